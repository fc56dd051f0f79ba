"""The paper's evaluation protocol (docs/method.md §13): 16-view renders of each result against the
style images, by FID and KID, beside the kit's geometric metrics.

- :func:`protocol_renders` — a mesh rendered from the protocol's :data:`PROTOCOL_VIEWS` turntable
  views, exactly as the style references of a style mesh are (``render_references``: normalized,
  clay shading, hard silhouette, supersampled), as RGB on white ``(16, 3, S, S)``.
- :func:`on_background` — straight RGBA images ``(N, 4, S, S)`` composited on a colour.
- :func:`image_distances` — FID and KID between two image sets with an
  :class:`~geostyle_lab.fid.InceptionFeatures` network, labelled with the network's weights.
- :func:`geometric_metrics` — the metrics of ``metrics.json`` plus roughness, and Chamfer to a
  target where one is known.
- :func:`evaluate_protocol` — all of it for one (source, result, style) triple, as ``geostyle eval``
  writes it. For the paper's table the renders of every result are pooled before the FID
  (:func:`image_distances` of the concatenated renders), which is what the comparison benchmark does.
"""

from __future__ import annotations

import numpy as np
import torch

from geostyle_lab.fid import (
    feature_frechet_distance,
    image_features,
    kernel_inception_distance,
)
from geostyle_lab.geometry.mesh import normalize
from geostyle_lab.guidance.references_io import render_references
from geostyle_lab.metrics import chamfer_to_target, evaluate, roughness

#: Views per result in the paper's FID protocol.
PROTOCOL_VIEWS = 16

__all__ = [
    "PROTOCOL_VIEWS",
    "evaluate_protocol",
    "geometric_metrics",
    "image_distances",
    "on_background",
    "protocol_renders",
]


def on_background(images: torch.Tensor, background=(1.0, 1.0, 1.0)) -> torch.Tensor:
    """``images: (N, 4, H, W)`` straight RGBA -> ``(N, 3, H, W)`` RGB over ``background``."""
    rgb, alpha = images[:, :3], images[:, 3:4]
    bg = images.new_tensor(background).view(1, 3, 1, 1)
    return rgb * alpha + bg * (1 - alpha)


def protocol_renders(
    vertices,
    faces,
    *,
    views: int = PROTOCOL_VIEWS,
    resolution: int = 256,
    elevation: float = 20.0,
    background=(1.0, 1.0, 1.0),
) -> torch.Tensor:
    """``(views, 3, resolution, resolution)`` renders of the mesh ``vertices (V, 3)``, ``faces (F, 3)``
    on the turntable of ``render_references`` (azimuth 360 i / views, the given elevation,
    distance 5, fov 30), normalized first, composited on ``background``."""
    v = torch.as_tensor(np.asarray(vertices, dtype=np.float32))
    f = torch.as_tensor(np.asarray(faces, dtype=np.int64))
    refs = render_references((v, f), n_views=views, resolution=resolution, elevation=elevation)
    return on_background(refs.images, background)


def image_distances(
    images: torch.Tensor,
    style: torch.Tensor,
    net,
    *,
    kid_subsets: int = 100,
    kid_subset_size: int = 1000,
    generator: torch.Generator | None = None,
) -> dict[str, object]:
    """FID and KID between ``images: (N, 3, H, W)`` and ``style: (M, 3, H', W')`` (RGB in [0, 1]).

    Returns ``fid``, ``kid``, ``kid_std`` (over the subsets, each of ``min(kid_subset_size, N, M)``
    images drawn by ``generator``), the image counts, and ``inception``: the network's label
    (``random-init …`` for a network without the published weights, whose numbers are not
    comparable with the paper's).
    """
    fx = image_features(net, images)
    fy = image_features(net, style)
    kid = kernel_inception_distance(
        fx, fy, subsets=kid_subsets, subset_size=kid_subset_size, generator=generator
    )
    return {
        "fid": feature_frechet_distance(fx, fy),
        "kid": kid["mean"],
        "kid_std": kid["std"],
        "kid_subset_size": kid["subset_size"],
        "fid_images": int(len(images)),
        "fid_style_images": int(len(style)),
        "inception": net.label,
    }


def geometric_metrics(source, result, references=None, target=None) -> dict[str, object]:
    """:func:`geostyle_lab.metrics.evaluate` of ``result`` against ``source`` (meshes with
    ``.vertices``, ``.faces``; the result in the source's frame) in the source's normalized frame,
    plus roughness; with a ``target`` mesh also Chamfer to it (each mesh on a unit diagonal) for
    the result and the source, their ratio, and the roughness ratio."""
    vs, norm = normalize(source.vertices)
    vr = norm.apply(result.vertices)
    out = evaluate(vs, source.faces, vr, result.faces, references)
    out["roughness_source"] = roughness(source.vertices, source.faces)
    out["roughness_result"] = roughness(result.vertices, result.faces)
    if target is not None:
        out["chamfer_to_target_source"] = chamfer_to_target(
            source.vertices, source.faces, target.vertices, target.faces
        )
        out["chamfer_to_target"] = chamfer_to_target(
            result.vertices, result.faces, target.vertices, target.faces
        )
        out["chamfer_to_target_ratio"] = out["chamfer_to_target"] / max(
            out["chamfer_to_target_source"], 1e-12
        )
        out["roughness_target"] = roughness(target.vertices, target.faces)
        out["roughness_ratio"] = out["roughness_result"] / max(out["roughness_target"], 1e-12)
    return out


def evaluate_protocol(
    source,
    result,
    references=None,
    *,
    target=None,
    inception=None,
    views: int = PROTOCOL_VIEWS,
    resolution: int = 256,
    kid_subsets: int = 100,
    kid_subset_size: int = 1000,
    generator: torch.Generator | None = None,
) -> dict[str, object]:
    """:func:`geometric_metrics`, and with an ``inception`` network and ``references`` the
    :func:`image_distances` of the result's :func:`protocol_renders` against the style images
    (composited on white, as the renders). Without a network ``fid`` stays None with the reason."""
    out = geometric_metrics(source, result, references, target)
    if inception is None:
        out["fid_note"] = (
            "FID/KID not computed: give --fid --inception PATH (the weights are never downloaded)"
        )
        return out
    if references is None:
        out["fid_note"] = "FID/KID not computed: no style images (--style)"
        return out
    renders = protocol_renders(result.vertices, result.faces, views=views, resolution=resolution)
    style = on_background(torch.as_tensor(references.images).float())
    out.pop("fid_note", None)
    out.update(
        image_distances(
            renders,
            style,
            inception,
            kid_subsets=kid_subsets,
            kid_subset_size=kid_subset_size,
            generator=generator,
        )
    )
    out["fid_views"] = views
    return out

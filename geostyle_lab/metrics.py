"""Evaluation of a stylization (the paper's App. C, and the kit's own measures): style agreement,
content kept, mesh quality.

All geometric metrics compare a *result* with its *source*, which share faces (the method keeps
topology and vertex order), and are computed in the source's normalized frame so that distances
are relative to its extent (the bounding-box diagonal, 2 after normalization).

- :func:`silhouette_iou` — agreement of the rendered silhouette with the reference images: for a
  reference with a known view, the IoU at that view; without views, the best IoU over a ring of
  candidate views. Averaged over references.
- :func:`chamfer_distance` — symmetric mean nearest-neighbour distance between surface samples,
  relative to the source extent (content kept).
- :func:`normal_consistency` — mean cosine between normals of adjacent faces (1 = smooth).
- :func:`jacobian_distortion` — per-face singular-value ratio of the in-plane deformation gradient.
- :func:`inverted_faces` — faces whose normal turned by more than 120° once the global rotation is
  removed (and, when the optimized Jacobians are given, faces with det J ≤ 0).
- :func:`edge_length_ratio` — the range of result / source edge lengths.
- :func:`chamfer_to_target` — for pairs whose target shape is known (the quality benchmark):
  Chamfer distance between the result and the target, each normalized on its own (bounding-box
  centre at the origin, unit diagonal), so it measures shape, not placement or size.
- :func:`roughness` — edge-length-weighted mean dihedral angle (radians) of the welded surface:
  folds and crumpling raise it; compare it with the target's.
- :func:`evaluate` — all of the above as the dict written to ``metrics.json``.

FID/KID need renders and an Inception network: :func:`evaluate` records ``fid: null`` with the
reason, and :mod:`geostyle_lab.evaluation` (``geostyle eval --fid --inception PATH``) computes
them with :mod:`geostyle_lab.fid`. See notebooks/07_ablations.ipynb.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from geostyle_lab.errors import ShapeError
from geostyle_lab.geometry.mesh import _topology, weld
from geostyle_lab.render import Renderer, Views

#: The headline metrics of a run, in the order summaries print them (CLI, batch tables).
SUMMARY_KEYS = (
    "silhouette_iou_source",
    "silhouette_iou_result",
    "chamfer_to_source",
    "inverted_faces",
    "faces_identical",
    "iterations",
    "skipped_steps",
)


def _face_frames(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edge vectors (F, 3, 2) and unnormalized normals (F, 3) of each face."""
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    e = np.stack([v1 - v0, v2 - v0], axis=-1)
    return e, np.cross(v1 - v0, v2 - v0)


def _unit(x: np.ndarray, eps: float = 1e-20) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), eps)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """Area-uniform surface samples (n, 3), deterministic for a seed.

    Not ``trimesh.sample.sample_surface``: its seeded draws (cumulative-area search, folded
    parallelogram) are as uniform but different points, which would move every recorded Chamfer
    value by Monte Carlo noise (~1e-3 relative at 20000 samples).
    """
    rng = np.random.default_rng(seed)
    _, normals = _face_frames(vertices, faces)
    area = 0.5 * np.linalg.norm(normals, axis=1)
    if area.sum() <= 0:
        return vertices[faces[:, 0]][:n]
    face = rng.choice(len(faces), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return np.einsum("nk,nkd->nd", bary, vertices[faces[face]])


def chamfer_distance(
    source: np.ndarray,
    source_faces: np.ndarray,
    result: np.ndarray,
    result_faces: np.ndarray,
    *,
    samples: int = 20000,
    seed: int = 0,
) -> float:
    """Symmetric mean nearest-neighbour distance between surface samples (in vertex units)."""
    a = sample_surface(source, source_faces, samples, seed)
    b = sample_surface(result, result_faces, samples, seed)  # same seed: identical meshes give 0
    d_ab, _ = cKDTree(b).query(a)
    d_ba, _ = cKDTree(a).query(b)
    return float(0.5 * (d_ab.mean() + d_ba.mean()))


def _sorted_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 3F face edges as sorted vertex pairs, sorted: ``edges (3F, 2)``, the face of each
    ``(3F,)``, and ``same (3F - 1,)``, True where a row repeats the previous row's edge."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    face_of = np.tile(np.arange(len(faces)), 3)
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    e = edges[order]
    return e, face_of[order], np.all(e[1:] == e[:-1], axis=1)


def unit_diagonal(vertices: np.ndarray) -> np.ndarray:
    """``vertices: (V, 3)`` moved to their bounding-box centre and scaled to a unit diagonal."""
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    diag = float(np.linalg.norm(hi - lo)) or 1.0
    return (v - 0.5 * (lo + hi)) / diag


def chamfer_to_target(
    result: np.ndarray,
    result_faces: np.ndarray,
    target: np.ndarray,
    target_faces: np.ndarray,
    *,
    samples: int = 20000,
    seed: int = 0,
) -> float:
    """Chamfer distance (:func:`chamfer_distance`) between ``result`` and ``target`` meshes, each
    normalized by :func:`unit_diagonal` (so in units of the bounding-box diagonal)."""
    return chamfer_distance(
        unit_diagonal(result), np.asarray(result_faces), unit_diagonal(target), np.asarray(target_faces),
        samples=samples, seed=seed,
    )


def roughness(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Edge-length-weighted mean dihedral angle (radians) over the interior edges of the welded mesh.

    The angle of an edge is the one between the normals of its two faces (0 when they are
    coplanar), so the measure is scale-invariant; seam duplicates are welded first, so a UV seam
    counts as the smooth edge it is. Edges with more than two faces are skipped.
    """

    welded = weld(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))
    v, f = welded.vertices, welded.faces
    _, n = _face_frames(v, f)
    n = _unit(n)
    e, fo, same = _sorted_edges(f)
    # an edge with exactly two faces: its pair is (k, k+1) and neither k-1 nor k+2 repeats it
    prev = np.concatenate([[False], same[:-1]])
    nxt = np.concatenate([same[1:], [False]])
    two = same & ~prev & ~nxt
    if not two.any():
        return 0.0
    a, b = fo[:-1][two], fo[1:][two]
    cos = np.clip(np.sum(n[a] * n[b], axis=1), -1.0, 1.0)
    angle = np.arccos(cos)
    ek = e[:-1][two]
    length = np.linalg.norm(v[ek[:, 0]] - v[ek[:, 1]], axis=1)
    return float(np.sum(angle * length) / max(np.sum(length), 1e-300))


def normal_consistency(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Mean cosine between the normals of faces sharing an edge (1 = perfectly smooth)."""
    _, n = _face_frames(vertices, faces)
    n = _unit(n)
    _, f, same = _sorted_edges(faces)
    if not same.any():
        return 1.0
    return float(np.mean(np.sum(n[f[1:][same]] * n[f[:-1][same]], axis=1)))


def jacobian_distortion(source: np.ndarray, result: np.ndarray, faces: np.ndarray) -> dict[str, float]:
    """Singular-value ratio σ_max/σ_min of each face's in-plane deformation gradient.

    The gradient maps the source triangle's edges onto the result's: J = E' E⁺ (3×3 of rank 2).
    Degenerate source faces are skipped. Returns ``{"mean": ..., "max": ...}``.
    """
    e, n = _face_frames(source, faces)
    e2, _ = _face_frames(result, faces)
    ok = np.linalg.norm(n, axis=1) > 1e-12 * max(np.abs(source).max(), 1.0) ** 2
    if not ok.any():
        return {"mean": 1.0, "max": 1.0}
    jac = e2[ok] @ np.linalg.pinv(e[ok])  # (F, 3, 3), rank 2
    sv = np.linalg.svd(jac, compute_uv=False)[:, :2]
    ratio = sv[:, 0] / np.maximum(sv[:, 1], 1e-12)
    return {"mean": float(ratio.mean()), "max": float(ratio.max())}


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation R minimizing ‖(a − ā) Rᵀ − (b − b̄)‖."""
    h = (a - a.mean(0)).T @ (b - b.mean(0))
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


def inverted_faces(
    source: np.ndarray,
    result: np.ndarray,
    faces: np.ndarray,
    jacobians: np.ndarray | torch.Tensor | None = None,
    *,
    flip_angle: float = 120.0,
) -> int:
    """Faces that flipped: normal turned by more than ``flip_angle`` once the global rotation is
    removed, or det J ≤ 0 for the optimized Jacobians when given.

    An inversion turns a face's normal by about 180°; a part rotated by a pose change (a leg swung
    forward) turns its faces by up to about 90°, which the default 120° does not count.
    """
    _, n0 = _face_frames(source, faces)
    _, n1 = _face_frames(result, faces)
    rot = _kabsch(source, result)
    valid = (np.linalg.norm(n0, axis=1) > 0) & (np.linalg.norm(n1, axis=1) > 0)
    cos = np.sum((n0 @ rot.T) * n1, axis=1) / np.maximum(
        np.linalg.norm(n0, axis=1) * np.linalg.norm(n1, axis=1), 1e-300
    )
    flipped = valid & (cos < np.cos(np.deg2rad(flip_angle)))
    if jacobians is not None:
        j = torch.as_tensor(jacobians).detach().double().cpu()
        flipped |= (torch.linalg.det(j) <= 0).numpy()
    return int(flipped.sum())


def edge_length_ratio(source: np.ndarray, result: np.ndarray, faces: np.ndarray) -> dict[str, float]:
    """Range of result / source edge lengths over all edges of non-degenerate faces."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    l0 = np.linalg.norm(source[edges[:, 0]] - source[edges[:, 1]], axis=1)
    l1 = np.linalg.norm(result[edges[:, 0]] - result[edges[:, 1]], axis=1)
    ok = l0 > 1e-12
    r = l1[ok] / l0[ok]
    return {"min": float(r.min()), "max": float(r.max())} if len(r) else {"min": 1.0, "max": 1.0}


def euler_characteristic(num_vertices: int, faces: np.ndarray) -> int:
    """V − E + F, with E the number of distinct undirected edges."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return int(num_vertices - len(np.unique(edges, axis=0)) + len(faces))


def welded_euler_characteristic(vertices: np.ndarray, faces: np.ndarray) -> int:
    """V − E + F of the welded mesh (coincident vertices merged, so UV seams are no boundaries),
    as ``geostyle info`` reports it (:func:`geostyle_lab.geometry.mesh.mesh_stats`); ``vertices: (V, 3)``,
    ``faces: (F, 3)``."""

    return int(_topology(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64))[
        "euler_characteristic"
    ])


def silhouette_iou(
    vertices: torch.Tensor | np.ndarray,
    faces: torch.Tensor | np.ndarray,
    references,
    *,
    resolution: int = 128,
    candidates: int = 16,
    elevations: tuple[float, ...] = (10.0, 20.0, 30.0),
    distance: float = 5.0,
    fov: float = 30.0,
) -> float:
    """Mean over references of the silhouette IoU with the rendered mesh (normalized frame).

    ``references`` has ``images`` (N, 4, H, W) with alpha in channel 3 and ``views`` (a Views or
    None). A reference with a view is compared at that view; without views, the best IoU over
    ``candidates`` azimuths × ``elevations`` is taken.
    """
    v = torch.as_tensor(np.asarray(vertices) if not torch.is_tensor(vertices) else vertices).float()
    f = torch.as_tensor(np.asarray(faces) if not torch.is_tensor(faces) else faces).long()
    images = torch.as_tensor(references.images).float()
    if images.ndim != 4 or images.shape[1] != 4:
        raise ShapeError(f"references must be (N, 4, H, W) RGBA, got {tuple(images.shape)}")
    ref_alpha = F.interpolate(images[:, 3:4], size=(resolution, resolution), mode="area") > 0.5
    renderer = Renderer(resolution=resolution, sigma=0.0)
    if references.views is not None:
        views = references.views
        with torch.no_grad():
            alpha = renderer(v, f, views)["alpha"] > 0.5
        inter = (alpha & ref_alpha).flatten(1).sum(1).float()
        union = (alpha | ref_alpha).flatten(1).sum(1).float().clamp_min(1)
        return float((inter / union).mean())
    az = torch.arange(candidates, dtype=torch.float32) * (360.0 / candidates)
    el = torch.tensor(elevations, dtype=torch.float32)
    az, el = torch.meshgrid(az, el, indexing="ij")
    n = az.numel()
    views = Views(
        azimuth=az.reshape(-1),
        elevation=el.reshape(-1),
        distance=torch.full((n,), float(distance)),
        fov=torch.full((n,), float(fov)),
    )
    with torch.no_grad():
        alpha = renderer(v, f, views)["alpha"] > 0.5  # (n, 1, H, W)
    inter = (alpha[None] & ref_alpha[:, None]).flatten(2).sum(2).float()
    union = (alpha[None] | ref_alpha[:, None]).flatten(2).sum(2).float().clamp_min(1)
    return float((inter / union).max(dim=1).values.mean())


def evaluate(
    source_vertices: np.ndarray,
    source_faces: np.ndarray,
    result_vertices: np.ndarray,
    result_faces: np.ndarray,
    references=None,
    *,
    jacobians: torch.Tensor | None = None,
    resolution: int = 128,
) -> dict[str, object]:
    """All metrics of a result vs its source, both given in the source's normalized frame."""
    src = np.asarray(source_vertices, dtype=np.float64)
    res = np.asarray(result_vertices, dtype=np.float64)
    f0 = np.asarray(source_faces, dtype=np.int64)
    f1 = np.asarray(result_faces, dtype=np.int64)
    extent = float(np.linalg.norm(src.max(0) - src.min(0))) or 1.0
    same_faces = f0.shape == f1.shape and bool(np.array_equal(f0, f1))
    out: dict[str, object] = {
        "faces_identical": same_faces,
        "vertex_count_identical": src.shape == res.shape,
        "euler_source": welded_euler_characteristic(src, f0),
        "euler_result": welded_euler_characteristic(res, f1),
        "chamfer_to_source": chamfer_distance(src, f0, res, f1) / extent,
        "normal_consistency_source": normal_consistency(src, f0),
        "normal_consistency_result": normal_consistency(res, f1),
    }
    if same_faces and src.shape == res.shape:
        dist = jacobian_distortion(src, res, f0)
        lengths = edge_length_ratio(src, res, f0)
        out.update(
            jacobian_distortion_mean=dist["mean"],
            jacobian_distortion_max=dist["max"],
            inverted_faces=inverted_faces(src, res, f0, jacobians),
            edge_length_ratio_min=lengths["min"],
            edge_length_ratio_max=lengths["max"],
        )
    else:
        out.update(inverted_faces=None)
    if references is not None:
        out["silhouette_iou_source"] = silhouette_iou(src, f0, references, resolution=resolution)
        out["silhouette_iou_result"] = silhouette_iou(res, f1, references, resolution=resolution)
    else:
        out["silhouette_iou_source"] = out["silhouette_iou_result"] = None
    out["fid"] = None
    out["fid_note"] = "FID/KID need an Inception network: geostyle eval --fid --inception PATH"
    return out

"""Normals, soft aggregation (SoftRas) and clay / normal shading.

Soft aggregation of the ``K`` faces of a pixel (``dist`` signed distance in pixels, negative inside;
``sigma`` the edge softness in pixels; ``gamma`` the depth softness in the units of depth):

* coverage, one-sided (default): ``D_k = 2 sigmoid(-max(dist_k, 0) / sigma)``: 1 on and inside
  the face, falling off outside it. SoftRas' two-sided ``D_k = sigmoid(-dist_k / sigma)`` is 1/2 on
  every edge, so a pixel centre on an edge *between* two faces of a surface gets alpha ~3/4: a
  wireframe of see-through seams wherever faces are larger than ``sigma``. The one-sided profile
  has no seams, at the price of a silhouette grown by about ``sigma`` (alpha 1/2 at
  ``1.1 sigma`` outside);
* silhouette ``alpha = 1 - prod_k (1 - D_k)`` (one-sided: ``1 - D = tanh(max(d, 0) / 2 sigma)``;
  two-sided: computed as ``-expm1(sum_k logsigmoid(dist_k / sigma))``, stable near 1);
* depth weights ``w_k = D_k exp(-(z_k - z_min) / gamma) / sum_j (...)`` (SoftRas' softmax over
  depth; ``z_min`` cancels out);

all computed per (pixel, face) entry of the :class:`Fragments` and summed per pixel with
deterministic segment sums;
* ``sigma = 0`` is the hard limit: ``D_k = [dist_k <= 0]`` and the nearest covering face takes
  all the weight.

SoftRas also puts the background into the depth softmax; with small ``gamma`` that makes colour
edges hard, so the renderer composites the foreground over the background with ``alpha`` instead
(``rgb = alpha * fg + (1 - alpha) * bg``): silhouette gradients then reach ``rgb`` as they do with
nvdiffrast's antialiasing. Shading is deferred: normals are blended with ``w`` and shaded once
per pixel.

See notebooks/00_quickstart.ipynb.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from geostyle_lab.render.rasterizer import Fragments
from geostyle_lab.render.search import _fast_cpu

__all__ = [
    "ClayMaterial",
    "Light",
    "blend_weights",
    "clay_shading",
    "coverage",
    "face_area_normals",
    "interpolate",
    "normal_shading",
    "segment_sum",
    "silhouette_alpha",
    "vertex_normals",
]


def face_area_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted face normals ``(..., F, 3)`` of ``vertices (..., V, 3)``: not unit length, their
    length is twice the face's area (for unit ones see :func:`geostyle_lab.geometry.mesh.face_normals`)."""
    v0, v1, v2 = (vertices.index_select(-2, faces[:, i]) for i in range(3))
    return torch.linalg.cross(v1 - v0, v2 - v0, dim=-1)


def vertex_normals(
    vertices: torch.Tensor, faces: torch.Tensor, eps: float = 1e-12, *, cpu_fast_paths: bool = True
) -> torch.Tensor:
    """Area-weighted unit vertex normals of ``vertices (V, 3)`` or ``(B, V, 3)``, differentiable.

    Deterministic on every device: on CPU the corners are accumulated with ``index_add`` (a
    sequential loop there); elsewhere with a segment sum over the corners sorted by vertex
    (``index_add`` uses atomics on CUDA). Vertices in no face (or only in degenerate faces) get a
    zero normal. ``cpu_fast_paths=False`` runs the other devices' code on CPU too (tests).
    """
    fn = face_area_normals(vertices, faces)  # (..., F, 3)
    corners = faces.T.reshape(-1)  # (3F,) corner-major: corner c of face f at c * F + f
    per_corner = fn.repeat(*([1] * (fn.dim() - 2)), 3, 1)  # (..., 3F, 3) in corner-major order
    if _fast_cpu(vertices, cpu_fast_paths):
        acc = fn.new_zeros(*fn.shape[:-2], vertices.shape[-2], 3).index_add(-2, corners, per_corner)
    else:
        order = torch.argsort(corners, stable=True)
        lengths = torch.bincount(corners, minlength=vertices.shape[-2])
        lengths = lengths.expand(*fn.shape[:-2], -1).contiguous()
        axis = fn.dim() - 2
        acc = torch.segment_reduce(per_corner.index_select(-2, order), "sum", lengths=lengths, axis=axis)
    return F.normalize(acc, dim=-1, eps=eps)


def interpolate(attributes: torch.Tensor, faces: torch.Tensor, fragments: Fragments) -> torch.Tensor:
    """Per-vertex ``attributes (V, C)`` or ``(B, V, C)`` interpolated at the fragments' entries:
    ``(N, C)`` with the perspective-correct barycentrics."""
    vidx = faces.index_select(0, fragments.face)  # (N, 3)
    if attributes.dim() == 3:
        vidx = vidx + fragments.view[:, None] * attributes.shape[1]
    flat = attributes.reshape(-1, attributes.shape[-1])
    bary = fragments.bary.unbind(1)  # one backward node for the three columns
    out = bary[0][:, None] * flat.index_select(0, vidx[:, 0])
    for j in (1, 2):
        out = out + bary[j][:, None] * flat.index_select(0, vidx[:, j])
    return out


def segment_sum(
    values: torch.Tensor,
    lengths: torch.Tensor,
    index: torch.Tensor | None = None,
    *,
    cpu_fast_paths: bool = True,
) -> torch.Tensor:
    """Sums ``(P, *C)`` of consecutive runs of ``values (N, *C)`` with ``lengths (P,)`` (deterministic).

    ``index (N,)``, optional: the run of each value (``0, 0, 1, ...``). With it, CPU tensors are
    summed with ``index_add``, several times faster there than ``segment_reduce`` both ways and
    as deterministic (it accumulates in order on CPU); other devices (and ``cpu_fast_paths=False``)
    use the segment sum.
    """
    if lengths.numel() == 0:
        return values.new_zeros((0, *values.shape[1:]))
    if index is not None and _fast_cpu(values, cpu_fast_paths):
        return values.new_zeros((lengths.shape[0], *values.shape[1:])).index_add(0, index, values)
    return torch.segment_reduce(values, "sum", lengths=lengths, axis=0)


def coverage(dist: torch.Tensor, sigma: float, one_sided: bool = True) -> torch.Tensor:
    """Coverage ``D (N,)`` in [0, 1] of entries at signed distance ``dist`` (pixels).

    ``one_sided``: ``D = 2 sigmoid(-max(dist, 0) / sigma)`` (1 inside the face); otherwise
    SoftRas' ``sigmoid(-dist / sigma)``. ``sigma = 0`` gives the hard 0/1 coverage.
    """
    if sigma == 0:
        return (dist <= 0).to(dist.dtype)
    if one_sided:
        return 2 * torch.sigmoid(-dist.clamp_min(0) / sigma)
    return torch.sigmoid(-dist / sigma)


def silhouette_alpha(
    dist: torch.Tensor,
    lengths: torch.Tensor,
    sigma: float,
    one_sided: bool = True,
    pixel: torch.Tensor | None = None,
    *,
    cpu_fast_paths: bool = True,
) -> torch.Tensor:
    """``alpha (P,) = 1 - prod_k (1 - D_k)`` over each pixel's entries (``lengths (P,)`` of them;
    ``pixel (N,)``, optional, each entry's pixel: see :func:`segment_sum`)."""
    fast = cpu_fast_paths
    inside = segment_sum((dist <= 0).to(dist.dtype), lengths, pixel, cpu_fast_paths=fast) > 0
    if sigma == 0:
        return inside.to(dist.dtype)
    if one_sided:  # 1 - 2 sigmoid(-x) = tanh(x / 2): exactly 0 inside a face, so alpha = 1 there
        outside = dist > 0
        safe = torch.where(outside, dist, torch.ones_like(dist))  # no log(0) even in the unused branch
        log_miss = torch.where(outside, torch.log(torch.tanh(safe / (2 * sigma))), torch.zeros_like(dist))
        return torch.where(
            inside,
            torch.ones_like(inside, dtype=dist.dtype),
            -torch.expm1(segment_sum(log_miss, lengths, pixel, cpu_fast_paths=fast)),
        )
    log_miss = F.logsigmoid(dist / sigma)  # log(1 - sigmoid(-x)) = logsigmoid(x)
    return -torch.expm1(segment_sum(log_miss, lengths, pixel, cpu_fast_paths=fast))


def blend_weights(
    depth: torch.Tensor,
    cover: torch.Tensor,
    lengths: torch.Tensor,
    pixel: torch.Tensor,
    gamma: float,
    hard: bool = False,
    *,
    cpu_fast_paths: bool = True,
) -> torch.Tensor:
    """Depth-softmax weights ``(N,)``, normalized per pixel: ``D_k exp(-(z_k - z_min) / gamma)``.

    ``pixel (N,)`` is each entry's pixel (runs of ``lengths``). Pixels without coverage get
    weights ~0. ``hard``: all the weight on each pixel's nearest entry (the first of its run).
    """
    if hard:
        first = torch.cumsum(lengths, 0) - lengths
        return torch.zeros_like(depth).index_fill(0, first, 1.0)
    if lengths.numel() == 0:
        return torch.zeros_like(depth)
    if _fast_cpu(depth, cpu_fast_paths):  # a max-scatter: faster there, and exact in any order
        z_min = depth.new_full(lengths.shape, torch.inf).scatter_reduce_(0, pixel, depth.detach(), "amin")
    else:
        z_min = torch.segment_reduce(depth.detach(), "min", lengths=lengths, axis=0)
    w = cover * torch.exp(((z_min.index_select(0, pixel) - depth) / gamma).clamp_min(-80.0))
    return w / (segment_sum(w, lengths, pixel, cpu_fast_paths=cpu_fast_paths).index_select(0, pixel) + 1e-12)


@dataclass(frozen=True)
class Light:
    """A directional light: ``direction`` points *towards* the light.

    ``frame="camera"`` lights move with the camera (OpenCV frame: x right, y down, z forward, so
    ``(0, 0, -1)`` comes from the camera); ``frame="world"`` lights are fixed (Y up).
    """

    direction: tuple[float, float, float]
    intensity: float
    frame: str = "camera"


def _default_lights() -> tuple[Light, ...]:
    return (
        Light((-0.4, -0.6, -1.0), 0.55),  # key: from the camera, above left
        Light((0.7, -0.1, -1.0), 0.2),  # fill: from the camera's right
        Light((0.0, 1.0, 0.0), 0.2, frame="world"),  # sky: from above
    )


@dataclass(frozen=True)
class ClayMaterial:
    """A matte clay look: Lambertian ``albedo`` under ``ambient`` plus directional lights.

    Default: the official code's diffuse ivory ``(1.0, 0.96, 0.86)``, lit from the camera and
    from above.
    """

    albedo: tuple[float, float, float] = (1.0, 0.96, 0.86)
    ambient: float = 0.2
    lights: tuple[Light, ...] = field(default_factory=_default_lights)

    def light_directions(self, rotation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World-space unit directions ``(B, L, 3)`` and intensities ``(L,)`` for views with
        world-to-camera ``rotation (B, 3, 3)``."""
        for light in self.lights:
            if light.frame not in ("camera", "world"):
                raise ValueError(f"light frame must be 'camera' or 'world', got {light.frame!r}")
        nb, opts = rotation.shape[0], {"device": rotation.device, "dtype": rotation.dtype}
        if not self.lights:
            return rotation.new_zeros(nb, 0, 3), rotation.new_zeros(0)
        d = F.normalize(torch.tensor([light.direction for light in self.lights], **opts), dim=-1)  # (L, 3)
        in_camera = torch.tensor([light.frame == "camera" for light in self.lights], device=rotation.device)
        world = torch.where(in_camera[:, None], d @ rotation, d)  # camera -> world: R^T d, row-wise
        power = torch.tensor([light.intensity for light in self.lights], **opts)
        return world, power


def clay_shading(
    normals: torch.Tensor,
    view: torch.Tensor,
    light_dirs: torch.Tensor,
    intensities: torch.Tensor,
    albedo: torch.Tensor,
    ambient: float,
) -> torch.Tensor:
    """Lambertian colour ``(P, 3)`` in [0, 1] of unit ``normals (P, 3)`` seen in views ``view (P,)``
    lit by ``light_dirs (B, L, 3)`` (world, towards the lights) of ``intensities (L,)``."""
    nb = light_dirs.shape[0]
    if view.numel() and bool((view[1:] >= view[:-1]).all()):  # grouped by view, as Fragments packs them
        parts = torch.split(normals, torch.bincount(view, minlength=nb).tolist())
        cosines = torch.cat([n @ light_dirs[b].T for b, n in enumerate(parts)])  # (P, L)
    else:
        cosines = torch.einsum("pc,plc->pl", normals, light_dirs.index_select(0, view))
    lambert = torch.relu(cosines)
    irradiance = ambient + lambert @ intensities[:, None]
    return (albedo * irradiance).clamp(0.0, 1.0)


def normal_shading(normals: torch.Tensor) -> torch.Tensor:
    """World normals mapped to colours ``(n + 1) / 2``."""
    return 0.5 * (normals + 1.0)

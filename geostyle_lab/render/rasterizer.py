"""Soft rasterization in pure PyTorch: for every pixel, the K nearest faces within a blur radius.

Two passes, SoftRas / PyTorch3D style, no custom kernels:

1. **Search (no autograd).** A face's screen bounding box (grown by the blur radius ``r`` and
   clipped to the image) is enumerated as a small dense window of pixel centres. Faces are grouped
   by window size (a ladder 1, 2, 3, 4, 6, 8, 12, ...; consecutive small groups share one
   window) and evaluated in chunks of at most ``max_slots`` (face, pixel) slots, so memory stays
   bounded and no pixels x faces matrix is ever built; large meshes are searched a few views at a
   time. A pixel is a *candidate* of a face when its centre lies in the grown box and
   within ``r`` of each edge line (the triangle offset outward by ``r``): this region holds every
   pixel within distance ``r`` of the face, plus a little near sharp corners, where the exact
   distance reported, and so the coverage, is small anyway. The candidates of each pixel are
   ranked by depth with one stable sort on a combined integer key (pixel id, depth bits) and the
   ``K`` nearest are kept.
2. **Values (autograd).** For the kept (pixel, k) pairs only, barycentrics, signed distances and
   depths are recomputed from the gathered projected vertices, so gradients reach the vertices.

``opaque=True`` (the renderer's default) treats surfaces as opaque: a pixel whose centre lies
inside some face (a *covered* pixel) keeps only the faces that cover it, within
``depth_tolerance`` of the nearest one; the other pixels keep every candidate. Covered pixels are
found first with a cheap pass over unexpanded boxes; only faces whose grown box reaches an
uncovered pixel (tested with an integral image) are then enumerated with the blur radius. So
the soft work scales with the silhouette, not with the surface. ``opaque=False`` keeps every
candidate of every pixel (SoftRas).

Conventions:

* pixel centres are integers (kornia): pixel ``(x, y)`` samples the point ``(x, y)``.
* faces are **two-sided**: a face counts whatever its winding; ``Fragments.facing`` says which
  side the camera sees (+1: counter-clockwise in the image, the side the right-hand normal
  points to) so shading can flip normals towards the camera.
* **clipping**: a face with any vertex at camera depth ``<= near`` is dropped entirely (no
  partial clipping). Degenerate faces (twice the screen area below ``1e-6 px^2 + 1e-5 *
  (longest edge)^2``: zero-area, collinear, or slivers too thin for float32) and faces with
  non-finite coordinates are dropped too, so nothing divides by a vanishing depth or area.
* barycentrics are clipped to the triangle (clamped at 0, renormalized) before the perspective
  correction, so depth and attributes of pixels just outside a face come from its boundary.
* signed distance: Euclidean screen distance in pixels from the pixel centre to the triangle,
  negative inside.

See notebooks/00_quickstart.ipynb.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import torch

from geostyle_lab.errors import MeshError, ShapeError
from geostyle_lab.render.search import (
    _DEFAULT_TUNING,
    SearchTuning,
    _nonzero,
    _search,
)

__all__ = ["Fragments", "SearchTuning", "check_faces", "rasterize"]


@dataclass
class Fragments:
    """The (pixel, face) pairs the rasterizer kept: the ``K`` nearest faces of each touched pixel.

    Packed over the ``P`` touched pixels and the ``N`` kept pairs ("entries"):

    * ``pixels (P,)`` int64 flat pixel ids ``b * H * W + y * W + x``, sorted;
    * per entry, sorted by pixel then depth: ``pixel (N,)`` index into ``pixels``, ``rank (N,)``
      depth rank within the pixel (0 = nearest), ``view (N,)``, ``face (N,)`` face index,
      ``bary (N, 3)`` perspective-correct barycentrics, ``depth (N,)`` camera-frame depth,
      ``dist (N,)`` signed distance in pixels (negative inside), ``facing (N,)`` +1 when the
      camera sees the side the right-hand normal points to, else -1.

    :meth:`slots` lays entry values out as ``(K', P, ...)`` (slot-major, ``K' <= K`` the most
    faces any pixel kept), :meth:`per_pixel` as ``(B, H, W, K, ...)`` images, :meth:`dense` puts
    per-pixel values into ``(B, H, W, ...)`` images.
    """

    pixels: torch.Tensor
    pixel: torch.Tensor
    rank: torch.Tensor
    view: torch.Tensor
    face: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor
    dist: torch.Tensor
    facing: torch.Tensor
    faces_per_pixel: int
    batch_size: int
    height: int
    width: int

    @cached_property
    def lengths(self) -> torch.Tensor:
        """``(P,)`` number of entries of each touched pixel (entries are runs of these)."""
        return torch.bincount(self.pixel, minlength=self.pixels.shape[0])

    @property
    def num_slots(self) -> int:
        """``K'``: the most faces kept at any pixel (0 when nothing is drawn)."""
        return int(self.rank.max()) + 1 if self.rank.numel() else 0

    @property
    def batch_index(self) -> torch.Tensor:
        """``(P,)`` view index of each touched pixel."""
        return torch.div(self.pixels, self.height * self.width, rounding_mode="floor")

    def slots(self, values: torch.Tensor, fill: float = 0.0, num_slots: int | None = None) -> torch.Tensor:
        """Entry values ``(N, *C)`` laid out slot-major as ``(K', P, *C)``, ``fill`` in empty slots."""
        k = self.num_slots if num_slots is None else num_slots
        out = values.new_full((k, self.pixels.shape[0], *values.shape[1:]), fill)
        return out.index_put((self.rank, self.pixel), values)

    def valid_slots(self, num_slots: int | None = None) -> torch.Tensor:
        """``(K', P)`` bool, True where a slot holds a face."""
        k = self.num_slots if num_slots is None else num_slots
        out = torch.zeros(k, self.pixels.shape[0], dtype=torch.bool, device=self.pixels.device)
        return out.index_put((self.rank, self.pixel), torch.ones_like(self.rank, dtype=torch.bool))

    def dense(self, values: torch.Tensor, fill: float = 0.0) -> torch.Tensor:
        """Per-pixel values ``(P, *C)`` scattered into ``(B, H, W, *C)`` images filled with ``fill``."""
        b, h, w = self.batch_size, self.height, self.width
        out = values.new_full((b * h * w, *values.shape[1:]), fill)
        out = out.index_copy(0, self.pixels, values)
        return out.view(b, h, w, *values.shape[1:])

    def per_pixel(self, values: torch.Tensor, fill: float = 0.0) -> torch.Tensor:
        """Entry values ``(N, *C)`` as ``(B, H, W, K, *C)`` images (PyTorch3D's layout)."""
        k = self.faces_per_pixel
        slots = self.slots(values, fill, num_slots=k)  # (K, P, *C)
        return self.dense(slots.transpose(0, 1), fill)


def check_faces(faces: torch.Tensor, num_vertices: int) -> torch.Tensor:
    """Validate ``faces (F, 3)`` integer indices into ``num_vertices`` vertices; return them as int64."""
    if not isinstance(faces, torch.Tensor) or faces.dim() != 2 or faces.shape[-1] != 3:
        shape = tuple(faces.shape) if isinstance(faces, torch.Tensor) else type(faces).__name__
        raise ShapeError(f"faces must be (F, 3) int64, got {shape}")
    if faces.is_floating_point() or faces.is_complex() or faces.dtype == torch.bool:
        raise ShapeError(f"faces must be (F, 3) int64, got dtype {faces.dtype}")
    faces = faces.long()
    if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= num_vertices):
        raise MeshError(f"faces index vertices outside [0, {num_vertices})")
    return faces


def _segment_distance2(dxj, dyj, dxk, dyk, w):
    """Squared distances ``(3, N)`` from the pixel to the three edges (segments), from the corners
    relative to the pixel; ``w`` are the (pixel, v_j, v_k) cross products."""
    ex, ey = dxk - dxj, dyk - dyj  # edge opposite corner i
    len2 = (ex * ex + ey * ey).clamp_min(1e-20)
    t = -(dxj * ex + dyj * ey) / len2  # position of the foot of the pixel along the edge
    excess = t - t.clamp(0.0, 1.0)
    return w * w / len2 + len2 * excess * excess


def _pair_values(screen, faces, b, f, px, py, inside_grad=True, fast=True):
    """Differentiable barycentrics, signed distance, depth and facing of (face, pixel) pairs.

    ``screen (B, V, 3)`` projected vertices (u, v, depth); ``b, f, px, py (N,)``.
    Returns ``bary (N, 3)``, ``dist (N,)``, ``depth (N,)``, ``facing (N,)``. Computed
    structure-of-arrays, ``(3 corners, N)``. ``inside_grad=False`` computes the distances of
    pairs whose pixel lies inside the face without autograd (their gradient is then zero).
    """
    nv = screen.shape[1]
    vidx = (faces.index_select(0, f).T + b * nv).reshape(-1)  # (3N,) corner-major
    cols = screen.reshape(-1, 3).T  # (3 uvz, B*V)
    x, y, z = (cols[i].index_select(0, vidx).view(3, -1) for i in range(3))  # (3, N) each
    dx = x - px.to(screen.dtype)  # corner minus pixel centre
    dy = y - py.to(screen.dtype)
    dxj, dxk, dyj, dyk = dx.roll(-1, 0), dx.roll(-2, 0), dy.roll(-1, 0), dy.roll(-2, 0)
    w = dxj * dyk - dxk * dyj  # twice the signed area of (p, v_j, v_k): l_i = w_i / area
    area = w.sum(0)
    area = torch.where(area == 0, torch.ones_like(area), area)  # never for kept faces; no NaN regardless
    lam = w / area
    inside = (lam.detach() >= 0).all(0)
    if inside_grad:
        d = torch.sqrt(_segment_distance2(dxj, dyj, dxk, dyk, w).amin(0).clamp_min(1e-12))
        dist = torch.where(inside, -d, d)
    else:  # only the pairs outside their face carry a distance gradient
        out = _nonzero(~inside, fast)
        parts = [t.index_select(1, out) for t in (dxj, dyj, dxk, dyk, w)]
        d_out = torch.sqrt(_segment_distance2(*parts).amin(0).clamp_min(1e-12))
        with torch.no_grad():
            d_all = torch.sqrt(_segment_distance2(dxj, dyj, dxk, dyk, w).amin(0).clamp_min(1e-12))
        dist = torch.where(inside, -d_all, 0.0).index_put((out,), d_out)
    # Quotients; the same values computed with products (c unnormalized, reciprocals) differ in
    # float rounding, and so do the runs that use them.
    lam_c = lam.clamp_min(0.0)
    lam_c = lam_c / lam_c.sum(0).clamp_min(1e-30)
    q = lam_c / z  # perspective correction: 1/z is affine in screen space
    qs = q.sum(0).clamp_min(1e-30)
    bary = (q / qs).T
    depth = 1.0 / qs
    facing = -torch.sign(area.detach())  # +1 when the right-hand normal faces the camera
    return bary, dist, depth, facing


def rasterize(
    screen: torch.Tensor,
    faces: torch.Tensor,
    height: int,
    width: int,
    *,
    blur_radius: float = 0.0,
    faces_per_pixel: int = 1,
    opaque: bool = True,
    depth_tolerance: float = math.inf,
    near: float = 1e-2,
    max_slots: int = 1 << 22,
    max_candidates: int = 1 << 24,
    inside_grad: bool = True,
    tuning: SearchTuning | None = None,
) -> Fragments:
    """Find, for every pixel, the ``faces_per_pixel`` nearest faces within ``blur_radius`` pixels.

    ``screen (B, V, 3)``: projected vertices ``(u, v, depth)`` per view, e.g. from
    :meth:`geostyle_lab.render.Views.project`; gradients flow from the fragment values back to it.
    ``faces (F, 3)`` int64. ``blur_radius = 0`` keeps only faces that cover the pixel centre.
    ``opaque``: covered pixels keep only their covering faces within ``depth_tolerance`` (depth
    units) of the nearest (see the module docstring); ``False`` gives SoftRas' candidate set.
    ``max_slots`` bounds the (face, pixel) slots evaluated at once and ``max_candidates`` the
    candidates held before they are reduced to the K nearest, so memory stays bounded for any
    mesh and camera. ``inside_grad=False`` skips the distance gradient of pairs whose pixel lies
    inside the face (their distances are still reported; the renderer's opaque mode does not need
    it). ``tuning`` (:class:`SearchTuning`) splits the work otherwise, never changing the result.
    See notebooks/00_quickstart.ipynb.
    """
    if screen.dim() != 3 or screen.shape[-1] != 3:
        raise ShapeError(f"screen vertices must be (B, V, 3), got {tuple(screen.shape)}")
    faces = check_faces(faces, screen.shape[1])
    return _rasterize(
        screen,
        faces,
        height,
        width,
        blur_radius=blur_radius,
        faces_per_pixel=faces_per_pixel,
        opaque=opaque,
        depth_tolerance=depth_tolerance,
        near=near,
        max_slots=max_slots,
        max_candidates=max_candidates,
        inside_grad=inside_grad,
        tuning=tuning,
    )


def _rasterize(
    screen, faces, height, width, *, blur_radius, faces_per_pixel, opaque, depth_tolerance, near, max_slots,
    max_candidates, inside_grad, tuning=None,
) -> Fragments:  # fmt: skip
    """:func:`rasterize` for ``faces`` already checked against ``screen`` (int64, in range)."""
    if faces_per_pixel < 1:
        raise MeshError(f"faces_per_pixel must be >= 1, got {faces_per_pixel}")
    if blur_radius < 0:
        raise MeshError(f"blur_radius must be >= 0, got {blur_radius}")
    tuning = _DEFAULT_TUNING if tuning is None else tuning
    nb, k = screen.shape[0], int(faces_per_pixel)
    args = (float(blur_radius), k, bool(opaque), float(depth_tolerance), float(near), int(max_slots))
    step = max(1, tuning.search_rows // max(faces.shape[0], 1))  # views per search: working set in cache
    parts = []
    for v0 in range(0, max(nb, 1), step):  # (one search even for no views)
        found = _search(
            screen[v0 : v0 + step].detach(), faces, height, width, *args, int(max_candidates), tuning
        )
        if v0:  # the part's pixel ids and views are local to it
            found = (found[0] + v0 * height * width, *found[1:3], found[3] + v0, found[4])
        parts.append(found)
    # each pixel belongs to one view, so the parts, in view order, are already sorted by pixel
    pid, rank, first, b, f = parts[0] if len(parts) == 1 else (torch.cat(t) for t in zip(*parts))
    pixels = pid[first]
    pixel = torch.cumsum(first.long(), 0) - 1
    rem = pid - b * (height * width)
    py = torch.div(rem, width, rounding_mode="floor")
    px = rem - py * width
    bary, dist, depth, facing = _pair_values(screen, faces, b, f, px, py, inside_grad, tuning.cpu_fast_paths)
    return Fragments(
        pixels=pixels,
        pixel=pixel,
        rank=rank,
        view=b,
        face=f,
        bary=bary,
        depth=depth,
        dist=dist,
        facing=facing,
        faces_per_pixel=k,
        batch_size=nb,
        height=height,
        width=width,
    )

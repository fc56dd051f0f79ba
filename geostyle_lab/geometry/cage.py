"""Coarse level: auxiliary sphere mesh, oriented-box cages and the cage loss (docs/method.md §6, §8).

The pieces, each a small function or class:

- :func:`farthest_point_sampling` picks well-spread vertices; :func:`build_aux_mesh` places a small
  icosphere at each (official code: subdivision 0, radius 0.03 in normalized coordinates), adds the
  symmetric partner of every sample when mirror planes are given, and returns an :class:`AuxMesh`.
- :func:`fit_obb` fits an :class:`OrientedBox` (PCA frame and extents) to a part's points;
  :func:`fit_part_boxes` does it for every part at once (a stacked box, leading dimension L).
- :class:`CageTransform` holds per-part scale s_l, rotation R_l and translation T_l, initialized to
  identity; a point of part l moves to ``p' = s_l R_l (p - c_l) + c_l + T_l`` about its box centre
  c_l, and the part's box moves with it (:meth:`CageTransform.transform_boxes`).
- :func:`trilinear_coordinates` gives the 8 cage coefficients of points w.r.t. a box's corners.
- :class:`Cages` bundles the source boxes, the source coefficients of every vertex and the
  transform; :func:`cage_loss` is docs/method.md §6::

      L_cage = (1/L) sum_l (1/|C_l|) sum_{v_i in C_l} || W_i^aux - W_i^tgt ||^2

  with W^aux the coefficients of the SOURCE vertex in its SOURCE box (equal to those of the
  cage-transformed source vertex in the transformed box, because trilinear coordinates are
  invariant under a similarity transform of point and box together; computed once) and W^tgt those
  of the DEFORMED vertex in the TRANSFORMED box.
- The cage-loss weight lambda_6(t) (paper, official) is defined once, as
  :func:`geostyle_lab.method.objective.cage_weight`, the one the pipeline uses.

Conventions: boxes store ``axes`` as ROWS (``axes[..., k, :]`` is the k-th unit axis, descending
variance, right-handed), ``extents`` as full side lengths along those axes, ``center`` as the box
centre (not the centroid). Corner ``k`` (0..7) has bits ``b_a = (k >> a) & 1`` for axes a = 0, 1, 2:
``corner_k = center + sum_a (b_a - 1/2) extents_a axes_a``; its trilinear weight is
``prod_a (u_a if b_a else 1 - u_a)`` with ``u`` the point's box coordinates in [0, 1] inside the box.

See notebooks/04_parts_and_cages.ipynb.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from torch import nn

from geostyle_lab.errors import ConfigError, MeshError, PartsError, ShapeError

__all__ = [
    "AuxMesh",
    "CageTransform",
    "Cages",
    "OrientedBox",
    "build_aux_mesh",
    "cage_loss",
    "attachment_loss",
    "part_junctions",
    "corner_bits",
    "farthest_point_sampling",
    "fit_obb",
    "fit_part_boxes",
    "rotation_6d_to_matrix",
    "axis_angle_to_matrix",
    "transform_points",
    "trilinear_coordinates",
]


def _as_points(points, name: str = "vertices") -> torch.Tensor:
    """(N, 3) float tensor; numpy input becomes float64 torch (CPU)."""
    if isinstance(points, torch.Tensor):
        t = points
    else:
        t = torch.as_tensor(np.asarray(points, dtype=np.float64))
    if t.ndim != 2 or t.shape[1] != 3:
        raise ShapeError(f"{name} must be (N, 3), got {tuple(t.shape)}")
    if not t.dtype.is_floating_point:
        t = t.double()
    return t


def _as_labels(labels, num: int, device, name: str = "vertex_labels") -> torch.Tensor:
    if labels is None:
        return torch.zeros(num, dtype=torch.long, device=device)
    t = labels if isinstance(labels, torch.Tensor) else torch.as_tensor(np.asarray(labels))
    if t.ndim != 1 or t.shape[0] != num:
        raise ShapeError(f"{name} must be ({num},) integers, got {tuple(t.shape)}")
    if t.dtype.is_floating_point or t.dtype == torch.bool:
        raise PartsError(f"{name} must be integers, got {t.dtype}")
    t = t.to(device=device, dtype=torch.long)
    if num and int(t.min()) < 0:
        raise PartsError(f"{name} must be >= 0, got {int(t.min())}")
    return t


# ----------------------------------------------------------------------------------------------
# farthest point sampling and the auxiliary mesh
# ----------------------------------------------------------------------------------------------


def _sample_count(n: int, num_samples: int | None, ratio: float | None, default: int) -> int:
    if num_samples is not None and ratio is not None:
        raise ConfigError("give num_samples or ratio, not both")
    if ratio is not None:
        if not 0.0 < ratio <= 1.0:
            raise ConfigError(f"ratio must be in (0, 1], got {ratio}")
        return max(1, int(round(ratio * n)))
    k = min(default, n) if num_samples is None else int(num_samples)
    if not 1 <= k <= n:
        raise ConfigError(f"num_samples must be in [1, {n}], got {num_samples}")
    return k


def farthest_point_sampling(points, num_samples: int | None = None, *, ratio: float | None = None,
                            start: int | None = None, seed: int = 0):
    """Greedy farthest point sampling of ``points: (N, 3)`` (numpy or torch), O(N K) time, O(N) memory.

    The first sample is ``start`` (default: drawn from ``numpy.random.default_rng(seed)``); each next
    sample maximizes the Euclidean distance to the samples chosen so far (ties: lowest index).
    Give ``num_samples`` (K) or ``ratio`` (K = round(ratio N)); neither: K = min(N, 1000).

    Returns ``(K,)`` int64 indices: a numpy array for numpy input, a torch tensor on the input's
    device for torch input. See notebooks/04_parts_and_cages.ipynb.
    """
    is_torch = isinstance(points, torch.Tensor)
    pts = _as_points(points, "points").detach()
    n = pts.shape[0]
    if n == 0:
        raise MeshError("points must not be empty")
    k = _sample_count(n, num_samples, ratio, 1000)
    first = int(np.random.default_rng(seed).integers(n)) if start is None else int(start)
    if not 0 <= first < n:
        raise ConfigError(f"start must be in [0, {n}), got {start}")
    index = torch.empty(k, dtype=torch.long, device=pts.device)
    index[0] = first
    nearest = (pts - pts[first]).square().sum(dim=1)  # squared distance to the chosen set
    for s in range(1, k):
        nxt = torch.argmax(nearest)
        index[s] = nxt
        nearest = torch.minimum(nearest, (pts - pts[nxt]).square().sum(dim=1))
    return index if is_torch else index.cpu().numpy()


def _planes_as_arrays(planes) -> list[tuple[np.ndarray, np.ndarray]]:
    """Mirror planes from SymmetryPlane-like objects (``.normal``, ``.point``), ``(normal, point)``
    tuples or bare normals (planes through the origin, the normalized-coordinates convention)."""
    out = []
    for plane in planes or ():
        if hasattr(plane, "normal"):
            normal, point = plane.normal, getattr(plane, "point", None)
        elif isinstance(plane, (tuple, list)) and len(plane) == 2 and np.ndim(plane[0]) == 1:
            normal, point = plane
        else:
            normal, point = plane, None
        normal = np.asarray(torch.as_tensor(normal).detach().cpu(), dtype=np.float64).reshape(-1)
        if normal.shape != (3,) or not np.linalg.norm(normal) > 0:
            raise ConfigError(f"a symmetry plane normal must be a non-zero (3,) vector, got {normal}")
        point = np.zeros(3) if point is None else np.asarray(
            torch.as_tensor(point).detach().cpu(), dtype=np.float64).reshape(3)
        out.append((normal / np.linalg.norm(normal), point))
    return out


def _reflect(points: np.ndarray, normal: np.ndarray, point: np.ndarray) -> np.ndarray:
    return points - 2.0 * ((points - point) @ normal)[:, None] * normal


def _unique_in_order(index: np.ndarray) -> np.ndarray:
    _, first = np.unique(index, return_index=True)
    return index[np.sort(first)]


@dataclass
class AuxMesh:
    """The auxiliary mesh: one small sphere (a shared template) per sampled vertex.

    Attributes:
        centres: (S, 3) source sphere centres (= ``vertices[indices]``).
        indices: (S,) int64 indices of the sampled source vertices.
        labels: (S,) int64 part label of each sample (its vertex's label).
        template_vertices: (Vs, 3) sphere template centred at the origin (already scaled to radius).
        template_faces: (Fs, 3) int64 template faces.
        radius: absolute sphere radius.
        pairs: one (P, 2) int64 tensor of sample-index mirror pairs per plane (``i <= j``, self-pairs
            for samples on the plane), for :func:`geostyle_lab.geometry.symmetry.symmetry_loss` on the
            centres (it sums over a list of planes).
    """

    centres: torch.Tensor
    indices: torch.Tensor
    labels: torch.Tensor
    template_vertices: torch.Tensor
    template_faces: torch.Tensor
    radius: float
    pairs: list[torch.Tensor] = field(default_factory=list)

    @property
    def num_samples(self) -> int:
        return int(self.centres.shape[0])

    def mesh_vertices(self, centres: torch.Tensor | None = None) -> torch.Tensor:
        """Vertices (S * Vs, 3) of the spheres around ``centres: (S, 3)`` (default: the source
        centres), sample-major; differentiable in ``centres``."""
        c = self.centres if centres is None else centres
        if c.ndim != 2 or c.shape != self.centres.shape:
            raise ShapeError(f"centres must be {tuple(self.centres.shape)}, got {tuple(c.shape)}")
        return (c[:, None, :] + self.template_vertices.to(c)[None]).reshape(-1, 3)

    @property
    def faces(self) -> torch.Tensor:
        """Faces (S * Fs, 3) int64 of the sphere union, matching :meth:`mesh_vertices`."""
        nv = self.template_vertices.shape[0]
        offsets = torch.arange(self.num_samples, device=self.template_faces.device) * nv
        return (self.template_faces[None] + offsets[:, None, None]).reshape(-1, 3)

    def centres_tensor(self, device=None, dtype=None) -> torch.Tensor:
        """The source centres (S, 3) on ``device`` / in ``dtype``."""
        return self.centres.to(device=device, dtype=dtype)

    def labels_tensor(self, device=None) -> torch.Tensor:
        """The sample part labels (S,) int64 on ``device``."""
        return self.labels.to(device=device)

    def faces_tensor(self, device=None) -> torch.Tensor:
        """:attr:`faces` on ``device``."""
        return self.faces.to(device=device)

    def symmetric_pairs(self, device=None) -> list[torch.Tensor]:
        """:attr:`pairs` (one (P, 2) tensor per plane) on ``device``."""
        return [p.to(device=device) for p in self.pairs]

    def set_centres(self, centres: torch.Tensor) -> None:
        """Replace the source centres (e.g. commit the cage motion before refitting the cages)."""
        if centres.shape != self.centres.shape:
            raise ShapeError(f"centres must be {tuple(self.centres.shape)}, got {tuple(centres.shape)}")
        self.centres = centres.detach().to(self.centres).clone()

    def to(self, device=None, dtype=None) -> AuxMesh:
        """A copy on ``device`` with float tensors cast to ``dtype``."""
        def move(t: torch.Tensor) -> torch.Tensor:
            return t.to(device=device, dtype=dtype if t.dtype.is_floating_point else None)

        return AuxMesh(move(self.centres), move(self.indices), move(self.labels),
                       move(self.template_vertices), move(self.template_faces), self.radius,
                       [move(p) for p in self.pairs])


def build_aux_mesh(vertices, vertex_labels=None, num_samples: int | None = None, ratio: float | None = None,
                   radius: float = 0.03, subdivisions: int = 0, planes: Sequence | None = None,
                   seed: int = 0, *, device=None, dtype=None) -> AuxMesh:
    """Auxiliary sphere mesh of ``vertices: (V, 3)`` with ``vertex_labels: (V,)`` (None: one part).

    Samples ``num_samples`` vertices (or ``ratio`` V; neither: min(V, 1000), a kit default — the
    paper gives no count) by :func:`farthest_point_sampling` from a start drawn with
    ``seed``. With mirror ``planes`` (SymmetryPlane objects, ``(normal, point)`` tuples, or bare
    normals meaning planes through the origin) every sample's mirror image is snapped to its
    nearest vertex and added (repeated over the planes, so the set is closed under them), duplicates
    dropped, so S >= K. Sphere: icosphere of ``subdivisions`` (official: 0, 12 vertices) with
    ``radius`` in units of the half bounding-box diagonal (official: 0.03 of the normalized mesh,
    whose half-diagonal is 1; so in normalized coordinates the radius is absolute).

    Tensors follow the input (torch in keeps device and dtype; numpy in gives float64 CPU tensors)
    unless ``device`` / ``dtype`` are given. Render it with
    ``renderer(aux.mesh_vertices(centres), aux.faces, views)``.
    See notebooks/04_parts_and_cages.ipynb.
    """
    verts = _as_points(vertices)
    verts = verts.to(device=device or verts.device, dtype=dtype or verts.dtype)
    labels = _as_labels(vertex_labels, verts.shape[0], verts.device)
    if radius <= 0:
        raise ConfigError(f"radius must be > 0, got {radius}")
    if subdivisions < 0:
        raise ConfigError(f"subdivisions must be >= 0, got {subdivisions}")
    v_np = verts.detach().cpu().double().numpy()
    index = np.asarray(farthest_point_sampling(v_np, num_samples, ratio=ratio, seed=seed))
    plane_list = _planes_as_arrays(planes)
    if plane_list:
        tree = cKDTree(v_np)
        for normal, point in plane_list:
            _, partner = tree.query(_reflect(v_np[index], normal, point))
            index = _unique_in_order(np.concatenate([index, partner]))
    centres_np = v_np[index]
    pairs = []
    if plane_list:
        centre_tree = cKDTree(centres_np)
        for normal, point in plane_list:
            _, j = centre_tree.query(_reflect(centres_np, normal, point))
            i = np.arange(len(index))
            lo, hi = np.minimum(i, j), np.maximum(i, j)
            keys = np.unique(lo * len(index) + hi)
            pairs.append(torch.as_tensor(np.stack([keys // len(index), keys % len(index)], 1),
                                         dtype=torch.long, device=verts.device))
    lo, hi = v_np.min(axis=0), v_np.max(axis=0)
    half_diag = 0.5 * float(np.linalg.norm(hi - lo)) or 1.0
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    idx_t = torch.as_tensor(index, dtype=torch.long, device=verts.device)
    return AuxMesh(
        centres=verts.detach()[idx_t].clone(),
        indices=idx_t,
        labels=labels[idx_t],
        template_vertices=torch.as_tensor(np.asarray(sphere.vertices) * radius * half_diag,
                                          dtype=verts.dtype, device=verts.device),
        template_faces=torch.as_tensor(np.asarray(sphere.faces), dtype=torch.long, device=verts.device),
        radius=radius * half_diag,
        pairs=pairs,
    )


# ----------------------------------------------------------------------------------------------
# oriented boxes and trilinear coordinates
# ----------------------------------------------------------------------------------------------


def corner_bits(device=None, dtype=torch.float64) -> torch.Tensor:
    """(8, 3) corner bit table: row k is ``((k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1)``."""
    k = torch.arange(8, device=device)
    return torch.stack([(k >> a) & 1 for a in range(3)], dim=1).to(dtype)


@dataclass
class OrientedBox:
    """An oriented box, or a stack of them (leading batch dimensions ``...``).

    Attributes:
        center: (..., 3) box centre.
        axes: (..., 3, 3) unit axes as ROWS (``axes[..., k, :]``), descending variance, right-handed.
        extents: (..., 3) full side lengths along the axes.
    """

    center: torch.Tensor
    axes: torch.Tensor
    extents: torch.Tensor

    @property
    def batch_shape(self) -> torch.Size:
        return self.center.shape[:-1]

    def __len__(self) -> int:
        if self.center.ndim == 1:
            raise TypeError("an unbatched OrientedBox has no len()")
        return int(self.center.shape[0])

    def __getitem__(self, index) -> OrientedBox:
        if self.center.ndim == 1:
            raise TypeError("an unbatched OrientedBox cannot be indexed")
        return OrientedBox(self.center[index], self.axes[index], self.extents[index])

    def edges(self) -> torch.Tensor:
        """(..., 3, 3) edge vectors as rows: ``extents_a * axes_a``."""
        return self.axes * self.extents[..., :, None]

    def corners(self) -> torch.Tensor:
        """(..., 8, 3) corners, corner k = ``center + sum_a (bit_a(k) - 1/2) extents_a axes_a``."""
        bits = corner_bits(self.center.device, self.center.dtype) - 0.5  # (8, 3)
        return self.center[..., None, :] + bits @ self.edges()

    def detach(self) -> OrientedBox:
        return OrientedBox(self.center.detach(), self.axes.detach(), self.extents.detach())

    def to(self, device=None, dtype=None) -> OrientedBox:
        return OrientedBox(self.center.to(device, dtype), self.axes.to(device, dtype),
                           self.extents.to(device, dtype))


def _fix_sign(axis: torch.Tensor, proj: torch.Tensor) -> torch.Tensor:
    """Sign so that the third moment of the projections is positive; for (nearly) symmetric spreads
    the largest-magnitude component of the axis is made positive (first such index)."""
    m3 = proj.pow(3).mean()
    scale = proj.square().mean().clamp_min(1e-300).pow(1.5)
    if abs(float(m3)) > 1e-6 * float(scale):
        return axis if m3 > 0 else -axis
    return axis if axis[int(torch.argmax(axis.abs()))] > 0 else -axis


#: Relative gap between two PCA variances under which :func:`fit_obb` takes world axes (kit).
AMBIGUOUS_PCA_GAP = 0.05


def fit_obb(points, *, min_extent: float = 0.01, scale: float | None = None) -> OrientedBox:
    """Oriented bounding box of ``points: (N, 3)`` from PCA (not differentiable; source boxes).

    Axes: covariance eigenvectors in descending variance (rows); when two variances are within
    ``AMBIGUOUS_PCA_GAP`` of the largest (a round part, whose PCA frame is arbitrary), the world
    axes in descending variance instead. Signs: the first two axes so that
    the third moment of the points along them is positive (falling back, for symmetric spreads, to
    "largest component positive"); the third is ``axes[0] x axes[1]`` (right-handed). Extents: the
    full extent of the points along each axis, at least ``min_extent * scale`` (``scale`` defaults to
    the box's own diagonal), so flat and tiny parts keep an invertible box. The centre is the box
    centre. Float64 internally; the result has the input's dtype/device (numpy in: float64 torch).
    """
    pts = _as_points(points, "points").detach()
    if pts.shape[0] == 0:
        raise PartsError("cannot fit a box to an empty point set")
    x = pts.double()
    mean = x.mean(dim=0)
    centred = x - mean
    cov = centred.T @ centred / x.shape[0]
    evals, vecs = torch.linalg.eigh(cov)
    axes = vecs.flip(1).T.contiguous()  # rows, descending variance
    gaps = evals.diff() / evals[-1].clamp_min(1e-300)
    if bool((gaps < AMBIGUOUS_PCA_GAP).any()):
        # Two variances (nearly) equal: the eigenvectors in their plane are arbitrary, set by
        # rounding. Take the world axes instead, in descending variance along them, so that a
        # round part (a sphere, a disc) gets a box its scales can stretch along X, Y or Z.
        order = torch.argsort(cov.diagonal(), descending=True)
        axes = torch.eye(3, dtype=x.dtype, device=x.device)[order]
    a0 = _fix_sign(axes[0], centred @ axes[0])
    a1 = _fix_sign(axes[1], centred @ axes[1])
    a2 = torch.linalg.cross(a0, a1)
    axes = torch.stack([a0, a1, a2 / a2.norm()])
    proj = centred @ axes.T
    lo, hi = proj.min(dim=0).values, proj.max(dim=0).values
    extents = hi - lo
    reference = float(extents.norm()) if scale is None else float(scale)
    floor = min_extent * reference
    if not floor > 0:
        raise PartsError("cannot fit a box to coincident points without a positive scale")
    center = mean + (0.5 * (lo + hi)) @ axes
    extents = extents.clamp_min(floor)
    return OrientedBox(center.to(pts), axes.to(pts), extents.to(pts))


def fit_part_boxes(vertices, vertex_labels, num_parts: int | None = None, *,
                   min_extent: float = 0.01) -> OrientedBox:
    """One :func:`fit_obb` box per part, stacked: center (L, 3), axes (L, 3, 3), extents (L, 3).

    ``vertex_labels: (V,)`` in [0, L), ``L = num_parts`` (default ``max + 1``). Minimum extent:
    ``min_extent`` times the bounding-box diagonal of ALL vertices. A part without vertices gets a
    placeholder box (all-vertex centroid, identity axes, extents = the diagonal); :class:`Cages`
    leaves such parts out of the loss.
    """
    verts = _as_points(vertices).detach()
    labels = _as_labels(vertex_labels, verts.shape[0], verts.device)
    top = int(labels.max()) + 1 if labels.numel() else 0
    num = top if num_parts is None else int(num_parts)
    if num < max(top, 1):
        raise PartsError(f"num_parts={num_parts} but labels go up to {top - 1}")
    diag = float((verts.max(dim=0).values - verts.min(dim=0).values).norm()) or 1.0
    centers, axes, extents = [], [], []
    for part in range(num):
        members = verts[labels == part]
        if members.shape[0] == 0:
            box = OrientedBox(verts.mean(dim=0), torch.eye(3, dtype=verts.dtype, device=verts.device),
                              torch.full((3,), diag, dtype=verts.dtype, device=verts.device))
        else:
            box = fit_obb(members, min_extent=min_extent, scale=diag)
        centers.append(box.center)
        axes.append(box.axes)
        extents.append(box.extents)
    return OrientedBox(torch.stack(centers), torch.stack(axes), torch.stack(extents))


def _weights_from_local(u: torch.Tensor) -> torch.Tensor:
    """Trilinear weights (..., 8) from box coordinates ``u: (..., 3)`` (0..1 inside the box).

    ``W[k] = prod_a (u_a if bit_a(k) else 1 - u_a)``, built as the outer product of the per-axis
    pairs ``(1 - u_a, u_a)`` laid out as [b2, b1, b0] so that the flat index is ``b0 + 2 b1 + 4 b2``.
    """
    f = torch.stack([1.0 - u, u], dim=-1)  # (..., 3, 2): f[..., a, b]
    w = f[..., 2, :, None, None] * f[..., 1, None, :, None] * f[..., 0, None, None, :]  # (..., 2, 2, 2)
    return w.reshape(*u.shape[:-1], 8)


def _box_coordinates(points: torch.Tensor, box: OrientedBox, labels: torch.Tensor | None = None,
                     orthonormal: bool = False) -> torch.Tensor:
    """Box coordinates u (N, 3) with ``p = center + (u - 1/2) @ edges``; see trilinear_coordinates."""
    if orthonormal:  # E^-1 = axes^T diag(1 / extents)
        inv = box.axes.transpose(-1, -2) / box.extents[..., None, :]
    else:
        inv = torch.linalg.inv(box.edges())  # (..., 3, 3): p - c = u' @ E  =>  u' = (p - c) @ E^-1
    center = box.center
    if labels is not None:
        if box.center.ndim != 2:
            raise ConfigError("labels need a stacked box (L, ...)")
        labels = _as_labels(labels, points.shape[0], points.device, "labels")
        if points.shape[0] and int(labels.max()) >= box.center.shape[0]:
            raise PartsError(f"labels go up to {int(labels.max())} but there are {box.center.shape[0]} boxes")
        inv, center = inv[labels], center[labels]
    return ((points - center)[..., None, :] @ inv)[..., 0, :] + 0.5


def trilinear_coordinates(points: torch.Tensor, box: OrientedBox,
                          labels: torch.Tensor | None = None) -> torch.Tensor:
    """Trilinear (cage) coefficients ``W: (N, 8)`` of ``points: (N, 3)`` w.r.t. the box corners.

    ``box`` is one box (applied to every point), a stack with batch shape (N,) (one per point), or,
    with ``labels: (N,)``, a stack of L boxes indexed per point. The box coordinates solve
    ``p = center + (u - 1/2) @ edges`` (any parallelepiped), and ``W_k = prod_a (u_a or 1 - u_a)`` by
    the corner bits. They sum to 1, reproduce the point exactly (``W @ corners = p``, inside and
    outside the box: trilinear extrapolation of an affine function is exact), and are invariant
    under a similarity (indeed any affine) transform of point and box together. Differentiable in
    the points and the box tensors.
    """
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ShapeError(f"points must be (N, 3), got {tuple(points.shape)}")
    return _weights_from_local(_box_coordinates(points, box, labels))


# ----------------------------------------------------------------------------------------------
# per-part cage transforms
# ----------------------------------------------------------------------------------------------


def rotation_6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) rotation by Gram-Schmidt (Zhou et al. 2019); the first three numbers
    give the first COLUMN direction, the last three the second. ``[1,0,0, 0,1,0]`` is the identity.
    (kornia 0.9 has no 6D conversion.)"""
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True)
    b2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = b2 / b2.norm(dim=-1, keepdim=True)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def axis_angle_to_matrix(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle (direction = axis, norm = angle in radians) -> (..., 3, 3) by Rodrigues,
    ``R = I + a K + b K^2`` with ``K = [w]_x``, ``a = sin t / t``, ``b = (1 - cos t) / t^2``, Taylor
    series near t = 0 (finite gradients at the identity).

    Equal to ``kornia.geometry.conversions.axis_angle_to_rotation_matrix`` of kornia >= 0.9 up to
    float64 rounding (tests/test_cage.py), but kept here: kornia 0.9 needs Python >= 3.11 and torch
    >= 2.5.1, while this package allows Python 3.10, torch 2.1 and kornia 0.7, whose version divides
    the axis by ``t + 1e-6`` (matrices off by ~2.5e-6, not orthogonal)."""
    t2 = w.square().sum(-1)
    small = t2 < 1e-8
    t2_safe = torch.where(small, torch.ones_like(t2), t2)
    t = t2_safe.sqrt()
    a = torch.where(small, 1.0 - t2 / 6.0, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(t)) / t2_safe)
    zero = torch.zeros_like(w[..., 0])
    k = torch.stack([zero, -w[..., 2], w[..., 1], w[..., 2], zero, -w[..., 0], -w[..., 1], w[..., 0], zero],
                    dim=-1).reshape(*w.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(k)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


class CageTransform(nn.Module):
    """Per-part similarity (or box-frame anisotropic) transforms, initialized to identity.

    Parameters (L = ``num_parts``): ``scale`` (L, 1), or (L, 3) with ``per_axis_scale`` (scales along
    the part's own box axes); ``rotation`` (L, 6) for ``"6d"`` or (L, 3) for ``"axis_angle"``;
    ``translation`` (L, 3). Scale is parametrized directly (s = 1 at start), as in the paper's
    ``s_l R_l p + T_l``; here it acts about the box centre c_l:
    ``p' = R_l S_l (p - c_l) + c_l + T_l`` with ``S_l = s_l I`` or ``B_l diag(s_l) B_l^T`` (B_l the box
    axes as columns). See notebooks/04_parts_and_cages.ipynb.
    """

    def __init__(self, num_parts: int, per_axis_scale: bool = False, rotation: str = "6d", *,
                 bounds: tuple[float, float, float] | None = None, device=None, dtype=None):
        super().__init__()
        if num_parts < 1:
            raise ConfigError(f"num_parts must be >= 1, got {num_parts}")
        if rotation not in ("6d", "axis_angle"):
            raise ConfigError(f"rotation must be '6d' or 'axis_angle', got {rotation!r}")
        if bounds is not None:
            if len(bounds) != 3 or not all(float(b) > 0 for b in bounds):
                raise ConfigError(f"bounds must be three positive numbers (max scale factor, max angle in "
                                  f"degrees, max translation), got {bounds!r}")
            if float(bounds[0]) <= 1.0:
                raise ConfigError(f"the max scale factor of the bounds must be > 1, got {bounds[0]}")
            rotation = "axis_angle"  # the bounded rotation is an axis-angle vector with bounded entries
        self.num_parts = int(num_parts)
        self.per_axis_scale = bool(per_axis_scale)
        self.rotation_kind = rotation
        self.bounds = None if bounds is None else tuple(float(b) for b in bounds)
        kw = {"device": device, "dtype": dtype}
        self.scale = nn.Parameter(torch.ones(num_parts, 3 if per_axis_scale else 1, **kw))
        self.rotation = nn.Parameter(torch.zeros(num_parts, 6 if rotation == "6d" else 3, **kw))
        self.translation = nn.Parameter(torch.zeros(num_parts, 3, **kw))
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Back to the identity (the official loop starts each iteration from fresh parameters)."""
        self.scale.fill_(0.0 if self.bounds else 1.0)
        self.rotation.zero_()
        if self.rotation_kind == "6d":
            self.rotation[:, 0] = 1.0
            self.rotation[:, 4] = 1.0
        self.translation.zero_()

    # With ``bounds = (s_max, a_max, t_max)`` the parameters are unconstrained and map to
    # s = s_max^tanh(u) in [1/s_max, s_max], axis-angle entries a_max tanh(u) (degrees), and
    # translation entries t_max tanh(u); all are the identity at u = 0 with unit slope there
    # (up to the bound's scale), so small steps act as in the direct parametrization.
    def _scale_values(self) -> torch.Tensor:
        if self.bounds is None:
            return self.scale
        return torch.exp(math.log(self.bounds[0]) * torch.tanh(self.scale))

    def translations(self) -> torch.Tensor:
        """(L, 3) translations T_l."""
        if self.bounds is None:
            return self.translation
        return self.bounds[2] * torch.tanh(self.translation)

    def rotations(self) -> torch.Tensor:
        """(L, 3, 3) rotation matrices R_l (acting on column vectors)."""
        if self.rotation_kind == "6d":
            return rotation_6d_to_matrix(self.rotation)
        if self.bounds is None:
            return axis_angle_to_matrix(self.rotation)
        return axis_angle_to_matrix(math.radians(self.bounds[1]) * torch.tanh(self.rotation))

    def scales(self) -> torch.Tensor:
        """(L, 3) scale along each box axis (equal entries for the uniform scale)."""
        return self._scale_values().expand(self.num_parts, 3)

    def _check(self, boxes: OrientedBox) -> None:
        if boxes.center.ndim != 2 or boxes.center.shape[0] != self.num_parts:
            raise PartsError(f"boxes must be a stack of {self.num_parts}, "
                             f"got batch {tuple(boxes.batch_shape)}")

    def linear_maps(self, boxes: OrientedBox) -> torch.Tensor:
        """(L, 3, 3) the linear part ``A_l = R_l S_l`` acting on column vectors ``p - c_l``."""
        self._check(boxes)
        rot = self.rotations().to(boxes.axes)
        if not self.per_axis_scale:
            return rot * self._scale_values().to(boxes.axes)[:, :, None]
        frame = boxes.axes.transpose(-1, -2)  # columns = box axes
        stretch = frame @ (self.scales().to(boxes.axes)[:, :, None] * boxes.axes)  # B diag(s) B^T
        return rot @ stretch

    def transform_boxes(self, boxes: OrientedBox) -> OrientedBox:
        """The boxes moved by their part transforms (centre + T, axes rotated, extents scaled);
        differentiable in the parameters. Negative scales give negative extents (still valid)."""
        self._check(boxes)
        rot = self.rotations().to(boxes.axes)
        return OrientedBox(boxes.center + self.translations().to(boxes.center),
                           boxes.axes @ rot.transpose(-1, -2),
                           boxes.extents * self.scales().to(boxes.extents))

    def transform_points(self, points: torch.Tensor, labels: torch.Tensor,
                         boxes: OrientedBox) -> torch.Tensor:
        """Move ``points: (N, 3)`` of parts ``labels: (N,)``: ``p' = A_l (p - c_l) + c_l + T_l``."""
        if points.ndim != 2 or points.shape[1] != 3:
            raise ShapeError(f"points must be (N, 3), got {tuple(points.shape)}")
        labels = _as_labels(labels, points.shape[0], points.device, "labels")
        maps = self.linear_maps(boxes)
        center = boxes.center[labels]
        moved = (maps[labels] @ (points - center)[..., None])[..., 0]
        return moved + center + self.translations().to(points)[labels]

    def forward(self, points: torch.Tensor, labels: torch.Tensor, boxes: OrientedBox) -> torch.Tensor:
        return self.transform_points(points, labels, boxes)


def transform_points(points: torch.Tensor, labels: torch.Tensor, boxes: OrientedBox,
                     transform: CageTransform) -> torch.Tensor:
    """``transform.transform_points(points, labels, boxes)``: each point follows its part's cage
    transform about its box centre (e.g. the auxiliary sphere centres)."""
    return transform.transform_points(points, labels, boxes)


# ----------------------------------------------------------------------------------------------
# cages and the cage loss
# ----------------------------------------------------------------------------------------------


class Cages(nn.Module):
    """Source part boxes, the source cage coefficients of every vertex, and the part transforms.

    Build with :meth:`fit` (fits the boxes) or from given boxes. Buffers: ``center``,
    ``axes``, ``extents`` (the source boxes), ``labels`` (V,), ``source_local`` (V, 3) (box coordinates
    of the source vertices in their source boxes), ``source_coefficients`` (V, 8) = W^aux (their
    trilinear weights), ``vertex_weights`` (V,) = 1 / (L |C_l|) with L the
    number of non-empty parts. ``transform`` is the :class:`CageTransform` whose parameters the
    coarse step optimizes. See notebooks/04_parts_and_cages.ipynb.
    """

    def __init__(self, boxes: OrientedBox, source_vertices: torch.Tensor, vertex_labels,
                 transform: CageTransform | None = None, *, per_axis_scale: bool = False,
                 rotation: str = "6d", min_extent: float = 0.01,
                 bounds: tuple[float, float, float] | None = None):
        super().__init__()
        verts = _as_points(source_vertices).detach()
        self.min_extent = float(min_extent)
        if boxes.center.ndim != 2:
            raise PartsError("Cages need a stack of boxes (L, ...), e.g. from fit_part_boxes")
        num_parts = boxes.center.shape[0]
        labels = _as_labels(vertex_labels, verts.shape[0], verts.device)
        if verts.shape[0] and int(labels.max()) >= num_parts:
            raise PartsError(f"vertex_labels go up to {int(labels.max())} but there are {num_parts} boxes")
        boxes = boxes.detach().to(verts.device, verts.dtype)
        gram = boxes.axes @ boxes.axes.transpose(-1, -2)
        if not torch.allclose(gram, torch.eye(3, dtype=gram.dtype, device=gram.device).expand_as(gram),
                              atol=1e-5):
            raise PartsError("cage boxes need orthonormal axes (rows)")
        self.register_buffer("center", boxes.center.clone())
        self.register_buffer("axes", boxes.axes.clone())
        self.register_buffer("extents", boxes.extents.clone())
        self.register_buffer("labels", labels.clone())
        self._source_vertices = verts
        self.register_buffer("source_local", _box_coordinates(verts, boxes, labels))
        self.register_buffer("source_coefficients", _weights_from_local(self.source_local))
        counts = torch.bincount(labels, minlength=num_parts).to(verts.dtype)
        nonempty = int((counts > 0).sum())
        weight_per_part = torch.where(counts > 0, 1.0 / (max(nonempty, 1) * counts.clamp_min(1)),
                                      torch.zeros_like(counts))
        self.register_buffer("vertex_weights", weight_per_part[labels])
        if transform is None:
            transform = CageTransform(num_parts, per_axis_scale, rotation, bounds=bounds, device=verts.device,
                                      dtype=verts.dtype)
        elif transform.num_parts != num_parts:
            raise PartsError(f"transform has {transform.num_parts} parts, boxes {num_parts}")
        self.transform = transform
        self.root = None  # optional whole-shape cage (see add_root)

    def add_root(self) -> Cages:
        """Add a whole-shape cage: one more bounded transform on the box of all vertices, whose
        linear map multiplies every part's in :meth:`linear_maps` (a kit option: a whole shape
        stretched is one parameter, not the same stretch found separately for every part).
        Uses the options and bounds of the part transforms. Returns ``self``."""
        verts = self._source_vertices
        box = fit_obb(verts, min_extent=self.min_extent)
        self.register_buffer("root_axes", box.axes[None].clone())
        t = self.transform
        self.root = CageTransform(1, True, t.rotation_kind, bounds=t.bounds, device=verts.device,
                                  dtype=verts.dtype)
        return self

    def linear_maps(self) -> torch.Tensor:
        """(L, 3, 3) the linear map of every part's cage, times the whole-shape cage's when there
        is one (:meth:`add_root`); differentiable in the cage parameters."""
        maps = self.transform.linear_maps(self.boxes)
        if self.root is None:
            return maps
        axes = self.root_axes
        root_box = OrientedBox(torch.zeros_like(axes[:, 0]), axes, torch.ones_like(axes[:, 0]))
        return self.root.linear_maps(root_box) @ maps

    @classmethod
    def fit(cls, vertices, vertex_labels, num_parts: int | None = None, *, min_extent: float = 0.01,
            per_axis_scale: bool = False, rotation: str = "6d",
            bounds: tuple[float, float, float] | None = None, device=None, dtype=None) -> Cages:
        """Fit one box per part (:func:`fit_part_boxes`) and build the cages of ``vertices: (V, 3)``
        with identity transforms. Tensors follow ``vertices`` unless ``device`` / ``dtype`` are given
        (numpy in: float64). ``bounds``: see :class:`CageTransform`."""
        verts = _as_points(vertices).detach()
        verts = verts.to(device=device or verts.device, dtype=dtype or verts.dtype)
        boxes = fit_part_boxes(verts, vertex_labels, num_parts, min_extent=min_extent)
        return cls(boxes, verts, vertex_labels, per_axis_scale=per_axis_scale, rotation=rotation,
                   min_extent=min_extent, bounds=bounds)

    def refit(self, vertices, vertex_labels=None) -> Cages:
        """New cages fitted to ``vertices: (V, 3)`` (e.g. the current deformed mesh) with fresh,
        identity transforms, the same options, device and dtype (the official per-iteration refit).
        ``vertex_labels`` default to :attr:`labels`."""
        labels = self.labels if vertex_labels is None else vertex_labels
        verts = _as_points(vertices).detach().to(self.center)
        return Cages.fit(verts, labels, self.num_parts, min_extent=self.min_extent,
                         per_axis_scale=self.transform.per_axis_scale, rotation=self.transform.rotation_kind,
                         bounds=self.transform.bounds)

    @property
    def num_parts(self) -> int:
        return int(self.center.shape[0])

    @property
    def boxes(self) -> OrientedBox:
        """The source boxes (stack of L)."""
        return OrientedBox(self.center, self.axes, self.extents)

    def transformed_boxes(self) -> OrientedBox:
        """The boxes after the current part transforms; differentiable in the cage parameters."""
        return self.transform.transform_boxes(self.boxes)

    def transform_points(self, points: torch.Tensor, labels) -> torch.Tensor:
        """Points of parts ``labels`` moved by their cage transforms (e.g. aux sphere centres)."""
        return self.transform.transform_points(points, labels, self.boxes)

    def reset_parameters(self) -> None:
        self.transform.reset_parameters()

    def target_local(self, vertices: torch.Tensor, detach_cage: bool = True) -> torch.Tensor:
        """Box coordinates (V, 3) of ``vertices: (V, 3)`` (in the cages' vertex order) in their parts'
        transformed boxes: 0..1 inside a box, :func:`trilinear_coordinates` are their trilinear weights.

        Uses the closed-form inverse of a box, ``E^-1 = axes^T diag(1 / extents)`` (the axes stay
        orthonormal under the rotations): ``u = p @ E_l^-1 + (1/2 - c_l @ E_l^-1)``, the products with
        all L parts in one (V, 3) x (3, 3L) matmul, each vertex's own part picked by ``gather``.
        """
        boxes = self.transformed_boxes()
        if detach_cage:
            boxes = boxes.detach()
        boxes = boxes.to(vertices.device, vertices.dtype)
        num_parts = boxes.center.shape[0]
        inv = boxes.axes.transpose(-1, -2) / boxes.extents[:, None, :]  # (L, 3, 3)
        offset = 0.5 - (boxes.center[:, None, :] @ inv)[:, 0, :]  # (L, 3)
        proj = (vertices @ inv.permute(1, 0, 2).reshape(3, 3 * num_parts)).view(-1, num_parts, 3)
        index = self.labels[:, None, None].expand(-1, 1, 3)
        return proj.gather(1, index)[:, 0, :] + offset[self.labels]

    def target_coefficients(self, vertices: torch.Tensor, detach_cage: bool = True) -> torch.Tensor:
        """W^tgt: (V, 8) trilinear coordinates of ``vertices`` in their parts' transformed boxes."""
        return _weights_from_local(self.target_local(vertices, detach_cage))


def _trilinear_sq_distance(u: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """``||W(u) - W(s)||^2`` per row for box coordinates ``u, s: (N, 3)``, without forming W.

    W is a tensor product of per-axis pairs f(x) = (1 - x, x), so inner products factor per axis:
    ``W(u).W(s) = prod_a B_a`` with ``B_a = (1-u_a)(1-s_a) + u_a s_a``. Writing
    ``W(u).W(u) = prod_a (B_a + alpha_a)`` and ``W(s).W(s) = prod_a (B_a - beta_a)`` with
    ``alpha = d (2u - 1)``, ``beta = d (2s - 1)``, ``d = u - s`` (so ``alpha - beta = 2 d^2``), the
    ``prod B`` terms cancel analytically, leaving only terms of order d^2:
    ``sum_a 2 d_a^2 B_b B_c + sum_c (alpha_a alpha_b + beta_a beta_b) B_c + prod alpha - prod beta``.
    Float32-accurate near zero (the naive ``||W(u)||^2 - 2 W(u).W(s) + ||W(s)||^2`` is not), and about
    half the cost of building the (N, 8) coefficients.
    """
    d = u - s
    b = 1.0 - u - s + 2.0 * u * s
    al = d * (2.0 * u - 1.0)
    be = d * (2.0 * s - 1.0)
    b0, b1, b2 = b.unbind(-1)
    a0, a1, a2 = al.unbind(-1)
    c0, c1, c2 = be.unbind(-1)
    e0, e1, e2 = (2.0 * d.square()).unbind(-1)
    return (e0 * b1 * b2 + e1 * b0 * b2 + e2 * b0 * b1
            + (a0 * a1 + c0 * c1) * b2 + (a0 * a2 + c0 * c2) * b1 + (a1 * a2 + c1 * c2) * b0
            + a0 * a1 * a2 - c0 * c1 * c2)


def cage_loss(vertices: torch.Tensor, parts, cages: Cages, *, detach_cage: bool = True) -> torch.Tensor:
    """Cage loss of docs/method.md §6 for the deformed ``vertices: (V, 3)`` with part labels ``parts: (V,)``.

    ``L = (1/L) sum_l (1/|C_l|) sum_{i in C_l} ||W_i^aux - W_i^tgt||^2`` with W^aux =
    ``cages.source_coefficients`` and W^tgt the trilinear coordinates of the deformed vertex in its
    part's transformed box. Zero when every vertex follows its part's cage transform; gradients reach
    the vertices, and the cage parameters unless ``detach_cage`` (default True: the paper's Jacobian
    step treats the cages as fixed). ``parts`` must be the labels the cages were built with (``None``:
    use ``cages.labels``). See notebooks/04_parts_and_cages.ipynb.
    """
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ShapeError(f"vertices must be (V, 3), got {tuple(vertices.shape)}")
    if vertices.shape[0] != cages.labels.shape[0]:
        raise ShapeError(f"vertices have {vertices.shape[0]} rows but the cages {cages.labels.shape[0]}")
    if parts is not None and parts is not cages.labels:
        labels = _as_labels(parts, vertices.shape[0], cages.labels.device, "parts")
        if not torch.equal(labels, cages.labels):
            raise PartsError("parts differ from the labels the cages were built with")
    local = cages.target_local(vertices, detach_cage)
    per_vertex = _trilinear_sq_distance(local, cages.source_local.to(local))  # ||W^tgt - W^aux||^2
    return (per_vertex * cages.vertex_weights.to(local)).sum()


def part_junctions(vertices, faces, vertex_labels) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where adjacent parts meet: the midpoints of the mesh edges whose two vertices have different
    part labels.

    ``vertices: (V, 3)``, ``faces: (F, 3)``, ``vertex_labels: (V,)``. Returns ``points: (J, 3)`` (same
    dtype and device as ``vertices`` when a tensor, else float64), and the two parts ``a, b: (J,)``
    long of each junction edge (``a < b``), each undirected edge once. Empty when the parts never
    touch (e.g. one part per connected component).
    """
    verts = _as_points(vertices).detach()
    f = torch.as_tensor(np.asarray(faces if not torch.is_tensor(faces) else faces.cpu()), dtype=torch.long)
    labels = _as_labels(vertex_labels, verts.shape[0], torch.device("cpu"))
    edges = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).sort(dim=1).values.unique(dim=0)
    la, lb = labels[edges[:, 0]], labels[edges[:, 1]]
    cut = (la != lb) & (la >= 0) & (lb >= 0)
    edges, la, lb = edges[cut].to(verts.device), la[cut].to(verts.device), lb[cut].to(verts.device)
    points = 0.5 * (verts[edges[:, 0]] + verts[edges[:, 1]])
    return points, torch.minimum(la, lb), torch.maximum(la, lb)


def attachment_loss(
    cages: Cages, points: torch.Tensor, part_a: torch.Tensor, part_b: torch.Tensor
) -> torch.Tensor:
    """How far adjacent part cages pull apart where their parts meet (a kit term, not the paper's).

    ``L_attach = mean_j ||A_a(p_j) - A_b(p_j)||^2 / d^2`` over the junction points ``p_j`` of
    :func:`part_junctions`, with ``A_l`` the cage transform of part ``l`` and ``d`` the cages' mean box
    diagonal, so the term is scale-free. Zero when the two transforms agree on every junction (the
    parts stay attached: a leg may stretch, but its top stays under the table top). Differentiable
    in the cage parameters; 0 (still in the graph) without junctions.
    """
    if points.shape[0] == 0:
        return cages.transform.translation.sum() * 0.0
    a = cages.transform_points(points, part_a)
    b = cages.transform_points(points, part_b)
    diag2 = cages.extents.square().sum(-1).mean().clamp_min(1e-12)
    return (a - b).square().sum(-1).mean() / diag2

"""Oriented part boxes (PCA frame and extents) and trilinear coordinates w.r.t. their corners."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from geostyle_lab.errors import ConfigError, PartsError, ShapeError
from geostyle_lab.geometry.cage.inputs import as_labels, as_points

__all__ = ["AMBIGUOUS_PCA_GAP", "OrientedBox", "box_coordinates", "corner_bits", "fit_obb", "fit_part_boxes",
           "trilinear_coordinates", "weights_from_local"]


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
    pts = as_points(points, "points").detach()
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
    verts = as_points(vertices).detach()
    labels = as_labels(vertex_labels, verts.shape[0], verts.device)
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


def weights_from_local(u: torch.Tensor) -> torch.Tensor:
    """Trilinear weights (..., 8) from box coordinates ``u: (..., 3)`` (0..1 inside the box).

    ``W[k] = prod_a (u_a if bit_a(k) else 1 - u_a)``, built as the outer product of the per-axis
    pairs ``(1 - u_a, u_a)`` laid out as [b2, b1, b0] so that the flat index is ``b0 + 2 b1 + 4 b2``.
    """
    f = torch.stack([1.0 - u, u], dim=-1)  # (..., 3, 2): f[..., a, b]
    w = f[..., 2, :, None, None] * f[..., 1, None, :, None] * f[..., 0, None, None, :]  # (..., 2, 2, 2)
    return w.reshape(*u.shape[:-1], 8)


def box_coordinates(points: torch.Tensor, box: OrientedBox, labels: torch.Tensor | None = None,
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
        labels = as_labels(labels, points.shape[0], points.device, "labels")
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
    return weights_from_local(box_coordinates(points, box, labels))

"""Part boxes refitted on the current mesh every iteration: the official code's coarse stage.

The paper describes one set of cage parameters per part, moved by the coarse stage and pulling the
mesh through its trilinear cage coordinates (:mod:`geostyle_lab.geometry.cage`). The authors' code
does something else each iteration of its cage window, and ``cage_stage="official"`` follows it:

1. fit one box per part to the *current* deformed vertices ``v: (V, 3)`` (:func:`pca_box`: PCA
   frame through the part's centroid, its axes matched to the previous iteration's boxes so that
   they do not swap or flip, the box spanning the points' extent along them);
2. express every vertex in its part's refitted box, ``w_base = box_weights(v, box): (V, 8)``, and
   place the sphere centres at ``w_base[samples] @ corners``: the current positions of the sampled
   vertices, written through the box (:meth:`RefitBoxes.corners`);
3. make fresh box parameters from the refitted boxes (:class:`RefitBoxes`: centre (3,), size per
   axis (3,), rotation as 6 numbers, the first two rows of its matrix), take ONE optimizer step on
   the auxiliary loss with a fresh optimizer (official: Adam, lr 1e-4);
4. pull the mesh with :func:`refit_cage_loss`: the vertices' weights in the *stepped* boxes (with
   gradient to the vertices, none to the boxes) against ``w_base``.

So the boxes never accumulate motion: each iteration's step only says where the mesh should go
next, relative to where it is now. Corner order: ``k = 4 b_x + 2 b_y + b_z`` with ``b_a`` the
corner's bit along box axis ``a``. See notebooks/04_parts_and_cages.ipynb for the kit's cages.
"""

from __future__ import annotations

import itertools

import torch
from torch import nn

from geostyle_lab.errors import ShapeError

__all__ = ["RefitBoxes", "box_corners", "box_weights", "pca_box", "refit_boxes", "refit_cage_loss",
           "rotation_from_6d"]

#: Added to the largest projection of a box (official: 1e-8), so a flat part keeps a box.
SIZE_EPS = 1e-8
#: Corner bits (8, 3) in the order of :func:`box_weights`: ``k = 4 b_x + 2 b_y + b_z``.
_PERMUTATIONS = list(itertools.permutations(range(3)))


def _bits(like: torch.Tensor) -> torch.Tensor:
    k = torch.arange(8, device=like.device)
    return torch.stack([(k >> 2) & 1, (k >> 1) & 1, k & 1], dim=-1).to(like.dtype)


def rotation_from_6d(d6: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` from ``d6: (..., 6)``, the matrix's first two rows.

    Gram–Schmidt: row 1 is ``a / |a|`` for the first three numbers ``a``, row 2 the second three
    made orthogonal to it and normalized, row 3 their cross product. The box axes are the matrix's
    columns. A rotation matrix's first two rows give it back exactly.
    """
    if d6.shape[-1] != 6:
        raise ShapeError(f"d6 must be (..., 6), got {tuple(d6.shape)}")
    a, b = d6[..., :3], d6[..., 3:]
    r1 = a / a.norm(dim=-1, keepdim=True)
    b = b - (r1 * b).sum(-1, keepdim=True) * r1
    r2 = b / b.norm(dim=-1, keepdim=True)
    return torch.stack([r1, r2, torch.linalg.cross(r1, r2)], dim=-2)


def pca_box(points: torch.Tensor, previous_axes: torch.Tensor | None = None
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The box of ``points: (N, 3)`` in their PCA frame: ``(center (3,), axes (3, 3), size (3,))``.

    ``axes`` holds the box axes as columns: the covariance eigenvectors (smallest variance first),
    right-handed. With ``previous_axes`` (the last box's axes), each column is instead the
    eigenvector matched to the previous axis of the same index (the assignment maximizing the
    summed ``|cos|``), its sign flipped to agree with it, so a box keeps its axis order and
    orientation from one iteration to the next (the official code matches axes the same way,
    one eigenvector at a time). ``size``: the extent of the points along each axis (the largest
    projection raised by :data:`SIZE_EPS`); ``center``: the middle of those extents. Not
    differentiated (boxes are fitted to detached vertices).
    """
    if points.dim() != 2 or points.shape[-1] != 3 or points.shape[0] < 2:
        raise ShapeError(f"points must be (N, 3) with N >= 2, got {tuple(points.shape)}")
    p = points.detach()
    mean = p.mean(dim=0)
    centred = p - mean
    _, vecs = torch.linalg.eigh(centred.T @ centred / (p.shape[0] - 1))
    if previous_axes is None:
        axes = vecs.clone()
    else:
        cos = (vecs.T @ previous_axes.to(vecs)).abs()  # (eigenvector, previous axis)
        best = max(_PERMUTATIONS, key=lambda perm: float(sum(cos[perm[j], j] for j in range(3))))
        axes = vecs[:, list(best)].clone()
        flip = (axes * previous_axes.to(vecs)).sum(0) < 0
        axes[:, flip] = -axes[:, flip]
    if torch.linalg.det(axes) < 0:
        axes[:, 2] = -axes[:, 2]
    proj = centred @ axes
    lo, hi = proj.min(dim=0).values, proj.max(dim=0).values + SIZE_EPS
    return mean + axes @ (0.5 * (lo + hi)), axes, hi - lo


def box_corners(center: torch.Tensor, axes: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """The 8 corners ``(..., 8, 3)`` of boxes ``center (..., 3)``, ``axes (..., 3, 3)`` (columns),
    ``size (..., 3)``, in the order of :func:`box_weights`."""
    local = (_bits(center) - 0.5) * size.unsqueeze(-2)  # (..., 8, 3)
    return center.unsqueeze(-2) + local @ axes.transpose(-1, -2)


def box_weights(points: torch.Tensor, center: torch.Tensor, axes: torch.Tensor, size: torch.Tensor
                ) -> torch.Tensor:
    """Trilinear weights ``(N, 8)`` of ``points (N, 3)`` in one box, or in each point's own box
    (``center (N, 3)``, ``axes (N, 3, 3)``, ``size (N, 3)``).

    ``u = ((p − center) · axes + size / 2) / size`` is the point's position in the box (0..1
    inside); corner ``k = 4 b_x + 2 b_y + b_z`` gets ``Π_a (u_a if b_a else 1 − u_a)``. They sum
    to 1 and reproduce the point, ``w @ box_corners(...) = p``, inside the box or out.
    """
    rel = (points - center).unsqueeze(-2) @ axes  # (N, 1, 3)
    u = rel.squeeze(-2) / size + 0.5
    bits = _bits(points)  # (8, 3)
    factors = bits * u.unsqueeze(-2) + (1.0 - bits) * (1.0 - u.unsqueeze(-2))  # (N, 8, 3)
    return factors.prod(dim=-1)


def refit_boxes(vertices: torch.Tensor, labels: torch.Tensor, num_parts: int,
                previous_axes: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`pca_box` of every part of ``vertices (V, 3)`` with ``labels (V,)`` in [0, L).

    Returns ``center (L, 3)``, ``axes (L, 3, 3)``, ``size (L, 3)`` and ``fitted (L,)`` bool: parts
    with fewer than 3 vertices get no box of their own (the official code skips them; here they get
    a unit box at the origin) and are left out of :func:`refit_cage_loss`.
    """
    v = vertices.detach()
    centers = v.new_zeros(num_parts, 3)
    axes = torch.eye(3, dtype=v.dtype, device=v.device).repeat(num_parts, 1, 1)
    sizes = v.new_ones(num_parts, 3)
    fitted = torch.zeros(num_parts, dtype=torch.bool, device=v.device)
    for part in range(num_parts):
        members = v[labels == part]
        if members.shape[0] < 3:
            continue
        prev = None if previous_axes is None else previous_axes[part]
        centers[part], axes[part], sizes[part] = pca_box(members, prev)
        fitted[part] = True
    return centers, axes, sizes, fitted


class RefitBoxes(nn.Module):
    """Fresh parameters of ``L`` boxes: ``center (L, 3)``, ``size (L, 3)`` (absolute extents per
    axis) and ``rot6d (L, 6)`` (the first two rows of the axes matrix, :func:`rotation_from_6d`),
    initialized to the given boxes so that :meth:`corners` starts at their corners."""

    def __init__(self, center: torch.Tensor, axes: torch.Tensor, size: torch.Tensor):
        super().__init__()
        self.center = nn.Parameter(center.detach().clone())
        self.size = nn.Parameter(size.detach().clone())
        self.rot6d = nn.Parameter(axes.detach()[..., :2, :].reshape(*axes.shape[:-2], 6).clone())

    def frames(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(center, axes, size)`` of the boxes now (differentiable in the parameters)."""
        return self.center, rotation_from_6d(self.rot6d), self.size

    def corners(self) -> torch.Tensor:
        """``(L, 8, 3)`` corners of the boxes now (differentiable in the parameters)."""
        return box_corners(*self.frames())


def refit_cage_loss(weights: torch.Tensor, base: torch.Tensor, labels: torch.Tensor,
                    fitted: torch.Tensor) -> torch.Tensor:
    """``(1/L') Σ_l (1/|C_l|) Σ_{i∈C_l} ‖w_i − w_i^base‖²`` over the ``L'`` parts with a box.

    ``weights, base: (V, 8)`` the vertices' trilinear weights in the stepped and in the refitted
    boxes (``base`` detached), ``labels: (V,)``, ``fitted: (L,)`` from :func:`refit_boxes`.
    """
    sq = (weights - base.detach()).square().sum(dim=-1)  # (V,)
    num_parts = fitted.shape[0]
    totals = sq.new_zeros(num_parts).index_add(0, labels, sq)
    counts = torch.bincount(labels, minlength=num_parts).to(sq.dtype)
    keep = fitted & (counts > 0)
    if not bool(keep.any()):
        return sq.sum() * 0.0
    return (totals[keep] / counts[keep]).mean()

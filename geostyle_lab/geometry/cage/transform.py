"""Per-part cage transforms: scale, rotation (6D or axis-angle) and translation about a box centre."""

from __future__ import annotations

import math

import torch
from torch import nn

from geostyle_lab.errors import ConfigError, PartsError, ShapeError
from geostyle_lab.geometry.cage.boxes import OrientedBox
from geostyle_lab.geometry.cage.inputs import as_labels

__all__ = ["CageTransform", "axis_angle_to_matrix", "rotation_6d_to_matrix", "transform_points"]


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
    float64 rounding (tests/geometry/test_cage.py), but kept here: kornia 0.9 needs Python >= 3.11 and torch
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
        labels = as_labels(labels, points.shape[0], points.device, "labels")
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

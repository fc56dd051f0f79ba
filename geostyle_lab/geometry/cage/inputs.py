"""The cage modules' input checks: points as an (N, 3) float tensor, labels as one int per point."""

from __future__ import annotations

import numpy as np
import torch

from geostyle_lab.errors import PartsError, ShapeError

__all__ = ["as_labels", "as_points"]


def as_points(points, name: str = "vertices") -> torch.Tensor:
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


def as_labels(labels, num: int, device, name: str = "vertex_labels") -> torch.Tensor:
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

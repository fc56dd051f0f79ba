"""Kernel Inception Distance: the unbiased squared MMD with the cubic polynomial kernel."""

from __future__ import annotations

import torch

from geostyle_lab.errors import ShapeError


def polynomial_mmd2(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Unbiased MMD² of ``x: (m, D)`` and ``y: (n, D)`` with ``k(a, b) = (aᵀb / D + 1)³``.

    ``Σ_{i≠j} k(xᵢ, xⱼ) / m(m−1) + Σ_{i≠j} k(yᵢ, yⱼ) / n(n−1) − 2 Σ_{i,j} k(xᵢ, yⱼ) / mn``: its
    expectation is the population MMD², 0 when both sets come from one distribution (so a single
    estimate can be slightly negative). Scalar float64 tensor.
    """
    if x.dim() != 2 or y.dim() != 2 or x.shape[1] != y.shape[1] or min(len(x), len(y)) < 2:
        raise ShapeError(
            f"x and y must be (m, D) and (n, D) with m, n >= 2, got {tuple(x.shape)} and {tuple(y.shape)}"
        )
    x, y = x.double(), y.double()
    d = x.shape[1]
    m, n = len(x), len(y)
    kxx = (x @ x.T / d + 1) ** 3
    kyy = (y @ y.T / d + 1) ** 3
    kxy = (x @ y.T / d + 1) ** 3
    return (
        (kxx.sum() - kxx.diagonal().sum()) / (m * (m - 1))
        + (kyy.sum() - kyy.diagonal().sum()) / (n * (n - 1))
        - 2 * kxy.mean()
    )


def kernel_inception_distance(
    x: torch.Tensor,
    y: torch.Tensor,
    *,
    subsets: int = 100,
    subset_size: int = 1000,
    generator: torch.Generator | None = None,
) -> dict[str, float]:
    """KID of feature sets ``x: (m, D)`` and ``y: (n, D)``: :func:`polynomial_mmd2` of ``subsets``
    random subsets of ``min(subset_size, m, n)`` rows of each (drawn without replacement by
    ``generator``, on the CPU), as ``{"mean", "std", "subset_size", "subsets"}``."""
    size = min(subset_size, len(x), len(y))
    if size < 2:
        raise ShapeError(f"KID needs at least 2 features per set, got {len(x)} and {len(y)}")
    values = []
    for _ in range(subsets):
        ix = torch.randperm(len(x), generator=generator)[:size].to(x.device)
        iy = torch.randperm(len(y), generator=generator)[:size].to(y.device)
        values.append(polynomial_mmd2(x[ix], y[iy]))
    v = torch.stack(values)
    std = float(v.std()) if len(v) > 1 else 0.0
    return {"mean": float(v.mean()), "std": std, "subset_size": size, "subsets": subsets}

"""The Fréchet distance between two Gaussians, and the Gaussian statistics of a feature set."""

from __future__ import annotations

import torch

from geostyle_lab.errors import ShapeError


def gaussian_statistics(features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean ``(D,)`` and unbiased covariance ``(D, D)`` of ``features: (N, D)``, in float64.

    ``N >= 2`` is needed for a covariance; it is singular when ``N <= D`` (16 views of 12 meshes
    against 2048 features), which :func:`frechet_distance` handles.
    """
    if features.dim() != 2 or features.shape[0] < 2:
        raise ShapeError(f"features must be (N, D) with N >= 2, got {tuple(features.shape)}")
    x = features.double()
    mu = x.mean(0)
    centred = x - mu
    return mu, centred.T @ centred / (x.shape[0] - 1)


def _psd_sqrt(matrix: torch.Tensor) -> torch.Tensor:
    """Symmetric square root of a symmetric positive semi-definite matrix (negative round-off
    eigenvalues clipped to 0)."""
    sym = 0.5 * (matrix + matrix.T)
    w, q = torch.linalg.eigh(sym)
    return (q * w.clamp_min(0).sqrt()) @ q.T


def frechet_distance(
    mu1: torch.Tensor, sigma1: torch.Tensor, mu2: torch.Tensor, sigma2: torch.Tensor
) -> float:
    """``‖μ₁ − μ₂‖² + tr Σ₁ + tr Σ₂ − 2 tr (Σ₁^½ Σ₂ Σ₁^½)^½`` for ``mu: (D,)``, ``sigma: (D, D)``.

    The trace of ``(Σ₁ Σ₂)^½`` is computed as that of the symmetric ``(Σ₁^½ Σ₂ Σ₁^½)^½`` (the two
    matrices are similar), by eigendecompositions: exact for singular covariances, and 0 for two
    identical Gaussians up to round-off (no ``sqrtm`` of a non-symmetric product, whose imaginary
    round-off other implementations discard).
    """
    d = mu1.shape[-1]
    for name, m, shape in (
        ("mu1", mu1, (d,)),
        ("mu2", mu2, (d,)),
        ("sigma1", sigma1, (d, d)),
        ("sigma2", sigma2, (d, d)),
    ):
        if tuple(m.shape) != shape:
            raise ShapeError(f"{name} must be {shape} (D = {d}), got {tuple(m.shape)}")
    mu1, mu2, sigma1, sigma2 = (t.double() for t in (mu1, mu2, sigma1, sigma2))
    root1 = _psd_sqrt(sigma1)
    inner = root1 @ sigma2 @ root1
    w = torch.linalg.eigvalsh(0.5 * (inner + inner.T)).clamp_min(0)
    value = (mu1 - mu2).square().sum() + sigma1.trace() + sigma2.trace() - 2.0 * w.sqrt().sum()
    return float(value.clamp_min(0))


def feature_frechet_distance(x: torch.Tensor, y: torch.Tensor) -> float:
    """:func:`frechet_distance` of the :func:`gaussian_statistics` of ``x: (m, D)`` and ``y: (n, D)``,
    without forming a ``D × D`` matrix.

    With the centred features ``A = x − x̄`` and ``B = y − ȳ``, ``Σ₁ = AᵀA / (m−1)`` and
    ``Σ₂ = BᵀB / (n−1)``; the non-zero eigenvalues of ``Σ₁ Σ₂`` are those of ``(B Aᵀ)(B Aᵀ)ᵀ``
    divided by ``(m−1)(n−1)``, so ``tr (Σ₁ Σ₂)^½`` is the sum of the singular values of the small
    ``(n, m)`` matrix ``B Aᵀ`` over ``√((m−1)(n−1))``. Exact, and the way to go when ``m, n ≪ D``
    (a few hundred renders against 2048 features).
    """
    for name, t in (("x", x), ("y", y)):
        if t.dim() != 2 or t.shape[0] < 2:
            raise ShapeError(f"{name} must be (N, D) with N >= 2, got {tuple(t.shape)}")
    if x.shape[1] != y.shape[1]:
        raise ShapeError(f"x and y must have the same feature size, got {x.shape[1]} and {y.shape[1]}")
    x, y = x.double(), y.double()
    a, b = x - x.mean(0), y - y.mean(0)
    m, n = len(x) - 1, len(y) - 1
    cross = torch.linalg.svdvals(b @ a.T).sum() / (m * n) ** 0.5
    value = (x.mean(0) - y.mean(0)).square().sum() + a.square().sum() / m + b.square().sum() / n - 2 * cross
    return float(value.clamp_min(0))

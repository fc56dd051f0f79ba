"""Re-framing rendered points to their bounding box, with a hard or a shared gradient."""

from __future__ import annotations

import torch

__all__ = ["bounding_box", "reframe"]


def bounding_box(points: torch.Tensor, softness: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lo, hi)``, each ``(3,)``: the bounding box of ``points (N, 3)``, with a hard or a shared
    gradient.

    The values are ``points.min(0)`` and ``points.max(0)`` either way. ``softness = 0``: their
    gradient reaches one extreme vertex per side (among tied extremes, whichever float rounding
    puts first: of four table legs of one length, one gets it all). ``softness > 0``: with the
    detached weights ``w = softmax(∓(p − extreme) / τ)``, ``τ = softness × extent`` per axis,
    ``L = Σ_i w_lo,i p_i`` and ``H = Σ_i w_hi,i p_i`` (weighted means of the vertices within a
    few τ of each extreme), the box is ``lo = L + a (H − L)``, ``hi = H − b (H − L)``, with the
    detached ``a, b`` that make the values exact. Each side is then an affine combination of the
    points (weights summing to 1), so the box moves and scales with them exactly
    (``bounding_box(c p + d) = c box + d`` for ``c > 0``, gradient included: a loss of the
    re-framed points has no gradient along a global move or scale), and tied extremes share the
    gradient equally.
    """
    lo, hi = points.min(0).values, points.max(0).values
    if softness <= 0:
        return lo, hi
    with torch.no_grad():
        extent = (hi - lo).clamp_min(1e-12)
        tau = softness * extent
        w_lo = torch.softmax(-(points - lo) / tau, dim=0)
        w_hi = torch.softmax((points - hi) / tau, dim=0)
        soft_lo, soft_hi = (w_lo * points).sum(0), (w_hi * points).sum(0)
        span = (soft_hi - soft_lo).clamp_min(1e-12)
        a, b = (lo - soft_lo) / span, (soft_hi - hi) / span
    low, high = (w_lo * points).sum(0), (w_hi * points).sum(0)
    return low + a * (high - low), high - b * (high - low)



def reframe(points: torch.Tensor, softness: float = 0.0, *, gradient: bool = False) -> torch.Tensor:
    """``points (N, 3)`` moved to their bounding-box centre and scaled to a diagonal of 2. The
    box (:func:`bounding_box` with ``softness``) is differentiated through when ``gradient``
    (a loss of the result then has no gradient along a global move or scale), detached otherwise."""
    with torch.set_grad_enabled(torch.is_grad_enabled() and gradient):
        lo, hi = bounding_box(points, softness)
        scale = 2.0 / (hi - lo).norm().clamp_min(1e-12)
    return (points - 0.5 * (lo + hi)) * scale

"""The method's schedules over the iterations: the cage-loss weight λ6(t) and the SDS-gradient
blur σ(t) (docs/method.md §8)."""

from __future__ import annotations

from geostyle_lab.config import StylizeConfig

__all__ = ["cage_weight", "sds_blur"]


def cage_weight(cfg: StylizeConfig, it: int) -> float:
    """λ6(t), the cage-loss weight at iteration ``it`` (0-based).

    Over the cage window ``[0, cage_end)`` (the coarse stage N1 of the paper schedule, the first
    ``cage_iters`` of the official one): ``cage_decay="linear"`` gives the paper's
    ``lambda_cage * (1 - 0.99 it / cage_end)``, a decay to about 1/100; ``"constant"`` gives
    ``lambda_cage``. After the window (the fine stage) it is 0.
    """
    end = cfg.schedule.cage_end
    if it >= end or end == 0:
        return 0.0
    weight = float(cfg.weights.lambda_cage)
    if cfg.weights.cage_decay == "constant":
        return weight
    return weight * (1.0 - 0.99 * it / end)


def sds_blur(cfg: StylizeConfig, it: int) -> float:
    """σ(t), the SDS-gradient blur at iteration ``it``: linear from ``sds_blur[0]`` at the first to
    ``sds_blur[1]`` at the last iteration."""
    start, end = (float(b) for b in cfg.guidance.sds_blur)
    frac = min(max(it / max(cfg.schedule.iters - 1, 1), 0.0), 1.0)
    return start + (end - start) * frac

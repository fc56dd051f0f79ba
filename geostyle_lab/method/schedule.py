"""The method's schedules over the iterations: the cage-loss weight λ6(t), the SDS-gradient
blur σ(t) (docs/method.md §8) and the fine stage's own learning rate (§11)."""

from __future__ import annotations

from geostyle_lab.config import StylizeConfig

__all__ = ["cage_weight", "fine_rate", "sds_blur"]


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


def fine_rate(cfg: StylizeConfig, it: int) -> float | None:
    """The Jacobians' learning rate at iteration ``it`` of the fine stage, or None where the run
    keeps the rate its optimizer has (the coarse stage; ``lr_jacobians_fine`` None).

    ``lr_jacobians_fine_decay="constant"``: ``lr_jacobians_fine``; ``"linear"``:
    ``lr_jacobians_fine * (1 - (it - cage_end) / (iters - cage_end))``, the full rate at the fine
    stage's first iteration, falling to 0 at ``iters``.
    """
    lr, start, end = cfg.optim.lr_jacobians_fine, cfg.schedule.cage_end, cfg.schedule.iters
    if lr is None or it < start:
        return None
    if cfg.optim.lr_jacobians_fine_decay == "constant":
        return float(lr)
    return float(lr) * max(0.0, 1.0 - (it - start) / max(1, end - start))

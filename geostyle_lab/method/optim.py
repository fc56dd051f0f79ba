"""Optimizers of the kit beyond torch's.

:class:`UniformAdam` is the Adam variant of "Large Steps in Inverse Rendering of Geometry"
(Nicolet et al. 2021): the second moment is one number per parameter tensor (the running mean of
the largest squared gradient entry) instead of one per entry. Adam's per-entry normalization
gives every entry a step of about the learning rate, whatever the size of its gradient: a
smooth gradient field then becomes a non-smooth step, and an entry with nothing but noise walks
as fast as one with signal. With one normalizer the step keeps the gradient's shape (smoothed by
:class:`geostyle_lab.geometry.deform.smoothing.FaceSmoother`, it stays smooth) and its relative sizes.
"""

from __future__ import annotations

import torch

__all__ = ["SpikeClip", "UniformAdam", "cage_optimizer", "jacobian_optimizer", "make_optimizer"]


class UniformAdam(torch.optim.Optimizer):
    """Adam with a per-tensor second moment ``v = β2 v + (1 − β2) max(g²)``.

    Step: ``p -= lr · m̂ / (√v̂ + eps)`` with the bias-corrected first moment ``m̂`` (per entry) and
    second moment ``v̂`` (per tensor). Same arguments as :class:`torch.optim.Adam` (no weight decay).
    """

    def __init__(self, params, lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        if not lr > 0:
            raise ValueError(f"lr must be > 0, got {lr}")
        if not (0.0 <= betas[0] < 1.0 and 0.0 <= betas[1] < 1.0):
            raise ValueError(f"betas must be in [0, 1), got {betas}")
        super().__init__(params, {"lr": lr, "betas": tuple(betas), "eps": eps})

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            b1, b2 = group["betas"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                g = p.grad
                state = self.state[p]
                if not state:
                    state["step"] = torch.zeros((), dtype=torch.float64)
                    state["exp_avg"] = torch.zeros_like(p)
                    state["exp_avg_sq"] = torch.zeros((), dtype=p.dtype, device=p.device)
                state["step"] += 1
                t = float(state["step"])
                state["exp_avg"].mul_(b1).add_(g, alpha=1 - b1)
                state["exp_avg_sq"].mul_(b2).add_(g.square().max(), alpha=1 - b2)
                m_hat = state["exp_avg"] / (1 - b1**t)
                v_hat = state["exp_avg_sq"] / (1 - b2**t)
                p.sub_(group["lr"] * m_hat / (v_hat.sqrt() + group["eps"]))
        return loss


class SpikeClip:
    """Clip a step's gradient when its norm is a spike: above ``factor`` × the median norm of the
    last ``window`` steps (the clipped norm, not the raw one, is what the history keeps).

    Adam divides each step by the root of a slow running mean of squared gradients (β2 = 0.999:
    a memory of about a thousand steps). One gradient a thousand times the usual size then
    shrinks every later step of that parameter a thousandfold: the optimization stops where it
    is. The derivative of the clay shading's normals gives such spikes (BENCHMARKS.md, Quality).
    Clipping relative to the run's own history needs no scale set by hand and leaves typical
    steps unchanged.
    ``factor <= 0`` disables it.
    """

    def __init__(self, factor: float, window: int = 50):
        self.factor = float(factor)
        self.window = int(window)
        self.norms: list[float] = []
        self.clipped = 0

    @torch.no_grad()
    def __call__(self, params) -> float:
        """Clip the gradients of ``params`` in place; returns the factor applied (1: none)."""
        grads = [p.grad for p in params if p.grad is not None]
        if self.factor <= 0 or not grads:
            return 1.0
        norm = float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads])))
        scale = 1.0
        if self.norms:
            limit = self.factor * float(torch.tensor(self.norms[-self.window:]).median())
            if norm > limit > 0:
                scale = limit / norm
                for g in grads:
                    g.mul_(scale)
                self.clipped += 1
        self.norms.append(norm * scale)
        return scale

    def state_dict(self) -> dict:
        return {"norms": list(self.norms[-self.window:]), "clipped": self.clipped}

    def load_state_dict(self, state: dict) -> None:
        self.norms = [float(x) for x in state.get("norms", [])]
        self.clipped = int(state.get("clipped", 0))


def make_optimizer(kind: str, params, lr: float, betas: tuple[float, float] = (0.9, 0.999)):
    """``"adam"`` (torch's, the paper's and the official code's) or ``"uniform_adam"``."""
    if kind == "adam":
        return torch.optim.Adam(params, lr=lr, betas=betas)
    if kind == "uniform_adam":
        return UniformAdam(params, lr=lr, betas=betas)
    raise ValueError(f"optimizer must be 'adam' or 'uniform_adam', got {kind!r}")


def jacobian_optimizer(optim, params, *, fine: bool = False):
    """The Jacobians' optimizer that the config's ``optim`` section (:class:`geostyle_lab.config.OptimConfig`)
    describes: ``optimizer`` at ``lr_jacobians``, or with ``fine`` at ``lr_jacobians_fine`` (the
    fresh optimizer of the fine stage; ``lr_jacobians`` when that is None)."""
    lr = optim.lr_jacobians_fine if fine and optim.lr_jacobians_fine is not None else optim.lr_jacobians
    return make_optimizer(optim.optimizer, params, lr)


def cage_optimizer(optim, params):
    """The cage parameters' optimizer of the ``optim`` section: ``cage_optimizer`` at ``lr_cage``."""
    return make_optimizer(optim.cage_optimizer, params, optim.lr_cage)

"""Score distillation sampling (SDS): the math shared by every guidance backend.

Both backends (the SDXL UNet in :mod:`geostyle_lab.guidance.sdxl` and the offline reference
prior in :mod:`geostyle_lab.guidance.reference`) only differ in how they predict the noise
``eps_hat``; everything else lives here. See notebooks/01_style_extraction.ipynb.

Public API (small and stable; the SDXL backend imports it)::

    ddpm_alphas_cumprod(num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012,
                        schedule="scaled_linear") -> (T,) float64 tensor
    SDSConfig(t_min=0.02, t_max=0.98, weighting="1-alpha_bar", grad_clamp=2.0,
              reduction="mean", weight=1.0)
    timestep_range(cfg, num_train_timesteps) -> (t_lo, t_hi)       inclusive integer bounds
    sample_timesteps(batch, cfg, generator=None, device=None, num_train_timesteps=1000) -> (B,) long
    sample_noise(like, generator=None) -> eps shaped like ``like``
    sds_weight(t, alphas_cumprod, kind) -> (B,) float64
    add_noise(z, eps, t, alphas_cumprod) -> z_t                      z, eps: (B, C, H, W)
    sds_from_noise_pred(z, eps, eps_hat, t, alphas_cumprod, cfg) -> (loss, grad)

The recipe (docs/method.md §4, official GeoStyle code)::

    t ~ U{t_lo, ..., t_hi},  eps ~ N(0, I),  z_t = sqrt(abar_t) z + sqrt(1 - abar_t) eps
    eps_hat = backend(z_t, t)                         (no gradient through the backend)
    g = w(t) (eps_hat - eps),  g = nan_to_num(g),  g = clamp(g, -c, c)
    loss = weight * 1/2 ||z - sg(z - g)||^2           (sum, mean over all elements, or
                                                       that mean over the B views: "batch_mean")

Timesteps. ``SDSConfig.t_min`` / ``t_max`` are *fractions* of the training schedule, as in
threestudio's ``min_step_percent`` / ``max_step_percent``; they are turned into inclusive
integer bounds ``t_lo = int(t_min * T)``, ``t_hi = int(t_max * T)``. With the defaults and T =
1000 this is the official code's integer t in [20, 980].

Weights. ``SDSConfig.weight`` defaults to **1.0**: a guidance returns a named loss term and
the pipeline weights it (threestudio style). The official code's "SDS weight 10" is therefore
the pipeline's ``lambda_sds`` (λ3, and λ1 for the auxiliary mesh), not this field. Setting
``SDSConfig.weight = 10`` *and* ``lambda_sds = 10`` would count it twice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from geostyle_lab.config import SDS_REDUCTIONS, SDS_WEIGHTINGS
from geostyle_lab.errors import ConfigError, ShapeError

WEIGHTINGS = SDS_WEIGHTINGS
REDUCTIONS = SDS_REDUCTIONS
SCHEDULES = ("scaled_linear", "linear")


def ddpm_alphas_cumprod(
    num_train_timesteps: int = 1000,
    beta_start: float = 0.00085,
    beta_end: float = 0.012,
    schedule: str = "scaled_linear",
) -> torch.Tensor:
    """Cumulative products ᾱ_t of a DDPM noise schedule, ``(T,)`` float64.

    Defaults are SDXL's training schedule (``scheduler_config.json`` of
    stabilityai/stable-diffusion-xl-base-1.0): "scaled_linear" means
    ``beta_t = linspace(sqrt(beta_start), sqrt(beta_end), T) ** 2``; "linear" means
    ``beta_t = linspace(beta_start, beta_end, T)``. Equals diffusers'
    ``DDPMScheduler(...).alphas_cumprod`` (which computes in float32) to float32 precision.
    """
    if schedule not in SCHEDULES:
        raise ConfigError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    if num_train_timesteps < 2:
        raise ConfigError(f"num_train_timesteps must be >= 2, got {num_train_timesteps}")
    if schedule == "scaled_linear":
        betas = torch.linspace(beta_start**0.5, beta_end**0.5, num_train_timesteps, dtype=torch.float64) ** 2
    else:
        betas = torch.linspace(beta_start, beta_end, num_train_timesteps, dtype=torch.float64)
    return torch.cumprod(1.0 - betas, dim=0)


@dataclass
class SDSConfig:
    """Options of the score-distillation loss (shared by all guidance backends)."""

    t_min: float = 0.02
    """Lowest timestep as a fraction of the schedule length (official code: t >= 20 of 1000)."""
    t_max: float = 0.98
    """Highest timestep as a fraction of the schedule length (official code: t <= 980 of 1000)."""
    weighting: str = "1-alpha_bar"
    """w(t): "1-alpha_bar" (paper and official code, DreamFusion's choice), "uniform" (w = 1),
    "sqrt_alpha_bar_1m" (w = sqrt(ᾱ_t)(1 - ᾱ_t), Fantasia3D / threestudio)."""
    grad_clamp: float | None = 2.0
    """Clamp g element-wise to [-c, c] (official code: 2); None disables."""
    reduction: str = "mean"
    """How the squared residual is reduced: "mean" over all elements of z, "sum", or
    "batch_mean", the mean divided once more by the batch size B (the official code's
    ``(0.5 / B) · mse_mean``: its gradient per element is ``g / (B · numel(z))``, 1/B of "mean"'s)."""
    weight: float = 1.0
    """Multiplier of the returned loss. Kept at 1: the official SDS weight 10 is the pipeline's
    lambda_sds (see the module docstring)."""

    @classmethod
    def from_config(cls, guidance) -> SDSConfig:
        """The SDS settings of the config's ``guidance`` section
        (:class:`geostyle_lab.config.GuidanceConfig`, which validates them)."""
        return cls(t_min=guidance.t_min, t_max=guidance.t_max, weighting=guidance.weighting,
                   grad_clamp=guidance.grad_clamp, reduction=guidance.sds_reduction)


def timestep_range(cfg: SDSConfig, num_train_timesteps: int = 1000) -> tuple[int, int]:
    """Inclusive integer bounds ``(int(t_min * T), int(t_max * T))``, clipped to [0, T - 1]."""
    hi = min(int(cfg.t_max * num_train_timesteps), num_train_timesteps - 1)
    lo = min(int(cfg.t_min * num_train_timesteps), hi)
    return lo, hi


def sample_timesteps(
    batch: int,
    cfg: SDSConfig,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    num_train_timesteps: int = 1000,
) -> torch.Tensor:
    """One timestep per batch element, uniform on the integers of :func:`timestep_range`, ``(B,)`` long.

    Drawn on the generator's device (CPU without one), then moved to ``device`` (default: the
    generator's device), so a generator state gives the same timesteps on any device.
    """
    lo, hi = timestep_range(cfg, num_train_timesteps)
    source = generator.device if generator is not None else torch.device("cpu")
    t = torch.randint(lo, hi + 1, (batch,), generator=generator, device=source, dtype=torch.long)
    return t.to(device if device is not None else source)


def sample_noise(like: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Standard normal noise shaped, typed and placed like ``like``.

    Drawn on the generator's device (CPU without one) in float32, then moved and cast, so a
    generator state gives the same noise on any device and dtype.
    """
    source = generator.device if generator is not None else torch.device("cpu")
    eps = torch.randn(like.shape, generator=generator, device=source, dtype=torch.float32)
    return eps.to(device=like.device, dtype=like.dtype)


def sds_weight(t: torch.Tensor, alphas_cumprod: torch.Tensor, kind: str = "1-alpha_bar") -> torch.Tensor:
    """w(t) for integer timesteps ``t: (B,)``; returns ``(B,)`` in the dtype of ``alphas_cumprod``."""
    abar = alphas_cumprod.to(t.device)[t]
    if kind == "1-alpha_bar":
        return 1.0 - abar
    if kind == "uniform":
        return torch.ones_like(abar)
    if kind == "sqrt_alpha_bar_1m":
        return abar.sqrt() * (1.0 - abar)
    raise ConfigError(f"weighting must be one of {WEIGHTINGS}, got {kind!r}")


def _per_sample(values: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(B,) -> (B, 1, ..., 1) in the dtype and device of ``like``."""
    return values.to(device=like.device, dtype=like.dtype).reshape(-1, *([1] * (like.dim() - 1)))


def add_noise(
    z: torch.Tensor, eps: torch.Tensor, t: torch.Tensor, alphas_cumprod: torch.Tensor
) -> torch.Tensor:
    """Forward diffusion ``z_t = sqrt(ᾱ_t) z + sqrt(1 - ᾱ_t) eps``; ``z, eps: (B, ...)``, ``t: (B,)``."""
    if z.shape != eps.shape:
        raise ShapeError(f"z and eps must have the same shape, got {tuple(z.shape)} and {tuple(eps.shape)}")
    if t.shape != (z.shape[0],):
        raise ShapeError(f"t must be (B,) with B={z.shape[0]}, got {tuple(t.shape)}")
    abar = alphas_cumprod.to(t.device)[t]
    return _per_sample(abar.sqrt(), z) * z + _per_sample((1.0 - abar).sqrt(), z) * eps


#: Up to this image side the blur is two dense matrix products (``blur_matrix``); above it, two
#: 1-D convolutions. On one CPU thread at 256², a 4-view batch at std 0.1: 10 ms against 94 ms
#: for the convolutions (2026-12-25, BENCHMARKS.md, Time against mesh size); a dense side-n matrix
#: costs n multiply-adds per pixel against the convolution's 2·radius + 1, so it stops paying past
#: about 1k pixels on a CPU.
BLUR_MATRIX_MAX_SIDE = 1024


def _gaussian_taps(std: float) -> tuple[int, torch.Tensor]:
    """``(radius, taps (2·radius + 1,) float64)``: a Gaussian of ``std`` pixels cut at 3 std, summing to 1."""
    radius = max(1, int(math.ceil(3.0 * std)))
    x = torch.arange(-radius, radius + 1, dtype=torch.float64)
    k = torch.exp(-0.5 * (x / std) ** 2)
    return radius, k / k.sum()


def blur_matrix(n: int, std: float) -> torch.Tensor:
    """The ``(n, n)`` float64 matrix of a 1-D Gaussian blur (``std`` pixels, cut at 3 std) with
    replicate padding: row ``i`` holds tap ``k_d`` at column ``clamp(i + d, 0, n − 1)``, so the
    taps that fall off an edge add up on the edge pixel. ``blur_matrix(n, s) @ x`` equals padding
    ``x`` by replication and convolving it with the taps."""
    radius, taps = _gaussian_taps(std)
    cols = (torch.arange(n)[:, None] + torch.arange(-radius, radius + 1)[None, :]).clamp_(0, n - 1)
    return torch.zeros(n, n, dtype=torch.float64).scatter_add_(1, cols, taps.expand(n, -1).contiguous())


def blur_gradient(grad: torch.Tensor, sigma: float) -> torch.Tensor:
    """Gaussian blur (std ``sigma`` as a fraction of the image side) of ``grad: (B, C, H, W)``.

    Used on the SDS gradient g (:attr:`Guidance.blur`): the loss then acts like an L2 between
    blurred images, whose gradient at a silhouette edge sees residuals up to a few ``sigma``
    away; an un-blurred loss sees only the pixels its soft edges touch, so a part whose target
    lies farther than that (a leg to be twice as long) gets no pull. A coarse-to-fine schedule
    of ``sigma`` (``StylizeConfig.sds_blur``) gives the long reach first and the detail last.
    ``sigma <= 0`` returns ``grad`` unchanged. Separable kernel (the same std in pixels along
    both axes, from the width), cut at 3 std, replicate padding: ``M_H · g · M_Wᵀ`` with
    :func:`blur_matrix` up to :data:`BLUR_MATRIX_MAX_SIDE`, two 1-D convolutions above.
    """
    if sigma <= 0:
        return grad
    std = float(sigma) * grad.shape[-1]
    b, c, h, w = grad.shape
    if max(h, w) <= BLUR_MATRIX_MAX_SIDE:
        m_h = blur_matrix(h, std).to(grad)
        m_w = blur_matrix(w, std).to(grad) if w != h else m_h
        return torch.matmul(torch.matmul(m_h, grad), m_w.transpose(0, 1))
    radius, taps = _gaussian_taps(std)
    k = taps.to(grad)
    flat = grad.reshape(b * c, 1, h, w)
    flat = F.conv2d(F.pad(flat, (radius, radius, 0, 0), mode="replicate"), k.reshape(1, 1, 1, -1))
    flat = F.conv2d(F.pad(flat, (0, 0, radius, radius), mode="replicate"), k.reshape(1, 1, -1, 1))
    return flat.reshape(b, c, h, w)


def sds_from_noise_pred(
    z: torch.Tensor,
    eps: torch.Tensor,
    eps_hat: torch.Tensor,
    t: torch.Tensor,
    alphas_cumprod: torch.Tensor,
    cfg: SDSConfig,
    blur: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """SDS loss of latents ``z: (B, C, H, W)`` (with grad) from a noise prediction.

    ``eps`` is the noise that was added, ``eps_hat`` the backend's prediction (both detached,
    same shape as ``z``), ``t: (B,)`` the timesteps. Returns ``(loss, grad)``: a scalar whose
    gradient with respect to ``z`` is ``cfg.weight * g`` (reduction "sum"),
    ``cfg.weight * g / z.numel()`` ("mean") or ``cfg.weight * g / (B * z.numel())`` ("batch_mean",
    the official code's), and the detached ``g = clamp(nan_to_num(w(t)(eps_hat - eps)))``,
    blurred by :func:`blur_gradient` when ``blur > 0``.
    """
    if not (z.shape == eps.shape == eps_hat.shape):
        raise ValueError(
            f"z, eps and eps_hat must share one shape, got {tuple(z.shape)}, {tuple(eps.shape)}, "
            f"{tuple(eps_hat.shape)}"
        )
    w = _per_sample(sds_weight(t, alphas_cumprod, cfg.weighting), z)
    grad = torch.nan_to_num(w * (eps_hat.detach() - eps.detach()))
    if cfg.grad_clamp is not None:
        grad = grad.clamp(-cfg.grad_clamp, cfg.grad_clamp)
    if blur > 0 and z.dim() == 4:
        grad = blur_gradient(grad, blur)
    # Detached-target trick: loss = 1/2 ||z - sg(z - g)||^2, so d loss / d z = g ("sum"),
    # g / numel(z) ("mean") or g / (B numel(z)) ("batch_mean"); the backend is never differentiated.
    target = (z - grad).detach()
    sq = (z - target).square()
    loss = 0.5 * (sq.sum() if cfg.reduction == "sum" else sq.mean())
    if cfg.reduction == "batch_mean":
        loss = loss / z.shape[0]
    return cfg.weight * loss, grad

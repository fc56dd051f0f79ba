"""The shared SDS math: schedule, timesteps, weights, forward noise, detached-target loss."""

from __future__ import annotations

import math

import pytest
import torch

from geostyle_lab.errors import ConfigError
from geostyle_lab.guidance.sds import (
    SDSConfig,
    add_noise,
    ddpm_alphas_cumprod,
    sample_noise,
    sample_timesteps,
    sds_from_noise_pred,
    sds_weight,
    timestep_range,
)


def test_schedule_matches_diffusers_ddpm_scheduler():
    from diffusers import DDPMScheduler

    config = {
        "num_train_timesteps": 1000,
        "beta_start": 0.00085,
        "beta_end": 0.012,
        "beta_schedule": "scaled_linear",
    }
    scheduler = DDPMScheduler.from_config(config)
    ours = ddpm_alphas_cumprod()
    assert ours.dtype == torch.float64 and ours.shape == (1000,)
    torch.testing.assert_close(ours.float(), scheduler.alphas_cumprod, rtol=1e-5, atol=1e-6)
    linear = DDPMScheduler.from_config({**config, "beta_schedule": "linear"})
    torch.testing.assert_close(
        ddpm_alphas_cumprod(schedule="linear").float(), linear.alphas_cumprod, rtol=1e-5, atol=1e-6
    )


def test_schedule_closed_form_and_monotone():
    abar = ddpm_alphas_cumprod(10, 0.01, 0.04)
    betas = torch.linspace(0.1, 0.2, 10, dtype=torch.float64) ** 2
    expected = torch.tensor([math.prod(1 - b for b in betas[: i + 1].tolist()) for i in range(10)])
    torch.testing.assert_close(abar, expected.double())
    full = ddpm_alphas_cumprod()
    assert bool((full[1:] < full[:-1]).all()) and 0 < float(full[-1]) < float(full[0]) < 1


def test_schedule_bad_input():
    with pytest.raises(ConfigError, match="schedule"):
        ddpm_alphas_cumprod(schedule="cosine")


def test_timesteps_official_range_and_generator():
    cfg = SDSConfig()
    assert timestep_range(cfg) == (20, 980)
    t = sample_timesteps(20000, cfg, torch.Generator().manual_seed(0))
    assert t.dtype == torch.long and t.shape == (20000,)
    assert int(t.min()) == 20 and int(t.max()) == 980  # inclusive bounds are reached
    t2 = sample_timesteps(20000, cfg, torch.Generator().manual_seed(0))
    assert torch.equal(t, t2)
    assert timestep_range(SDSConfig(t_min=0.5, t_max=0.5)) == (500, 500)
    assert timestep_range(SDSConfig(t_min=0.0, t_max=1.0)) == (0, 999)


def test_the_guidance_section_is_the_rule_of_the_sds_settings():
    from geostyle_lab.config import GuidanceConfig

    bad_values = ({"t_min": 0.9, "t_max": 0.1}, {"weighting": "sds"}, {"sds_reduction": "max"},
                  {"grad_clamp": 0.0})
    for bad in bad_values:
        with pytest.raises(ConfigError, match=next(iter(bad))):
            GuidanceConfig(**bad)
    fixed = SDSConfig.from_config(GuidanceConfig(t_min=0.5, t_max=0.5, sds_reduction="sum"))
    assert (fixed.t_min, fixed.t_max, fixed.reduction) == (0.5, 0.5, "sum")
    assert timestep_range(fixed) == (500, 500)  # t_min == t_max: one noise level, as the section allows


def test_weighting_kinds():
    abar = ddpm_alphas_cumprod()
    t = torch.tensor([20, 500, 980])
    a = abar[t]
    torch.testing.assert_close(sds_weight(t, abar, "1-alpha_bar"), 1 - a)
    torch.testing.assert_close(sds_weight(t, abar, "uniform"), torch.ones(3, dtype=torch.float64))
    torch.testing.assert_close(sds_weight(t, abar, "sqrt_alpha_bar_1m"), a.sqrt() * (1 - a))
    with pytest.raises(ConfigError):
        sds_weight(t, abar, "nope")


def test_add_noise_is_the_forward_marginal():
    abar = ddpm_alphas_cumprod()
    g = torch.Generator().manual_seed(1)
    z = torch.randn(3, 4, 5, 5, generator=g, dtype=torch.float64)
    eps = torch.randn(3, 4, 5, 5, generator=g, dtype=torch.float64)
    t = torch.tensor([0, 400, 999])
    zt = add_noise(z, eps, t, abar)
    for b in range(3):
        a = float(abar[t[b]])
        torch.testing.assert_close(zt[b], math.sqrt(a) * z[b] + math.sqrt(1 - a) * eps[b])
    with pytest.raises(ValueError, match="t must be"):
        add_noise(z, eps, t[:2], abar)


def _case(dtype=torch.float64, seed=0, shape=(2, 4, 6, 6)):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(*shape, generator=g, dtype=dtype, requires_grad=True)
    eps = torch.randn(*shape, generator=g, dtype=dtype)
    eps_hat = torch.randn(*shape, generator=g, dtype=dtype)
    t = torch.tensor([50, 900])
    return z, eps, eps_hat, t


@pytest.mark.parametrize("reduction", ["mean", "sum"])
@pytest.mark.parametrize("weighting", ["1-alpha_bar", "uniform", "sqrt_alpha_bar_1m"])
def test_sds_gradient_equals_formula(reduction, weighting):
    abar = ddpm_alphas_cumprod()
    z, eps, eps_hat, t = _case()
    cfg = SDSConfig(reduction=reduction, weighting=weighting, grad_clamp=None, weight=3.0)
    loss, grad = sds_from_noise_pred(z, eps, eps_hat, t, abar, cfg)
    (dz,) = torch.autograd.grad(loss, z)
    # Independent formula: w(t) (eps_hat - eps), per sample.
    expected = torch.empty_like(eps)
    for b in range(2):
        a = float(abar[t[b]])
        w = {"1-alpha_bar": 1 - a, "uniform": 1.0, "sqrt_alpha_bar_1m": math.sqrt(a) * (1 - a)}[weighting]
        expected[b] = w * (eps_hat[b] - eps[b])
    torch.testing.assert_close(grad, expected)
    scale = 3.0 if reduction == "sum" else 3.0 / z.numel()
    torch.testing.assert_close(dz, scale * expected)
    # The loss value is weight * 1/2 ||g||^2 (sum) or its mean.
    sq = 0.5 * expected.square()
    torch.testing.assert_close(loss, 3.0 * (sq.sum() if reduction == "sum" else sq.mean()))


def test_sds_gradient_does_not_flow_into_the_prediction():
    abar = ddpm_alphas_cumprod()
    z, eps, eps_hat, t = _case()
    eps_hat.requires_grad_(True)
    loss, _ = sds_from_noise_pred(z, eps, eps_hat, t, abar, SDSConfig())
    loss.backward()
    assert eps_hat.grad is None and z.grad is not None


def test_sds_clamp_and_nan_to_num():
    abar = ddpm_alphas_cumprod()
    z, eps, eps_hat, t = _case()
    eps_hat = eps_hat.detach() * 50
    eps_hat[0, 0, 0, 0] = float("nan")
    eps_hat[1, 1, 1, 1] = float("inf")
    cfg = SDSConfig(weighting="uniform", grad_clamp=2.0, reduction="sum")
    loss, grad = sds_from_noise_pred(z, eps, eps_hat, t, abar, cfg)
    assert torch.isfinite(grad).all() and torch.isfinite(loss)
    assert float(grad.abs().max()) == pytest.approx(2.0)
    assert float(grad[0, 0, 0, 0]) == 0.0  # nan -> 0
    assert float(grad[1, 1, 1, 1]) == 2.0  # +inf -> largest float -> clamped
    raw = eps_hat - eps
    finite = torch.isfinite(raw)
    torch.testing.assert_close(grad[finite], raw[finite].clamp(-2, 2))
    (dz,) = torch.autograd.grad(loss, z)
    torch.testing.assert_close(dz, grad)
    no_clamp = SDSConfig(weighting="uniform", grad_clamp=None)
    _, unclamped = sds_from_noise_pred(z, eps, eps_hat, t, abar, no_clamp)
    assert float(unclamped[torch.isfinite(raw)].abs().max()) > 10


def test_sds_float32_and_shape_check():
    abar = ddpm_alphas_cumprod()
    z, eps, eps_hat, t = _case(dtype=torch.float32)
    loss, grad = sds_from_noise_pred(z, eps, eps_hat, t, abar, SDSConfig())
    assert loss.dtype == torch.float32 and grad.dtype == torch.float32
    with pytest.raises(ValueError, match="share one shape"):
        sds_from_noise_pred(z, eps[:1], eps_hat, t, abar, SDSConfig())


def test_sds_descent_moves_toward_the_prediction_target():
    """With eps_hat = (z_t - a x0) / s (an ideal denoiser for x0), SDS descent pulls z to x0."""
    abar = ddpm_alphas_cumprod()
    g = torch.Generator().manual_seed(3)
    x0 = torch.randn(1, 4, 4, 4, generator=g)
    z = torch.zeros(1, 4, 4, 4, requires_grad=True)
    opt = torch.optim.SGD([z], lr=2.0)
    cfg = SDSConfig(reduction="sum")
    for _ in range(200):
        t = sample_timesteps(1, cfg, g)
        eps = torch.randn(1, 4, 4, 4, generator=g)
        zt = add_noise(z.detach(), eps, t, abar)
        a, s = abar[t].sqrt().float(), (1 - abar[t]).sqrt().float()
        eps_hat = (zt - a * x0) / s
        loss, _ = sds_from_noise_pred(z, eps, eps_hat, t, abar, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float((z.detach() - x0).abs().max()) < 1e-2


def test_noise_follows_like_and_generator():
    like = torch.zeros(2, 4, 3, 3, dtype=torch.float64)
    a = sample_noise(like, torch.Generator().manual_seed(5))
    b = sample_noise(like, torch.Generator().manual_seed(5))
    assert a.dtype == torch.float64 and a.shape == like.shape and torch.equal(a, b)
    ref = torch.randn(2, 4, 3, 3, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(a, ref.double())


def test_batch_mean_reduction_is_the_official_half_mse_over_b():
    """``batch_mean`` is the official ``(0.5 / B) · mse_mean(z, sg(z - g))``: value and gradient."""
    for b in (1, 2, 4):
        z, eps, eps_hat, _ = _case(shape=(b, 4, 3, 3), seed=b)
        t = torch.full((b,), 500)
        abar = ddpm_alphas_cumprod()
        cfg = SDSConfig(reduction="batch_mean", grad_clamp=None)
        loss, g = sds_from_noise_pred(z, eps, eps_hat, t, abar, cfg)
        (grad_z,) = torch.autograd.grad(loss, z)
        # the official formula written out by hand, on a separate leaf
        z2 = z.detach().clone().requires_grad_(True)
        target = (z2 - g).detach()
        official = (0.5 / b) * torch.nn.functional.mse_loss(z2, target, reduction="mean")
        official.backward()
        torch.testing.assert_close(loss, official)
        torch.testing.assert_close(grad_z, z2.grad)
        # closed form: ½ ‖g‖² / (B · numel) and g / (B · numel)
        torch.testing.assert_close(loss, 0.5 * g.square().sum() / (b * z.numel()))
        torch.testing.assert_close(grad_z, g / (b * z.numel()))
        # the kit's "mean" is B times as large
        mean_loss, _ = sds_from_noise_pred(z, eps, eps_hat, t, abar, SDSConfig(grad_clamp=None))
        torch.testing.assert_close(mean_loss, b * loss)


"""SDXL guidance on a tiny random-weight SDXL model (offline, CPU).

The SDS gradient, the CFG forms, the text conditioning and the encoders are checked against
independent re-implementations written here from the diffusers modules directly.
"""

from __future__ import annotations

import json
import shutil

import pytest
import torch
import torch.nn.functional as F

from geostyle_lab.cli import main
from geostyle_lab.config import style_prompt
from geostyle_lab.errors import GuidanceError
from geostyle_lab.guidance.encoder import LinearEncoder
from geostyle_lab.guidance.sds import SDSConfig
from geostyle_lab.guidance.sdxl import SDXLGuidance, cfg_combine
from geostyle_lab.guidance.sdxl_models import SDXL_LAYOUT, encode_prompt, load_sdxl_components


@pytest.fixture
def components(tiny_sdxl_dir):
    return load_sdxl_components(tiny_sdxl_dir, device="cpu")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# -- naive reference implementations ----------------------------------------------------------


def reference_text(c, prompt: str):
    """Penultimate hidden states of both encoders, concatenated; pooled projection of encoder 2."""
    hidden = []
    for tok, enc in ((c.tokenizer, c.text_encoder), (c.tokenizer_2, c.text_encoder_2)):
        ids = tok([prompt], padding="max_length", max_length=tok.model_max_length, truncation=True,
                  return_tensors="pt").input_ids  # fmt: skip
        with torch.no_grad():
            out = enc(ids, output_hidden_states=True)
        hidden.append(out.hidden_states[-2])
    return torch.cat(hidden, -1), out.text_embeds


def reference_eps_hat(c, z_t, t, prompt, negative, scale, form="official"):
    """Two separate UNet calls (uncond, text) and the CFG formula written out."""
    b = z_t.shape[0]
    ids = torch.tensor([[1024.0, 1024, 0, 0, 1024, 1024]]).repeat(b, 1)
    preds = []
    for p in (negative, prompt):
        emb, pooled = reference_text(c, p)
        cond = {"text_embeds": pooled.expand(b, -1), "time_ids": ids}
        with torch.no_grad():
            preds.append(
                c.unet(z_t, t, encoder_hidden_states=emb.expand(b, -1, -1), added_cond_kwargs=cond).sample
            )
    e_u, e_c = preds
    return e_c + scale * (e_c - e_u) if form == "official" else e_u + scale * (e_c - e_u)


def reference_sds_grad(c, z, seed, cfg_scale=100.0, clamp=2.0, form="official"):
    """w(t)(eps_hat - eps) from the same draws (t then eps), ᾱ from diffusers' DDPMScheduler."""
    g = gen(seed)
    t = torch.randint(20, 981, (z.shape[0],), generator=g)
    eps = torch.randn(z.shape, generator=g)
    abar = c.scheduler.alphas_cumprod[t].view(-1, 1, 1, 1)
    z_t = abar.sqrt() * z + (1 - abar).sqrt() * eps
    eps_hat = reference_eps_hat(c, z_t, t, "A TOK style sculpture", "", cfg_scale, form)
    raw = (1 - abar) * (eps_hat - eps)
    return t, raw, (raw if clamp is None else raw.clamp(-clamp, clamp))


# -- the tiny model and loading --------------------------------------------------------------


def test_tiny_model_is_sdxl_shaped(tiny_sdxl_dir, components):
    for sub in SDXL_LAYOUT:
        assert (tiny_sdxl_dir / sub).is_dir()
    index = json.loads((tiny_sdxl_dir / "model_index.json").read_text())
    assert index["_class_name"] == "StableDiffusionXLPipeline"
    assert (tiny_sdxl_dir / "tokenizer" / "vocab.json").is_file()
    assert (tiny_sdxl_dir / "tokenizer" / "merges.txt").is_file()
    u, c = components.unet.config, components
    assert u.addition_embed_type == "text_time"
    assert u.cross_attention_dim == c.text_encoder.config.hidden_size + c.text_encoder_2.config.hidden_size
    assert u.projection_class_embeddings_input_dim == (
        c.text_encoder_2.config.projection_dim + 6 * u.addition_time_embed_dim
    )
    assert c.vae.config.latent_channels == 4 and c.vae.config.scaling_factor == 0.13025
    assert c.scheduler.config.beta_schedule == "scaled_linear"
    tokens = c.tokenizer.convert_ids_to_tokens(c.tokenizer("A TOK style giraffe").input_ids)
    assert tokens == ["<|startoftext|>", "a</w>", "tok</w>", "style</w>", "giraffe</w>", "<|endoftext|>"]
    # CPU: fp32, frozen.
    assert c.dtype == torch.float32 and c.device.type == "cpu"
    assert not any(p.requires_grad for m in (c.unet, c.vae, c.text_encoder) for p in m.parameters())


def test_missing_model_folder_names_the_layout(tmp_path):
    with pytest.raises(GuidanceError, match=r"unet/.*vae/.*text_encoder/.*text_encoder_2/.*tokenizer/.*"
                                            r"tokenizer_2/.*scheduler/"):  # fmt: skip
        load_sdxl_components(tmp_path / "nowhere", device="cpu")
    (tmp_path / "partial" / "unet").mkdir(parents=True)
    with pytest.raises(GuidanceError, match="missing vae/"):
        SDXLGuidance(tmp_path / "partial", device="cpu")


def test_corrupt_weights_are_one_guidance_error(tiny_sdxl_dir, tmp_path):
    broken = shutil.copytree(tiny_sdxl_dir, tmp_path / "broken")
    (broken / "unet" / "diffusion_pytorch_model.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(GuidanceError, match=r"unet: cannot load UNet2DConditionModel"):
        load_sdxl_components(broken, device="cpu")


def test_cli_missing_model_is_one_line_exit_2(tmp_path, capsys):
    rc = main(["fit-encoder", "--model", str(tmp_path / "nowhere"), "--mesh", str(tmp_path / "m.obj"),
               "--out", str(tmp_path / "fit.safetensors"), "--views", "1", "--res", "32"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "text_encoder_2/" in err


# -- text conditioning ---------------------------------------------------------------------


def test_prompt_embeddings_match_pipeline_and_are_cached(components):
    c = components
    prompt = style_prompt("giraffe")
    assert prompt == "A TOK style giraffe" and style_prompt() == "A TOK style sculpture"
    pe, npe, pp, npp = c.pipeline().encode_prompt(prompt, device="cpu", negative_prompt="")
    embeds, pooled = encode_prompt(
        (c.tokenizer, c.tokenizer_2), (c.text_encoder, c.text_encoder_2), ["", prompt]
    )
    torch.testing.assert_close(embeds, torch.cat([npe, pe]))
    torch.testing.assert_close(pooled, torch.cat([npp, pp]))
    ref, ref_pooled = reference_text(c, prompt)
    torch.testing.assert_close(embeds[1:], ref)
    torch.testing.assert_close(pooled[1:], ref_pooled)

    guidance = SDXLGuidance(c, condition="giraffe", encoder="vae", vae_resolution=32)
    calls = []
    hooks = [m.register_forward_hook(lambda *a: calls.append(1)) for m in (c.text_encoder, c.text_encoder_2)]
    images = torch.rand(1, 3, 16, 16)
    guidance(images, generator=gen(0))
    guidance(images, generator=gen(1))
    for h in hooks:
        h.remove()
    assert len(calls) == 2  # one batched call per encoder, then the cache
    e, p = guidance.text_embeddings()
    torch.testing.assert_close(e, torch.cat([npe, pe]))
    # negative_prompt=None: zero unconditional embeddings (diffusers' force_zeros_for_empty_prompt)
    e0, p0 = SDXLGuidance(c, negative_prompt=None, encoder="vae").text_embeddings()
    assert e0[0].abs().max() == 0 and p0[0].abs().max() == 0
    torch.testing.assert_close(e0[1:], reference_text(c, "A TOK style sculpture")[0])


# -- the SDS gradient ------------------------------------------------------------------------


def test_sds_gradient_equals_weighted_residual_unclamped(components):
    guidance = SDXLGuidance(components, encoder="vae", sds=SDSConfig(grad_clamp=None))
    z = torch.randn(2, 4, 8, 8, generator=gen(3)).requires_grad_(True)
    out = guidance.sds_latents(z, generator=gen(7))
    out["sds"].backward()
    t, raw, expected = reference_sds_grad(components, z.detach(), seed=7, clamp=None)
    assert torch.equal(out["t"], t)
    # mean reduction: d loss / d z = g / numel(z)
    torch.testing.assert_close(z.grad * z.numel(), expected, rtol=1e-4, atol=1e-4)
    assert out["grad_norm"] == pytest.approx(float(expected.norm()), rel=1e-4)


def test_sds_gradient_is_clamped_and_finite(components):
    guidance = SDXLGuidance(components, encoder="vae")  # official defaults: clamp 2, CFG 100
    z = torch.randn(3, 4, 8, 8, generator=gen(4)).requires_grad_(True)
    guidance.sds_latents(z, generator=gen(11))["sds"].backward()
    _, raw, expected = reference_sds_grad(components, z.detach(), seed=11, clamp=2.0)
    assert (raw.abs() > 2).any() and (raw.abs() < 2).any()  # the clamp is active on some elements only
    g = z.grad * z.numel()
    torch.testing.assert_close(g, expected, rtol=1e-4, atol=1e-4)
    assert g.abs().max() <= 2.0 + 1e-6


def test_sds_noise_is_drawn_on_the_generators_device(components, monkeypatch):
    """A CPU generator with latents on another device (here 'meta', standing in for CUDA): the
    noise is drawn on the generator's device and moved, as sds.sample_noise does; drawing it
    directly on the latents' device with that generator is what CUDA refuses."""
    guidance = SDXLGuidance(components, encoder="vae")
    real_randn = torch.randn

    def strict_randn(*args, generator=None, device=None, **kwargs):  # CUDA's generator check, anywhere
        if generator is not None and torch.device(device or "cpu").type != generator.device.type:
            raise RuntimeError(f"Expected a '{torch.device(device).type}' device type for generator "
                               f"but found '{generator.device.type}'")
        return real_randn(*args, generator=generator, device=device, **kwargs)

    class Reached(Exception):
        pass

    seen = {}

    def stop(z_t, t):
        seen.update(z_t=z_t, t=t)
        raise Reached

    monkeypatch.setattr(torch, "randn", strict_randn)
    monkeypatch.setattr(guidance, "predict_noise", stop)
    with pytest.raises(Reached):
        guidance.sds_latents(torch.zeros(2, 4, 8, 8, device="meta"), generator=gen(3))
    assert seen["z_t"].device.type == "meta" and seen["z_t"].shape == (2, 4, 8, 8)


def test_cfg_forms(components):
    e_u, e_c = torch.randn(2, 4, 3, 3, generator=gen(0)).unbind(0)
    torch.testing.assert_close(cfg_combine(e_u, e_c, 100.0, "official"), e_c + 100 * (e_c - e_u))
    torch.testing.assert_close(cfg_combine(e_u, e_c, 7.5, "standard"), e_u + 7.5 * (e_c - e_u))
    torch.testing.assert_close(
        cfg_combine(e_u, e_c, 100.0, "official"), cfg_combine(e_u, e_c, 101.0, "standard")
    )

    z = torch.randn(1, 4, 8, 8, generator=gen(5))
    t = torch.tensor([400])
    ref = reference_eps_hat(components, z, t, "A TOK style sculpture", "", 7.5, "standard")
    std = SDXLGuidance(components, encoder="vae", cfg_scale=7.5, cfg_form="standard").predict_noise(z, t)
    torch.testing.assert_close(std, ref, rtol=1e-4, atol=1e-4)
    off = SDXLGuidance(components, encoder="vae", cfg_scale=6.5, cfg_form="official").predict_noise(z, t)
    torch.testing.assert_close(off, std, rtol=1e-4, atol=1e-4)  # official s == standard s + 1


def test_v_prediction_is_converted_to_noise(components):
    guidance = SDXLGuidance(components, encoder="vae", cfg_scale=0.0, cfg_form="official")  # eps_hat = e_text
    z_t = torch.randn(1, 4, 8, 8, generator=gen(6))
    t = torch.tensor([700])
    v = guidance.predict_noise(z_t, t)  # the raw UNet output, read as v below
    guidance.prediction_type = "v_prediction"
    abar = float(components.scheduler.alphas_cumprod[700])
    torch.testing.assert_close(guidance.predict_noise(z_t, t), abar**0.5 * v + (1 - abar) ** 0.5 * z_t)


# -- encoders and the image path ---------------------------------------------------------------


def test_gradient_reaches_images_approx(components):
    a = torch.randn(4, 4, generator=gen(1))
    guidance = SDXLGuidance(components, encoder=LinearEncoder(a), latent_size=8)
    images = torch.rand(2, 3, 32, 32, generator=gen(2)).requires_grad_(True)
    out = guidance(images, generator=gen(9))
    out["sds"].backward()
    # Reference: z = A·[area-mean 4x4 blocks of the image, 1]; d loss/d image = A[:, :3]ᵀ g / numel / 16.
    pooled = images.detach().unflatten(2, (8, 4)).unflatten(4, (8, 4)).mean((3, 5))
    z = torch.einsum("cj,bjhw->bchw", a[:, :3], pooled) + a[:, 3].view(1, 4, 1, 1)
    _, _, g = reference_sds_grad(components, z, seed=9)
    dz = g / z.numel()
    expected = (
        torch.einsum("cj,bchw->bjhw", a[:, :3], dz).repeat_interleave(4, 2).repeat_interleave(4, 3) / 16
    )
    torch.testing.assert_close(images.grad, expected, rtol=1e-4, atol=1e-4 * float(expected.abs().max()))
    assert images.grad.abs().sum() > 0


def test_gradient_reaches_images_vae(components):
    guidance = SDXLGuidance(components, encoder="vae", vae_resolution=64)
    images = torch.rand(2, 3, 32, 32, generator=gen(2)).requires_grad_(True)
    z = guidance.encode(images, generator=gen(3))
    assert z.shape == (2, 4, 8, 8)
    # Reference: bilinear upsampling to 64², VAE posterior sample × scaling factor.
    up = F.interpolate(images.detach(), size=(64, 64), mode="bilinear", align_corners=False)
    with torch.no_grad():
        ref = components.vae.encode(2 * up - 1).latent_dist.sample(generator=gen(3)) * 0.13025
    torch.testing.assert_close(z.detach(), ref)
    out = guidance(images, generator=gen(4))
    out["sds"].backward()
    assert torch.isfinite(images.grad).all() and images.grad.abs().sum() > 0
    assert out["t"].shape == (2,) and out["t"].dtype == torch.long and out["sds"].dim() == 0
    # gradient checkpointing in the VAE encoder: same gradient
    grad = images.grad.clone()
    images.grad = None
    SDXLGuidance(components, encoder="vae", vae_resolution=64, vae_gradient_checkpointing=True)(
        images, generator=gen(4)
    )["sds"].backward()
    torch.testing.assert_close(images.grad, grad)


def test_approx_without_fit_and_bad_input(components):
    guidance = SDXLGuidance(components)  # encoder="approx" but no fitted matrix yet
    with pytest.raises(GuidanceError, match="fit_encoder"):
        guidance(torch.rand(1, 3, 16, 16))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        SDXLGuidance(components, encoder="vae")(torch.rand(1, 4, 16, 16))

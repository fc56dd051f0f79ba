"""The paper's guidance: score distillation from Stable Diffusion XL with a style LoRA.

Components come from a local model folder in diffusers layout (``--model PATH``) or from the local
Hugging Face cache (always ``local_files_only=True``; nothing is downloaded), loaded by
:mod:`geostyle_lab.guidance.sdxl_models`; the style LoRA is an adapter on them
(:mod:`geostyle_lab.guidance.sdxl_lora`)::

    model/                 (e.g. a snapshot of stabilityai/stable-diffusion-xl-base-1.0)
      unet/ vae/ text_encoder/ text_encoder_2/ tokenizer/ tokenizer_2/ scheduler/

One SDS step (docs/method.md §4, official GeoStyle code)::

    z      = E(images)                         "approx": A·[r,g,b,1] on the 128² render (LinearEncoder)
                                                "vae":    the real VAE on the render upsampled to 1024²
    t ~ U{20..980},  eps ~ N(0, I),  z_t = sqrt(ᾱ_t) z + sqrt(1 - ᾱ_t) eps
    e_u, e_c = UNet(z_t, t, "" / "A TOK style sculpture", time ids (1024,1024,0,0,1024,1024))
    eps_hat = e_c + s (e_c - e_u)               official form, s = 100  (standard form: e_u + s (e_c - e_u))
    g = clamp(nan_to_num((1 - ᾱ_t)(eps_hat - eps)), ±2);  loss = mean ½‖z - sg(z - g)‖²

The random draws happen in a fixed order from ``generator``: in "vae" mode the posterior sample
of the VAE, then t (``sample_timesteps``), then eps (``torch.randn``). Text embeddings of both
encoders are computed once per prompt and cached (the official code recomputes them every call).

See notebooks/01_style_extraction.ipynb (LoRA and SDS), 02_approximate_encoder.ipynb (the encoder) and
07_ablations.ipynb (approx vs VAE).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
import torch.nn.functional as F

from geostyle_lab.config import CFG_FORMS, DEFAULT_PROMPT, ENCODER_MODES, style_prompt
from geostyle_lab.errors import ConfigError, GuidanceError, ShapeError
from geostyle_lab.guidance.base import Guidance, check_images
from geostyle_lab.guidance.encoder import LinearEncoder, fit_linear_encoder
from geostyle_lab.guidance.sds import (
    SDSConfig,
    add_noise,
    sample_noise,
    sample_timesteps,
    sds_from_noise_pred,
)
from geostyle_lab.guidance.sdxl_lora import activate_lora, load_lora
from geostyle_lab.guidance.sdxl_models import (
    SDXL_TIME_IDS,
    alphas_cumprod_of,
    as_components,
    encode_prompt,
    time_ids,
)

__all__ = ["CFG_FORMS", "ENCODER_MODES", "SDXLGuidance", "cfg_combine"]

#: "official": e_text + s (e_text - e_uncond) (= the standard form with s + 1);
#: "standard": e_uncond + s (e_text - e_uncond).


def cfg_combine(eps_uncond: torch.Tensor, eps_text: torch.Tensor, scale: float, form: str = "official"):
    """Classifier-free guidance of two noise predictions.

    "official" (GeoStyle code): ``e_text + s (e_text - e_uncond)``, which is the standard form
    with scale ``s + 1`` (s = 100 there means 101 here); "standard": ``e_uncond + s (e_text - e_uncond)``.
    """
    if form == "official":
        return eps_text + scale * (eps_text - eps_uncond)
    if form == "standard":
        return eps_uncond + scale * (eps_text - eps_uncond)
    raise ConfigError(f"cfg_form must be one of {CFG_FORMS}, got {form!r}")


# ----------------------------------------------------------------------------------------------
# Guidance
# ----------------------------------------------------------------------------------------------


class SDXLGuidance(Guidance):
    """SDS from SDXL with a style LoRA (the paper's guidance). See notebooks/01_style_extraction.ipynb.

    Args:
        model: model folder in diffusers layout, a model id in the local HF cache, or loaded
            :class:`SDXLComponents` (shared, not copied).
        lora: LoRA file, folder or state dict (diffusers, or any format ``load_lora_weights`` reads).
        lora_scale: LoRA strength (0 = base model).
        prompt: SDS prompt (paper: "A TOK style sculpture"); ``condition`` replaces "sculpture".
        negative_prompt: unconditional prompt, "" (official code); None uses zero embeddings
            (diffusers' ``force_zeros_for_empty_prompt``).
        encoder: "approx" (a fitted :class:`LinearEncoder` on the render downsampled to
            ``latent_size``; set with :meth:`fit_encoder` / :meth:`set_encoder`), "vae" (the real
            encoder on the render upsampled to ``vae_resolution``), a :class:`LinearEncoder`, or the
            path of a saved fit.
        cfg_scale: guidance scale (official code: 100 in the "official" form).
        cfg_form: "official" ``e_text + s (e_text - e_uncond)`` or
            "standard" ``e_uncond + s (e_text - e_uncond)``.
        sds: :class:`SDSConfig` (t range, weighting, clamp, reduction).
        device, dtype: default CUDA + fp16 when available, else CPU + fp32 (ignored for loaded
            components).
        latent_size: latent resolution of the "approx" path (official code: 128).
        vae_resolution: render size fed to the real VAE in "vae" mode (official code: 1024; latents are 1/8).
        time_ids: SDXL micro-conditioning (official code: (1024, 1024, 0, 0, 1024, 1024)).
        vae_gradient_checkpointing: checkpoint the VAE encoder in "vae" mode (less memory, slower;
            set on the shared VAE module).

    The device and dtypes are those of the components (``.to()`` does not move them).
    """

    def __init__(
        self,
        model,
        lora=None,
        lora_scale: float = 1.0,
        prompt: str = DEFAULT_PROMPT,
        condition: str | None = None,
        negative_prompt: str | None = "",
        encoder="approx",
        cfg_scale: float = 100.0,
        cfg_form: str = "official",
        sds: SDSConfig | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        latent_size: int = 128,
        vae_resolution: int = 1024,
        time_ids: tuple = SDXL_TIME_IDS,
        vae_gradient_checkpointing: bool = False,
    ):
        super().__init__()
        if cfg_form not in CFG_FORMS:
            raise ConfigError(f"cfg_form must be one of {CFG_FORMS}, got {cfg_form!r}")
        if len(time_ids) != 6:
            raise ConfigError(f"time_ids must have 6 values, got {len(time_ids)}")
        self.components = as_components(model, device=device, dtype=dtype)
        unet_factor = 2 ** (len(self.components.unet.config.block_out_channels) - 1)
        vae_factor = 2 ** (len(self.components.vae.config.block_out_channels) - 1)
        if latent_size < 1 or latent_size % unet_factor:
            raise ConfigError(f"latent_size must be a positive multiple of {unet_factor}, got {latent_size}")
        if vae_resolution < 1 or vae_resolution % (vae_factor * unet_factor):
            raise ConfigError(
                f"vae_resolution must be a positive multiple of {vae_factor * unet_factor}, "
                f"got {vae_resolution}"
            )
        self.prompt = style_prompt(condition, prompt)
        self.negative_prompt = negative_prompt
        self.cfg_scale = float(cfg_scale)
        self.cfg_form = cfg_form
        self.sds = sds if sds is not None else SDSConfig()
        self.latent_size = int(latent_size)
        self.vae_resolution = int(vae_resolution)
        self.time_ids = tuple(time_ids)
        self.alphas_cumprod = alphas_cumprod_of(self.components.scheduler)
        self.prediction_type = self.components.scheduler.config.get("prediction_type", "epsilon")
        if self.prediction_type not in ("epsilon", "v_prediction"):
            raise GuidanceError(f"unsupported scheduler prediction_type {self.prediction_type!r}")
        self._text_cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}
        self.lora_adapter: str | None = None
        self.lora_layers = 0
        if lora is not None:
            self.lora_adapter, self.lora_layers = load_lora(self.components, lora)
        self.lora_scale = float(lora_scale)
        self.encoder_mode = "approx"
        self.linear_encoder = None
        self.set_encoder(encoder)
        if vae_gradient_checkpointing:
            self.components.vae.enable_gradient_checkpointing()

    # -- configuration ------------------------------------------------------------------------

    @property
    def device(self) -> torch.device:
        return self.components.device

    def set_encoder(self, encoder) -> None:
        """Switch to "approx" (keeps the current fit), "vae", a :class:`LinearEncoder` or a saved fit file."""
        if isinstance(encoder, LinearEncoder):
            self.encoder_mode, self.linear_encoder = "approx", encoder.to(self.device)
        elif isinstance(encoder, str) and encoder in ENCODER_MODES:
            self.encoder_mode = encoder
        elif isinstance(encoder, (str, Path)):
            self.encoder_mode = "approx"
            self.linear_encoder = LinearEncoder.load(encoder, model=self.components).to(self.device)
        else:
            raise ConfigError(
                f"encoder must be 'approx', 'vae', a LinearEncoder or a fit file, got {encoder!r}"
            )

    def fit_encoder(self, mesh, cache: str | Path | None = None, **kwargs):
        """Fit (or load from ``cache``) the approximate encoder for ``mesh`` and use it.

        ``cache``: a fit file; when it exists it is loaded and checked (a fit made for another mesh
        or model raises :class:`GuidanceError`), else the fit is computed and saved there.
        ``kwargs`` go to :func:`fit_linear_encoder` (``n_views``, ``resolution``, ``renderer``, ...).
        """
        if cache is not None and Path(cache).exists():
            encoder = LinearEncoder.load(cache, mesh=mesh, model=self.components)
        else:
            encoder = fit_linear_encoder(mesh, self.components, **kwargs)
            if cache is not None:
                encoder.save(cache)
        self.set_encoder(encoder)
        return encoder

    def set_lora_scale(self, scale: float) -> None:
        """Change the LoRA strength (text embeddings are cached per strength)."""
        if self.lora_adapter is None:
            raise ConfigError("no LoRA is loaded")
        self.lora_scale = float(scale)

    # -- building blocks ----------------------------------------------------------------------

    @torch.no_grad()
    def text_embeddings(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Cached ``(embeds (2, L, D), pooled (2, P))`` rows ``[uncond, text]`` in the UNet's dtype."""
        key = (self.prompt, self.negative_prompt, self.lora_adapter, self.lora_scale)
        if key not in self._text_cache:
            c = self.components
            activate_lora(c, self.lora_adapter, self.lora_scale)
            prompts = [self.negative_prompt or "", self.prompt]
            embeds, pooled = encode_prompt(
                (c.tokenizer, c.tokenizer_2), (c.text_encoder, c.text_encoder_2), prompts
            )
            if self.negative_prompt is None:
                embeds[0].zero_()
                pooled[0].zero_()
            self._text_cache[key] = (embeds.to(c.dtype), pooled.to(c.dtype))
        return self._text_cache[key]

    def encode(self, images: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Latents ``(B, 4, h, w)`` float32 of ``images (B, 3, H, W)`` in [0, 1], differentiable."""
        check_images(images)
        if self.encoder_mode == "approx":
            if self.linear_encoder is None:
                raise GuidanceError(
                    "encoder 'approx' has no fitted matrix: call guidance.fit_encoder(mesh), pass "
                    "encoder=LinearEncoder.load(path, ...) or a fit file (`geostyle fit-encoder`), "
                    "or use encoder='vae'"
                )
            return self.linear_encoder(images.float(), latent_size=self.latent_size)
        vae = self.components.vae
        x = images
        if x.shape[-1] < self.vae_resolution and not getattr(self, "_warned_upsample", False):
            warnings.warn(f"encoder 'vae' on a {x.shape[-1]}² render upsampled to {self.vae_resolution}²: "
                          f"not the paper's VAE ablation (render at resolution={self.vae_resolution})",
                          stacklevel=2)
            self._warned_upsample = True
        if x.shape[-2:] != (self.vae_resolution, self.vae_resolution):
            x = F.interpolate(x, size=(self.vae_resolution,) * 2, mode="bilinear", align_corners=False)
        x = (2.0 * x - 1.0).to(vae.dtype)
        dist = vae.encode(x).latent_dist
        z = dist.sample(generator=generator)
        shift = getattr(vae.config, "shift_factor", None) or 0.0
        return ((z - shift) * vae.config.scaling_factor).float()

    @torch.no_grad()
    def predict_noise(self, z_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """CFG-combined noise prediction ``(B, 4, h, w)`` float32 at ``z_t (B, 4, h, w)``, ``t (B,)``."""
        c = self.components
        b = z_t.shape[0]
        embeds, pooled = self.text_embeddings()
        activate_lora(c, self.lora_adapter, self.lora_scale)
        embeds = embeds.repeat_interleave(b, dim=0)  # rows [uncond]*B + [text]*B
        pooled = pooled.repeat_interleave(b, dim=0)
        z_in = torch.cat([z_t, z_t]).float()
        tt = torch.cat([t, t])
        cond = {"text_embeds": pooled, "time_ids": time_ids(2 * b, self.time_ids, z_t.device, c.dtype)}
        out = c.unet(
            z_in.to(c.dtype), tt, encoder_hidden_states=embeds, added_cond_kwargs=cond
        ).sample.float()
        if self.prediction_type == "v_prediction":  # eps = sqrt(abar) v + sqrt(1 - abar) z_t
            abar = self.alphas_cumprod.to(z_t.device)[tt].float().view(-1, 1, 1, 1)
            out = abar.sqrt() * out + (1 - abar).sqrt() * z_in
        eps_uncond, eps_text = out.chunk(2)
        return cfg_combine(eps_uncond, eps_text, self.cfg_scale, self.cfg_form)

    def sds_latents(self, z: torch.Tensor, generator: torch.Generator | None = None) -> dict:
        """SDS on latents ``z (B, 4, h, w)``; draws t, then eps, from ``generator`` (module docstring)."""
        if z.dim() != 4 or z.shape[1] != self.components.unet.config.in_channels:
            raise ShapeError(
                f"latents must be (B, {self.components.unet.config.in_channels}, h, w), got {tuple(z.shape)}"
            )
        num_t = self.alphas_cumprod.shape[0]
        t = sample_timesteps(z.shape[0], self.sds, generator, device=z.device, num_train_timesteps=num_t)
        z0 = z.detach().float()
        eps = sample_noise(z0, generator)  # drawn on the generator's device, then moved to z's
        z_t = add_noise(z0, eps, t, self.alphas_cumprod)
        eps_hat = self.predict_noise(z_t, t)
        loss, grad = sds_from_noise_pred(
            z.float(), eps, eps_hat, t, self.alphas_cumprod, self.sds, blur=self.blur
        )
        return {"sds": loss, "t": t, "grad_norm": float(grad.norm()), "latents": z.detach()}

    def forward(self, images: torch.Tensor, views=None, generator: torch.Generator | None = None) -> dict:
        """SDS loss of ``images (B, 3, H, W)`` in [0, 1]; ``views`` is ignored (view-agnostic prompt)."""
        return self.sds_latents(self.encode(images, generator), generator)

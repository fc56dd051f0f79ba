"""The guidance a config asks for: SDXL with its LoRA and encoder, or the offline reference prior."""

from __future__ import annotations

import warnings

import torch

from geostyle_lab.config import StylizeConfig
from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.mesh import Mesh
from geostyle_lab.guidance.encoder import LinearEncoder, fit_linear_encoder
from geostyle_lab.guidance.reference import ReferenceGuidance
from geostyle_lab.guidance.references_io import load_references
from geostyle_lab.guidance.sds import SDSConfig
from geostyle_lab.guidance.sdxl import SDXLGuidance
from geostyle_lab.guidance.sdxl_models import load_sdxl_components

__all__ = ["GUIDANCE_FIELDS", "build_guidance"]

#: The config fields :func:`build_guidance` reads: a guidance built for one config serves another
#: only when these agree (``widgets.DemoSetup.with_config`` rebuilds it otherwise).
GUIDANCE_FIELDS = (
    *(f"guidance.{k}" for k in (
        "backend", "model", "lora", "lora_scale", "encoder", "encoder_mode", "encoder_views",
        "encoder_view_sampling", "encoder_resize",
        "prompt", "text_condition", "cfg_scale", "cfg_form",
        "t_min", "t_max", "weighting", "grad_clamp", "sds_reduction",
        "style", "reference_space", "reference_resolution", "reference_augment", "view_window",
    )),
    "render.background", "render.frame", "run.seed", "run.device",
)  # fmt: skip


def build_guidance(cfg: StylizeConfig, mesh: Mesh | None = None, references=None):
    """The guidance the config asks for: SDXL (model set) or the offline reference prior.

    ``mesh`` (normalized) is needed by SDXL to fit the approximate encoder when
    ``cfg.guidance.encoder`` is unset; ``references`` (loaded) overrides ``cfg.guidance.style`` for the prior.
    """
    sds = SDSConfig(
        t_min=cfg.guidance.t_min,
        t_max=cfg.guidance.t_max,
        weighting=cfg.guidance.weighting,
        grad_clamp=cfg.guidance.grad_clamp,
        reduction=cfg.guidance.sds_reduction,
    )
    kind = cfg.guidance.backend
    if cfg.guidance.lora and not cfg.guidance.model:
        raise ConfigError(
            f"--lora {cfg.guidance.lora}: SDXL guidance needs the model it was trained on (--model PATH)"
        )
    if kind == "auto":
        kind = "sdxl" if cfg.guidance.model else "reference"
    if kind == "sdxl":
        if not cfg.guidance.model:
            raise ConfigError("guidance=sdxl needs a model folder (--model PATH)")
        components = load_sdxl_components(cfg.guidance.model, device=cfg.run.device)
        encoder: object = cfg.guidance.encoder_mode
        if cfg.guidance.encoder_mode == "approx":
            if cfg.guidance.encoder:
                encoder = LinearEncoder.load(cfg.guidance.encoder, mesh=mesh, model=cfg.guidance.model)
                fitted = {"frame": encoder.metadata.get("frame", "diagonal"), "resize": encoder.resize}
                wanted = {"frame": cfg.render.frame, "resize": cfg.guidance.encoder_resize}
                if fitted != wanted:
                    warnings.warn(f"{cfg.guidance.encoder}: fitted with {fitted}, this run uses {wanted} "
                                  "(geostyle fit-encoder --frame/--resize)", stacklevel=2)
            else:
                if mesh is None:
                    raise ConfigError("fitting the approximate encoder needs the mesh")
                encoder = fit_linear_encoder(
                    mesh,
                    components.vae,
                    n_views=cfg.guidance.encoder_views,
                    model=cfg.guidance.model,
                    generator=torch.Generator().manual_seed(cfg.run.seed),
                    device=cfg.run.device,
                    frame=cfg.render.frame,
                    view_distribution=cfg.guidance.encoder_view_sampling,
                    resize=cfg.guidance.encoder_resize,
                )
            encoder.resize = cfg.guidance.encoder_resize
        return SDXLGuidance(
            components,
            lora=cfg.guidance.lora,
            lora_scale=cfg.guidance.lora_scale,
            prompt=cfg.guidance.full_prompt,
            encoder=encoder,
            cfg_scale=cfg.guidance.cfg_scale,
            cfg_form=cfg.guidance.cfg_form,
            sds=sds,
            device=cfg.run.device,
        )
    if references is None:
        if not cfg.guidance.style:
            raise ConfigError(
                "the reference prior needs a style folder (--style DIR) or a model (--model PATH)"
            )
        references = load_references(cfg.guidance.style)
    return ReferenceGuidance(
        references,
        space=cfg.guidance.reference_space,
        resolution=cfg.guidance.reference_resolution,
        augment=cfg.guidance.reference_augment,
        background=cfg.render.background,
        view_window=cfg.guidance.view_window,
        sds=sds,
        seed=cfg.run.seed,
    ).to(cfg.run.device)


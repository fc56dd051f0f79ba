"""The guidance a config's ``guidance`` section asks for: SDXL with its LoRA and encoder, or the
offline reference prior."""

from __future__ import annotations

import warnings

import torch

from geostyle_lab.config import GuidanceConfig, StylizeConfig
from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.mesh import Mesh
from geostyle_lab.guidance.encoder import LinearEncoder, fit_linear_encoder
from geostyle_lab.guidance.reference import ReferenceGuidance
from geostyle_lab.guidance.references_io import load_references
from geostyle_lab.guidance.sds import SDSConfig
from geostyle_lab.guidance.sdxl import SDXLGuidance
from geostyle_lab.guidance.sdxl_models import load_sdxl_components
from geostyle_lab.render import Renderer
from geostyle_lab.render.environment import EnvironmentMaterial

__all__ = ["build_guidance", "guidance_inputs"]


def _fit_renderer(shading: str, environment, light_rotations: int):
    """The encoder fit's renderer (1024², the fit's default) under the run's light; None for clay
    (the fit's default renderer)."""
    if shading == "clay":
        return None
    return Renderer(resolution=1024, shading=shading,
                    environment=EnvironmentMaterial.from_environment(environment, light_rotations))


def guidance_inputs(cfg: StylizeConfig) -> dict:
    """What :func:`build_guidance` takes from a whole config: the ``guidance`` section and the
    values of the other sections it reads (background, frame, shading, seed, device, the edge
    width of the render). Two configs
    with equal inputs build the same guidance."""
    r = cfg.render
    return {"guidance": cfg.guidance, "background": tuple(r.background), "frame": r.frame,
            "seed": int(cfg.run.seed), "device": cfg.run.device,
            "shading": (r.shading, r.environment, int(r.light_rotations)),
            "edge_sigma": (float(r.sigma) * cfg.guidance.reference_resolution / r.resolution
                           if cfg.guidance.reference_edges == "renderer" else None)}


def build_guidance(guidance: GuidanceConfig, *, background=(1.0, 1.0, 1.0), seed: int = 0,
                   device: str = "cpu", frame: str = "diagonal", shading=("clay", None, 32),
                   mesh: Mesh | None = None, references=None, edge_sigma: float | None = None):
    """The guidance the section ``guidance`` asks for: SDXL (model set) or the offline reference prior.

    ``background`` (the render's), ``seed``, ``device``, ``frame`` (the normalization of the
    mesh an encoder is fitted on) and ``shading`` (``render.shading``, ``render.environment``,
    ``render.light_rotations``: the light the encoder is fitted under, as the optimization
    renders) come from the other sections (:func:`guidance_inputs`). ``mesh``
    (normalized) is needed by SDXL to fit the approximate encoder when ``guidance.encoder`` is
    unset; ``references`` (loaded) overrides ``guidance.style`` for the prior. ``edge_sigma``:
    the soft renderer's edge width in the prior's pixels when ``guidance.reference_edges`` is
    ``renderer`` (None: the references' own edges).
    """
    g = guidance
    sds = SDSConfig.from_config(g)
    kind = g.backend
    if g.lora and not g.model:
        raise ConfigError(f"--lora {g.lora}: SDXL guidance needs the model it was trained on (--model PATH)")
    if kind == "auto":
        kind = "sdxl" if g.model else "reference"
    if kind == "sdxl":
        if not g.model:
            raise ConfigError("guidance=sdxl needs a model folder (--model PATH)")
        components = load_sdxl_components(g.model, device=device)
        encoder: object = g.encoder_mode
        if g.encoder_mode == "approx":
            if g.encoder:
                encoder = LinearEncoder.load(g.encoder, mesh=mesh, model=g.model)
                fitted = {"frame": encoder.metadata.get("frame", "diagonal"), "resize": encoder.resize}
                wanted = {"frame": frame, "resize": g.encoder_resize}
                if fitted != wanted:
                    warnings.warn(f"{g.encoder}: fitted with {fitted}, this run uses {wanted} "
                                  "(geostyle fit-encoder --frame/--resize)", stacklevel=2)
            else:
                if mesh is None:
                    raise ConfigError("fitting the approximate encoder needs the mesh")
                encoder = fit_linear_encoder(
                    mesh,
                    components.vae,
                    n_views=g.encoder_views,
                    model=g.model,
                    generator=torch.Generator().manual_seed(seed),
                    device=device,
                    frame=frame,
                    view_distribution=g.encoder_view_sampling,
                    resize=g.encoder_resize,
                    renderer=_fit_renderer(*shading),
                )
            encoder.resize = g.encoder_resize
        return SDXLGuidance(
            components,
            lora=g.lora,
            lora_scale=g.lora_scale,
            prompt=g.full_prompt,
            encoder=encoder,
            cfg_scale=g.cfg_scale,
            cfg_form=g.cfg_form,
            sds=sds,
            device=device,
        )
    if references is None:
        if not g.style:
            raise ConfigError(
                "the reference prior needs a style folder (--style DIR) or a model (--model PATH)"
            )
        references = load_references(g.style)
    return ReferenceGuidance(
        references,
        space=g.reference_space,
        resolution=g.reference_resolution,
        augment=g.reference_augment,
        background=background,
        view_window=g.view_window,
        sds=sds,
        seed=seed,
        edge_sigma=edge_sigma,
    ).to(device)

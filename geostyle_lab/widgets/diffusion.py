"""What SDS sees, and the two encoders (notebooks/01_style_extraction.ipynb, 02_approximate_encoder.ipynb)."""

from __future__ import annotations

import os
import tempfile

import huggingface_hub.utils
import matplotlib
import numpy as np
import torch

from geostyle_lab.guidance import SDXLGuidance, build_tiny_sdxl, fit_linear_encoder, hf
from geostyle_lab.guidance.encoder import encode_latents
from geostyle_lab.guidance.sds import ddpm_alphas_cumprod
from geostyle_lab.guidance.sdxl_models import load_sdxl_components
from geostyle_lab.render import Renderer, sample_views
from geostyle_lab.widgets.figures import _numpy
from geostyle_lab.widgets.panels import Panel, slider
from geostyle_lab.widgets.size import notebook_size


def _tile(image, size: int) -> np.ndarray:
    """``(3, H, W)`` / ``(H, W, 3)`` float in [0, 1] -> ``(size, size, 3)`` uint8 (nearest)."""
    a = _numpy(image, np.float64)
    if a.ndim == 3 and a.shape[0] in (3, 4) and a.shape[-1] not in (3, 4):
        a = np.moveaxis(a, 0, -1)
    a = a[..., :3]
    rows = (np.arange(size) * a.shape[0] // size).clip(0, a.shape[0] - 1)
    cols = (np.arange(size) * a.shape[1] // size).clip(0, a.shape[1] - 1)
    return (np.clip(a[rows][:, cols], 0, 1) * 255).round().astype(np.uint8)


def noise_panel(image, *, size: int = 160, seed: int = 0) -> Panel:
    """A time-step slider over SDXL's noise schedule: the clean image, the noise, and the noisy
    image ``x_t = sqrt(ᾱ_t) x + sqrt(1 - ᾱ_t) ε`` that SDS denoises at ``t``, with the weight
    ``w(t) = 1 - ᾱ_t`` (in pixels here, for the picture; SDS works on latents)."""

    abar = ddpm_alphas_cumprod()
    x = _numpy(image, np.float64)
    x = np.moveaxis(x, -1, 0) if x.ndim == 3 and x.shape[-1] in (3, 4) else x
    x = x[:3] * 2 - 1  # [-1, 1], as the models see images
    eps = np.random.default_rng(seed).standard_normal(x.shape)
    sliders = {"t": slider(500, 20, 980, step=10, integer=True, description="time step t")}

    def action(values):
        t = int(values["t"])
        a = float(abar[t])
        xt = np.sqrt(a) * x + np.sqrt(1 - a) * eps
        return {"t": t, "alpha_bar": a, "weight": 1 - a, "x_t": xt}

    def picture(result):
        tiles = [_tile((im + 1) / 2, size) for im in (x, eps / 3, result["x_t"])]
        gap = np.full((size, 6, 3), 255, np.uint8)
        return np.concatenate([tiles[0], gap, tiles[1], gap, tiles[2]], axis=1)

    def show(result):
        return (
            f"t = {result['t']}: sqrt(ᾱ_t) = {np.sqrt(result['alpha_bar']):.3f} (signal), "
            f"sqrt(1 - ᾱ_t) = {np.sqrt(1 - result['alpha_bar']):.3f} (noise), "
            f"w(t) = 1 - ᾱ_t = {result['weight']:.3f}\npictures: x, ε, x_t"
        )

    return Panel("The noisy input of SDS", action, sliders=sliders, show=show, picture=picture, auto=True)


def latent_tiles(components, encoder, mesh, *, azimuth: float, elevation: float = 20.0, resolution: int = 64):
    """The latents of one view of ``mesh`` through the VAE (top row) and the fitted map (bottom),
    channel by channel, each scaled to [0, 1]: a ``(2 × 64, C × 64, 3)`` uint8 picture and the
    per-view R² of the fitted map against the VAE."""
    view = sample_views(1, azimuth=float(azimuth), elevation=float(elevation))
    verts = torch.as_tensor(np.asarray(mesh.vertices)).float()
    rgb = Renderer(resolution=resolution)(verts, torch.as_tensor(np.asarray(mesh.faces)), view)["rgb"]
    with torch.no_grad():
        z_vae = encode_latents(components.vae, rgb, generator=torch.Generator().manual_seed(0))[0]
        z_lin = encoder(rgb, latent_size=z_vae.shape[-1])[0]
    cmap = matplotlib.colormaps["magma"]
    rows = []
    for z in (z_vae, z_lin):
        tiles = []
        for c in range(z.shape[0]):
            v = z[c].double().numpy()
            v = (v - v.min()) / (v.max() - v.min() + 1e-8)
            tiles.append(_tile(cmap(v)[..., :3], 64))
        rows.append(np.concatenate(tiles, axis=1))
    resid = ((z_vae - z_lin) ** 2).sum()
    total = ((z_vae - z_vae.mean((1, 2), keepdim=True)) ** 2).sum()
    return np.concatenate(rows, axis=0), float(1 - resid / total)


def latent_panel(components, encoder, mesh) -> Panel:
    """Azimuth and elevation sliders: the latents of that view through the VAE and through the fitted map."""
    sliders = {
        "azimuth": slider(30.0, 0.0, 360.0, step=15.0, description="azimuth (deg)"),
        "elevation": slider(20.0, 10.0, 30.0, step=5.0, description="elevation (deg)"),
    }

    def action(values):
        image, r2 = latent_tiles(
            components, encoder, mesh, azimuth=values["azimuth"], elevation=values["elevation"]
        )
        return {"image": image, "r2": r2}

    return Panel(
        "Latents of one view: VAE (top) and the fitted map A (bottom), channels 0-3",
        action,
        sliders=sliders,
        show=lambda r: f"R² of A against the VAE on this view: {r['r2']:.3f}",
        picture=lambda r: r["image"],
        auto=True,
    )


def quiet_hf_progress() -> None:
    """Switch off the progress bars of huggingface_hub, transformers and diffusers (they print
    timings to stderr, which stored notebook outputs must not contain)."""
    os.environ["HF_HUB_DISABLE_PROGRESS_BARS"] = "1"
    huggingface_hub.utils.disable_progress_bars()
    hf.transformers().utils.logging.disable_progress_bar()
    hf.transformers().utils.logging.set_verbosity_error()  # e.g. "requires torchvision" notices on stderr
    hf.diffusers().utils.logging.disable_progress_bar()


def sdxl_components(seed: int = 0, size: str | None = None):
    """The SDXL components of the notebooks: a tiny random-weight SDXL in CI size, else the folder
    named by ``GEOSTYLE_SDXL_MODEL`` (the tiny model when it is unset).

    The tiny model (:func:`geostyle_lab.guidance.build_tiny_sdxl`) is written to a new temporary
    folder and loaded by the same code as the real one; progress bars are switched off.
    """
    quiet_hf_progress()
    size = notebook_size() if size is None else size
    model = os.environ.get("GEOSTYLE_SDXL_MODEL") if size == "full" else None
    if model is None:
        model = build_tiny_sdxl(tempfile.mkdtemp() + "/tiny_sdxl", seed=seed)
    return load_sdxl_components(model)


def encoder_sds_steps(mesh, *, resolution: int = 64, seed: int = 0) -> dict[str, dict]:
    """One SDS step on a render of ``mesh`` through the approximate encoder and through the VAE.

    Runs on a tiny random-weight SDXL (:func:`geostyle_lab.guidance.build_tiny_sdxl`): the code
    paths a GPU run compares with ``--set encoder_mode=vae``. Returns, per encoder, the latent
    shape and the norm of the gradient reaching the vertices.
    """

    def gen():
        return torch.Generator().manual_seed(seed)

    components = sdxl_components(seed, size="ci")
    approx = fit_linear_encoder(mesh, components, n_views=4, resolution=resolution, generator=gen())
    encoders = {
        "approx": SDXLGuidance(components, encoder=approx, latent_size=resolution // 8),
        "vae": SDXLGuidance(components, encoder="vae", vae_resolution=resolution),
    }
    views = sample_views(2, generator=gen())
    out = {}
    for name, guidance in encoders.items():
        verts = torch.tensor(np.asarray(mesh.vertices), dtype=torch.float32, requires_grad=True)
        render = Renderer(resolution=resolution)(verts, torch.as_tensor(np.asarray(mesh.faces)), views)["rgb"]
        step = guidance(render, views, generator=gen())
        step["sds"].backward()
        out[name] = {"latents": tuple(step["latents"].shape), "grad_norm": float(verts.grad.norm())}
    return out

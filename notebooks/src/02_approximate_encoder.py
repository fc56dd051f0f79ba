# ---
# jupyter:
#   jupytext:
#     formats: ipynb,src//py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# > **Stored outputs are the CI miniature** (`GEOSTYLE_NB_SIZE=ci`): run the notebook for the
# > default size (`cpu`; the cheap steps here are the same).
#
# # 02 · The approximate VAE encoder
#
# SDS needs the latent $z$ of every render, and its gradient through the encoder. The
# paper does not use SDXL's VAE encoder for that: it fits, once per mesh, an affine map
# from pixel colour to latent, on $N = 500$ random renders (1024² → 128² latents):
#
# $$z[c, y, x] \approx \sum_j A_{cj}\,[r, g, b, 1]_j, \qquad
# A = \arg\min_A \sum_{\text{views, pixels}} \lVert z - A\,[r, g, b, 1]^\top\rVert^2,$$
#
# with the render downsampled to the latent size. The paper calls this crucial: through
# the real encoder the mesh barely deforms (its Jacobian is a deep network's, badly
# conditioned); through $A$ the gradient on the render is $A^\top g$ per pixel
# ([docs/method.md §3](../docs/method.md#encoder)).
#
# **What is miniature on CPU:** the fit runs against the tiny random-weight VAE of 01 on
# 8 views at 64² (latents 8²). A random VAE is not linear in colour, so $R^2$ is near 0 —
# a real SDXL VAE gives a high $R^2$ (its latents are close to an affine function of colour).
# Section 3 checks the least squares itself on data that *is* affine.

# %% [markdown]
# ## 0. Setup

# %%
from geostyle_lab import widgets as gw

SIZE = gw.setup_notebook(seed=0)  # GEOSTYLE_NB_SIZE: cpu (default), ci (the CI miniature) or full
print("notebook size:", SIZE)

# %%
# CI size: a tiny SDXL-shaped model with random weights (~2 MB), built in a temporary folder;
# full size: the SDXL folder named by GEOSTYLE_SDXL_MODEL
components = gw.sdxl_components(seed=0)

# %% [markdown]
# ## 1. Fit on the tiny VAE

# %%
# NBVAL_CHECK_OUTPUT
import torch

from geostyle_lab.geometry.samples import load_sample
from geostyle_lab.guidance import fit_linear_encoder

source = load_sample("quadruped").mesh
encoder = fit_linear_encoder(source, components, n_views=gw.by_size(8, 500), resolution=gw.by_size(64, 1024),
                             generator=torch.Generator().manual_seed(0))
meta = encoder.metadata
print("A:", tuple(encoder.matrix.shape), " latent channels:", encoder.latent_channels, " rank:", meta["rank"])
print("pixels fitted:", meta["num_pixels"], " latent size:", meta["latent_size"])
print("R^2 per channel below 0.2 (random VAE):", all(r < 0.2 for r in meta["r2"]))

# %% [markdown]
# ## 2. Compared with the VAE
#
# The latents of one view through the real encoder (top row) and through $A$ (bottom row),
# channel by channel, each scaled to its own range. With SDXL the two rows look alike; with
# random weights they do not. Once the cell has run, moving a slider renders and encodes that
# view at once (no Run button); the status gives $R^2$ of $A$ on that view.

# %%
panel = gw.latent_panel(components, encoder, source)
panel.set(azimuth=30.0, elevation=20.0)
panel

# %% [markdown]
# ## 3. The least squares, checked
#
# On pixels whose latents *are* affine in colour (plus a little noise), `fit_linear_map`
# recovers the matrix and $R^2 \to 1$; `NormalEquations` streams $X^\top X$, $X^\top Y$ so
# that 500 views × 128² pixels fit in constant memory.

# %%
# NBVAL_CHECK_OUTPUT
from geostyle_lab.guidance.encoder import fit_linear_map

g = torch.Generator().manual_seed(0)
A_true = torch.randn(4, 4, generator=g, dtype=torch.float64)
pixels = torch.rand(20000, 3, generator=g, dtype=torch.float64)
latents = torch.cat([pixels, torch.ones(20000, 1, dtype=torch.float64)], 1) @ A_true.T
latents += 1e-3 * torch.randn(latents.shape, generator=g, dtype=torch.float64)
fit = fit_linear_map(pixels, latents)
print("max |A - A_true| < 1e-3:", bool((fit.matrix - A_true).abs().max() < 1e-3))
print("R^2:", gw.rounded(fit.r2, 4), " rank:", fit.rank)

# %% [markdown]
# ## 4. Cost
#
# The VAE encoder is a deep network run on a 1024² render (8× upsampled from the 128²
# path); the approximate encoder is a 4×4 matrix. Its gradient is exact and cheap.

# %%
# NBVAL_CHECK_OUTPUT
encoder_params = sum(p.numel() for p in components.vae.encoder.parameters())
print("VAE encoder parameters (tiny model):", encoder_params, " (SDXL: about 34 M)")
print("approximate encoder parameters:", encoder.matrix.numel())

# %% [markdown]
# ## 5. Full size on a GPU
#
# ```bash
# geostyle fit-encoder --mesh my_mesh.obj --model stabilityai/stable-diffusion-xl-base-1.0 \
#     --out my_mesh_encoder.safetensors --device cuda   # 500 views at 1024²
# geostyle stylize --mesh my_mesh.obj --lora style_lora/ --model stabilityai/stable-diffusion-xl-base-1.0 \
#     --encoder my_mesh_encoder.safetensors --device cuda --out stylized/
# ```
#
# `--set encoder_mode=vae` runs the real encoder instead (the paper's ablation; 07).
# A fit is tied to its mesh and model: loading it for another raises an error.

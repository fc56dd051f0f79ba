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
# # 01 · Style extraction: a DreamBooth LoRA, and SDS with it
#
# The style is a LoRA: rank-16 adapters $W + \tfrac{\alpha}{r} BA$ on the attention
# projections of SDXL's UNet, fine-tuned with the DreamBooth objective on the reference
# images and the prompt "A photo of TOK sculpture" (no prior preservation, lr $10^{-4}$,
# 800 steps; [docs/method.md §2](../docs/method.md#style-lora)). **TOK** is a placeholder word: a
# rare token that means almost nothing to the text encoder, so the fine-tuning binds it to what
# the style images have in common. After training, "TOK" in a prompt means "in this style".
#
# $$L_{DB} = \mathbb E_{x, t, \epsilon}\,\big\lVert \epsilon - \epsilon_\theta(\alpha_t z(x) + \sigma_t \epsilon,\; t,\; c_{\text{TOK}})\big\rVert^2 .$$
#
# During stylization the LoRA-equipped UNet gives the SDS gradient on the latent $z$ of a
# render, prompted "A TOK style sculpture" ([§4](../docs/method.md#sds)), with classifier-free
# guidance $\hat\epsilon = e_{text} + s(e_{text} - e_{uncond})$, $s = 100$:
#
# $$\nabla_z L_{SDS} = w(t)\,(\hat\epsilon(z_t; t, y) - \epsilon), \qquad w(t) = 1 - \bar\alpha_t,$$
#
# for $t \sim \mathcal U[0.02, 0.98]$, clamped to $\pm 2$ and injected as
# $\tfrac12\lVert z - \mathrm{sg}(z - g)\rVert^2$ (sg: stop-gradient), whose gradient is $g$.
#
# **What is miniature on CPU:** without SDXL weights (CI has none), the *code path* runs on a
# tiny SDXL-shaped model with random weights (built in code, same layout, same loading,
# same LoRA and SDS code), trained for 2 steps at 32². It generates noise; the numbers show
# that the machinery works, not a learned style.

# %% [markdown]
# ## 0. Setup

# %%
from geostyle_lab import widgets as gw

SIZE = gw.setup_notebook(seed=0)  # GEOSTYLE_NB_SIZE: cpu (default), ci (the CI miniature) or full
print("notebook size:", SIZE)

# %% [markdown]
# ## 1. A tiny SDXL

# %%
# CI size: a tiny SDXL-shaped model with random weights (~2 MB), built in a temporary folder;
# full size: the SDXL folder named by GEOSTYLE_SDXL_MODEL
components = gw.sdxl_components(seed=0)


# %%
# NBVAL_CHECK_OUTPUT
def millions(module):
    return gw.rounded(sum(p.numel() for p in module.parameters()) / 1e6, 3)

print("UNet:", millions(components.unet), "M parameters (SDXL: 2567 M)")
print("VAE:", millions(components.vae), "M   text encoders:", millions(components.text_encoder), "M +",
      millions(components.text_encoder_2), "M")
print("latent channels:", components.vae.config.latent_channels, " scaling factor:", components.vae.config.scaling_factor)

# %% [markdown]
# ## 2. The style images
#
# Rendered from the kit's giraffe-like sample (in practice: 4–12 photos).

# %%
from geostyle_lab.geometry.samples import load_sample
from geostyle_lab.guidance.references_io import render_references

refs = render_references(load_sample("quadruped_giraffe").mesh, n_views=4, resolution=64)
images = refs.composite()  # (4, 3, 64, 64) on white
fig = gw.image_grid_figure({f"view {i}": im for i, im in enumerate(images)})

# %% [markdown]
# ## 3. Train the LoRA
#
# `train_style_lora` follows diffusers' `train_dreambooth_lora_sdxl.py` (peft LoRA on
# `to_q, to_k, to_v, to_out.0`, AdamW, gradient clipping, diffusers-format output).

# %%
# NBVAL_CHECK_OUTPUT
import warnings

from geostyle_lab.guidance import train_style_lora

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    lora = train_style_lora(images, components, rank=gw.by_size(4, 16), steps=gw.by_size(2, 800),
                            resolution=gw.by_size(32, 1024), seed=0)
print("LoRA tensors:", len(lora.state_dict), " first key:", sorted(lora.state_dict)[0])
print("loss per step:", gw.rounded(lora.losses[:4], 2))

# %% [markdown]
# ## 4. SDS with the LoRA
#
# SDS adds noise to the render's latent at a random time step $t$ and asks the model to
# predict it. The panel shows what that input looks like (on a style image, in pixels):
# move the slider — the picture and the weight $w(t) = 1 - \bar\alpha_t$ update at once. Small
# $t$: almost the clean image, low weight; large $t$: almost pure noise, weight near 1.

# %%
noise = gw.noise_panel(images[0])
noise.set(t=500)
noise

# %% [markdown]
# `SDXLGuidance` loads the LoRA into the UNet and returns the SDS loss of a render. Here
# the render goes through the real (tiny) VAE encoder; 02 replaces it by the fitted linear
# map, as the paper does.

# %%
# NBVAL_CHECK_OUTPUT
import torch

from geostyle_lab.guidance import SDXLGuidance
from geostyle_lab.render import Renderer, sample_views

guidance = SDXLGuidance(components, lora=lora.state_dict, encoder="vae", vae_resolution=64)
source = load_sample("quadruped").mesh
verts = torch.tensor(source.vertices, dtype=torch.float32, requires_grad=True)
views = sample_views(2, generator=torch.Generator().manual_seed(0))
render = Renderer(resolution=64)(verts, torch.as_tensor(source.faces), views)["rgb"]
out = guidance(render, views, generator=torch.Generator().manual_seed(0))
out["sds"].backward()
print("prompt:", repr(guidance.prompt))
print("t in [20, 980]:", bool(((out["t"] >= 20) & (out["t"] <= 980)).all()))
print("gradient reaches the vertices:", bool(verts.grad.abs().sum() > 0))

# %% [markdown]
# ## 5. The offline substitute
#
# Without SDXL weights the kit's default prior is `ReferenceGuidance`: the exact posterior
# mean $\mathbb E[x_0 \mid x_t] = \sum_i \mathrm{softmax}_i(-\lVert x_t - \alpha_t x_i\rVert^2/2\sigma_t^2)\,x_i$
# over the (augmented) references, i.e. what a DreamBooth model converges to when it
# memorizes its training images. Same SDS code, no weights, CPU-fast; it cannot invent
# unseen views, which is why it conditions on the view. 00, 06, 07 and 08 use it
# ([docs/method.md §11](../docs/method.md#reference-prior)).

# %% [markdown]
# ## 6. Full size on a GPU
#
# ```bash
# # 800 steps, rank 16, 1024², lr 1e-4:
# geostyle train-style --images my_style/ --model stabilityai/stable-diffusion-xl-base-1.0 \
#     --out style_lora/ --device cuda
# ```
#
# In this notebook, `GEOSTYLE_NB_SIZE=full GEOSTYLE_SDXL_MODEL=/path/to/sdxl` trains the
# real LoRA (800 steps at 1024²; hours on a CPU, minutes on a GPU).

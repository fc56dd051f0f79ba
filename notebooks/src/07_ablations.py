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
# # 07 · Ablations: cages, symmetry, and the encoder
#
# The paper ablates its components; the kit makes each one a switch:
#
# - **no cage loss** — `cage=False`: no coarse stage ($N_1 = 0$), every iteration is a fine one;
# - **no symmetry** — `symmetry="off"`: $\lambda_2 = \lambda_5 = 0$ in effect;
# - **approximate encoder vs VAE** — `encoder_mode="vae"`: SDXL only (the offline prior works
#   in pixel space and has no encoder), so that row is compared on the tiny model (§3).
#
# Metrics (`geostyle_lab.metrics.evaluate`): silhouette IoU with the style views (higher =
# closer to the style), Chamfer distance to the source (content kept), normal consistency
# (smoothness), mean Jacobian distortion, inverted faces. FID needs Inception weights and
# is not computed offline ([docs/method.md](../docs/method.md) describes each component).
# **What is miniature on CPU:** the reference prior and 12
# iterations per run — differences between rows are small and not the paper's numbers.

# %% [markdown]
# ## 0. Setup

# %%
from geostyle_lab import widgets as gw

SIZE = gw.setup_notebook(seed=0)  # GEOSTYLE_NB_SIZE=ci (default) or full
print("notebook size:", SIZE)

# %% [markdown]
# ## 1. The runs
#
# Same seed, same views, one switch changed per row.

# %%
short = gw.by_size({"iters": 12, "coarse_iters": 6}, {})  # CI: 12 iterations per run
setup = gw.demo_setup(gw.notebook_config(**short))
panel = gw.ablation_panel(setup)  # toggles: which rows to run; nothing runs before Run
panel

# %% [markdown]
# The checked rows run one after the other when Run is pressed; the panel's progress bar
# counts the iterations of all of them and its status shows the table. The next cell does what
# the button does.

# %%
runs = panel.run()

# %%
print(gw.ablation_table(runs, sig=2))

# %% [markdown]
# The digits of such a short run depend on the machine's float rounding; what the check below
# holds fixed is what every ablation must keep whatever its numbers: the faces, and no face
# turned inside out.

# %%
# NBVAL_CHECK_OUTPUT
for name, r in runs.items():
    print(f"{name}: faces identical {r.metrics['faces_identical']}, inverted faces {r.metrics['inverted_faces']}")

# %% [markdown]
# ## 2. Side by side

# %%
faces = setup.source.mesh.faces
rows = {"source": (setup.source.mesh.vertices, faces)} | {name: (r.vertices, faces) for name, r in runs.items()}
fig = gw.turntable_figure(rows, references=setup.references, resolution=80)

# %% [markdown]
# ## 3. Approximate encoder vs VAE (tiny SDXL)
#
# The same SDS step on the same render through both encoders. The paper's observation is
# that through the VAE encoder the gradient reaching the mesh is tiny and badly conditioned;
# with random weights the magnitudes mean little, but the two code paths are the ones a GPU
# run compares with `--set encoder_mode=vae`.

# %%
# NBVAL_CHECK_OUTPUT
steps = gw.encoder_sds_steps(setup.source.mesh)  # tiny random SDXL: one SDS step per encoder
for name, step in steps.items():
    print(f"{name}: latents {step['latents']}, gradient reaches the mesh: {step['grad_norm'] > 0}")

# %% [markdown]
# ## 4. Full size on a GPU
#
# Each ablation is a config switch of `geostyle stylize`:
#
# ```bash
# M=stabilityai/stable-diffusion-xl-base-1.0
# geostyle stylize --mesh my_mesh.obj --lora style_lora/ --model $M --device cuda --out full/
# geostyle stylize --mesh my_mesh.obj --lora style_lora/ --model $M --device cuda --set coarse_iters=0 --set lambda_cage=0 --out no_cage/
# geostyle stylize --mesh my_mesh.obj --lora style_lora/ --model $M --device cuda --symmetry off --out no_sym/
# geostyle stylize --mesh my_mesh.obj --lora style_lora/ --model $M --device cuda --set encoder_mode=vae --out vae/
# geostyle eval --source my_mesh.obj --result no_cage/stylized.obj --style my_style/
# ```

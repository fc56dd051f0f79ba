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
# > default size (`cpu`: the `cpu` preset cut to 120 iterations, two runs of about half a minute
# > each on 2 cores).
#
# # 08 · Localized deformation and text conditions
#
# **Localized deformation** ([docs/method.md §10](../docs/method.md#localized)): the user picks parts, and only the Jacobians of
# their faces receive gradients; the others stay at the identity, whatever their parameter
# holds. In the Poisson solve the picked region deforms and the rest moves rigidly with it
# (up to the blend at the boundary):
#
# $$J_i = \begin{cases} J_i^{\text{param}} & i \in \text{picked parts} \\ I & \text{otherwise.}\end{cases}$$
#
# **Text conditions**: the SDS prompt "A TOK style sculpture" can name the object,
# "A TOK style giraffe", to steer SDXL. The offline reference prior has no text input —
# it only knows its images — so on CPU the prompt is carried through the config but does
# not change the result; the tiny SDXL shows that the text reaches the UNet.
# **What differs on CPU:** as in 06 (the reference prior; the `cpu` preset cut to 120 iterations,
# 16 at 64² in CI). The source here is the quadruped (its neck and head are parts).

# %% [markdown]
# ## 0. Setup

# %%
from geostyle_lab import widgets as gw

SIZE = gw.setup_notebook(seed=0)  # GEOSTYLE_NB_SIZE: cpu (default), ci (the CI miniature) or full
print("notebook size:", SIZE)

# %% [markdown]
# ## 1. The part picker
#
# A multi-select of the part names, a text box and a Run button: the choice takes effect when
# Run is pressed, and the panel's progress bar counts the iterations. Its picture: the source
# with the picked parts dark, beside the result coloured by how far each vertex moved from the
# source (pale: not at all; dark red: a tenth of the bounding-box diagonal or more). Here the cell
# picks the neck and head and the text "giraffe"; the next cell runs the panel, as the button
# would. The check below compares the mean relative change of the edges of each part: the
# picked ones deform, the rest keeps its shape.

# %%
short = gw.by_size({}, {}, cpu={"iters": 120, "coarse_iters": 90})
setup = gw.demo_setup(gw.notebook_config(**short), source="quadruped", style="quadruped_giraffe")
panel = gw.part_picker_panel(setup)
names = setup.source.part_names
picked = (names.index("neck"), names.index("head"))
panel.set(local_parts=picked, text="giraffe")
panel

# %%
result = panel.run()  # what the Run button does

# %%
faces = setup.source.mesh.faces
gw.show_mesh((setup.source.mesh.vertices, faces), (result.vertices, faces),
             titles=("source", "neck + head may move"))

# %%
# NBVAL_CHECK_OUTPUT
cfg = result.stylizer.cfg
print("local parts:", [names[i] for i in cfg.cages.local_parts])
change = gw.edge_change_by_part(result, names)
inside = max(change[names[i]] for i in cfg.cages.local_parts)
outside = max(v for k, v in change.items() if names.index(k) not in cfg.cages.local_parts)
print("picked parts change more than 5x the others:", inside > 5 * outside)
print("prompt:", repr(cfg.guidance.full_prompt))

# %% [markdown]
# ## 2. With and without localization
#
# The giraffe's references differ from the quadruped everywhere: a longer neck, but also legs
# twice as long and a shorter body. A run on the whole mesh follows them everywhere; the
# localized run changes the neck and head only and leaves the rest where it was. The same panel
# with no part picked (what unselecting every part and pressing Run does), then both results
# side by side, coloured as in the panel, and the mean displacement outside the neck and head
# (`gw.outside_displacement`, in bounding-box diagonals).

# %%
# NBVAL_IGNORE_OUTPUT
localized = result
free = panel.set(local_parts=()).run()
runs = {"localized": localized, "not localized": free}
gw.show_mesh(*gw.displacement_items(setup, runs, picked))

# %%
# NBVAL_CHECK_OUTPUT
outside = {name: gw.outside_displacement(setup, r, picked)["outside_mean"] for name, r in runs.items()}
print("localized: the rest moved less than 1e-4 of the diagonal:", outside["localized"] < 1e-4)
print("not localized: the rest moved more than 0.005 of it:", outside["not localized"] > 0.005)

# %% [markdown]
# ## 3. The text reaches SDXL
#
# On the tiny SDXL the prompt embeddings of "A TOK style sculpture" and "A TOK style
# giraffe" differ, so their noise predictions — and SDS gradients — differ.

# %%
import torch

from geostyle_lab.guidance import SDXLGuidance

components = gw.sdxl_components(size="ci")  # always the tiny model here (a few MB, random weights)

# %%
# NBVAL_CHECK_OUTPUT
emb = {}
for condition in (None, "giraffe"):
    guidance = SDXLGuidance(components, condition=condition, encoder="vae", vae_resolution=64)
    emb[condition or "sculpture"] = guidance.text_embeddings()[0]
print("embedding shape:", tuple(emb["giraffe"].shape))
print("prompts give different embeddings:", not torch.allclose(emb["giraffe"], emb["sculpture"]))

# %% [markdown]
# ## 4. Full size on a GPU
#
# ```bash
# geostyle parts my_mesh.obj --num-parts 6 --out parts.npy      # or PartField's labels
# geostyle stylize --mesh my_mesh.obj --parts parts.npy --local-parts 1,2 --text giraffe \
#     --lora style_lora/ --model stabilityai/stable-diffusion-xl-base-1.0 --device cuda --out local/
# ```

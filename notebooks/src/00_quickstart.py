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
# > **Stored outputs are the CI miniature** (`GEOSTYLE_NB_SIZE=ci`, 16 iterations): run the notebook
# > (Run All) for the real result, about a minute on 2 cores at the default size (`cpu`).
#
# # 00 · Quickstart: stylize a mesh toward a few images
#
# GeoStyle deforms a source mesh so that its renders look like a handful of style images,
# while it keeps the mesh's topology and vertex order. The parameters are per-face
# Jacobians (03), integrated by a Poisson solve; the gradient comes from score distillation
# (SDS) of a diffusion prior that has seen the style; a coarse stage moves part cages
# first (04), symmetry is kept (05). One iteration minimizes
#
# $$L_{tgt} = \lambda_3\,\mathrm{SDS} + \lambda_4 L_{reg} + \lambda_5 L_{sym} + \lambda_6(t)\,L_{cage}$$
#
# (06 explains every term; the whole method with its hyperparameters is in
# [docs/method.md](../docs/method.md)). **What differs from the paper on CPU:** the prior is the
# kit's offline *reference prior* — the closed-form denoiser of the reference images, the
# memorizing limit of a DreamBooth model, **not** the paper's SDXL — and the run is the `cpu`
# preset cut to 200 iterations at 128² instead of 3600 at 1024². At the default size this is
# what `geostyle demo` does: a table becomes a tall, narrow table. The full command for a GPU is
# at the end.

# %% [markdown]
# ## 0. Setup

# %%
from geostyle_lab import widgets as gw

SIZE = gw.setup_notebook(seed=0)  # GEOSTYLE_NB_SIZE: cpu (default), ci (the CI miniature) or full
print("notebook size:", SIZE)

# %% [markdown]
# ## 1. Source and style
#
# The source is the kit's procedural table (5 parts: the top and four legs); the style
# references are 8 views rendered from a tall, narrow table, each tagged with its camera (so
# the prior is conditioned on the view being rendered). Because the style comes from a mesh,
# the result can be scored against that known target.

# %%
setup = gw.demo_setup()  # source "table", style references from "table_tall"
cfg = setup.cfg
print(f"{cfg.schedule.iters} iterations ({cfg.schedule.coarse_iters} coarse), {cfg.schedule.views_per_iter} views/iteration, {cfg.render.resolution}^2 renders")
fig = gw.turntable_figure({"source": (setup.source.mesh.vertices, setup.source.mesh.faces)},
                          references=setup.references, resolution=96)

# %% [markdown]
# ## 2. Stylize
#
# `gw.run_stylizer` steps `geostyle_lab.run.stylizer.Stylizer`; the bar below the cell shows the
# iterations done and the stage (coarse: the part cages move and the mesh follows them; fine:
# the Jacobians alone, under SDS).

# %%
out = gw.run_stylizer(setup)

# %% [markdown]
# ## 3. Before and after
#
# Four turntable views of the source and of the result (each scaled to a unit bounding-box
# diagonal, so a taller table looks narrower), with the style references below them:

# %%
faces = setup.source.mesh.faces
fig = gw.turntable_figure({"source": (setup.source.mesh.vertices, faces), "result": (out.vertices, faces)},
                          references=setup.references, resolution=128)

# %% [markdown]
# The source, the result and the target the references were rendered from, in 3D: drag any
# view to turn all three, scroll to zoom (where the notebook is not trusted, a static picture
# is shown instead).

# %%
target = setup.style.mesh  # a mesh of its own (its own faces)
gw.show_mesh((setup.source.mesh.vertices, faces), (out.vertices, faces), (target.vertices, target.faces),
             titles=("source", "result", "target"))

# %% [markdown]
# ## 4. How close it came
#
# Faces and vertex order are untouched by construction. The Chamfer distance to the target
# (in units of the bounding-box diagonal) says how far the result is from the tall table;
# its ratio to the source's is 0 for the target reached and 1 for no closer than the source.
# The silhouette IoU against the style views is the kit's stand-in for the paper's FID (which
# needs Inception weights). The checked cell holds what every run keeps:

# %%
# NBVAL_CHECK_OUTPUT
m = gw.target_measures(setup, out)
stages = [h["stage"] for h in out.history]
print("iterations:", len(stages), "coarse:", stages.count("coarse"), "fine:", stages.count("fine"))
print("faces identical:", out.metrics["faces_identical"], " inverted faces:", m["inverted_faces"])

# %% [markdown]
# The measured values (at the default size: a Chamfer ratio near 0.04 and an IoU near 0.95, as
# `geostyle demo`; in the CI miniature the mesh has barely moved). Their last digits depend on
# the machine's float rounding, so nbval does not compare this cell:

# %%
# NBVAL_IGNORE_OUTPUT
print("chamfer to the target: source", gw.rounded(m["chamfer_source"], 2), "-> result", gw.rounded(m["chamfer_result"], 2))
print("chamfer ratio (result / source):", gw.rounded(m["chamfer_ratio"], 2))
print("silhouette IoU: source", gw.rounded(m["iou_source"], 2), "-> result", gw.rounded(m["iou_result"], 2))

# %% [markdown]
# ## 5. The same from the command line
#
# `geostyle demo` runs this demo with the whole `cpu` preset (900 iterations, two to three minutes on
# a CPU) and writes the mesh, a turntable GIF, loss curves and `metrics.json`; `geostyle eval`
# scores it against the target:
#
# ```bash
# geostyle demo --out demo_output
# geostyle eval --source sample:table --result demo_output/stylized.obj --target sample:table_tall
# ```

# %% [markdown]
# **Sizes.** `GEOSTYLE_NB_SIZE=cpu` (the default) runs what you saw; `ci` is the miniature CI
# executes (its outputs are the ones stored); `full` switches to the full setting. The paper's
# whole method on your own mesh, with SDXL and a style LoRA on a CUDA machine, is two commands
# (train the style, then stylize; 09 does the offline version on your mesh in a notebook):
#
# ```bash
# geostyle train-style --images my_style/ --model stabilityai/stable-diffusion-xl-base-1.0 --out style_lora/ --device cuda
# geostyle stylize --mesh my_mesh.obj --lora style_lora/ --model stabilityai/stable-diffusion-xl-base-1.0 \
#     --preset paper --device cuda --out stylized/
# ```

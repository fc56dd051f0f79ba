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
# [docs/method.md](../docs/method.md)). **What is miniature on CPU:** the prior is the kit's offline
# *reference prior* — the closed-form denoiser of the reference images, the memorizing
# limit of a DreamBooth model, **not** the paper's SDXL — and the run is 16 iterations at
# 64² instead of 3600 at 1024². Expect a mesh that has started to move, not a finished
# stylization. The full command for a GPU is at the end.

# %% [markdown]
# ## 0. Setup

# %%
from geostyle_lab import widgets as gw

SIZE = gw.setup_notebook(seed=0)  # GEOSTYLE_NB_SIZE=ci (default) or full
print("notebook size:", SIZE)

# %% [markdown]
# ## 1. Source and style
#
# The source is the kit's procedural quadruped; the style references are 8 views rendered
# from a giraffe-like variant, each tagged with its camera (so the prior is conditioned on
# the view being rendered).

# %%
setup = gw.demo_setup()  # source "quadruped", style references from "quadruped_giraffe"
cfg = setup.cfg
print(f"{cfg.schedule.iters} iterations ({cfg.schedule.coarse_iters} coarse), {cfg.schedule.views_per_iter} views/iteration, {cfg.render.resolution}^2 renders")
fig = gw.turntable_figure({"source": (setup.source.mesh.vertices, setup.source.mesh.faces)},
                          references=setup.references, resolution=96)

# %% [markdown]
# ## 2. Stylize
#
# `gw.run_stylizer` steps `geostyle_lab.run.stylizer.Stylizer`; the bar below the cell shows the
# iterations done and the stage (coarse, then fine).

# %%
out = gw.run_stylizer(setup)

# %% [markdown]
# ## 3. Before and after
#
# Four turntable views of both meshes, with the style references below them:

# %%
faces = setup.source.mesh.faces
fig = gw.turntable_figure({"before": (setup.source.mesh.vertices, faces), "after": (out.vertices, faces)},
                          references=setup.references, resolution=96)

# %% [markdown]
# The same two meshes in 3D: drag either view to turn both, scroll to zoom (where the notebook
# is not trusted, a static picture is shown instead).

# %%
gw.show_mesh((setup.source.mesh.vertices, faces), (out.vertices, faces), titles=("before", "after"))

# %% [markdown]
# ## 4. What changed
#
# Faces and vertex order are untouched by construction; the silhouette IoU against the
# style views is the kit's stand-in for the paper's FID (which needs Inception weights).
# Sixteen iterations are the start of a run, mostly spent in the coarse stage: the IoU need
# not have improved yet (`geostyle demo` runs the whole `demo` preset).

# %%
# NBVAL_CHECK_OUTPUT
m = out.metrics
stages = [h["stage"] for h in out.history]
print("iterations:", len(stages), "coarse:", stages.count("coarse"), "fine:", stages.count("fine"))
print("faces identical:", m["faces_identical"], " inverted faces:", m["inverted_faces"])
print("moved less than 5% of the extent:", m["chamfer_to_source"] < 0.05)

# %% [markdown]
# The measured values (their last digits depend on the machine's float rounding, so the check
# above only asks what they mean):

# %%
print("silhouette IoU source -> result:", gw.rounded(m["silhouette_iou_source"], 2), "->",
      gw.rounded(m["silhouette_iou_result"], 2))
print("chamfer to source (fraction of the extent):", gw.rounded(m["chamfer_to_source"], 2))

# %% [markdown]
# ## 5. The same from the command line
#
# `geostyle demo` runs this offline demo at its full size (the `demo` preset, a few minutes on
# a CPU) and writes the mesh, a turntable GIF, loss curves and `metrics.json`:
#
# ```bash
# geostyle demo --out demo_output
# ```

# %% [markdown]
# **Full size on a GPU.** The notebooks run the miniature above with `GEOSTYLE_NB_SIZE=ci` (the
# default, what CI executes); `GEOSTYLE_NB_SIZE=full` switches to the full setting. The paper's
# whole method on your own mesh, with SDXL and a style LoRA on a CUDA machine, is two commands
# (train the style, then stylize):
#
# ```bash
# geostyle train-style --images my_style/ --model stabilityai/stable-diffusion-xl-base-1.0 --out style_lora/ --device cuda
# geostyle stylize --mesh my_mesh.obj --lora style_lora/ --model stabilityai/stable-diffusion-xl-base-1.0 \
#     --preset paper --device cuda --out stylized/
# ```

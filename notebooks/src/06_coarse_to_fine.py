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
# > for the real result (the default size, `cpu`: two runs of about a minute each on 2 cores).
#
# # 06 · Coarse to fine: the whole pipeline with sliders
#
# Each iteration renders 4 random views (elevation U[10°, 30°], azimuth U[0°, 360°)) and
# takes, in the **coarse** stage, an Adam step on the cage parameters and one on the
# Jacobians; in the **fine** stage only the second, without the cage loss
# ([docs/method.md §8](../docs/method.md#schedule), where every weight is listed):
#
# $$L_{aux} = \lambda_1\,\mathrm{SDS}(\text{aux render}) + \lambda_2 L^{aux}_{sym}, \qquad
# L_{tgt} = \lambda_3\,\mathrm{SDS} + \lambda_4 L_{reg} + \lambda_5 L_{sym} + \lambda_6(t)\,L_{cage},$$
#
# $$\lambda_6(t) = \lambda_6\,(1 - 0.99\,t / N_1)\ \text{for } t < N_1, \text{ then } 0.$$
#
# The paper: $N_1 = 1800$, $N_2 = 3600$. The official code instead updates the Jacobians
# from the start and runs the cage terms for the first 1000 iterations (`preset("official")`).
# **What differs on CPU:** the offline reference prior instead of SDXL (01) and the `cpu` preset
# cut to 200 iterations (150 coarse) at 128² (the CI miniature: 16 iterations at 64²).

# %% [markdown]
# ## 0. Setup

# %%
from geostyle_lab import widgets as gw

SIZE = gw.setup_notebook(seed=0)  # GEOSTYLE_NB_SIZE: cpu (default), ci (the CI miniature) or full
print("notebook size:", SIZE)

# %% [markdown]
# ## 1. The stage schedule

# %%
# NBVAL_CHECK_OUTPUT
import matplotlib.pyplot as plt

from geostyle_lab.config import preset
from geostyle_lab.method.objective import cage_weight

paper, official = preset("paper"), preset("official")
for name, c in (("paper", paper), ("official", official)):
    print(f"{name}: cage window [0, {c.schedule.cage_end}) of {c.schedule.iters}; lambda_6 at 0, N1/2, N1-1:",
          [gw.rounded(cage_weight(c, t), 4) for t in (0, c.schedule.cage_end // 2, c.schedule.cage_end - 1)])

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 2.6))
gw.plot_schedule(paper, axes[0])
gw.plot_schedule(official, axes[1])
fig.tight_layout()

# %% [markdown]
# A config is made of typed sections, one per component: `schedule` (above), `weights`
# ($\lambda_1 \ldots \lambda_6$), `optim`, `cages`, `symmetry`, `guidance`, `render` and `run`.
# Each checks its own values. A key can be given short (`lambda_cage`) or with its section
# (`weights.lambda_cage`), in `geostyle stylize --set`, in a YAML file and here:

# %%
# NBVAL_CHECK_OUTPUT
print(paper.schedule)
mine = paper.override(["weights.lambda_cage=500", "aux_render=glued"])
print("lambda_cage:", mine.weights.lambda_cage, " aux_render:", mine.cages.aux_render)
try:
    paper.override(["sigma=-1"])
except Exception as exc:  # a one-line ConfigError naming the key
    print(type(exc).__name__ + ":", exc)

# %% [markdown]
# ## 2. The panel
#
# Six log sliders for $\lambda_1 \ldots \lambda_6$, the number of iterations, toggles for the
# coarse stage and symmetry, and a Run button. A run takes a while, so the sliders do nothing
# until Run is pressed; while it runs, the panel's progress bar counts the iterations and the
# picture updates every quarter of the run. The picture shows the **cages**: on the left the
# source inside the boxes fitted to its parts (a table: the top and four legs), on the right
# the mesh now, inside the boxes as the coarse stage has moved them — the legs' boxes stretch
# first, and the mesh follows them. The source is the table of 00, the references the tall
# table, whose mesh is the known target the status line measures against. The next cell runs
# the panel, as the button would: watch the panel above.

# %%
setup = gw.demo_setup()  # the table toward the tall table, as in 00
panel = gw.stylize_panel(setup)
panel

# %%
result = panel.run()  # what the Run button does

# %%
# NBVAL_CHECK_OUTPUT
cfg = result.stylizer.cfg
print("config from the sliders: lambda_sym =", cfg.weights.lambda_sym, " lambda_cage =", cfg.weights.lambda_cage, " iters =", cfg.schedule.iters)
stages = [h["stage"] for h in result.history]
print("stages:", {s: stages.count(s) for s in ("coarse", "fine")})
print("lambda_6 used:", [gw.rounded(h["lambda_cage"], 3) for h in result.history[:: max(cfg.schedule.iters // 4, 1)]])
print("cage terms only in the coarse stage:", all(("cage" in h) == (h["stage"] == "coarse") for h in result.history))
print("inverted faces:", result.metrics["inverted_faces"])

# %% [markdown]
# **Without the coarse stage.** Untick "coarse stage (cages)" and press Run (the next cell does
# it): every iteration is then a fine one, the cages never move, and the Jacobians alone must
# carry the whole change under SDS. The panel above now shows that run; the figure below puts
# both results beside the references.

# %%
panel.toggles["cage"].value = False  # what unticking the box does
without = panel.run()

# %%
faces = setup.source.mesh.faces
fig = gw.turntable_figure({"source": (setup.source.mesh.vertices, faces), "with coarse stage": (result.vertices, faces),
                           "without": (without.vertices, faces)}, references=setup.references, resolution=80)

# %% [markdown]
# How close each came to the target (Chamfer ratio: result over source, 0 = reached). Digits
# of a short run depend on the machine's float rounding, so nbval does not compare them:

# %%
# NBVAL_IGNORE_OUTPUT
for name, r in (("with coarse stage", result), ("without coarse stage", without)):
    m = gw.target_measures(setup, r)
    print(f"{name}: Chamfer ratio {gw.rounded(m['chamfer_ratio'], 2)}, IoU {gw.rounded(m['iou_result'], 2)}, inverted faces {m['inverted_faces']}")

# %% [markdown]
# ## 3. Loss curves
#
# The dashed line is the end of the coarse stage. These are not curves of one objective going
# down. `sds` and `aux_sds` are $\tfrac12\lVert g\rVert^2$, the size of the current SDS
# gradient, which depends on the random time step, noise and views drawn at each iteration:
# they jump from one iteration to the next. `reg` $= \mathrm{mean}\lVert J - I\rVert^2$ rises
# because the Jacobians leave the identity: that is the deformation. `sym` rises slowly too:
# the SDS gradients of random views are not mirror-symmetric, and $\lambda_5 L_{sym}$ only holds
# the asymmetry small. `cage` exists only in the coarse stage and grows in this short run: the
# cage step moves the boxes every iteration while $\lambda_6(t)$ decays, so the mesh lags
# further behind its cage. At the dashed line the cage terms stop
# ([docs/method.md §8](../docs/method.md#schedule)).

# %%
fig = gw.plot_history(result.history, cage_end=cfg.schedule.cage_end)

# %% [markdown]
# ## 4. Stepping by hand
#
# `Stylizer(...).step()` is one iteration; a notebook can stop, inspect and continue.

# %%
# NBVAL_CHECK_OUTPUT
from geostyle_lab.run.stylizer import Stylizer

st = Stylizer(setup.cfg, setup.source.mesh, setup.guidance, face_labels=setup.source.face_labels,
              references=setup.references)
record = st.step()
print("iteration 0:", record["stage"], "terms:", sorted(k for k in record if k not in ("iteration", "stage", "seconds")))
print("parameters: Jacobians", tuple(st.field.jacobians.shape), " cage parts", st.cages.num_parts)

# %% [markdown]
# ## 5. Full size
#
# `GEOSTYLE_NB_SIZE=full` runs the whole `cpu` preset (900 iterations), or, with
# `GEOSTYLE_SDXL_MODEL` (and `GEOSTYLE_LORA`) set, the paper's preset on SDXL. From a shell:
#
# ```bash
# geostyle stylize --mesh sample:quadruped --lora style_lora/ --model stabilityai/stable-diffusion-xl-base-1.0 \
#     --preset paper --device cuda --out stylized/            # or --preset official
# geostyle stylize --mesh sample:table --style my_style/ --preset cpu --out stylized_cpu/   # offline
# ```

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
# > default size (`cpu`: the two stylizations of §5 run 120 iterations each, about a minute in all
# > on 2 cores; the cheap steps before them are the same).
#
# # 05 · Symmetry: detection and the two losses
#
# Many assets are mirror-symmetric, and a stylization should keep them so. GeoStyle finds
# mirror planes of the source and adds two losses over the mirror pairs $(i, j)$
# ([docs/method.md §7](../docs/method.md#symmetry)):
#
# $$L_{mid} = \operatorname{mean}_{ij} \big|\tilde n^\top (m_{ij} - \bar v)\big|^2,\qquad
# L_{dir} = \operatorname{mean}_{ij} \Big(1 - \big|\tilde n^\top \hat d_{ij}\big|\Big),\qquad
# L_{sym} = L_{mid} + L_{dir},$$
#
# with $m_{ij} = (v_i + v_j)/2$ the pair midpoints, $\bar v$ their mean, $\tilde n$ the
# normal of the plane fitted to all midpoints (SVD) and $\hat d_{ij}$ the unit vector of
# $v_i - v_j$: midpoints stay
# on one plane, and pairs stay perpendicular to it. The plane itself may move.
#
# **Detection.** Candidate normals are the principal axes of the vertices (and their
# bisectors); each plane is refined by a mirrored ICP. A plane is accepted when the mirror
# distances pass thresholds relative to the bounding-box diagonal: every distance
# $< \tau_1$ and their mean $< \tau_2$ (`mode="paper"`) or the kit's noise-tolerant default.
# The official code's rule (`"official"`) takes the three PCA planes through the centroid as
# they are, pairs vertices closer than $0.001$ × the largest side and accepts a plane with at
# least $V/10$ pairs whose mean error is below $0.001$ × the largest side. A k-d tree pairs the
# vertices in $O(V \log V)$ memory-light time (the official code builds a $V\times V$ matrix).
# `stylize` uses the rule of `symmetry_rule`. Nothing is miniature here.

# %% [markdown]
# ## 0. Setup

# %%
from geostyle_lab import widgets as gw

SIZE = gw.setup_notebook(seed=0)  # GEOSTYLE_NB_SIZE: cpu (default), ci (the CI miniature) or full
print("notebook size:", SIZE)

# %% [markdown]
# ## 1. Detection on the sample shapes

# %%
# NBVAL_CHECK_OUTPUT
from geostyle_lab.geometry.samples import load_sample
from geostyle_lab.geometry.symmetry import detect_symmetry

samples = {name: load_sample(name) for name in ("table", "quadruped", "humanoid")}
for name, s in samples.items():
    planes = detect_symmetry(s.mesh.vertices)
    print(f"{name}: {len(planes)} plane(s)")
    for p in planes:
        print(f"  n = {gw.rounded(p.normal, 3)}  pairs = {len(p.pairs)}  paired fraction = {p.score:.3f}")
    truth = [gw.rounded(n, 3) for n in s.symmetry_normals]
    print(f"  ground truth normals: {truth}")

# %% [markdown]
# ## 2. When does a plane stop being a symmetry?
#
# `gw.asymmetric_bump` pushes a smooth bump out of one side of the $x = 0$ plane. The
# panel detects planes of the bumped mesh and marks a subset of the mirror pairs of the best
# plane (red dots); its status lists the accepted planes. Once the cell has run, every change
# of the amplitude, the rule or the tolerance $\tau_1$ re-detects at once (about a second; no
# Run button). Choosing a rule resets $\tau_1$ to that rule's value. The cell sets a bump of
# 0.1 under the tolerant rule.

# %%
panel = gw.symmetry_panel(samples)
panel.set(sample="quadruped", bump=0.1, mode="tolerant")  # one detection after all values are set
panel

# %% [markdown]
# The same detection for each rule and bump, without touching the panel. The strict `paper`
# rule (every distance below $\tau_1 = 0.01$) and the official rule (its PCA plane, not
# refined, through a centroid the bump has moved) reject the bumped quadruped; the tolerant
# rule still accepts it. Loosening the official rule's pair threshold from 0.001 to 0.02 does
# not bring the plane back: its mean-error test still holds it to 0.001 (last line).

# %%
# NBVAL_CHECK_OUTPUT
quad = samples["quadruped"]
for bump in (0.0, 0.05, 0.1):
    found = {mode: gw.planes_found(quad, bump, mode) for mode in ("tolerant", "official", "paper")}
    print(f"bump {bump}: planes found per rule {found}")
print("official rule with a 0.02 pair threshold, bump 0.05:",
      gw.planes_found(quad, 0.05, "official", pair_tol=0.02))

# %% [markdown]
# ## 3. The losses
#
# Pairs come from the *source* (detected once, before optimization). On the source both
# terms vanish; on the bumped mesh they do not.

# %%
# NBVAL_CHECK_OUTPUT
import torch

from geostyle_lab.geometry.symmetry import symmetry_loss

pairs = detect_symmetry(quad.mesh.vertices)[0].pairs
bumped = gw.asymmetric_bump(quad.mesh.vertices, 0.1)
on_source = symmetry_loss(torch.as_tensor(quad.mesh.vertices), pairs)
on_bumped = symmetry_loss(torch.as_tensor(bumped), pairs)
print("source: all terms < 1e-12:", all(float(t) < 1e-12 for t in on_source.values()))
print("bumped:", gw.rounded({k: float(t) for k, t in on_bumped.items()}, 3))

# %% [markdown]
# ## 4. The gradient of $L_{sym}$
#
# Both terms are differentiable (the plane normal is the smallest eigenvector of the
# midpoint covariance, with its own backward). Minimizing $L_{sym}$ alone by Adam on the
# vertices of the bumped mesh pulls each pair back into mirror position; in the pipeline
# the same gradient flows to the Jacobians, weighted by $\lambda_5$ (and by $\lambda_2$ for
# the sphere centres of the auxiliary mesh).

# %%
# NBVAL_CHECK_OUTPUT
steps = gw.by_size(40, 200)
restored, history = gw.symmetrize(bumped, pairs, steps=steps, lr=0.005)
first, last = history[0]["sym"], history[-1]["sym"]
print(f"L_sym: {gw.rounded(first, 3)} -> {gw.rounded(last, 2)} after {steps} steps")
print("reduced more than 10x:", last < first / 10)

# %% [markdown]
# The curves: $L_{mid}$ falls from the first step, while $L_{dir}$ first *rises* for a few
# steps, then falls. Adam's first steps move every coordinate by about the learning rate,
# whatever the size of its gradient, so they tilt many pair directions before the moment
# estimates settle; the sum then decreases steadily.

# %%
fig = gw.plot_history(history, keys=("mid", "dir", "sym"))

# %% [markdown]
# ## 5. In the pipeline: references that pull one side
#
# `Stylizer` detects the planes once (`symmetry="auto"`: use them when found; `"on"`: fail
# without one; `"off"`) and adds $\lambda_5 L_{sym}$ on the mesh and $\lambda_2 L_{sym}$ on the
# sphere centres of the auxiliary mesh. Where the references are symmetric the losses have
# little to do; they matter where the guidance pulls one side more than the other. Here the
# humanoid is stylized toward references rendered from itself with its right arm 1.6x longer
# (`gw.one_sided_setup`, `gw.lengthen_part`); its left arm is left as it is.

# %%
short = gw.by_size({"iters": 48, "coarse_iters": 36}, {}, cpu={"iters": 120, "coarse_iters": 90})
setup = gw.one_sided_setup(gw.notebook_config(symmetry="on", **short))
tiles = gw.reference_tiles(setup.references, 4, 96)  # 4 of the 8 references
fig = gw.image_grid_figure({f"reference {k}": tile for k, tile in enumerate(tiles)}, size=1.8)

# %% [markdown]
# The panel runs the whole pipeline with or without the two losses (`symmetry="on"` or `"off"`;
# at the default size 120 iterations, about half a minute). Its picture: the references' shape,
# and the result coloured by its mirror asymmetry: for each mirror pair of the source, the distance
# between one vertex and the mirror image of the other (`gw.pair_asymmetry`, in units of the
# bounding-box diagonal; pale = symmetric, dark red = 0.04 or more). The next cells run it once
# with the losses and once without, as ticking the box and pressing Run would.

# %%
panel = gw.symmetry_run_panel(setup)
panel

# %%
# NBVAL_IGNORE_OUTPUT
with_losses = panel.run()
without = panel.set(symmetry=False).run()
runs = {"with symmetry losses": with_losses, "without": without}
gw.show_mesh(*gw.asymmetry_items(setup, runs))

# %% [markdown]
# Without the losses the result follows the references onto one side: one arm grows, the other
# does not. With them the mirror pairs of the source hold the two sides together and the result
# is a compromise, closer to mirror-symmetric but not exactly: the mean mirror-pair distance (in
# the titles above) falls to less than half at the kit's weight $\lambda_5 = 10$ (0.015 → 0.008
# at the default size on this machine), and the right hand still reaches further than the left. A larger
# $\lambda_5$ on the panel's slider holds the sides closer still ($\lambda_5 = 100$: 0.005).

# %%
# NBVAL_CHECK_OUTPUT
pairs = gw.source_pairs(setup)
asym = {name: gw.mirror_asymmetry(r.vertices, pairs)["mean"] for name, r in runs.items()}
source = gw.mirror_asymmetry(setup.source.mesh.vertices, pairs)["mean"]
print("the source is mirror-symmetric:", source < 1e-9)
print("without the losses, more than 1.5x as asymmetric:", asym["without"] > 1.5 * asym["with symmetry losses"])

# %% [markdown]
# Imposing the source's symmetry is the paper's rule, and it holds back a style that is meant to
# be asymmetric. The kit's default (`symmetry="auto"` with `symmetry_reference_iou=0.9` in the
# `cpu` preset) first asks the references: a plane is kept only when each reference view and the
# view mirrored across the plane show mirrored silhouettes. Here they do not, so `auto` would
# drop the plane (with a warning) and run as `"off"`; 07_ablations switches symmetry off to compare.

# %%
# NBVAL_CHECK_OUTPUT
from geostyle_lab.geometry.symmetry import reference_mirror_agreement

planes = detect_symmetry(setup.source.mesh.vertices)
iou = reference_mirror_agreement(planes, setup.references)[0]
print("the references agree with the mirror plane (IoU >= 0.9), so auto keeps it:", iou >= 0.9)

# %% [markdown]
# **Full size on a GPU.** The notebooks run at `GEOSTYLE_NB_SIZE=cpu` by default (a minute or so on
# a CPU); CI sets `ci`, the miniature whose outputs are stored; `full` switches to the full setting. The paper's
# whole method on your own mesh, with SDXL and a style LoRA on a CUDA machine, is two commands
# (train the style, then stylize):
#
# ```bash
# geostyle train-style --images my_style/ --model stabilityai/stable-diffusion-xl-base-1.0 --out style_lora/ --device cuda
# geostyle stylize --mesh my_mesh.obj --lora style_lora/ --model stabilityai/stable-diffusion-xl-base-1.0 \
#     --preset paper --device cuda --out stylized/
# ```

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
# # 04 · Parts, the auxiliary mesh and cages (the coarse level)
#
# Large, part-level changes — a longer neck, a turned head — are hard to reach by
# per-face Jacobians alone. GeoStyle's coarse stage moves *cages* first
# ([docs/method.md §6](../docs/method.md#cages)):
#
# 1. the mesh is segmented into parts (the paper: PartField; one label per face);
# 2. an **auxiliary mesh** of small icospheres sits at farthest-point samples of the vertices;
# 3. each part $l$ gets an oriented bounding box $C_l$ and a similarity transform
#    $p \mapsto s_l R_l p + T_l$; the spheres of the part follow it, and SDS on the
#    sphere render optimizes $s_l, R_l, T_l$;
# 4. the **cage loss** pulls the mesh to follow its part's cage, through the trilinear
#    coordinates $W$ of every vertex w.r.t. the 8 box corners:
#
# $$L_{cage} = \frac1L\sum_l \frac1{|C_l|}\sum_{v_i \in C_l}\big\lVert W_i^{aux} - W_i^{tgt}\big\rVert^2 ,$$
#
# $W^{aux}$ of the source vertex in its source box, $W^{tgt}$ of the deformed vertex in
# the transformed box. Nothing is miniature here except the number of spheres.

# %% [markdown]
# ## 0. Setup

# %%
from geostyle_lab import widgets as gw

SIZE = gw.setup_notebook(seed=0)  # GEOSTYLE_NB_SIZE: cpu (default), ci (the CI miniature) or full
print("notebook size:", SIZE)

# %% [markdown]
# ## 1. Parts
#
# The samples carry ground-truth part labels; `segment_parts` is the kit's built-in
# segmentation (spectral clustering of the crease-weighted face graph) for meshes without
# labels, scored by the part mIoU against the truth.

# %%
# NBVAL_CHECK_OUTPUT
from geostyle_lab.geometry.parts import part_miou, segment_parts
from geostyle_lab.geometry.samples import load_sample

sample = load_sample("quadruped")
mesh = sample.mesh
predicted = segment_parts(mesh, sample.num_parts, seed=0)
print("parts:", sample.part_names)
print("built-in segmentation mIoU vs ground truth:", gw.rounded(part_miou(predicted, sample.face_labels), 2))

# %%
gw.show_mesh(gw.MeshItem(mesh.vertices, mesh.faces, scalars=sample.face_labels, title="ground truth"),
             gw.MeshItem(mesh.vertices, mesh.faces, scalars=predicted, title="segment_parts"))

# %% [markdown]
# ## 2. Auxiliary mesh and boxes
#
# `CageEditor` builds both for a sample: `build_aux_mesh` (farthest point sampling, 0.03
# radius icospheres of 12 vertices) and `Cages.fit` (a PCA box per part and the source
# coefficients $W^{aux}$).

# %%
# NBVAL_CHECK_OUTPUT
editor = gw.CageEditor(sample, num_samples=gw.by_size(128, 512))
aux, cages = editor.aux, editor.cages
print("spheres:", aux.num_samples, " vertices per sphere:", aux.template_vertices.shape[0])
print("boxes:", cages.num_parts, " coefficient matrix W:", tuple(cages.source_coefficients.shape))
print("W rows sum to 1:", bool((cages.source_coefficients.sum(1) - 1).abs().max() < 1e-12))

# %% [markdown]
# ## 3. Trilinear coordinates are similarity-invariant
#
# $W$ reproduces the point ($W\,\text{corners} = p$) and does not change when point and box
# move together — so the cage loss is zero when the mesh follows its cage exactly.

# %%
# NBVAL_CHECK_OUTPUT
import torch

from geostyle_lab.geometry.cage import trilinear_coordinates

box = cages.boxes[0]
p = torch.as_tensor(mesh.vertices[:200])
W = trilinear_coordinates(p, box)
print("W @ corners reproduces p:", bool((W @ box.corners() - p).abs().max() < 1e-10))
moved = editor.move(sample.part_names[0], scale=1.5, angle=40.0, translation=(0.1, 0.2, 0.0))["boxes"][0]
R = gw.rotation_y(40.0)
p_moved = 1.5 * (p - box.center) @ R.T + box.center + torch.tensor([0.1, 0.2, 0.0], dtype=torch.float64)
print("invariant under the similarity:", bool((trilinear_coordinates(p_moved, moved) - W).abs().max() < 1e-9))

# %% [markdown]
# ## 4. A cage moved with sliders
#
# Pick a part, scale it, turn it about $y$, move it: once the cell has run, every change
# moves the cage and redraws at once (no Run button). Left: the mesh (the picked part red) and
# the part's moved box; right: the auxiliary spheres that followed, with all boxes. The status
# line is the cage loss the *undeformed* mesh pays against the moved cage. The cell sets the
# neck scaled 1.3×, turned 30° and raised 0.1.

# %%
panel = gw.cage_panel(editor)
panel.set(part="neck", scale=1.3, angle=30.0, ty=0.1)  # one update after all values are set
panel

# %% [markdown]
# ## 5. The cage loss pulls the mesh
#
# A few Adam steps on the Jacobians (03) minimizing $L_{cage}$ alone against the moved neck
# cage: the mesh follows it (in the pipeline this is $\lambda_6(t) L_{cage}$, next to SDS).

# %%
# NBVAL_CHECK_OUTPUT
steps = gw.by_size(30, 200)
pulled, losses = editor.follow_cage(steps=steps, lr=0.02)  # Adam on a JacobianField, L_cage alone
print("L_cage:", gw.rounded(losses[0], 3), "->", gw.rounded(losses[-1], 1), f"after {steps} steps")
print("reduced more than 3x:", losses[-1] < losses[0] / 3)

# %% [markdown]
# Before and after, in 3D (drag to turn both):

# %%
gw.show_mesh((mesh.vertices, mesh.faces), (pulled, mesh.faces),
             titles=("source", f"after {steps} steps on L_cage (neck cage moved)"))

# %% [markdown]
# ## 6. In the pipeline
#
# The coarse stage alternates an Adam step on the cage parameters (SDS on the sphere
# render, $\lambda_1$, and $L_{sym}$ of the sphere centres, $\lambda_2$) with the Jacobian step
# including $\lambda_6(t) L_{cage}$; 06 plots the schedule. Your own labels:
# `--parts labels.npy` (PartField's per-face output) or `--num-parts K`.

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

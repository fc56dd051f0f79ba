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
# # 03 · The Jacobian deformer (Neural Jacobian Fields)
#
# GeoStyle never moves vertices directly. Its parameters are one 3×3 matrix $J_i$ per face,
# initialised to the identity, and the vertices are the least-squares integral of that
# field — a Poisson solve:
#
# $$\phi^\star = \arg\min_\phi \sum_i |t_i|\,\lVert \nabla_i \phi - J_i \rVert^2
# \quad\Longleftrightarrow\quad L\,\phi = G^\top M J, \qquad L = G^\top M G,$$
#
# with $G$ the per-face gradient operator ($3m\times n$), $M$ the face areas and $L$ the
# cotangent Laplacian. $L$ is singular (constants are in its null space), so one vertex per
# connected component is pinned; $L$ is factored once (sparse Cholesky) and every step is
# a pair of triangular solves, forward and backward
# ([docs/method.md §5](../docs/method.md#jacobians)). Here you check the
# identities, reproduce affine maps exactly, and edit a Jacobian with sliders.
#
# *Nothing is miniature in this notebook*: the sample mesh has ~9k faces, as many as a
# typical asset, and the solve takes milliseconds on a CPU.

# %% [markdown]
# ## 0. Setup

# %%
from geostyle_lab import widgets as gw

SIZE = gw.setup_notebook(seed=0)  # GEOSTYLE_NB_SIZE: cpu (default), ci (the CI miniature) or full
print("notebook size:", SIZE)

# %%
from geostyle_lab.geometry.samples import load_sample

sample = load_sample("quadruped")  # normalized: bbox centre at 0, bbox diagonal 2
V, F = sample.mesh.vertices, sample.mesh.faces
print(f"{len(V)} vertices, {len(F)} faces, parts: {', '.join(sample.part_names)}")

# %% [markdown]
# ## 1. The operators: $G$, $M$ and $L = G^\top M G$
#
# Row $3f + a$ of $G$ differentiates a piecewise-linear function along axis $a$ on face
# $f$. Two identities must hold: constants have zero gradient ($G\mathbf 1 = 0$, so
# $L\mathbf 1 = 0$), and $L$ equals $G^\top M G$ and is symmetric.

# %%
# NBVAL_CHECK_OUTPUT
import numpy as np

from geostyle_lab.geometry.deform import grad_operator, laplacian, mass_matrix

G, M, L = grad_operator(V, F), mass_matrix(V, F), laplacian(V, F)
ones = np.ones(len(V))
print("G:", G.shape, " M:", M.shape, " L:", L.shape)
print("|G 1| < 1e-9:", bool(np.abs(G @ ones).max() < 1e-9))
print("|L 1| < 1e-9:", bool(np.abs(L @ ones).max() < 1e-9))
print("L == G^T M G:", bool(abs(L - G.T @ M @ G).max() < 1e-9), " symmetric:", bool(abs(L - L.T).max() < 1e-12))
print("total area:", gw.rounded(M.diagonal().sum() / 3, 4))

# %% [markdown]
# ## 2. Identity Jacobians give back the source
#
# `JacobianField` owns the parameters `jacobians: (F, 3, 3)`; `vertices()` runs the solve.
# With $J_i = I$ the right-hand side is $G^\top M G\,V = L V$, so the solve returns $V$
# (each component keeps its centroid).

# %%
# NBVAL_CHECK_OUTPUT
import torch

from geostyle_lab.geometry.deform import JacobianField

field = JacobianField(sample.mesh, dtype=torch.float64)
print(field)
with torch.no_grad():
    err = np.abs(field.vertices().numpy() - V).max()
    reg = float(field.regularization())
print("identity reproduces the source (max error < 1e-9):", bool(err < 1e-9))
print("L_reg = mean ||J - I||^2 =", reg)

# %% [markdown]
# ## 3. Affine maps are reproduced exactly
#
# If every face has $J_i = A$, the gradient of $\phi(x) = A x$ matches it on every face
# with zero residual, so the solve returns $A V$ up to a translation. This is what makes
# the parametrization well behaved: a global stretch costs nothing but $L_{reg}$.

# %%
# NBVAL_CHECK_OUTPUT
A = np.array([[1.4, 0.0, 0.0], [0.2, 0.8, 0.0], [0.0, 0.3, 1.1]])
with torch.no_grad():
    field.jacobians.copy_(torch.as_tensor(A).expand(len(F), 3, 3))
    out = field.vertices().numpy()
    reg = field.regularization()
target = V @ A.T
residual = (out - out.mean(0)) - (target - target.mean(0))
print("A V reproduced up to translation (max error < 1e-8):", bool(np.abs(residual).max() < 1e-8))
print("L_reg =", gw.rounded(reg, 4))
field.reset()

# %% [markdown]
# ## 4. A Jacobian edited with sliders
#
# Set $J = A$ on one part only (the identity elsewhere): the Poisson solve blends the edit
# into the rest of the surface, without tearing it. Once the cell has run, every slider
# release re-solves and redraws at once (under a second; there is no Run button). The cell
# sets the sliders in code: the neck is stretched 1.8× along $y$ and sheared forward.
# Red = the edited region (the whole mesh for region `all`), blue = the rest.

# %%
editor = gw.JacobianEditor(V, F, sample.face_labels, sample.part_names)
panel = gw.jacobian_panel(editor)
panel.set(region="neck", J11=1.8, J21=0.6)  # one solve after all values are set
panel

# %%
# NBVAL_CHECK_OUTPUT
result = panel.result
print("region:", result["region"], " det J =", gw.rounded(np.linalg.det(result["matrix"]), 3))
print("bbox extents before:", gw.rounded(np.ptp(V, axis=0), 3))
print("bbox extents after: ", gw.rounded(np.ptp(result["vertices"], axis=0), 3))
body = sample.face_labels == sample.part_names.index("body")
moved = np.abs(result["vertices"] - V)[np.unique(F[body])].max()
print("body vertices moved by at most", gw.rounded(moved, 2))

# %% [markdown]
# ## 5. Gradients go through the solve
#
# The backward pass of the solve is another solve with the same factor ($L$ is
# symmetric), so any loss on the vertices — SDS on a render, $L_{sym}$, $L_{cage}$ —
# reaches the Jacobians. A toy loss, the height of the highest vertex:

# %%
# NBVAL_CHECK_OUTPUT
field.reset()
height = field.vertices()[:, 1].max()
height.backward()
g = field.jacobians.grad  # (F, 3, 3)
print("height:", gw.rounded(height, 4))
print("faces with a non-zero gradient:", int((g.abs().sum((1, 2)) > 1e-12).sum()), "of", len(F))
print("|dL/dJ| =", gw.rounded(g.norm(), 3))

# %% [markdown]
# ## 6. Where this goes next
#
# In the pipeline (`geostyle_lab.run.stylizer.Stylizer`) the Jacobians are optimized by Adam
# (lr 0.002) on $\lambda_3\,\mathrm{SDS} + \lambda_4 L_{reg} + \ldots$, with the result
# mean-centred; see 06_coarse_to_fine. Localized deformation (08) passes a face mask: the
# faces outside it keep $J = I$ whatever their parameter holds.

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

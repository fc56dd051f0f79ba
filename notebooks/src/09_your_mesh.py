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
# > **Stored outputs are the CI miniature** (`GEOSTYLE_NB_SIZE=ci`, 16 iterations on a bundled
# > sample): set your own files in §1 and run the notebook (the default size, `cpu`: about a
# > minute for a 10k-face mesh on 2 cores).
#
# # 09 · Your own mesh
#
# Everything 00 did, on your files: a source mesh (a path, or an upload), style references (a
# folder of images, or a target mesh rendered to references), the parts the cages act on, a run
# with a progress bar, and the result saved as OBJ, PLY or GLB. The method and its settings are in
# [docs/method.md](../docs/method.md); the offline reference prior stands in for SDXL here (the
# GPU command is at the end).

# %% [markdown]
# ## 0. Setup

# %%
from geostyle_lab import widgets as gw

SIZE = gw.setup_notebook(seed=0)  # GEOSTYLE_NB_SIZE: cpu (default), ci (the CI miniature) or full
print("notebook size:", SIZE)

# %% [markdown]
# ## 1. Your files
#
# Set these three, or upload a mesh below (an upload wins over `MESH` once a file is chosen; run
# the cells after it again):
#
# - `MESH`: a mesh file (`.obj`, `.ply`, `.glb`, `.off`, `.stl`) or a bundled `sample:NAME`;
# - `STYLE`: a folder of style images (with `views.json` when you know their cameras:
#   `geostyle references --help`), or a mesh whose shape is the style — it is rendered to 8
#   references, and is then also the known target the result is measured against;
# - `PARTS`: `"auto"` (the built-in segmentation chooses; several connected components are cut
#   along them), a count such as `4`, a `.npy` of per-face labels (PartField's format), or
#   `"sample"` for a bundled sample's own labels.

# %%
MESH = "sample:quadruped"  # e.g. "my_mesh.obj"
STYLE = "sample:quadruped_giraffe"  # e.g. "my_style/" (images) or "target.obj"
PARTS = "auto"  # or 4, or "my_parts.npy", or "sample"
upload = gw.mesh_upload()
upload

# %%
mesh = gw.uploaded_mesh_path(upload) or MESH  # an uploaded file is written to uploads/
setup = gw.own_setup(mesh, STYLE, parts=PARTS)
print(f"{setup.source.mesh.num_faces} faces; {len(setup.references.images)} references; {setup.cfg.schedule.iters} iterations")
fig = gw.turntable_figure({"source": (setup.source.mesh.vertices, setup.source.mesh.faces)},
                          references=setup.references, resolution=96)

# %% [markdown]
# ## 2. Run
#
# The bar counts the iterations (coarse stage, then fine); at the default size this is the `cpu`
# preset cut to 200 iterations, `GEOSTYLE_NB_SIZE=full` runs the whole preset (600).

# %%
out = gw.run_stylizer(setup)

# %% [markdown]
# ## 3. The result and its parts
#
# The parts the run used (coloured), the result, and how close it came. With `PARTS="auto"`
# the count is the segmentation's choice; if a part you care about is split or merged, give a
# count or a `.npy` and run again.

# %%
faces = setup.source.mesh.faces
gw.show_mesh(gw.MeshItem(setup.source.mesh.vertices, faces, scalars=out.stylizer.face_labels, title="parts"),
             gw.MeshItem(out.vertices, faces, title="result"))

# %%
# NBVAL_CHECK_OUTPUT
print("parts:", out.stylizer.cages.num_parts, "faces identical:", out.metrics["faces_identical"],
      "inverted faces:", out.metrics["inverted_faces"])

# %%
# NBVAL_IGNORE_OUTPUT
m = gw.target_measures(setup, out) if setup.style is not None else out.metrics  # a target: its Chamfer
print({k: gw.rounded(m[k], 2) for k in ("chamfer_ratio", "iou_source", "iou_result") if k in m}
      or {k: gw.rounded(m[k], 2) for k in ("silhouette_iou_source", "silhouette_iou_result")})

# %% [markdown]
# ## 4. Save
#
# The result keeps your mesh's scale, vertex order, faces and UVs; the format follows the suffix.

# %%
# NBVAL_CHECK_OUTPUT
for name in ("stylized.obj", "stylized.ply", "stylized.glb"):
    path = gw.save_result(out, f"my_result/{name}")
    print(path, path.stat().st_size > 0)

# %% [markdown]
# **From a shell, and on a GPU.** The same run offline, then the paper's method with SDXL and a
# style LoRA trained on your images:
#
# ```bash
# geostyle references target.obj --distance 3.5 --out my_style/   # a target mesh to references (cpu camera)
# geostyle stylize --mesh my_mesh.obj --style my_style/ --preset cpu --out stylized/
# geostyle train-style --images my_style/ --model stabilityai/stable-diffusion-xl-base-1.0 --out style_lora/ --device cuda
# geostyle stylize --mesh my_mesh.obj --parts my_parts.npy --lora style_lora/ \
#     --model stabilityai/stable-diffusion-xl-base-1.0 --preset paper --device cuda --out stylized_gpu/
# ```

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
# > **Stored outputs are the CI miniature** (`GEOSTYLE_NB_SIZE=ci`, 12 to 16 iterations a run): run
# > the notebook for the real runs (the default size, `cpu`: three ablation runs and two comparison
# > runs of 80 iterations, one bend of 200, about two minutes and a half on 2 cores). The gallery pictures
# > are the benchmark's own, at full size.
#
# # 07 · Ablations: cages, symmetry, and the encoder
#
# The paper ablates its components; the kit makes each one a switch:
#
# - **no cage loss** — `cage=False`: no coarse stage ($N_1 = 0$), every iteration is a fine one;
# - **no symmetry** — `symmetry="off"`: $\lambda_2 = \lambda_5 = 0$ in effect;
# - **approximate encoder vs VAE** — `encoder_mode="vae"`: SDXL only (the offline prior works
#   in pixel space and has no encoder), so that row is compared on the tiny model (§5).
#
# Metrics (`geostyle_lab.metrics.evaluate`): silhouette IoU with the style views (higher =
# closer to the style), Chamfer distance to the source (content kept), normal consistency
# (smoothness), mean Jacobian distortion, inverted faces. FID needs Inception weights and
# is not computed offline ([docs/method.md](../docs/method.md) describes each component).
# **What differs on CPU:** the reference prior instead of SDXL, and short runs (80 iterations
# at the default size, 12 in CI) — the live rows below are a sketch; the benchmark's gallery
# (§1) is the `cpu` preset's whole run on every pair.

# %% [markdown]
# ## 0. Setup

# %%
from geostyle_lab import widgets as gw

SIZE = gw.setup_notebook(seed=0)  # GEOSTYLE_NB_SIZE: cpu (default), ci (the CI miniature) or full
print("notebook size:", SIZE)

# %% [markdown]
# ## 1. The benchmark's gallery
#
# `benchmarks/bench_quality.py` (`make bench-quality`, about an hour) runs the whole `cpu` preset
# on pairs whose target is known — a source mesh and a deformed copy the references are rendered
# from — and stores a gallery in `benchmarks/results/`: per pair, three views of the source, of
# the result (its label: seed, Chamfer ratio to the target `x…`, inverted faces `inv…`) and of the
# target. These pictures are stored, not recomputed here (the benchmark refreshes them):

# %%
rows = gw.gallery_rows()  # benchmarks/results/quality_gallery.png, the kit's own pairs
fig = gw.image_grid_figure({"quality_gallery.png (cpu preset, seed 0)": rows}, size=9.0) if rows is not None else print("no stored gallery (benchmarks/results/ is not there)")

# %% [markdown]
# ## 2. The runs, live, on one pair
#
# The table → tall table pair of 00 (the gallery's first row), once per ablation: same seed,
# same views, one switch changed per row.

# %%
short = gw.by_size({"iters": 12, "coarse_iters": 6}, {}, cpu={"iters": 80, "coarse_iters": 60})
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
# NBVAL_IGNORE_OUTPUT
print(gw.ablation_table(runs, sig=2))
for name, r in runs.items():
    print(f"{name}: Chamfer ratio to the tall table {gw.rounded(gw.target_measures(setup, r)['chamfer_ratio'], 2)}")

# %% [markdown]
# The digits of such a short run depend on the machine's float rounding; what the check below
# holds fixed is what every ablation must keep whatever its numbers: the faces, and no face
# turned inside out.

# %%
# NBVAL_CHECK_OUTPUT
for name, r in runs.items():
    print(f"{name}: faces identical {r.metrics['faces_identical']}, inverted faces {r.metrics['inverted_faces']}")

# %% [markdown]
# ## 3. Side by side

# %%
faces = setup.source.mesh.faces
rows = {"source": (setup.source.mesh.vertices, faces)} | {name: (r.vertices, faces) for name, r in runs.items()}
fig = gw.turntable_figure(rows, references=setup.references, resolution=80)

# %% [markdown]
# ## 4. A pair that needs a bend
#
# Cages move each part by an affine map; a bend is not one. The benchmark measures, for each
# pair, the **affine ceiling**: the per-part affine map that best takes the source to the target
# (a least-squares fit over the known correspondence, `geostyle_lab.quality.affine_ceiling`),
# as a Chamfer ratio. Where the result beats it, the fine stage (the Jacobians) did what no cage
# can. The cactus bent sideways is a public mesh, not bundled (`python benchmarks/fetch_meshes.py`
# fetches it); its stored row from the benchmark on real meshes:

# %%
bent = gw.gallery_rows("_real_final", pairs=["cactus_bent"])  # benchmarks/results/quality_gallery_real_final.png
fig = gw.image_grid_figure({"cactus_bent: source | each seed | target": bent}, size=9.0) if bent is not None else print("no stored gallery")

# %%
# NBVAL_IGNORE_OUTPUT
for r in gw.stored_runs("_real_final", pairs=["cactus_bent"]) or []:
    print(f"{r['pair']} seed {r['seed']}: result Chamfer ratio {gw.rounded(r['chamfer_ratio'], 2)}, "
          f"affine ceiling {gw.rounded(r['affine_ratio'], 2)}, inverted faces {r['inverted_faces']}")

# %% [markdown]
# With the mesh fetched, the ceiling is recomputed here (one affine map for the whole cactus, and
# one per part of the automatic segmentation the run used would be lower still); without it the
# cell says so and the notebook goes on (so its output depends on the machine, and nbval does not
# compare it; nor the numbers above, which the benchmark refreshes):

# %%
# NBVAL_IGNORE_OUTPUT
from geostyle_lab import errors, quality

try:
    pair = quality.load_pair("cactus_bent")
    print("affine ceiling, one part:", gw.rounded(quality.affine_ceiling(pair, [0] * len(pair.source.faces))["affine_ratio"], 2))
except errors.ConfigError as exc:  # not fetched
    print("skipped:", str(exc).split(";")[-1].strip())

# %% [markdown]
# **Live, on a mesh every machine has.** The open tube of §5 bent sideways by the cactus's
# parabola (`gw.bent_pair`: `geostyle_lab.quality.bend`, a known non-affine map; the tube is one
# part, so its affine ceiling is the best single affine map, a shear). The run is the notebook
# size's (200 iterations at the default size, about half a minute; 16 in CI, too few to bend
# anything). Beside the result, the affine ceiling drawn: what cages alone could make.

# %%
# NBVAL_IGNORE_OUTPUT
bent = gw.bent_pair("tube_longer", amount=0.5)
bend_run = gw.run_stylizer(gw.pair_setup(bent))
gw.show_mesh(*gw.bend_items(bent, bend_run))

# %%
# NBVAL_IGNORE_OUTPUT
m = gw.bend_measures(bent, bend_run)
print(f"Chamfer ratio to the bent tube: result {m['chamfer_ratio']:.2f}, affine ceiling {m['affine_ratio']:.2f}; "
      f"beyond the ceiling: {m['chamfer_ratio'] < m['affine_ratio']}")

# %% [markdown]
# At the default size the result passes the ceiling (about 0.13 against 0.42 on this machine):
# the fine stage bent the tube. What every size keeps, checked:

# %%
# NBVAL_CHECK_OUTPUT
print("the best affine map gets part way, not all the way:", 0.2 < m["affine_ratio"] < 0.8)
print("the run moved toward the bent tube:", m["chamfer_ratio"] < 1.0, "; inverted faces:", m["inverted_faces"])

# %% [markdown]
# ## 5. GeoStyle and the baselines
#
# `geostyle_lab.baselines` builds the paper's baselines as configurations of the same pipeline
# (docs/method.md §13): the same reference prior, renderer, views and iterations, each with its own
# deformer — Paparazzi (vertex offsets, filtered), N3MR (free offsets, Laplacian), Text2Mesh (a
# neural field along the normal), TextDeformer (Jacobians, no cages, no symmetry) and MeshUp
# (TextDeformer's Jacobians with a region weight). `benchmarks/bench_comparison.py` runs them all
# on the kit's pairs (benchmarks/results/comparison.md); its gallery on the open tube made 1.6x
# longer (source, each method's result with its Chamfer ratio to the target, target):

# %%
strip = gw.comparison_strip("tube_longer")  # benchmarks/results/comparison_gallery_tube_longer.png
title = "comparison_gallery_tube_longer.png (cpu preset, seed 0)"
fig = gw.image_grid_figure({title: strip}, size=9.0, height=1.6) if strip is not None else print("no stored gallery")

# %%
# NBVAL_IGNORE_OUTPUT
for r in gw.stored_comparison("tube_longer") or []:
    print(f"{r['method']:12s} Chamfer ratio {r['chamfer_ratio']:.2f}, inverted faces {r['inverted_faces']}, "
          f"roughness x{r['roughness_ratio']:.2f}")

# %% [markdown]
# The panel: choose a method and press Run. Its picture puts the benchmark's stored result of
# that method (the whole `cpu` preset, 900 iterations) beside a live run of it here, on the
# notebook's short schedule (80 iterations at the default size; the baselines have no coarse
# stage, so all of theirs are fine steps): the benchmark's own code path
# (`geostyle_lab.quality.run_pair` with `baselines.method_config`). MeshUp has no stored row: on a
# pair with no region of interest it is TextDeformer. The cell runs GeoStyle, then N3MR.

# %%
compare = gw.comparison_panel("tube_longer", gw.notebook_config(**short))
compare

# %%
live = {method: compare.set(method=method).run()["measures"] for method in ("geostyle", "n3mr")}

# %%
# NBVAL_CHECK_OUTPUT
for method, m in live.items():
    print(f"{method}: moved toward the target {m['chamfer_ratio'] < 1.0}, faces identical {m['faces_identical']}")

# %% [markdown]
# ## 6. Approximate encoder vs VAE (tiny SDXL)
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
# ## 7. Full size on a GPU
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

"""Write the tutorial notebooks from the Python source in this file, then execute them to store outputs.

The notebooks in ``notebooks/`` are build products: edit the cells here and rebuild, so that every
notebook is reproducible and reviewed as code::

    .venv/bin/python tools/build_notebooks.py               # write and execute all (CI size)
    .venv/bin/python tools/build_notebooks.py 03 06         # only the notebooks starting with 03, 06
    .venv/bin/python tools/build_notebooks.py --no-execute  # write without outputs
    .venv/bin/python tools/build_notebooks.py --list        # names, cell counts, checked cells

Execution runs each notebook with nbclient in ``notebooks/`` with ``GEOSTYLE_NB_SIZE=ci`` (the
outputs stored are the ones ``pytest --nbval-lax notebooks`` compares against) and prints the
wall time of each. Rules checked at build time (a violation stops the build):

- at least one checked cell (``# NBVAL_CHECK_OUTPUT``) per notebook; checked cells print rounded
  numbers only (no tqdm, no timings, no addresses);
- code cells of at most ``MAX_CELL_LINES`` lines; sections numbered ``## 0.``, ``## 1.``, ...;
- a Markdown cell giving the full-size GPU command (a fenced block with ``geostyle`` in it).
"""

# ruff: noqa: E501  (cell text: LaTeX, shell commands and notebook code keep their rendered width)
from __future__ import annotations

import argparse
import os
import re
import sys
import textwrap
import time
from pathlib import Path

import nbformat

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
MAX_CELL_LINES = 20
CHECK = "# NBVAL_CHECK_OUTPUT"
KERNEL = {"display_name": "Python 3 (ipykernel)", "language": "python", "name": "python3"}


def md(text: str):
    return nbformat.v4.new_markdown_cell(textwrap.dedent(text).strip("\n"))


def code(text: str):
    return nbformat.v4.new_code_cell(textwrap.dedent(text).strip("\n"))


SETUP = code(
    """
    from geostyle_lab import widgets as gw

    SIZE = gw.setup_notebook(seed=0)  # GEOSTYLE_NB_SIZE=ci (default) or full
    print("notebook size:", SIZE)
    """
)

NOTEBOOKS: dict[str, list] = {}


def notebook(name: str):
    def register(fn):
        NOTEBOOKS[name] = fn
        return fn

    return register


# =============================================================================================
# the notebooks (one function each, registered in order)
# =============================================================================================
GPU_NOTE = """
**Full size on a GPU.** The notebooks run the miniature above with `GEOSTYLE_NB_SIZE=ci` (the
default, what CI executes); `GEOSTYLE_NB_SIZE=full` switches to the full setting. The paper's
whole method on your own mesh, with SDXL and a style LoRA on a CUDA machine, is one command:

```bash
geostyle train-style --images my_style/ --model stabilityai/stable-diffusion-xl-base-1.0 --out style_lora/ --device cuda
geostyle stylize --mesh my_mesh.obj --lora style_lora/ --model stabilityai/stable-diffusion-xl-base-1.0 \\
    --preset paper --device cuda --out stylized/
```
"""


@notebook("03_jacobian_deformer")
def nb_03():
    return [
        md(r"""
        # 03 · The Jacobian deformer (Neural Jacobian Fields)

        GeoStyle never moves vertices directly. Its parameters are one 3×3 matrix $J_i$ per face,
        initialised to the identity, and the vertices are the least-squares integral of that
        field — a Poisson solve:

        $$\phi^\star = \arg\min_\phi \sum_i |t_i|\,\lVert \nabla_i \phi - J_i \rVert^2
        \quad\Longleftrightarrow\quad L\,\phi = G^\top M J, \qquad L = G^\top M G,$$

        with $G$ the per-face gradient operator ($3m\times n$), $M$ the face areas and $L$ the
        cotangent Laplacian. $L$ is singular (constants are in its null space), so one vertex per
        connected component is pinned; $L$ is factored once (sparse Cholesky) and every step is
        a pair of triangular solves, forward and backward (DESIGN.md §4). Here you check the
        identities, reproduce affine maps exactly, and edit a Jacobian with sliders.

        *Nothing is miniature in this notebook*: the sample mesh has ~9k faces, as many as a
        typical asset, and the solve takes milliseconds on a CPU.
        """),
        md("## 0. Setup"),
        SETUP,
        code("""
        from geostyle_lab.samples import load_sample

        sample = load_sample("quadruped")  # normalized: bbox centre at 0, bbox diagonal 2
        V, F = sample.mesh.vertices, sample.mesh.faces
        print(f"{len(V)} vertices, {len(F)} faces, parts: {', '.join(sample.part_names)}")
        """),
        md(r"""
        ## 1. The operators: $G$, $M$ and $L = G^\top M G$

        Row $3f + a$ of $G$ differentiates a piecewise-linear function along axis $a$ on face
        $f$. Two identities must hold: constants have zero gradient ($G\mathbf 1 = 0$, so
        $L\mathbf 1 = 0$), and $L$ equals $G^\top M G$ and is symmetric.
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        import numpy as np

        from geostyle_lab.deform import grad_operator, laplacian, mass_matrix

        G, M, L = grad_operator(V, F), mass_matrix(V, F), laplacian(V, F)
        ones = np.ones(len(V))
        print("G:", G.shape, " M:", M.shape, " L:", L.shape)
        print("|G 1| < 1e-9:", bool(np.abs(G @ ones).max() < 1e-9))
        print("|L 1| < 1e-9:", bool(np.abs(L @ ones).max() < 1e-9))
        print("L == G^T M G:", bool(abs(L - G.T @ M @ G).max() < 1e-9), " symmetric:", bool(abs(L - L.T).max() < 1e-12))
        print("total area:", gw.rounded(M.diagonal().sum() / 3, 4))
        """),
        md(r"""
        ## 2. Identity Jacobians give back the source

        `JacobianField` owns the parameters `jacobians: (F, 3, 3)`; `vertices()` runs the solve.
        With $J_i = I$ the right-hand side is $G^\top M G\,V = L V$, so the solve returns $V$
        (each component keeps its centroid).
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        import torch

        from geostyle_lab.deform import JacobianField

        field = JacobianField(sample.mesh, dtype=torch.float64)
        print(field)
        with torch.no_grad():
            err = np.abs(field.vertices().numpy() - V).max()
            reg = float(field.regularization())
        print("identity reproduces the source (max error < 1e-9):", bool(err < 1e-9))
        print("L_reg = mean ||J - I||^2 =", reg)
        """),
        md(r"""
        ## 3. Affine maps are reproduced exactly

        If every face has $J_i = A$, the gradient of $\phi(x) = A x$ matches it on every face
        with zero residual, so the solve returns $A V$ up to a translation. This is what makes
        the parametrization well behaved: a global stretch costs nothing but $L_{reg}$.
        """),
        code("""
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
        """),
        md(r"""
        ## 4. A Jacobian edited with sliders

        Set $J = A$ on one part only (the identity elsewhere): the Poisson solve blends the edit
        into the rest of the surface, without tearing it. Move the sliders in JupyterLab (each
        release re-solves, ~50 ms); below, the cell sets them in code: the neck is stretched 1.8×
        along $y$ and sheared forward. Red = the edited region.
        """),
        code("""
        editor = gw.JacobianEditor(V, F, sample.face_labels, sample.part_names)
        panel = gw.jacobian_panel(editor)
        panel.set(region="neck", J11=1.8, J21=0.6)  # one solve after all values are set
        panel
        """),
        code("""
        panel.snapshot()  # the panel's picture as a static image (for the saved notebook)
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        result = panel.result
        print("region:", result["region"], " det J =", gw.rounded(np.linalg.det(result["matrix"]), 3))
        print("bbox extents before:", gw.rounded(np.ptp(V, axis=0), 3))
        print("bbox extents after: ", gw.rounded(np.ptp(result["vertices"], axis=0), 3))
        body = sample.face_labels == sample.part_names.index("body")
        moved = np.abs(result["vertices"] - V)[np.unique(F[body])].max()
        print("body vertices moved by at most", gw.rounded(moved, 2))
        """),
        md(r"""
        ## 5. Gradients go through the solve

        The backward pass of the solve is another solve with the same factor ($L$ is
        symmetric), so any loss on the vertices — SDS on a render, $L_{sym}$, $L_{cage}$ —
        reaches the Jacobians. A toy loss, the height of the highest vertex:
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        field.reset()
        height = field.vertices()[:, 1].max()
        height.backward()
        g = field.jacobians.grad  # (F, 3, 3)
        print("height:", gw.rounded(height, 4))
        print("faces with a non-zero gradient:", int((g.abs().sum((1, 2)) > 1e-12).sum()), "of", len(F))
        print("|dL/dJ| =", gw.rounded(g.norm(), 3))
        """),
        md("""
        ## 6. Where this goes next

        In the pipeline (`geostyle_lab.pipeline.Stylizer`) the Jacobians are optimized by Adam
        (lr 0.002) on $\\lambda_3\\,\\mathrm{SDS} + \\lambda_4 L_{reg} + \\ldots$, with the result
        mean-centred; see 06_coarse_to_fine. Localized deformation (08) passes a face mask: the
        faces outside it keep $J = I$ whatever their parameter holds.
        """ + GPU_NOTE),
    ]

@notebook("05_symmetry")
def nb_05():
    return [
        md(r"""
        # 05 · Symmetry: detection and the two losses

        Many assets are mirror-symmetric, and a stylization should keep them so. GeoStyle finds
        mirror planes of the source and adds two losses over the mirror pairs $(i, j)$
        (DESIGN.md §6):

        $$L_{mid} = \operatorname{mean}_{ij} \big|\tilde n^\top (m_{ij} - \bar v)\big|^2,\qquad
        L_{dir} = \operatorname{mean}_{ij} \Big(1 - \big|\tilde n^\top \hat d_{ij}\big|\Big),\qquad
        L_{sym} = L_{mid} + L_{dir},$$

        with $m_{ij} = (v_i + v_j)/2$ the pair midpoints, $\bar v$ their mean, $\tilde n$ the
        normal of the plane fitted to all midpoints (SVD) and $d_{ij} = v_i - v_j$: midpoints stay
        on one plane, and pairs stay perpendicular to it. The plane itself may move.

        **Detection.** Candidate normals are the principal axes of the vertices (and their
        bisectors); each plane is refined by a mirrored ICP. A plane is accepted when the mirror
        distances pass thresholds relative to the bounding-box diagonal: every distance
        $< \tau_1$ and their mean $< \tau_2$ (`mode="paper"`), the official code's rule
        (`"official"`: pair threshold $0.001$, ≥ 10 % of the vertices paired) or the kit's
        noise-tolerant default. A k-d tree pairs the vertices in $O(V \log V)$ memory-light time
        (the official code builds a $V\times V$ matrix). Nothing is miniature here.
        """),
        md("## 0. Setup"),
        SETUP,
        md("## 1. Detection on the sample shapes"),
        code("""
        # NBVAL_CHECK_OUTPUT
        from geostyle_lab.samples import load_sample
        from geostyle_lab.symmetry import detect_symmetry

        samples = {name: load_sample(name) for name in ("table", "quadruped", "humanoid")}
        for name, s in samples.items():
            planes = detect_symmetry(s.mesh.vertices)
            print(f"{name}: {len(planes)} plane(s)")
            for p in planes:
                print(f"  n = {gw.rounded(p.normal, 3)}  pairs = {len(p.pairs)}  paired fraction = {p.score:.3f}")
            truth = [gw.rounded(n, 3) for n in s.symmetry_normals]
            print(f"  ground truth normals: {truth}")
        """),
        md(r"""
        ## 2. When does a plane stop being a symmetry?

        `gw.asymmetric_bump` pushes a smooth bump out of one side of the $x = 0$ plane. The
        panel detects planes of the bumped mesh and marks a subset of the mirror pairs of the best
        plane (red). In JupyterLab move the amplitude and the tolerance $\tau_1$ (choosing a rule
        resets $\tau_1$ to its value); here a cell sets them. The strict `paper` rule (every
        distance below $\tau_1 = 0.01$) rejects the bumped quadruped; the tolerant rule still
        accepts it. Loosen the official rule's $\tau_1$ from 0.001 to 0.02 and it accepts
        spurious planes (last line).
        """),
        code("""
        panel = gw.symmetry_panel(samples)
        panel.set(sample="quadruped", bump=0.1, mode="tolerant")
        panel.run()
        panel.snapshot()
        panel
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        for bump in (0.0, 0.05, 0.1):
            found = {}
            for mode in ("tolerant", "official", "paper"):
                panel.set(bump=bump, mode=mode)  # each rule with its own tau_1
                found[mode] = len(panel.run()["planes"])
            print(f"bump {bump}: planes found per rule {found}")
        panel.set(bump=0.0, mode="official", pair_tol=0.02)
        print("official rule with tau_1 = 0.02 accepts spurious planes:", len(panel.run()["planes"]) > 1)
        """),
        md(r"""
        ## 3. The losses

        Pairs come from the *source* (detected once, before optimization). On the source both
        terms vanish; on the bumped mesh they do not.
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        import torch

        from geostyle_lab.symmetry import symmetry_loss

        quad = samples["quadruped"]
        pairs = detect_symmetry(quad.mesh.vertices)[0].pairs
        bumped = gw.asymmetric_bump(quad.mesh.vertices, 0.1)
        on_source = symmetry_loss(torch.as_tensor(quad.mesh.vertices), pairs)
        on_bumped = symmetry_loss(torch.as_tensor(bumped), pairs)
        print("source: all terms < 1e-12:", all(float(t) < 1e-12 for t in on_source.values()))
        print("bumped:", gw.rounded({k: float(t) for k, t in on_bumped.items()}, 3))
        """),
        md(r"""
        ## 4. The gradient of $L_{sym}$

        Both terms are differentiable (the plane normal is the smallest eigenvector of the
        midpoint covariance, with its own backward). Minimizing $L_{sym}$ alone by Adam on the
        vertices of the bumped mesh pulls each pair back into mirror position; in the pipeline
        the same gradient flows to the Jacobians, weighted by $\lambda_5$ (and by $\lambda_2$ for
        the sphere centres of the auxiliary mesh).
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        steps = gw.by_size(40, 200)
        restored, history = gw.symmetrize(bumped, pairs, steps=steps, lr=0.005)
        first, last = history[0]["sym"], history[-1]["sym"]
        print(f"L_sym: {gw.rounded(first, 3)} -> {gw.rounded(last, 2)} after {steps} steps")
        print("reduced more than 10x:", last < first / 10)
        """),
        code("""
        fig = gw.plot_history(history, keys=("mid", "dir", "sym"))
        """),
        md("""
        ## 5. In the pipeline

        `Stylizer` detects the planes once (`symmetry="auto"`: use them when found; `"on"`: fail
        without one; `"off"`) and adds $\\lambda_5 L_{sym}$ on the mesh and $\\lambda_2 L_{sym}$ on the
        sphere centres of the auxiliary mesh; 07_ablations switches it off to compare.
        """ + GPU_NOTE),
    ]

@notebook("00_quickstart")
def nb_00():
    return [
        md(r"""
        # 00 · Quickstart: stylize a mesh toward a few images

        GeoStyle deforms a source mesh so that its renders look like a handful of style images,
        while it keeps the mesh's topology and vertex order. The parameters are per-face
        Jacobians (03), integrated by a Poisson solve; the gradient comes from score distillation
        (SDS) of a diffusion prior that has seen the style; a coarse stage moves part cages
        first (04), symmetry is kept (05). One iteration minimizes

        $$L_{tgt} = \lambda_3\,\mathrm{SDS} + \lambda_4 L_{reg} + \lambda_5 L_{sym} + \lambda_6(t)\,L_{cage}$$

        (06 explains every term). **What is miniature on CPU:** the prior is the kit's offline
        *reference prior* — the closed-form denoiser of the reference images, the memorizing
        limit of a DreamBooth model, **not** the paper's SDXL — and the run is 16 iterations at
        64² instead of 3600 at 1024². Expect a mesh that has started to move, not a finished
        stylization. The full command for a GPU is at the end.
        """),
        md("## 0. Setup"),
        SETUP,
        md(r"""
        ## 1. Source and style

        The source is the kit's procedural quadruped; the style references are 8 views rendered
        from a giraffe-like variant, each tagged with its camera (so the prior is conditioned on
        the view being rendered).
        """),
        code("""
        setup = gw.demo_setup()  # source "quadruped", style references from "quadruped_giraffe"
        cfg = setup.cfg
        print(f"{cfg.iters} iterations ({cfg.coarse_iters} coarse), {cfg.views_per_iter} views/iteration, {cfg.resolution}^2 renders")
        fig = gw.turntable_figure({"source": (setup.source.mesh.vertices, setup.source.mesh.faces)},
                                  references=setup.references, resolution=96)
        """),
        md("## 2. Stylize\n\n`gw.run_stylizer` steps `geostyle_lab.pipeline.Stylizer` with a progress bar."),
        code("""
        out = gw.run_stylizer(setup)
        """),
        md("## 3. Before and after"),
        code("""
        faces = setup.source.mesh.faces
        fig = gw.turntable_figure({"before": (setup.source.mesh.vertices, faces), "after": (out.vertices, faces)},
                                  references=setup.references, resolution=96)
        """),
        md(r"""
        ## 4. What changed

        Faces and vertex order are untouched by construction; the silhouette IoU against the
        style views is the kit's stand-in for the paper's FID (which needs Inception weights).
        Sixteen iterations are the start of a run, mostly spent in the coarse stage: the IoU need
        not have improved yet (the full demo runs 160).
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        m = out.metrics
        stages = [h["stage"] for h in out.history]
        print("iterations:", len(stages), "coarse:", stages.count("coarse"), "fine:", stages.count("fine"))
        print("faces identical:", m["faces_identical"], " inverted faces:", m["inverted_faces"])
        print("silhouette IoU source -> result:", gw.rounded(m["silhouette_iou_source"], 2), "->",
              gw.rounded(m["silhouette_iou_result"], 2))
        print("chamfer to source (fraction of the extent):", gw.rounded(m["chamfer_to_source"], 2))
        """),
        md("""
        ## 5. The same from the command line

        `geostyle demo` runs this offline demo at its full size (160 iterations, a few minutes on
        a CPU) and writes the mesh, a turntable GIF, loss curves and `metrics.json`:

        ```bash
        geostyle demo --out demo_output
        ```
        """ + GPU_NOTE),
    ]


TINY_MODEL = code("""
    import os
    import tempfile

    from geostyle_lab.guidance import build_tiny_sdxl
    from geostyle_lab.guidance.sdxl import load_sdxl_components

    # CI size: a tiny SDXL-shaped model with random weights (~2 MB); full size: your SDXL folder
    model = os.environ.get("GEOSTYLE_SDXL_MODEL") if SIZE == "full" else None
    if model is None:
        model = build_tiny_sdxl(tempfile.mkdtemp() + "/tiny_sdxl", seed=0)
    components = load_sdxl_components(model)
    """)


@notebook("01_style_extraction")
def nb_01():
    return [
        md(r"""
        # 01 · Style extraction: a DreamBooth LoRA, and SDS with it

        The style is a LoRA: rank-16 adapters $W + \tfrac{\alpha}{r} BA$ on the attention
        projections of SDXL's UNet, fine-tuned with the DreamBooth objective on the reference
        images and the prompt "A photo of TOK sculpture" (no prior preservation, lr $10^{-4}$,
        800 steps; DESIGN.md §1):

        $$L_{DB} = \mathbb E_{x, t, \epsilon}\,\big\lVert \epsilon - \epsilon_\theta(\alpha_t z(x) + \sigma_t \epsilon,\; t,\; c_{\text{TOK}})\big\rVert^2 .$$

        During stylization the LoRA-equipped UNet gives the SDS gradient on the latent $z$ of a
        render (DESIGN.md §3), with classifier-free guidance $\hat\epsilon = e_{text} + s(e_{text} - e_{uncond})$:

        $$\nabla_z L_{SDS} = w(t)\,(\hat\epsilon(z_t; t, y) - \epsilon), \qquad w(t) = 1 - \bar\alpha_t,$$

        injected as $\tfrac12\lVert z - \mathrm{sg}(z - g)\rVert^2$.

        **What is miniature on CPU:** SDXL cannot be downloaded here, so the *code path* runs on a
        tiny SDXL-shaped model with random weights (built in code, same layout, same loading,
        same LoRA and SDS code), trained for 2 steps at 32². It generates noise; the numbers show
        that the machinery works, not a learned style.
        """),
        md("## 0. Setup"),
        SETUP,
        md("## 1. A tiny SDXL"),
        TINY_MODEL,
        code("""
        # NBVAL_CHECK_OUTPUT
        def millions(module):
            return gw.rounded(sum(p.numel() for p in module.parameters()) / 1e6, 3)

        print("UNet:", millions(components.unet), "M parameters (SDXL: 2567 M)")
        print("VAE:", millions(components.vae), "M   text encoders:", millions(components.text_encoder), "M +",
              millions(components.text_encoder_2), "M")
        print("latent channels:", components.vae.config.latent_channels, " scaling factor:", components.vae.config.scaling_factor)
        """),
        md("## 2. The style images\n\nRendered from the kit's giraffe-like sample (in practice: 4–12 photos)."),
        code("""
        from geostyle_lab.guidance.references_io import render_references
        from geostyle_lab.samples import load_sample

        refs = render_references(load_sample("quadruped_giraffe").mesh, n_views=4, resolution=64)
        images = refs.composite()  # (4, 3, 64, 64) on white
        fig = gw.image_grid({f"view {i}": im for i, im in enumerate(images)})
        """),
        md(r"""
        ## 3. Train the LoRA

        `train_style_lora` follows diffusers' `train_dreambooth_lora_sdxl.py` (peft LoRA on
        `to_q, to_k, to_v, to_out.0`, AdamW, gradient clipping, diffusers-format output).
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        import warnings

        from geostyle_lab.guidance import train_style_lora

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            lora = train_style_lora(images, components, rank=gw.by_size(4, 16), steps=gw.by_size(2, 800),
                                    resolution=gw.by_size(32, 1024), seed=0)
        print("LoRA tensors:", len(lora.state_dict), " first key:", sorted(lora.state_dict)[0])
        print("loss per step:", gw.rounded(lora.losses[:4], 2))
        """),
        md(r"""
        ## 4. SDS with the LoRA

        `SDXLGuidance` loads the LoRA into the UNet and returns the SDS loss of a render. Here
        the render goes through the real (tiny) VAE encoder; 02 replaces it by the fitted linear
        map, as the paper does.
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        import torch

        from geostyle_lab.guidance import SDXLGuidance
        from geostyle_lab.render import Renderer, sample_views

        guidance = SDXLGuidance(components, lora=lora.state_dict, encoder="vae", vae_resolution=64)
        source = load_sample("quadruped").mesh
        verts = torch.tensor(source.vertices, dtype=torch.float32, requires_grad=True)
        views = sample_views(2, generator=torch.Generator().manual_seed(0))
        render = Renderer(resolution=64)(verts, torch.as_tensor(source.faces), views)["rgb"]
        out = guidance(render, views, generator=torch.Generator().manual_seed(0))
        out["sds"].backward()
        print("prompt:", repr(guidance.prompt))
        print("t in [20, 980]:", bool(((out["t"] >= 20) & (out["t"] <= 980)).all()))
        print("gradient reaches the vertices:", bool(verts.grad.abs().sum() > 0))
        """),
        md(r"""
        ## 5. The offline substitute

        Without SDXL weights the kit's default prior is `ReferenceGuidance`: the exact posterior
        mean $\mathbb E[x_0 \mid x_t] = \sum_i \mathrm{softmax}_i(-\lVert x_t - \alpha_t x_i\rVert^2/2\sigma_t^2)\,x_i$
        over the (augmented) references, i.e. what a DreamBooth model converges to when it
        memorizes its training images. Same SDS code, no weights, CPU-fast; it cannot invent
        unseen views, which is why it conditions on the view. 00, 06, 07 and 08 use it.

        ## 6. Full size on a GPU

        ```bash
        geostyle train-style --images my_style/ --model stabilityai/stable-diffusion-xl-base-1.0 \\
            --out style_lora/ --device cuda        # 800 steps, rank 16, 1024², lr 1e-4
        ```

        In this notebook, `GEOSTYLE_NB_SIZE=full GEOSTYLE_SDXL_MODEL=/path/to/sdxl` trains the
        real LoRA (800 steps at 1024²; hours on a CPU, minutes on a GPU).
        """),
    ]


@notebook("02_approximate_encoder")
def nb_02():
    return [
        md(r"""
        # 02 · The approximate VAE encoder

        SDS needs the latent $z$ of every render, and its gradient through the encoder. The
        paper does not use SDXL's VAE encoder for that: it fits, once per mesh, an affine map
        from pixel colour to latent, on $N = 500$ random renders (1024² → 128² latents):

        $$z[c, y, x] \approx \sum_j A_{cj}\,[r, g, b, 1]_j, \qquad
        A = \arg\min_A \sum_{\text{views, pixels}} \lVert z - A\,[r, g, b, 1]^\top\rVert^2,$$

        with the render downsampled to the latent size. The paper calls this crucial: through
        the real encoder the mesh barely deforms (its Jacobian is a deep network's, badly
        conditioned); through $A$ the gradient on the render is $A^\top g$ per pixel.

        **What is miniature on CPU:** the fit runs against the tiny random-weight VAE of 01 on
        8 views at 64² (latents 8²). A random VAE is not linear in colour, so $R^2$ is near 0 —
        a real SDXL VAE gives a high $R^2$ (its latents are close to an affine function of colour).
        Section 3 checks the least squares itself on data that *is* affine.
        """),
        md("## 0. Setup"),
        SETUP,
        TINY_MODEL,
        md("## 1. Fit on the tiny VAE"),
        code("""
        # NBVAL_CHECK_OUTPUT
        import torch

        from geostyle_lab.guidance import fit_linear_encoder
        from geostyle_lab.samples import load_sample

        source = load_sample("quadruped").mesh
        encoder = fit_linear_encoder(source, components, n_views=gw.by_size(8, 500), resolution=gw.by_size(64, 1024),
                                     generator=torch.Generator().manual_seed(0))
        meta = encoder.metadata
        print("A:", tuple(encoder.matrix.shape), " latent channels:", encoder.latent_channels, " rank:", meta["rank"])
        print("pixels fitted:", meta["num_pixels"], " latent size:", meta["latent_size"])
        print("R^2 per channel below 0.2 (random VAE):", all(r < 0.2 for r in meta["r2"]))
        """),
        md(r"""
        ## 2. Compared with the VAE

        The latents of one view through the real encoder (top) and through $A$ (bottom), channel
        by channel. With SDXL the two rows look alike; with random weights they do not.
        """),
        code("""
        from geostyle_lab.guidance.encoder import encode_latents
        from geostyle_lab.render import Renderer, sample_views

        view = sample_views(1, generator=torch.Generator().manual_seed(3))
        rgb = Renderer(resolution=64)(torch.as_tensor(source.vertices).float(), torch.as_tensor(source.faces), view)["rgb"]
        with torch.no_grad():
            z_vae = encode_latents(components.vae, rgb, generator=torch.Generator().manual_seed(0))[0]
            z_lin = encoder(rgb, latent_size=z_vae.shape[-1])[0]
        scale = lambda z: (z - z.min()) / (z.max() - z.min() + 1e-8)  # noqa: E731
        tiles = {f"VAE c{c}": scale(z_vae[c]) for c in range(4)} | {f"A c{c}": scale(z_lin[c]) for c in range(4)}
        fig = gw.image_grid(tiles, cols=4, cmap="magma")
        """),
        md(r"""
        ## 3. The least squares, checked

        On pixels whose latents *are* affine in colour (plus a little noise), `fit_linear_map`
        recovers the matrix and $R^2 \to 1$; `NormalEquations` streams $X^\top X$, $X^\top Y$ so
        that 500 views × 128² pixels fit in constant memory.
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        from geostyle_lab.guidance.encoder import fit_linear_map

        g = torch.Generator().manual_seed(0)
        A_true = torch.randn(4, 4, generator=g, dtype=torch.float64)
        pixels = torch.rand(20000, 3, generator=g, dtype=torch.float64)
        latents = torch.cat([pixels, torch.ones(20000, 1, dtype=torch.float64)], 1) @ A_true.T
        latents += 1e-3 * torch.randn(latents.shape, generator=g, dtype=torch.float64)
        fit = fit_linear_map(pixels, latents)
        print("max |A - A_true| < 1e-3:", bool((fit.matrix - A_true).abs().max() < 1e-3))
        print("R^2:", gw.rounded(fit.r2, 4), " rank:", fit.rank)
        """),
        md(r"""
        ## 4. Cost

        The VAE encoder is a deep network run on a 1024² render (8× upsampled from the 128²
        path); the approximate encoder is a 4×4 matrix. Its gradient is exact and cheap.
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        encoder_params = sum(p.numel() for p in components.vae.encoder.parameters())
        print("VAE encoder parameters (tiny model):", encoder_params, " (SDXL: about 34 M)")
        print("approximate encoder parameters:", encoder.matrix.numel())
        """),
        md("""
        ## 5. Full size on a GPU

        ```bash
        geostyle fit-encoder --mesh my_mesh.obj --model stabilityai/stable-diffusion-xl-base-1.0 \\
            --out my_mesh_encoder.safetensors --device cuda   # 500 views at 1024²
        geostyle stylize --mesh my_mesh.obj --lora style_lora/ --model stabilityai/stable-diffusion-xl-base-1.0 \\
            --encoder my_mesh_encoder.safetensors --device cuda --out stylized/
        ```

        `--set encoder_mode=vae` runs the real encoder instead (the paper's ablation; 07).
        A fit is tied to its mesh and model: loading it for another raises an error.
        """),
    ]


@notebook("04_parts_and_cages")
def nb_04():
    return [
        md(r"""
        # 04 · Parts, the auxiliary mesh and cages (the coarse level)

        Large, part-level changes — a longer neck, a turned head — are hard to reach by
        per-face Jacobians alone. GeoStyle's coarse stage moves *cages* first (DESIGN.md §5):

        1. the mesh is segmented into parts (the paper: PartField; one label per face);
        2. an **auxiliary mesh** of small icospheres sits at farthest-point samples of the vertices;
        3. each part $l$ gets an oriented bounding box $C_l$ and a similarity transform
           $p \mapsto s_l R_l p + T_l$; the spheres of the part follow it, and SDS on the
           sphere render optimizes $s_l, R_l, T_l$;
        4. the **cage loss** pulls the mesh to follow its part's cage, through the trilinear
           coordinates $W$ of every vertex w.r.t. the 8 box corners:

        $$L_{cage} = \frac1L\sum_l \frac1{|C_l|}\sum_{v_i \in C_l}\big\lVert W_i^{aux} - W_i^{tgt}\big\rVert^2 ,$$

        $W^{aux}$ of the source vertex in its source box, $W^{tgt}$ of the deformed vertex in
        the transformed box. Nothing is miniature here except the number of spheres.
        """),
        md("## 0. Setup"),
        SETUP,
        md(r"""
        ## 1. Parts

        The samples carry ground-truth part labels; `segment_parts` is the kit's built-in
        segmentation (spectral clustering of the crease-weighted face graph) for meshes without
        labels, scored by the part mIoU against the truth.
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        from geostyle_lab.parts import part_miou, segment_parts
        from geostyle_lab.samples import load_sample

        sample = load_sample("quadruped")
        mesh = sample.mesh
        predicted = segment_parts(mesh, sample.num_parts, seed=0)
        print("parts:", sample.part_names)
        print("built-in segmentation mIoU vs ground truth:", gw.rounded(part_miou(predicted, sample.face_labels), 2))
        """),
        code("""
        gw.show_mesh(gw.MeshItem(mesh.vertices, mesh.faces, scalars=sample.face_labels, title="ground truth"),
                     gw.MeshItem(mesh.vertices, mesh.faces, scalars=predicted, title="segment_parts"));
        """),
        md(r"""
        ## 2. Auxiliary mesh and boxes

        `CageEditor` builds both for a sample: `build_aux_mesh` (farthest point sampling, 0.03
        radius icospheres of 12 vertices) and `Cages.fit` (a PCA box per part and the source
        coefficients $W^{aux}$).
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        editor = gw.CageEditor(sample, num_samples=gw.by_size(128, 512))
        aux, cages = editor.aux, editor.cages
        print("spheres:", aux.num_samples, " vertices per sphere:", aux.template_vertices.shape[0])
        print("boxes:", cages.num_parts, " coefficient matrix W:", tuple(cages.source_coefficients.shape))
        print("W rows sum to 1:", bool((cages.source_coefficients.sum(1) - 1).abs().max() < 1e-12))
        """),
        md(r"""
        ## 3. Trilinear coordinates are similarity-invariant

        $W$ reproduces the point ($W\,\text{corners} = p$) and does not change when point and box
        move together — so the cage loss is zero when the mesh follows its cage exactly.
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        import torch

        from geostyle_lab.cage import trilinear_coordinates

        box = cages.boxes[0]
        p = torch.as_tensor(mesh.vertices[:200])
        W = trilinear_coordinates(p, box)
        print("W @ corners reproduces p:", bool((W @ box.corners() - p).abs().max() < 1e-10))
        moved = editor.move(sample.part_names[0], scale=1.5, angle=40.0, translation=(0.1, 0.2, 0.0))["boxes"][0]
        R = gw.rotation_y(40.0)
        p_moved = 1.5 * (p - box.center) @ R.T + box.center + torch.tensor([0.1, 0.2, 0.0], dtype=torch.float64)
        print("invariant under the similarity:", bool((trilinear_coordinates(p_moved, moved) - W).abs().max() < 1e-9))
        """),
        md(r"""
        ## 4. A cage moved with sliders

        Pick a part, scale it, turn it about $y$, move it. Left: the mesh and the part's moved
        box; right: the auxiliary spheres that followed. The status line is the cage loss the
        *undeformed* mesh pays against the moved cage.
        """),
        code("""
        panel = gw.cage_panel(editor)
        panel.set(part="neck", scale=1.3, angle=30.0, ty=0.1)
        panel.run()
        panel.snapshot()
        panel
        """),
        md(r"""
        ## 5. The cage loss pulls the mesh

        A few Adam steps on the Jacobians (03) minimizing $L_{cage}$ alone against the moved neck
        cage: the mesh follows it (in the pipeline this is $\lambda_6(t) L_{cage}$, next to SDS).
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        from geostyle_lab.cage import cage_loss
        from geostyle_lab.deform import JacobianField

        field = JacobianField(mesh, dtype=torch.float64)
        opt = torch.optim.Adam(field.parameters(), lr=0.02)
        losses = []
        for _ in range(gw.by_size(30, 200)):
            loss = cage_loss(field.vertices(), editor.vertex_labels, cages)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        print("L_cage:", gw.rounded(losses[0], 3), "->", gw.rounded(losses[-1], 1))
        print("reduced more than 3x:", losses[-1] < losses[0] / 3)
        """),
        code("""
        with torch.no_grad():
            pulled = field.vertices().numpy()
        gw.show_mesh((mesh.vertices, mesh.faces), (pulled, mesh.faces));
        """),
        md("""
        ## 6. In the pipeline

        The coarse stage alternates an Adam step on the cage parameters (SDS on the sphere
        render, $\\lambda_1$, and $L_{sym}$ of the sphere centres, $\\lambda_2$) with the Jacobian step
        including $\\lambda_6(t) L_{cage}$; 06 plots the schedule. Your own labels:
        `--parts labels.npy` (PartField's per-face output) or `--num-parts K`.
        """ + GPU_NOTE),
    ]


@notebook("06_coarse_to_fine")
def nb_06():
    return [
        md(r"""
        # 06 · Coarse to fine: the whole pipeline with sliders

        Each iteration renders 4 random views (elevation U[10°, 30°], azimuth U[0°, 360°)) and
        takes, in the **coarse** stage, an Adam step on the cage parameters and one on the
        Jacobians; in the **fine** stage only the second, without the cage loss (DESIGN.md §7):

        $$L_{aux} = \lambda_1\,\mathrm{SDS}(\text{aux render}) + \lambda_2 L^{aux}_{sym}, \qquad
        L_{tgt} = \lambda_3\,\mathrm{SDS} + \lambda_4 L_{reg} + \lambda_5 L_{sym} + \lambda_6(t)\,L_{cage},$$

        $$\lambda_6(t) = \lambda_6\,(1 - 0.99\,t / N_1)\ \text{for } t < N_1, \text{ then } 0.$$

        The paper: $N_1 = 1800$, $N_2 = 3600$. The official code instead updates the Jacobians
        from the start and runs the cage terms for the first 1000 iterations (`preset("official")`).
        **What is miniature on CPU:** the offline reference prior instead of SDXL (01), 16
        iterations (8 coarse) at 64², 2 views per iteration.
        """),
        md("## 0. Setup"),
        SETUP,
        md("## 1. The stage schedule"),
        code("""
        # NBVAL_CHECK_OUTPUT
        import matplotlib.pyplot as plt

        from geostyle_lab.config import preset

        paper, official = preset("paper"), preset("official")
        for name, c in (("paper", paper), ("official", official)):
            print(f"{name}: cage window [0, {c.cage_end}) of {c.iters}; lambda_6 at 0, N1/2, N1-1:",
                  [gw.rounded(c.cage_weight(t), 4) for t in (0, c.cage_end // 2, c.cage_end - 1)])
        """),
        code("""
        fig, axes = plt.subplots(1, 2, figsize=(11, 2.6))
        gw.plot_schedule(paper, axes[0])
        gw.plot_schedule(official, axes[1])
        fig.tight_layout()
        """),
        md(r"""
        ## 2. The panel

        Six log sliders for $\lambda_1 \ldots \lambda_6$, the number of iterations, toggles for the
        coarse stage and symmetry, a Run button; the image updates every quarter of the run
        (live in JupyterLab) and a tqdm bar shows the progress. Here the cell sets a slider and
        runs it, as the button would.
        """),
        code("""
        setup = gw.demo_setup()
        panel = gw.stylize_panel(setup)
        panel.sliders["lambda_sym"].value = 5.0
        panel
        """),
        code("""
        result = panel.run()
        panel.snapshot()
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        cfg = result.stylizer.cfg
        print("config from the sliders: lambda_sym =", cfg.lambda_sym, " lambda_cage =", cfg.lambda_cage, " iters =", cfg.iters)
        stages = [h["stage"] for h in result.history]
        print("stages:", {s: stages.count(s) for s in ("coarse", "fine")})
        print("lambda_6 used:", [gw.rounded(h["lambda_cage"], 3) for h in result.history[:: max(cfg.iters // 4, 1)]])
        print("cage terms only in the coarse stage:", all(("cage" in h) == (h["stage"] == "coarse") for h in result.history))
        print("inverted faces:", result.metrics["inverted_faces"])
        """),
        md("## 3. Loss curves\n\nThe dashed line is the end of the coarse stage."),
        code("""
        fig = gw.plot_history(result.history, cage_end=cfg.cage_end)
        """),
        md(r"""
        ## 4. Stepping by hand

        `Stylizer.step()` is one iteration; a notebook can stop, inspect and continue.
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        from geostyle_lab.pipeline import Stylizer

        st = Stylizer(setup.cfg, setup.source.mesh, setup.guidance, face_labels=setup.source.face_labels)
        record = st.step()
        print("iteration 0:", record["stage"], "terms:", sorted(k for k in record if k not in ("iteration", "stage", "seconds")))
        print("parameters: Jacobians", tuple(st.field.jacobians.shape), " cage parts", st.cages.num_parts)
        """),
        md("""
        ## 5. Full size

        `GEOSTYLE_NB_SIZE=full` runs the full demo (160 iterations), or, with
        `GEOSTYLE_SDXL_MODEL` (and `GEOSTYLE_LORA`) set, the paper's preset on SDXL. From a shell:

        ```bash
        geostyle stylize --mesh sample:quadruped --lora style_lora/ --model stabilityai/stable-diffusion-xl-base-1.0 \\
            --preset paper --device cuda --out stylized/            # or --preset official
        geostyle stylize --mesh sample:quadruped --style my_style/ --preset demo --out stylized_cpu/   # offline
        ```
        """),
    ]


@notebook("07_ablations")
def nb_07():
    return [
        md(r"""
        # 07 · Ablations: cages, symmetry, and the encoder

        The paper ablates its components; the kit makes each one a switch:

        - **no cage loss** — `cage=False`: no coarse stage ($N_1 = 0$), every iteration is a fine one;
        - **no symmetry** — `symmetry="off"`: $\lambda_2 = \lambda_5 = 0$ in effect;
        - **approximate encoder vs VAE** — `encoder_mode="vae"`: SDXL only (the offline prior works
          in pixel space and has no encoder), so that row is compared on the tiny model (§3).

        Metrics (`geostyle_lab.metrics.evaluate`): silhouette IoU with the style views (higher =
        closer to the style), Chamfer distance to the source (content kept), normal consistency
        (smoothness), mean Jacobian distortion, inverted faces. FID needs Inception weights and
        is not computed offline. **What is miniature on CPU:** the reference prior and 12
        iterations per run — differences between rows are small and not the paper's numbers.
        """),
        md("## 0. Setup"),
        SETUP,
        md("## 1. The runs\n\nSame seed, same views, one switch changed per row."),
        code("""
        short = gw.by_size({"iters": 12, "coarse_iters": 6}, {})  # CI: 12 iterations per run
        setup = gw.demo_setup(gw.notebook_config(**short))
        panel = gw.ablation_panel(setup)  # toggles: which rows to run
        panel
        """),
        code("""
        runs = panel.run()
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        print(gw.ablation_table(runs, sig=2))
        """),
        md("## 2. Side by side"),
        code("""
        faces = setup.source.mesh.faces
        rows = {"source": (setup.source.mesh.vertices, faces)} | {name: (r.vertices, faces) for name, r in runs.items()}
        fig = gw.turntable_figure(rows, references=setup.references, resolution=80)
        """),
        md(r"""
        ## 3. Approximate encoder vs VAE (tiny SDXL)

        The same SDS step on the same render through both encoders. The paper's observation is
        that through the VAE encoder the gradient reaching the mesh is tiny and badly conditioned;
        with random weights the magnitudes mean little, but the two code paths are the ones a GPU
        run compares with `--set encoder_mode=vae`.
        """),
        code("""
        import tempfile

        import torch

        from geostyle_lab.guidance import SDXLGuidance, build_tiny_sdxl, fit_linear_encoder
        from geostyle_lab.guidance.sdxl import load_sdxl_components
        from geostyle_lab.render import Renderer, sample_views

        components = load_sdxl_components(build_tiny_sdxl(tempfile.mkdtemp() + "/tiny_sdxl"))
        mesh = setup.source.mesh
        approx = fit_linear_encoder(mesh, components, n_views=4, resolution=64, generator=torch.Generator().manual_seed(0))
        encoders = {"approx": SDXLGuidance(components, encoder=approx, latent_size=8),
                    "vae": SDXLGuidance(components, encoder="vae", vae_resolution=64)}
        views = sample_views(2, generator=torch.Generator().manual_seed(0))
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        for name, guidance in encoders.items():
            verts = torch.tensor(mesh.vertices, dtype=torch.float32, requires_grad=True)
            render = Renderer(resolution=64)(verts, torch.as_tensor(mesh.faces), views)["rgb"]
            out = guidance(render, views, generator=torch.Generator().manual_seed(0))
            out["sds"].backward()
            print(f"{name}: latents {tuple(out['latents'].shape)}, gradient reaches the mesh: {bool(verts.grad.abs().sum() > 0)}")
        """),
        md("""
        ## 4. Full size on a GPU

        Each ablation is a config switch of `geostyle stylize`:

        ```bash
        M=stabilityai/stable-diffusion-xl-base-1.0
        geostyle stylize --mesh my_mesh.obj --lora style_lora/ --model $M --device cuda --out full/
        geostyle stylize --mesh my_mesh.obj --lora style_lora/ --model $M --device cuda --set coarse_iters=0 --set lambda_cage=0 --out no_cage/
        geostyle stylize --mesh my_mesh.obj --lora style_lora/ --model $M --device cuda --symmetry off --out no_sym/
        geostyle stylize --mesh my_mesh.obj --lora style_lora/ --model $M --device cuda --set encoder_mode=vae --out vae/
        geostyle eval --source my_mesh.obj --result no_cage/stylized.obj --style my_style/
        ```
        """),
    ]


@notebook("08_localized_and_text")
def nb_08():
    return [
        md(r"""
        # 08 · Localized deformation and text conditions

        **Localized deformation** (DESIGN.md §9): the user picks parts, and only the Jacobians of
        their faces receive gradients; the others stay at the identity, whatever their parameter
        holds. In the Poisson solve the picked region deforms and the rest moves rigidly with it
        (up to the blend at the boundary):

        $$J_i = \begin{cases} J_i^{\text{param}} & i \in \text{picked parts} \\ I & \text{otherwise.}\end{cases}$$

        **Text conditions**: the SDS prompt "A TOK style sculpture" can name the object,
        "A TOK style giraffe", to steer SDXL. The offline reference prior has no text input —
        it only knows its images — so on CPU the prompt is carried through the config but does
        not change the result; the tiny SDXL shows that the text reaches the UNet.
        **What is miniature on CPU:** as in 06 (reference prior, 16 iterations at 64²).
        """),
        md("## 0. Setup"),
        SETUP,
        md(r"""
        ## 1. The part picker

        A multi-select of the part names and a text box. Here the neck and head are picked. The
        check below compares the mean relative change of the edges of each part: the picked ones
        deform, the rest moves (nearly) rigidly — the Poisson fit spreads a small residual.
        """),
        code("""
        setup = gw.demo_setup()
        panel = gw.part_picker_panel(setup)
        names = setup.source.part_names
        panel.set(local_parts=(names.index("neck"), names.index("head")), text="giraffe")
        panel
        """),
        code("""
        result = panel.run()
        faces = setup.source.mesh.faces
        fig = gw.turntable_figure({"source": (setup.source.mesh.vertices, faces), "neck + head": (result.vertices, faces)},
                                  resolution=96)
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        cfg = result.stylizer.cfg
        print("local parts:", [names[i] for i in cfg.local_parts])
        change = gw.edge_change_by_part(result, names)
        inside = max(change[names[i]] for i in cfg.local_parts)
        outside = max(v for k, v in change.items() if names.index(k) not in cfg.local_parts)
        print("picked parts change more than 5x the others:", inside > 5 * outside)
        print("prompt:", repr(cfg.full_prompt))
        """),
        md(r"""
        ## 2. The text reaches SDXL

        On the tiny SDXL the prompt embeddings of "A TOK style sculpture" and "A TOK style
        giraffe" differ, so their noise predictions — and SDS gradients — differ.
        """),
        code("""
        import tempfile

        import torch

        from geostyle_lab.guidance import SDXLGuidance, build_tiny_sdxl
        from geostyle_lab.guidance.sdxl import load_sdxl_components

        components = load_sdxl_components(build_tiny_sdxl(tempfile.mkdtemp() + "/tiny_sdxl"))
        """),
        code("""
        # NBVAL_CHECK_OUTPUT
        emb = {}
        for condition in (None, "giraffe"):
            guidance = SDXLGuidance(components, condition=condition, encoder="vae", vae_resolution=64)
            emb[condition or "sculpture"] = guidance.text_embeddings()[0]
        print("embedding shape:", tuple(emb["giraffe"].shape))
        print("prompts give different embeddings:", not torch.allclose(emb["giraffe"], emb["sculpture"]))
        """),
        md("""
        ## 3. Full size on a GPU

        ```bash
        geostyle parts my_mesh.obj --num-parts 6 --out parts.npy      # or PartField's labels
        geostyle stylize --mesh my_mesh.obj --parts parts.npy --local-parts 1,2 --text giraffe \\
            --lora style_lora/ --model stabilityai/stable-diffusion-xl-base-1.0 --device cuda --out local/
        ```
        """),
    ]



# =============================================================================================
# build
# =============================================================================================
def check(name: str, cells: list) -> None:
    """The rules of the module docstring; raises SystemExit naming the notebook and the cell."""
    problems = []
    if not any(c.cell_type == "code" and CHECK in c.source for c in cells):
        problems.append("no checked cell (# NBVAL_CHECK_OUTPUT)")
    for i, c in enumerate(cells):
        n = len(c.source.splitlines())
        if c.cell_type == "code" and n > MAX_CELL_LINES:
            problems.append(f"cell {i}: {n} lines > {MAX_CELL_LINES}")
        if c.cell_type == "code" and CHECK in c.source and re.search(r"tqdm|time\.|progress=True", c.source):
            problems.append(f"cell {i}: checked cell shows progress or timings")
    sections = [m.group(1) for c in cells if c.cell_type == "markdown"
                for m in re.finditer(r"^## (\d+)\.", c.source, flags=re.M)]
    if sections != [str(k) for k in range(len(sections))] or not sections:
        problems.append(f"sections must be numbered ## 0., ## 1., ... in order, got {sections}")
    if not any(c.cell_type == "markdown" and "```" in c.source and "geostyle " in c.source for c in cells):
        problems.append("no Markdown cell with the full-size command (a fenced block with `geostyle ...`)")
    if problems:
        raise SystemExit(f"{name}: " + "; ".join(problems))


def build(name: str) -> nbformat.NotebookNode:
    cells = NOTEBOOKS[name]()
    check(name, cells)
    nb = nbformat.v4.new_notebook(cells=cells)
    nb.metadata["kernelspec"] = KERNEL
    nb.metadata["language_info"] = {"name": "python"}
    return nb


def check_outputs(name: str, nb: nbformat.NotebookNode) -> None:
    """Checked cells must be reproducible: no errors, no stderr (warnings), no addresses, no timings."""
    for i, c in enumerate(nb.cells):
        if c.cell_type != "code":
            continue
        for out in c.get("outputs", []):
            if out.output_type == "error":
                raise SystemExit(f"{name}: cell {i} raised {out.ename}: {out.evalue}")
            if CHECK not in c.source:
                continue
            text = out.get("text", "") + str(out.get("data", {}).get("text/plain", ""))
            if out.get("name") == "stderr":
                raise SystemExit(f"{name}: checked cell {i} writes to stderr: {text[:200]!r}")
            if re.search(r"0x[0-9a-f]{6,}|\d+(\.\d+)? ?s\b|it/s", text):
                raise SystemExit(f"{name}: checked cell {i} prints an address or a timing: {text[:200]!r}")


def execute(nb: nbformat.NotebookNode, timeout: int) -> None:
    from nbclient import NotebookClient

    os.environ["GEOSTYLE_NB_SIZE"] = "ci"  # the stored outputs are the CI-size ones nbval compares
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3", record_timing=False,
                            store_widget_state=False, resources={"metadata": {"path": str(NOTEBOOK_DIR)}})
    client.execute()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("only", nargs="*", help="build only the notebooks whose names start with these")
    parser.add_argument("--no-execute", action="store_true", help="write the notebooks without outputs")
    parser.add_argument("--timeout", type=int, default=600, help="seconds per cell (default 600)")
    parser.add_argument("--list", action="store_true", help="list the notebooks and exit")
    args = parser.parse_args(argv)
    names = sorted(n for n in NOTEBOOKS if not args.only or any(n.startswith(p) for p in args.only))
    if not names:
        parser.error(f"no notebook matches {args.only}; known: {', '.join(NOTEBOOKS)}")
    if args.list:
        for n in names:
            cells = NOTEBOOKS[n]()
            checked = sum(CHECK in c.source for c in cells)
            print(f"{n}: {len(cells)} cells, {checked} checked")
        return 0
    NOTEBOOK_DIR.mkdir(exist_ok=True)
    for n in names:
        nb = build(n)
        t0 = time.perf_counter()
        if not args.no_execute:
            execute(nb, args.timeout)
            check_outputs(n, nb)
        path = NOTEBOOK_DIR / f"{n}.ipynb"
        nbformat.write(nb, path)
        print(f"{path.relative_to(ROOT)}: {time.perf_counter() - t0:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

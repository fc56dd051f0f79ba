"""The pipeline in a notebook: configs by size, the demo setup, runs with progress and previews,
ablations (notebooks 00, 06, 07; the part picker of 08 is :mod:`geostyle_lab.widgets.localized`)."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from geostyle_lab.config import cpu_config, preset
from geostyle_lab.geometry.samples import load_sample
from geostyle_lab.guidance.build import build_guidance, guidance_inputs
from geostyle_lab.guidance.references_io import load_references, render_references
from geostyle_lab.method.objective import TERM_NAMES, TERMS
from geostyle_lab.metrics import chamfer_to_target, inverted_faces
from geostyle_lab.run import stylize as driver
from geostyle_lab.widgets.cages import box_lines
from geostyle_lab.widgets.figures import _in_ipython, _numpy, import_ipython, metrics_table
from geostyle_lab.widgets.panels import Panel, Progress, slider, toggle
from geostyle_lab.widgets.size import notebook_size
from geostyle_lab.widgets.views import MeshItem, show_mesh

LAMBDAS = {t.weight: (t.label, *t.span) for t in TERMS}
"""The loss weights of :data:`geostyle_lab.method.objective.TERMS` (docs/method.md §8): config
field -> (label, slider min, slider max); a weight whose span starts at 0 gets a linear slider."""


CPU_ITERS = {"iters": 200, "coarse_iters": 150}
"""The default notebook size (``cpu``): the ``cpu`` preset cut from 900 iterations to 200 (150
coarse), about a minute on one core for the 9,892-face table (the coarse stage does most of the
shape change in the ``cpu`` preset; BENCHMARKS.md, Demo)."""

CI_OVERRIDES = {
    "iters": 16,
    "coarse_iters": 8,
    "views_per_iter": 2,
    "resolution": 64,
    "reference_resolution": 32,
    "aux_samples": 48,
    "turntable_frames": 4,
}
"""The CI miniature: a few seconds per run, enough to exercise the stages, not to see a result."""


def notebook_config(size: str | None = None, **overrides):
    """The stylization config of the notebooks, by size (:func:`~geostyle_lab.widgets.notebook_size`).

    - ``cpu`` (default): :func:`geostyle_lab.config.cpu_config` cut to :data:`CPU_ITERS` — the real
      method with the offline reference prior, about a minute on a 2-core CPU;
    - ``ci``: the same preset cut to :data:`CI_OVERRIDES` (16 iterations at 64²), what CI runs;
    - ``full``: the paper's preset with SDXL when ``GEOSTYLE_SDXL_MODEL`` names a model (and
      ``GEOSTYLE_LORA`` a style LoRA; CUDA when available); else the whole ``cpu`` preset (900
      iterations, as ``geostyle demo``).
    """

    size = notebook_size() if size is None else size
    if size == "ci":
        cfg = cpu_config().override(CI_OVERRIDES)
    elif size == "cpu":
        cfg = cpu_config().override(CPU_ITERS)
    elif os.environ.get("GEOSTYLE_SDXL_MODEL"):
        cfg = preset("paper").override(
            {
                "guidance": "sdxl",
                "model": os.environ["GEOSTYLE_SDXL_MODEL"],
                "lora": os.environ.get("GEOSTYLE_LORA"),
                "device": "cuda" if torch.cuda.is_available() else "cpu",
            }
        )
    else:
        cfg = cpu_config()
    return cfg.override(overrides) if overrides else cfg


@dataclass
class DemoSetup:
    """What the pipeline notebooks share: source and style samples, references, config, guidance."""

    source: Any
    style: Any
    references: Any
    cfg: Any
    guidance: Any

    def with_config(self, cfg) -> DemoSetup:
        """The same setup with another config. The guidance is kept when every field it is built
        from (:func:`geostyle_lab.guidance.build.guidance_inputs`: the guidance section, the seed,
        background, frame and device) agrees, else rebuilt; a new ``style`` folder also reloads the
        references."""

        if guidance_inputs(cfg) == guidance_inputs(self.cfg):
            return DemoSetup(self.source, self.style, self.references, cfg, self.guidance)
        references = self.references
        if cfg.guidance.style != self.cfg.guidance.style and cfg.guidance.style:
            references = load_references(cfg.guidance.style)
        guidance = build_guidance(**guidance_inputs(cfg), mesh=self.source.mesh, references=references)
        return DemoSetup(self.source, self.style, references, cfg, guidance)


def demo_setup(
    cfg=None,
    *,
    source: str = "table",
    style: str = "table_tall",
    ref_views: int | None = None,
    ref_resolution: int = 128,
) -> DemoSetup:
    """The offline demo (as ``geostyle demo``): ``source`` stylized toward references rendered
    from the ``style`` sample, with the config's camera distance and field of view.

    The references carry their views, so the reference prior is view-conditioned
    (docs/method.md §11). ``ref_views`` default: 8 (as ``geostyle demo``). The style sample is
    also the known target of :func:`target_measures` (its mesh has faces of its own).
    """

    cfg = notebook_config() if cfg is None else cfg
    src, sty = load_sample(source), load_sample(style)
    refs = render_references(
        sty.mesh, n_views=ref_views or 8, resolution=ref_resolution,
        distance=float(cfg.render.distance), fov=float(cfg.render.fov),
    )
    guidance = build_guidance(**guidance_inputs(cfg), mesh=src.mesh, references=refs)
    return DemoSetup(src, sty, refs, cfg, guidance)


def target_measures(setup: DemoSetup, result: RunOutput) -> dict[str, float]:
    """How close a run's result came to the known target (the style sample's mesh).

    ``chamfer_source`` / ``chamfer_result``: Chamfer distance to the target of the source and of
    the result (:func:`geostyle_lab.metrics.chamfer_to_target`, in units of the bounding-box
    diagonal); ``chamfer_ratio``: their ratio (0 = the target reached, 1 = no closer than the
    source); ``iou_source`` / ``iou_result``: silhouette IoU with the references and
    ``inverted_faces`` (faces turned inside out), from the run's own metrics.
    """
    faces = np.asarray(setup.source.mesh.faces)
    src = np.asarray(setup.source.mesh.vertices, dtype=np.float64)
    res = np.asarray(result.vertices, dtype=np.float64)
    tgt_v, tgt_f = np.asarray(setup.style.mesh.vertices), np.asarray(setup.style.mesh.faces)
    m = result.metrics
    out = {
        "chamfer_source": chamfer_to_target(src, faces, tgt_v, tgt_f),
        "chamfer_result": chamfer_to_target(res, faces, tgt_v, tgt_f),
        "iou_source": float(m.get("silhouette_iou_source", float("nan"))),
        "iou_result": float(m.get("silhouette_iou_result", float("nan"))),
        "inverted_faces": int(m.get("inverted_faces", inverted_faces(src, res, faces))),
    }
    out["chamfer_ratio"] = out["chamfer_result"] / max(out["chamfer_source"], 1e-12)
    return out


@dataclass
class RunOutput:
    """A finished (or stopped) run: the stylizer, its history, final vertices (normalized) and metrics."""

    stylizer: Any
    history: list[dict]
    vertices: np.ndarray
    metrics: dict

    @property
    def faces(self) -> np.ndarray:
        return np.asarray(self.stylizer.mesh.faces)

    def final(self, keys: Sequence[str] = TERM_NAMES, last: int = 4) -> dict[str, float]:
        """The mean of each loss term over the last ``last`` iterations where it was computed."""
        out = {}
        for k in keys:
            vals = [h[k] for h in self.history if k in h][-last:]
            if vals:
                out[k] = float(np.mean(vals))
        return out


def run_stylizer(
    setup: DemoSetup,
    *,
    progress: bool | Progress = True,
    preview: Callable[[Any], None] | None = None,
    preview_every: int = 0,
    metrics: bool = True,
) -> RunOutput:
    """Run ``setup.cfg`` through the pipeline's own loop (:func:`geostyle_lab.run.stylize.stylize`,
    no output folder) with a progress bar; its callback drives the bar and the previews.

    Every random draw is seeded by ``setup.cfg.run.seed``, as in ``geostyle stylize`` (torch's global
    generator is left alone), and the kit's warnings (e.g. a skipped non-finite step) are shown.
    ``progress``: ``True`` displays a new :class:`Progress` bar in the cell's output (in IPython;
    a tqdm bar on stderr elsewhere), a :class:`Progress` reports to that bar (a panel's: a
    full bar is restarted, a partly filled one continues, so that several runs share one bar),
    ``False`` none. ``preview(stylizer)`` is called every ``preview_every`` iterations (live
    pictures in a panel). ``metrics``: keep the run's metrics (``False``: an empty dict).
    """

    iters = setup.cfg.schedule.iters
    bar: Any = None
    if isinstance(progress, Progress):
        bar = progress
        if bar.value == 0 or bar.value >= bar.total:
            bar.begin(iters)
    elif progress and _in_ipython():
        bar = Progress("stylize").begin(iters)
        import_ipython().display.display(bar)
    elif progress:
        bar = _TqdmProgress(tqdm(total=iters, desc="stylize", unit="it"))

    stylizers: list = []

    def on_step(st, record: dict) -> None:
        if not stylizers:
            stylizers.append(st)
        if bar is not None:
            bar.advance(f"{record['stage']} stage")
        if preview is not None and preview_every and st.iteration % preview_every == 0:
            preview(st)

    result = driver.stylize(
        setup.cfg,
        setup.source.mesh,
        guidance=setup.guidance,
        references=setup.references,
        face_labels=setup.source.face_labels,
        callbacks=[on_step],
        progress=False,
    )
    st = stylizers[0]
    if bar is not None and bar.value >= bar.total:
        bar.finish(f"{st.iteration} iterations")
    with torch.no_grad():
        verts = st.vertices().double().cpu().numpy()
    return RunOutput(st, result.history, verts, result.metrics if metrics else {})


class _TqdmProgress:
    """The :class:`Progress` interface on a tqdm bar (runs outside IPython)."""

    def __init__(self, bar):
        self._bar = bar

    @property
    def value(self) -> int:
        return int(self._bar.n)

    @property
    def total(self) -> int:
        return int(self._bar.total)

    def advance(self, text: str = "") -> None:
        self._bar.set_postfix_str(text, refresh=False)
        self._bar.update(1)

    def finish(self, text: str = "") -> None:
        self._bar.close()


def config_from_values(base, values: Mapping[str, Any]):
    """A config from panel values: λ sliders, ``iters``, toggles ``cage`` / ``symmetry``, ``encoder``,
    ``local_parts``, ``text``.

    ``cage=False`` removes the coarse stage (no cage loss, no auxiliary steps): every iteration is
    a fine one. ``symmetry=False`` sets ``symmetry="off"``. A new ``iters`` keeps the coarse /
    cage fractions of ``base``.
    """
    changes: dict[str, Any] = {k: float(values[k]) for k in LAMBDAS if k in values}
    if "iters" in values:
        iters = int(values["iters"])
        changes["iters"] = iters
        changes["coarse_iters"] = round(base.schedule.coarse_iters * iters / base.schedule.iters)
        changes["cage_iters"] = round(base.schedule.cage_iters * iters / base.schedule.iters)
    if "cage" in values and not values["cage"]:
        changes.update(coarse_iters=0, cage_iters=0, lambda_cage=0.0)
    if "symmetry" in values:
        changes["symmetry"] = base.symmetry.mode if values["symmetry"] else "off"
    if "encoder" in values:
        changes["encoder_mode"] = values["encoder"]
    if "local_parts" in values:
        parts = [int(p) for p in values["local_parts"]]
        changes["local_parts"] = parts or None
    if "text" in values:
        changes["text_condition"] = str(values["text"]).strip() or None
    return base.override(changes, source="panel")


def cage_picture(stylizer, vertices=None, *, window_size=(330, 280), title: str = "result") -> np.ndarray:
    """Two views ``(H, W, 3)`` uint8: the source with its part cages as fitted (left) and the mesh
    now (``vertices``, default the stylizer's current ones) inside the cages as the coarse stage
    moved them (right; without a coarse stage they never move). Both in the run's normalized frame."""
    st = stylizer
    faces = np.asarray(st.mesh.faces)
    labels = np.asarray(st.face_labels)
    with torch.no_grad():
        now = st.vertices() if vertices is None else vertices
        fitted, moved = st.cages.boxes, st.cages.transformed_boxes()
    n = int(st.cages.num_parts)
    src = st.source_vertices.detach().cpu().numpy()
    source = MeshItem(src, faces, scalars=labels, title="source + cages",
                      lines=[(*box_lines(fitted[i]), "black") for i in range(n)])
    result = MeshItem(_numpy(now, np.float64), faces, scalars=labels, title=title,
                      lines=[(*box_lines(moved[i]), "black") for i in range(n)])
    return show_mesh(source, result, window_size=window_size, display=False)


def stylize_panel(
    setup: DemoSetup, *, preview_every: int | None = None, window_size=(330, 280)
) -> Panel:
    """Sliders for the loss weights (λ1…λ6, λ_attach) and the iterations, cage / symmetry toggles,
    Run: the whole pipeline.

    Each run builds a fresh :class:`~geostyle_lab.run.stylizer.Stylizer` from
    :func:`config_from_values`; the picture (:func:`cage_picture`: the source in its fitted
    cages, the mesh in the cages as moved) updates every ``preview_every`` iterations (default:
    a quarter of the run) and at the end; the status line gives the Chamfer distance to the
    known target (:func:`target_measures`) and the silhouette IoU.
    """
    cfg = setup.cfg
    sliders = {
        k: slider(cfg.get(k), lo, hi, log=lo > 0, description=label)
        for k, (label, lo, hi) in LAMBDAS.items()
    }
    iters = cfg.schedule.iters
    sliders["iters"] = slider(iters, 1, max(4 * iters, 8), integer=True, description="iterations N2")
    toggles = {
        "cage": toggle(True, "coarse stage (cages)"),
        "symmetry": toggle(cfg.symmetry.mode != "off", "symmetry"),
    }
    panel: Panel

    def picture(st, vertices=None) -> np.ndarray:
        coarse = st.cfg.schedule.cage_end > 0
        title = f"{'with' if coarse else 'without'} coarse stage, it. {st.iteration}"
        return cage_picture(st, vertices, window_size=window_size, title=title)

    def action(values):
        run_setup = setup.with_config(config_from_values(cfg, values))
        every = preview_every if preview_every is not None else max(run_setup.cfg.schedule.iters // 4, 1)
        return run_stylizer(
            run_setup,
            progress=panel.progress,
            preview=lambda st: panel.set_picture(picture(st)),
            preview_every=every,
        )

    def show(result: RunOutput) -> str:
        m = target_measures(setup, result)
        coarse = result.stylizer.cfg.schedule.cage_end
        return (
            f"{len(result.history)} iterations ({coarse} coarse); Chamfer to the target "
            f"{m['chamfer_source']:.3f} -> {m['chamfer_result']:.3f} (ratio {m['chamfer_ratio']:.2f}); "
            f"silhouette IoU {m['iou_source']:.3f} -> {m['iou_result']:.3f}; "
            f"inverted faces {m['inverted_faces']}"
        )

    panel = Panel(
        "GeoStyle coarse-to-fine",
        action,
        sliders=sliders,
        toggles=toggles,
        show=show,
        picture=lambda r: picture(r.stylizer, r.vertices),
    )
    return panel


ABLATIONS = {
    "full method": {},
    "no cage loss": {"cage": False},
    "no symmetry": {"symmetry": False},
}
"""The ablations of 07_ablations: name -> panel values changed from the full method."""

ABLATION_KEYS = (
    "silhouette_iou_result",
    "chamfer_to_source",
    "normal_consistency_result",
    "jacobian_distortion_mean",
    "inverted_faces",
)


ABLATION_LABELS = {
    "silhouette_iou_result": "IoU(style)↑",
    "chamfer_to_source": "Chamfer(src)",
    "normal_consistency_result": "normals↑",
    "jacobian_distortion_mean": "distortion↓",
    "inverted_faces": "inverted↓",
}
"""Short column names of :func:`ablation_table` (the table fits a narrow notebook column)."""


def run_ablations(
    setup: DemoSetup, variants: Mapping[str, Mapping] | None = None, *, progress: bool | Progress = True
) -> dict[str, RunOutput]:
    """One run per variant (``name -> values`` for :func:`config_from_values`), same seed and views.

    One progress bar covers all runs (``progress``: as :func:`run_stylizer`).
    """
    variants = ABLATIONS if variants is None else variants
    configs = {name: config_from_values(setup.cfg, values) for name, values in variants.items()}
    total = sum(cfg.schedule.iters for cfg in configs.values())
    bar: Any = progress
    if progress is True and _in_ipython():
        bar = Progress("ablations")
        import_ipython().display.display(bar)
    if isinstance(bar, Progress):
        bar.begin(total)
    out = {}
    for name, cfg in configs.items():
        if isinstance(bar, Progress):
            bar.label.value = f"{bar.value} / {bar.total} · {name}"
        out[name] = run_stylizer(setup.with_config(cfg), progress=bar)
    return out


def ablation_table(runs: Mapping[str, RunOutput], keys: Sequence[str] = ABLATION_KEYS, sig: int = 3) -> str:
    """:func:`metrics_table` of the runs' metrics, with the short column names of ``ABLATION_LABELS``."""
    return metrics_table({name: r.metrics for name, r in runs.items()}, keys, sig, labels=ABLATION_LABELS)


def ablation_panel(setup: DemoSetup, variants: Mapping[str, Mapping] | None = None) -> Panel:
    """One toggle per ablation; Run runs the checked ones and shows the metrics table."""
    variants = dict(ABLATIONS if variants is None else variants)
    toggles = {name: toggle(True, name) for name in variants}

    def action(values):
        chosen = {name: variants[name] for name in variants if values[name]}
        return run_ablations(setup, chosen, progress=panel.progress)

    panel = Panel("Ablations", action, toggles=toggles, show=ablation_table)
    return panel

"""The benchmark pairs in a notebook: GeoStyle and the baselines on one pair, the benchmark's stored
results beside a live run of a chosen method (notebooks/07_ablations.ipynb, §5), and a pair that
needs a bend with its affine ceiling (§4).

``benchmarks/bench_comparison.py`` writes ``benchmarks/results/comparison_{pair}.json`` (every
run) and ``comparison_gallery_{pair}.png`` (source, each method's first seed, target: one tile of
three views each). A live run is the benchmark's own: :func:`geostyle_lab.quality.run_pair` with
the method's config (:func:`geostyle_lab.baselines.method_config`) on the notebook's size.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from geostyle_lab.baselines import METHODS, method_config
from geostyle_lab.geometry.mesh import Mesh, normalize
from geostyle_lab.geometry.samples import Sample
from geostyle_lab.guidance.build import build_guidance, guidance_inputs
from geostyle_lab.guidance.references_io import render_references
from geostyle_lab.quality import Pair, affine_ceiling, affine_fit, bend, load_pair, measure, run_pair
from geostyle_lab.viz import turntable_images
from geostyle_lab.widgets.gallery import RESULTS_DIR
from geostyle_lab.widgets.panels import Panel, import_ipywidgets
from geostyle_lab.widgets.stylize import DemoSetup, RunOutput, notebook_config
from geostyle_lab.widgets.views import MeshItem

TILE_VIEWS = 3
"""Views per gallery tile (the benchmark's: the first three of an 8-frame turntable)."""

TILE_RESOLUTION = 96
"""Pixels of one view of a gallery tile (the benchmark's)."""


def stored_comparison(pair: str, *, folder: Path | None = None) -> list[dict] | None:
    """The runs of ``comparison_{pair}.json`` (dicts: ``method``, ``seed``, ``chamfer_ratio``,
    ``inverted_faces``, ``roughness_ratio``, ``seconds``, ...); None when the file is not there."""
    path = (folder or RESULTS_DIR) / f"comparison_{pair}.json"
    if not path.is_file():
        return None
    return [r for r in json.loads(path.read_text())["runs"] if r["pair"] == pair]


def comparison_tiles(pair: str, *, folder: Path | None = None) -> dict[str, np.ndarray] | None:
    """The tiles of ``comparison_gallery_{pair}.png`` by name: ``source``, each stored method (its
    first seed), ``target``; each ``(H, W, 3)`` uint8. None when the gallery or its JSON is missing."""
    folder = folder or RESULTS_DIR
    runs = stored_comparison(pair, folder=folder)
    path = folder / f"comparison_gallery_{pair}.png"
    if runs is None or not path.is_file():
        return None
    image = np.asarray(Image.open(path).convert("RGB"))
    names = ["source", *dict.fromkeys(r["method"] for r in runs), "target"]
    width = image.shape[1] // len(names)
    return {name: image[:, k * width:(k + 1) * width] for k, name in enumerate(names)}


def comparison_strip(pair: str, per_row: int = 4, *, folder: Path | None = None) -> np.ndarray | None:
    """The tiles of :func:`comparison_tiles` in rows of ``per_row`` (the last padded white),
    ``(H, W, 3)`` uint8; None when the gallery is not there."""
    tiles = comparison_tiles(pair, folder=folder)
    if tiles is None:
        return None
    items = list(tiles.values())
    items += [np.full_like(items[0], 255)] * (-len(items) % per_row)
    rows = [np.concatenate(items[k:k + per_row], axis=1) for k in range(0, len(items), per_row)]
    return np.concatenate(rows, axis=0)


def result_tile(vertices, faces, text: str = "") -> np.ndarray:
    """A tile as the benchmark's gallery draws one: three turntable views, ``text`` in red."""
    views = turntable_images(vertices, faces, frames=8, resolution=TILE_RESOLUTION)[:TILE_VIEWS]
    return label_image(np.concatenate(list(views), axis=1), text)


def label_image(image: np.ndarray, text: str) -> np.ndarray:
    """``image`` ``(H, W, 3)`` uint8 with ``text`` (lines split at ``\\n``) written at its top left (red)."""
    im = Image.fromarray(np.ascontiguousarray(image))
    ImageDraw.Draw(im).text((4, 2), text, fill=(200, 30, 30))
    return np.asarray(im)


def method_run(pair: str, method: str, cfg=None, *, progress=None) -> tuple[np.ndarray, dict]:
    """Method ``method`` (:data:`geostyle_lab.baselines.METHODS`) on the benchmark pair ``pair``,
    as ``bench_comparison.py`` runs it, on ``cfg`` (default: the notebook config); returns the
    result vertices and the measures of :func:`geostyle_lab.quality.run_pair`. ``progress``: a
    :class:`~geostyle_lab.widgets.Progress` advanced once per iteration."""
    run_cfg = method_config(method, notebook_config() if cfg is None else cfg)
    if progress is not None:
        progress.begin(run_cfg.schedule.iters)

    def step(st) -> None:
        if progress is not None:
            progress.advance(f"{method}, {st.stage} stage")

    verts, measures = run_pair(pair, run_cfg, callback=step)
    if progress is not None:
        progress.finish(f"{method}: {run_cfg.schedule.iters} iterations")
    return verts, measures


def comparison_picture(
    pair: str, method: str, vertices, measures: dict, *, folder: Path | None = None
) -> np.ndarray:
    """Two rows ``(H, W, 3)`` uint8: the stored gallery's source, ``method`` and target tiles
    (a blank tile where the benchmark stored no result of ``method``); below, the live result
    (its Chamfer ratio to the target and inverted faces)."""
    tiles = comparison_tiles(pair, folder=folder) or {}
    p = load_pair(pair)
    source, target = tiles.get("source"), tiles.get("target")
    if source is None:
        source = result_tile(p.source.vertices, p.source.faces, f"{pair}: source")
    if target is None:
        target = result_tile(p.target.vertices, p.target.faces, "target")
    stored = tiles.get(method)
    if stored is None:
        stored = label_image(np.full_like(source, 255), f"{method}: no stored result")
    live = result_tile(
        vertices, p.source.faces,
        f"live {method} x{measures['chamfer_ratio']:.2f} inv {measures['inverted_faces']}",
    )
    top = np.concatenate([source, stored, target], axis=1)
    note = label_image(np.full_like(source, 255), "above: stored (benchmark)\nbelow: live (notebook)")
    bottom = np.concatenate([note, live, np.full_like(source, 255)], axis=1)
    return np.concatenate([top, bottom], axis=0)


def comparison_panel(pair: str = "tube_longer", cfg=None, *, folder: Path | None = None) -> Panel:
    """A method dropdown (GeoStyle and the baselines) and Run: the benchmark's stored result of the
    chosen method on ``pair`` beside a live run of it at the notebook size
    (:func:`comparison_picture`); the status gives both Chamfer ratios to the target."""
    w = import_ipywidgets()
    cfg = notebook_config() if cfg is None else cfg
    stored = {r["method"]: r for r in stored_comparison(pair, folder=folder) or [] if r["seed"] == 0}
    controls = {"method": w.Dropdown(options=list(METHODS), value="geostyle", description="method")}
    panel: Panel

    def action(values):
        verts, measures = method_run(pair, values["method"], cfg, progress=panel.progress)
        return {"method": values["method"], "vertices": verts, "measures": measures}

    def show(result) -> str:
        m, method = result["measures"], result["method"]
        kept = stored.get(method)
        was = (f"stored run (the benchmark's cpu preset): x{kept['chamfer_ratio']:.2f}, "
               f"inverted {kept['inverted_faces']}" if kept else "no stored run")
        return (f"{method} on {pair}: live run ({cfg.schedule.iters} iterations) Chamfer ratio to the "
                f"target x{m['chamfer_ratio']:.2f}, inverted faces {m['inverted_faces']}; {was}")

    def picture(result) -> np.ndarray:
        method, verts = result["method"], result["vertices"]
        return comparison_picture(pair, method, verts, result["measures"], folder=folder)

    panel = Panel("GeoStyle and the baselines", action, controls=controls, show=show, picture=picture)
    return panel


# --- a pair that needs a bend --------------------------------------------------------------------


def bent_pair(source: str = "tube_longer", amount: float = 0.5) -> Pair:
    """The source of benchmark pair ``source`` and, as its known target, the same mesh bent
    sideways by :func:`geostyle_lab.quality.bend` (``v_x += amount · u²``, ``u`` from bottom to
    top: the cactus's bend), normalized. No affine map makes it; see :func:`bend_measures`."""
    base = load_pair(source)
    src = base.source
    target, _ = normalize(bend(np.asarray(src.vertices), along=1, toward=0, amount=amount))
    return Pair(f"{source}_bent", src, base.face_labels, Mesh(vertices=target, faces=src.faces.copy()),
                f"the source of {source} bent sideways, parabolic ({amount}; non-affine)")


def pair_setup(pair: Pair, cfg=None, *, ref_views: int = 8) -> DemoSetup:
    """A :class:`~geostyle_lab.widgets.DemoSetup` for ``pair``: references rendered from its
    target with the config's camera, the guidance built on them (``cfg`` default: the notebook
    config). The pair's part labels become the source's (one part when it has none)."""
    cfg = notebook_config() if cfg is None else cfg
    faces = np.asarray(pair.source.faces)
    labels = np.zeros(len(faces), np.int64) if pair.face_labels is None else np.asarray(pair.face_labels)
    names = [f"part {k}" for k in range(int(labels.max()) + 1)]
    source = Sample(pair.name, pair.source, labels, names, [])
    style = Sample(f"{pair.name} target", pair.target, labels, names, [])
    refs = render_references(pair.target, n_views=ref_views, resolution=128,
                             distance=float(cfg.render.distance), fov=float(cfg.render.fov))
    guidance = build_guidance(**guidance_inputs(cfg), mesh=pair.source, references=refs)
    return DemoSetup(source, style, refs, cfg, guidance)


def bend_measures(pair: Pair, result: RunOutput) -> dict[str, float]:
    """The benchmark's measures of a run on ``pair`` (:func:`geostyle_lab.quality.measure`) and
    its affine ceiling over the run's parts (:func:`geostyle_lab.quality.affine_ceiling`): where
    ``chamfer_ratio < affine_ratio`` the result is closer to the target than any per-part affine
    map, i.e. than cages alone can get."""
    labels = np.asarray(result.stylizer.face_labels)
    return {**measure(pair, result.vertices), **affine_ceiling(pair, labels)}


def bend_items(pair: Pair, result: RunOutput) -> list[MeshItem]:
    """The 3D-view items of 07 §4: source, the affine ceiling (:func:`geostyle_lab.quality.
    affine_fit`), the result and the target, each titled with its Chamfer ratio to the target."""
    m = bend_measures(pair, result)
    faces = np.asarray(pair.source.faces)
    ceiling = affine_fit(pair, np.asarray(result.stylizer.face_labels))
    return [
        MeshItem(pair.source.vertices, faces, title="source x1.00"),
        MeshItem(ceiling, faces, title=f"affine ceiling x{m['affine_ratio']:.2f}", color="lightsteelblue"),
        MeshItem(result.vertices, faces, title=f"GeoStyle x{m['chamfer_ratio']:.2f}", color="wheat"),
        MeshItem(pair.target.vertices, faces, title="target"),
    ]

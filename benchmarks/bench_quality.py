"""Quality benchmark: stylization of pairs with a known target, over seeds, presets and ablations.

    .venv/bin/python benchmarks/bench_quality.py                      # every pair, 5 seeds, cpu preset
    .venv/bin/python benchmarks/bench_quality.py --rows cpu,oracle,no_cages,no_symmetry --seeds 0,1
    .venv/bin/python benchmarks/bench_quality.py --pairs legs_longer --seeds 0 --threads 1,2
    .venv/bin/python benchmarks/fetch_meshes.py && \
        .venv/bin/python benchmarks/bench_quality.py --pairs real --out ...  # meshes the kit did not make

Each pair (geostyle_lab/quality.py) is a source and a target whose shape is known (``samples``:
the kit's own procedural meshes with part labels; ``real``: public meshes from Debian packages,
no part labels, targets made by known maps, with the *affine ceiling*, the best affine map per
part, as what cages alone could reach); the
references are the target rendered from 8 turntable views (with their views, as
``geostyle references`` writes them). A *row* is a way of running: ``cpu`` (the cpu preset with
the offline reference prior), ``oracle`` (the same preset with the oracle guidance: the L2 to
the target rendered from the very cameras of each step, the ceiling), and the ablations
``no_cages`` (Jacobians only), ``no_symmetry``, ``paper_cage`` (the paper's sphere render and
trilinear cage loss inside the cpu preset), ``paper_steps`` (Adam, no smoothing, no blur), the
baseline ``offsets`` (per-vertex offsets with a Laplacian penalty instead of Jacobians), and the
kit's own departures switched off one at a time: ``frame_detached`` (re-framing factors
detached), ``full_t`` (the paper's noise range 0.02-0.98), ``no_symmetry_check`` (the source's
planes kept whatever the references show), ``no_spike_clip`` (gradient spikes not clipped:
plain Adam steps), ``hard_frame`` (the re-framing's gradient through the hard bounding box, one
extreme vertex per side), ``unit_normals`` (unit shading normals, not floored in length: the
preset before 2026-12-19). Per run: Chamfer result->target and source->target
(both normalized: bbox centre, unit diagonal), silhouette IoU to the references, inverted
faces, roughness relative to the target's, time.

Writes benchmarks/results/quality.json (every run) and benchmarks/results/quality_gallery.png
(per pair: source, the result of each seed, the affine ceiling where the target corresponds
vertex for vertex, target; one block per row), and prints a table.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch

from geostyle_lab.config import preset
from geostyle_lab.quality import REAL_PAIRS, CoarseTrace, affine_fit, list_pairs, load_pair, run_pair

RESULTS = Path(__file__).resolve().parent / "results"

#: row name -> (guidance kind, overrides of the cpu preset)
ROWS = {
    "cpu": ("reference", {}),
    "oracle": ("oracle", {}),
    "no_cages": ("reference", {"coarse_iters": 0}),
    "no_symmetry": ("reference", {"symmetry": "off"}),
    "paper_cage": ("reference", {"aux_render": "spheres", "cage_loss_kind": "trilinear",
                                 "lambda_cage": 100.0}),
    "paper_steps": ("reference", {"optimizer": "adam", "jacobian_smoothing": 0.0, "sds_blur": [0.0, 0.0]}),
    "offsets": ("reference", {"deformer": "offsets", "lambda_reg": 1.0}),
    "frame_detached": ("reference", {"frame_gradient": False}),
    "full_t": ("reference", {"t_min": 0.02, "t_max": 0.98}),
    "no_symmetry_check": ("reference", {"symmetry_reference_iou": None}),
    "no_spike_clip": ("reference", {"spike_clip": 0.0}),
    "hard_frame": ("reference", {"frame_softness": 0.0}),
    "unit_normals": ("reference", {"normal_floor": 0.0}),
}


def _images(vertices, faces, resolution=112):
    """Front, 45-degree and side views side by side (a side view shows what a front view hides:
    a body stretched front to back, legs splayed backwards)."""
    from geostyle_lab.viz import turntable_images

    views = turntable_images(vertices, faces, frames=8, resolution=resolution)[:3]
    return np.concatenate(list(views), axis=1)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    ImageDraw.Draw(im).text((4, 2), text, fill=(200, 30, 30))
    return np.asarray(im)


def affine_tile(name: str, face_labels: np.ndarray, ratio: float | None) -> np.ndarray | None:
    """The gallery tile of the pair's affine ceiling (:func:`geostyle_lab.quality.affine_fit` over
    the run's parts, labelled with its Chamfer ratio), or None when the target does not correspond
    to the source vertex for vertex (no ceiling is defined then)."""
    pair = load_pair(name)
    verts = affine_fit(pair, face_labels)
    if verts is None:
        return None
    return _label(_images(verts, pair.source.faces), f"affine ceiling x{ratio:.2f}")


class KeepLabels:
    """A ``Stylizer`` callback that keeps the run's face labels (its parts) from its first step."""

    def __init__(self, then=None) -> None:
        self.labels: np.ndarray | None = None
        self.then = then

    def __call__(self, st) -> None:
        if self.labels is None:
            self.labels = np.asarray(st.face_labels).copy()
        if self.then is not None:
            self.then(st)


def gallery(blocks: list[tuple[str, list[np.ndarray]]], path: Path) -> Path:
    """Rows of labelled tiles: one row per (row, pair), tiles source / seeds... / [affine] / target."""
    from PIL import Image

    width = max(sum(t.shape[1] for t in tiles) for _, tiles in blocks)
    rows = []
    for _title, tiles in blocks:
        row = np.concatenate(tiles, axis=1)
        if row.shape[1] < width:
            row = np.concatenate([row, np.full((row.shape[0], width - row.shape[1], 3), 255, np.uint8)], 1)
        rows.append(row)
    Image.fromarray(np.concatenate(rows, axis=0)).save(path)
    return path


def meets_bar(pair: str, rs: list[dict]) -> bool:
    """The bar of a pair's runs: the bundled pairs, Chamfer ratio max <= 0.6 and median <= 0.4; the
    real ones, max <= 0.5 and median <= 0.35, and on the non-affine pairs at most 0.75x the
    Chamfer distance of the affine ceiling; always 0 inverted faces, roughness <= 1.15x the
    target's, finite vertices, faces identical."""
    ratios = [r["chamfer_ratio"] for r in rs]
    common = (max(r["inverted_faces"] for r in rs) == 0 and max(r["roughness_ratio"] for r in rs) <= 1.15
              and all(r["finite"] and r["faces_identical"] for r in rs))
    if pair not in REAL_PAIRS:
        return bool(common and max(ratios) <= 0.6 and statistics.median(ratios) <= 0.4)
    ok = max(ratios) <= 0.5 and statistics.median(ratios) <= 0.35
    if "non-affine" in load_pair(pair).change:
        ok = ok and all(r["chamfer_result"] <= 0.75 * (r["chamfer_affine"] or 0.0) for r in rs)
    return bool(common and ok)


def summarize(runs: list[dict]) -> list[dict]:
    table = []
    keys = sorted({(r["row"], r["pair"], r["threads"]) for r in runs},
                  key=lambda k: (list(ROWS).index(k[0]), k[1], k[2]))
    for row, pair, threads in keys:
        rs = [r for r in runs if (r["row"], r["pair"], r["threads"]) == (row, pair, threads)]
        ratios = [r["chamfer_ratio"] for r in rs]
        table.append({
            "row": row, "pair": pair, "threads": threads, "seeds": len(rs),
            "chamfer_source": rs[0]["chamfer_source"],
            "chamfer_ratio_median": statistics.median(ratios), "chamfer_ratio_max": max(ratios),
            "iou_source": rs[0].get("iou_source"),
            "iou_result_median": statistics.median(r["iou_result"] for r in rs),
            "inverted_max": max(r["inverted_faces"] for r in rs),
            "roughness_ratio_max": max(r["roughness_ratio"] for r in rs),
            "seconds_median": statistics.median(r["seconds"] for r in rs),
            "affine_ratio": rs[0].get("affine_ratio"),
            "num_parts": rs[0].get("num_parts"),
            "meets_bar": meets_bar(pair, rs),
        })
    return table


def print_table(table: list[dict]) -> str:
    head = ("| row | pair | thr | seeds | parts | Chamfer src | ratio med | ratio max | affine ceiling "
            "| IoU src -> med | inv max | rough/target max | s med | bar |")
    lines = [head, "|" + "---|" * 14]
    for t in table:
        affine = "" if t.get("affine_ratio") is None else f"{t['affine_ratio']:.2f}"
        lines.append(
            f"| {t['row']} | {t['pair']} | {t['threads']} | {t['seeds']} | {t.get('num_parts', '')} | "
            f"{t['chamfer_source']:.4f} | "
            f"{t['chamfer_ratio_median']:.2f} | {t['chamfer_ratio_max']:.2f} | {affine} | "
            f"{t['iou_source']:.2f} -> {t['iou_result_median']:.2f} | {t['inverted_max']} | "
            f"{t['roughness_ratio_max']:.2f} | {t['seconds_median']:.0f} | "
            f"{'yes' if t['meets_bar'] else 'no'} |"
        )
    text = "\n".join(lines)
    print(text)
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", default=",".join(list_pairs()))
    parser.add_argument("--seeds", default="0,1,2,3,4")
    parser.add_argument("--rows", default="cpu")
    parser.add_argument("--threads", default="1")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--set", nargs="*", default=[],
                        help="key=value overrides, applied after the row's own (e.g. an ablation's lambda)")
    parser.add_argument("--out", type=Path, default=RESULTS / "quality.json")
    parser.add_argument("--gallery", type=Path, default=RESULTS / "quality_gallery.png")
    parser.add_argument("--trace", action="store_true",
                        help="record the coarse stage of each pair's first seed (cage parameters, pulls) "
                             "and plot it next to the gallery")
    args = parser.parse_args(argv)
    pairs = [p for p in args.pairs.split(",") if p]
    pairs = [q for p in pairs for q in (list_pairs(p) if p in ("real", "samples") else [p])]
    seeds = [int(s) for s in args.seeds.split(",") if s]
    rows = [r for r in args.rows.split(",") if r]
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        parser.error(f"unknown rows {unknown}; known: {', '.join(ROWS)}")
    base = preset(args.preset)
    runs, blocks = [], []
    t_all = time.time()
    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        for row in rows:
            kind, overrides = ROWS[row]
            for name in pairs:
                pair = load_pair(name)
                tiles = [_label(_images(pair.source.vertices, pair.source.faces), f"{name}: source")]
                ceiling = None  # (labels, ratio) of the first seed: the parts do not depend on it
                for seed in seeds:
                    cfg = base.override({**overrides, "seed": seed})
                    if args.set:  # the command line wins over the row's own overrides
                        cfg = cfg.override(args.set)
                    trace = CoarseTrace() if args.trace and seed == seeds[0] else None
                    keep = KeepLabels(then=trace)
                    verts, m = run_pair(name, cfg, guidance=kind, callback=keep)
                    if ceiling is None:
                        ceiling = (keep.labels, m["affine_ratio"])
                    if trace is not None:
                        stem = args.gallery.with_suffix("")
                        trace.plot(f"{stem}_trace_{row}_{name}.png", f"{row} / {name} / seed {seed}")
                    runs.append({"row": row, "pair": name, "seed": seed, "threads": threads, **m})
                    print(f"{row:12s} {name:15s} seed {seed} thr {threads}: "
                          f"chamfer x{m['chamfer_ratio']:.2f} "
                          f"(affine x{m['affine_ratio'] or float('nan'):.2f}, "
                          f"{m['num_parts']} parts) "
                          f"inv {m['inverted_faces']} rough x{m['roughness_ratio']:.2f} "
                          f"iou {m['iou_source']:.2f}->{m['iou_result']:.2f} {m['seconds']:.0f}s", flush=True)
                    tiles.append(_label(_images(verts, pair.source.faces),
                                        f"{row} s{seed} x{m['chamfer_ratio']:.2f} inv{m['inverted_faces']}"))
                tile = affine_tile(name, *ceiling) if ceiling is not None and ceiling[1] is not None else None
                if tile is not None:
                    tiles.append(tile)
                tiles.append(_label(_images(pair.target.vertices, pair.target.faces), "target"))
                blocks.append((f"{row}/{name}/{threads}", tiles))
    table = summarize(runs)
    print_table(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "date": date.today().isoformat(),
        "machine": f"{platform.machine()}, {torch.get_num_threads()} threads max",
        "torch": torch.__version__, "preset": args.preset, "overrides": args.set,
        "seconds": time.time() - t_all,
        "table": table, "runs": runs,
    }, indent=1))
    gallery(blocks, args.gallery)
    print(f"wrote {args.out} and {args.gallery}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Comparison benchmark: GeoStyle against the paper's five baselines in one pipeline.

    .venv/bin/python benchmarks/bench_comparison.py                         # every method, pair, 3 seeds
    .venv/bin/python benchmarks/bench_comparison.py --methods geostyle,n3mr --pairs legs_longer --seeds 0
    .venv/bin/python benchmarks/bench_comparison.py --inception PATH         # + FID/KID, 16 views per result
    .venv/bin/python benchmarks/bench_comparison.py --sweep --pairs legs_longer,neck_longer --seeds 0

A *method* (geostyle_lab/baselines.py) is the cpu preset with one deformer: ``geostyle`` (Jacobians,
part cages, symmetry), ``paparazzi``, ``n3mr``, ``text2mesh``, ``textdeformer``, ``meshup`` (no cages, no
symmetry, each with its own parameterization and regularizer), all driven by the same offline
reference prior, views and iterations (the vertex-space baselines step with Adam, see
geostyle_lab/baselines.py). Per run, on the quality pairs
(geostyle_lab/quality.py): Chamfer result->target over source->target, inverted faces, roughness
relative to the target's, time. With ``--inception PATH`` the paper's protocol too: each result
rendered from 16 views, the renders of all pairs pooled per method and compared with the pooled
style images (each pair's target on the same 16 views) by FID and KID (``--inception random-init``
exercises the path on random weights; those numbers are not comparable with the paper's).

``--manifest DIR``: write the same runs as a ``geostyle batch`` manifest instead of running them
(DIR/comparison.yaml, with each pair's source mesh, part labels and references beside it), so
that they run on Ray across a cluster: ``geostyle batch DIR/comparison.yaml --out RUNS``; then
``geostyle eval --target`` (and ``--fid``) scores each result. A batch job's schedule is the
preset's own (``config.configure`` keeps its coarse fraction), so the batch runs are those of
this script.

``--results-dir DIR``: keep each run's result (DIR/METHOD/PAIR_sSEED.npz: the vertices, the
measures and the config they came from) and reuse it when the same config asks again. Runs can be
split over processes by method (``--methods geostyle,meshup`` in one, the rest in another, both
with the same DIR), and a last call with every method then only loads: it computes FID/KID over
the pooled renders and writes the table and the gallery. A result whose config differs is run
again.

``--sweep``: the fairness sweep of each baseline's learning rate and regularization weight
(:data:`SWEEP`), to be run on the developers' pairs, not on the pairs reported; it writes
comparison_sweep.json and prints one line per setting.

Writes benchmarks/results/comparison.json (every run), comparison.md (the table) and
comparison_gallery.png (one row per pair: source, each method's first seed, target).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch

from geostyle_lab.baselines import METHODS, method_config
from geostyle_lab.config import preset
from geostyle_lab.evaluation import image_distances, protocol_renders
from geostyle_lab.quality import list_pairs, load_pair, run_pair

RESULTS = Path(__file__).resolve().parent / "results"

#: method -> the settings the fairness sweep tries (overrides of the method's own).
SWEEP: dict[str, list[dict]] = {
    "paparazzi": [
        {"lr_jacobians": lr, "displacement_filter": w} for lr in (0.002, 0.005, 0.01) for w in (0.3, 1.0, 3.0)
    ],
    "n3mr": [{"lr_jacobians": lr, "lambda_reg": w} for lr in (0.002, 0.005, 0.01) for w in (0.1, 1.0, 10.0)],
    "text2mesh": [{"lr_jacobians": lr} for lr in (1e-4, 5e-4, 2e-3)],
    "textdeformer": [{"lr_jacobians": lr, "lambda_reg": w} for lr in (0.002, 0.005) for w in (0.001, 0.01)],
    "meshup": [{"lr_jacobians": lr, "lambda_reg": w} for lr in (0.002, 0.005) for w in (0.001, 0.01)],
}


def _images(vertices, faces, resolution=96):
    from geostyle_lab.viz import turntable_images

    return np.concatenate(
        list(turntable_images(vertices, faces, frames=8, resolution=resolution)[:3]), axis=1
    )


def _label(img: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    ImageDraw.Draw(im).text((4, 2), text, fill=(200, 30, 30))
    return np.asarray(im)


def gallery(rows: list[list[np.ndarray]], path: Path) -> Path:
    from PIL import Image

    width = max(sum(t.shape[1] for t in tiles) for tiles in rows)
    out = []
    for tiles in rows:
        row = np.concatenate(tiles, axis=1)
        pad = np.full((row.shape[0], width - row.shape[1], 3), 255, np.uint8)
        out.append(np.concatenate([row, pad], axis=1))
    Image.fromarray(np.concatenate(out, axis=0)).save(path)
    return path


def summarize(runs: list[dict], methods: list[str]) -> list[dict]:
    """Per method: median and worst Chamfer ratio over every pair and seed, inverted faces,
    roughness, time; ``pairs``: the median ratio per pair."""
    table = []
    for method in methods:
        rs = [r for r in runs if r["method"] == method]
        if not rs:
            continue
        ratios = [r["chamfer_ratio"] for r in rs]
        per_pair = {
            p: statistics.median(r["chamfer_ratio"] for r in rs if r["pair"] == p)
            for p in dict.fromkeys(r["pair"] for r in rs)
        }
        table.append(
            {
                "method": method,
                "runs": len(rs),
                "chamfer_ratio_median": statistics.median(ratios),
                "chamfer_ratio_worst": max(ratios),
                "inverted_max": max(r["inverted_faces"] for r in rs),
                "roughness_ratio_median": statistics.median(r["roughness_ratio"] for r in rs),
                "seconds_median": statistics.median(r["seconds"] for r in rs),
                "moves": statistics.median(ratios) < 0.9,
                "pairs": per_pair,
            }
        )
    return table


def markdown(table: list[dict], fid: dict) -> str:
    pairs = list(table[0]["pairs"]) if table else []
    head = ["method", "ratio med", "ratio worst", "inv max", "rough/target med", "s med", *pairs]
    if fid:
        head += ["FID", "KID"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for t in table:
        cells = [
            t["method"],
            f"{t['chamfer_ratio_median']:.2f}",
            f"{t['chamfer_ratio_worst']:.2f}",
            str(t["inverted_max"]),
            f"{t['roughness_ratio_median']:.2f}",
            f"{t['seconds_median']:.0f}",
            *(f"{t['pairs'][p]:.2f}" for p in pairs),
        ]
        if fid:
            f = fid.get(t["method"], {})
            cells += [f"{f['fid']:.2f}" if f else "", f"{f['kid']:.4f}" if f else ""]
        lines.append("| " + " | ".join(cells) + " |")
    if fid:
        lines.append("")
        lines.append(f"FID/KID inception: {next(iter(fid.values()))['inception']}")
    return "\n".join(lines)


def _commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).parent,
            check=False,
        ).stdout.strip()
    except OSError:
        return ""


def _cached_run(results_dir: Path | None, method: str, name: str, cfg) -> tuple[np.ndarray, dict]:
    """``run_pair(name, cfg)``, or its stored result under ``results_dir`` when that result came
    from the same config (the stored file is replaced atomically, so an interrupted run leaves no
    half-written result)."""
    if results_dir is None:
        return run_pair(name, cfg)
    key = json.dumps(cfg.to_dict(), sort_keys=True, default=str)
    path = results_dir / method / f"{name}_s{cfg.run.seed}.npz"
    if path.is_file():
        with np.load(path) as z:
            if str(z["config"]) == key:
                return z["vertices"], json.loads(str(z["measures"]))
        print(f"{path}: stored with another config; running again", flush=True)
    verts, m = run_pair(name, cfg)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, vertices=verts, measures=json.dumps(m), config=key)
    tmp.replace(path)
    return verts, m


def _config(method: str, args, seed: int, setting: dict | None = None):
    """The method's config on the preset, with a sweep setting, the seed, then ``--set``."""
    cfg = method_config(method, preset(args.preset), **{**(setting or {}), "seed": seed})
    return cfg.override(args.set) if args.set else cfg


def sweep(args, pairs, seeds) -> int:
    rows = []
    for method in [m for m in args.methods.split(",") if m in SWEEP]:
        for setting in SWEEP[method]:
            ratios = []
            for name in pairs:
                for seed in seeds:
                    cfg = _config(method, args, seed, setting)
                    _, m = run_pair(name, cfg)
                    ratios.append(m["chamfer_ratio"])
                    rows.append({"method": method, "setting": setting, "pair": name, "seed": seed, **m})
            print(
                f"{method:12s} {json.dumps(setting):48s} ratio median {statistics.median(ratios):.3f}",
                flush=True,
            )
    out = args.out.with_name("comparison_sweep.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps({"date": date.today().isoformat(), "commit": _commit(), "runs": rows}, indent=1)
    )
    print(f"wrote {out}")
    return 0


def write_manifest(
    out: Path, methods: list[str], pairs: list[str], seeds: list[int], preset_name: str
) -> Path:
    """A ``geostyle batch`` manifest of every method x pair x seed, with the pairs' files beside it."""
    import yaml

    from geostyle_lab.geometry.io import save_mesh
    from geostyle_lab.guidance.references_io import render_references

    out.mkdir(parents=True, exist_ok=True)
    cfg = preset(preset_name)
    jobs = []
    for name in pairs:
        pair = load_pair(name)
        for sub in ("meshes", "parts", "targets"):
            (out / sub).mkdir(exist_ok=True)
        save_mesh(out / "meshes" / f"{name}.obj", pair.source)
        save_mesh(out / "targets" / f"{name}.obj", pair.target)
        np.save(out / "parts" / f"{name}.npy", np.asarray(pair.face_labels, dtype=np.int64))
        render_references(
            pair.target,
            n_views=8,
            out_dir=out / "refs" / name,
            distance=float(cfg.render.distance),
            fov=float(cfg.render.fov),
            overwrite=True,
        )
        for method in methods:
            for seed in seeds:
                jobs.append(
                    {
                        "name": f"{method}-{name}-s{seed}",
                        "mesh": f"meshes/{name}.obj",
                        "style": f"refs/{name}",
                        "overrides": {**METHODS[method], "seed": seed, "parts": f"parts/{name}.npy"},
                    }
                )
    path = out / "comparison.yaml"
    path.write_text(yaml.safe_dump({"base": {"preset": preset_name}, "jobs": jobs}, sort_keys=False))
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--pairs", default=",".join(list_pairs()))
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument(
        "--set", nargs="*", default=[], help="key=value overrides for every method (e.g. iters=20)"
    )
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--inception", help="FID weights file (or 'random-init'): adds FID/KID over 16 views")
    parser.add_argument("--views", type=int, default=16, help="renders per result for FID")
    parser.add_argument("--sweep", action="store_true", help="the fairness sweep of the baselines' settings")
    parser.add_argument(
        "--manifest", type=Path, help="write a geostyle batch manifest of the runs to this folder"
    )
    parser.add_argument("--out", type=Path, default=RESULTS / "comparison.json")
    parser.add_argument(
        "--results-dir", type=Path, help="keep every run's result here and reuse it (see above)"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    pairs = [p for p in args.pairs.split(",") if p]
    seeds = [int(s) for s in args.seeds.split(",") if s]
    methods = [m for m in args.methods.split(",") if m]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        parser.error(f"unknown methods {unknown}; known: {', '.join(METHODS)}")
    if args.sweep:
        return sweep(args, pairs, seeds)
    if args.manifest:
        print(f"wrote {write_manifest(args.manifest, methods, pairs, seeds, args.preset)}")
        return 0

    net = None
    if args.inception:
        from geostyle_lab.fid import load_inception, random_inception

        net = random_inception(0) if args.inception == "random-init" else load_inception(args.inception)
    runs, renders, rows = [], {m: [] for m in methods}, []
    t_all = time.time()
    for name in pairs:
        pair = load_pair(name)
        tiles = [_label(_images(pair.source.vertices, pair.source.faces), f"{name}: source")]
        for method in methods:
            for seed in seeds:
                cfg = _config(method, args, seed)
                verts, m = _cached_run(args.results_dir, method, name, cfg)
                runs.append({"method": method, "pair": name, "seed": seed, **m})
                print(
                    f"{method:12s} {name:15s} seed {seed}: chamfer x{m['chamfer_ratio']:.2f} "
                    f"inv {m['inverted_faces']} rough x{m['roughness_ratio']:.2f} {m['seconds']:.0f}s",
                    flush=True,
                )
                if seed == seeds[0]:
                    tiles.append(
                        _label(_images(verts, pair.source.faces), f"{method} x{m['chamfer_ratio']:.2f}")
                    )
                if net is not None:
                    renders[method].append(protocol_renders(verts, pair.source.faces, views=args.views))
        tiles.append(_label(_images(pair.target.vertices, pair.target.faces), "target"))
        rows.append(tiles)
    fid = {}
    if net is not None:
        # the style images: each pair's target on the protocol's own turntable, so that renders
        # and style images differ by shape only, not by camera distance or resolution
        style = torch.cat(
            [
                protocol_renders(target.vertices, target.faces, views=args.views)
                for target in (load_pair(p).target for p in pairs)
            ]
        )
        for method in methods:
            fid[method] = image_distances(
                torch.cat(renders[method]), style, net, generator=torch.Generator().manual_seed(0)
            )
    table = summarize(runs, methods)
    text = markdown(table, fid)
    print(text)
    meta = {
        "date": date.today().isoformat(),
        "commit": _commit(),
        "machine": f"{platform.machine()}, {args.threads} thread(s)",
        "torch": torch.__version__,
        "preset": args.preset,
        "overrides": args.set,
        "seeds": seeds,
        "seconds": time.time() - t_all,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({**meta, "table": table, "fid": fid, "runs": runs}, indent=1))
    md = args.out.with_suffix(".md")
    md.write_text(
        f"Comparison ({meta['date']}, commit {meta['commit']}, {meta['machine']}, preset "
        f"{args.preset}, seeds {seeds}, overrides {args.set})\n\n{text}\n"
    )
    png = gallery(rows, args.out.with_name(args.out.stem + "_gallery.png"))
    print(f"wrote {args.out}, {md} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Gradient spikes of the coarse stage: the raw norm of each cage step's gradient on a quality pair.

    .venv/bin/python benchmarks/bench_spikes.py --pair legs_longer --iters 120 --seed 4
    .venv/bin/python benchmarks/bench_spikes.py --pair legs_longer --iters 120 --seed 4 --set normal_floor=0

The ``cpu`` preset with the clip out of the way (``spike_clip`` set so high that it records the
norms without ever clipping), and the given ``--set`` overrides. Prints, and writes to
benchmarks/results/spikes.json (appending one row per run): the median norm, the largest over the
median, the steps above 10x the median and the Chamfer ratio reached (BENCHMARKS.md, Quality).
"""

from __future__ import annotations

import argparse
import json
from datetime import date
from pathlib import Path

import numpy as np
import torch

from geostyle_lab import quality
from geostyle_lab.config import preset
from geostyle_lab.run.stylizer import Stylizer

OUT = Path(__file__).parent / "results" / "spikes.json"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pair", default="legs_longer", choices=quality.list_pairs())
    parser.add_argument("--iters", type=int, default=120)
    parser.add_argument("--seed", type=int, default=4)
    parser.add_argument("--set", nargs="*", default=[], help="key=value overrides of the cpu preset")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    torch.set_num_threads(1)

    cfg = preset("cpu").override({"iters": args.iters, "coarse_iters": args.iters, "seed": args.seed,
                                  "spike_clip": 1e12})  # records the norms, never clips
    cfg = cfg.override(args.set)
    pair = quality.load_pair(args.pair)
    refs = quality.references_for(args.pair, 8, float(cfg.render.distance), float(cfg.render.fov))
    guidance = quality.build_pair_guidance(cfg, pair, "reference", refs)
    st = Stylizer(cfg, pair.source, guidance, face_labels=pair.face_labels, references=refs)
    for _ in range(args.iters):
        st.step()
    norms = np.asarray(st._clips["cage"].norms)
    med = float(np.median(norms))
    row = {
        "date": date.today().isoformat(), "pair": args.pair, "seed": args.seed, "iters": args.iters,
        "overrides": args.set, "median": med, "max_over_median": float(norms.max() / med),
        "steps_over_10x": int((norms > 10 * med).sum()),
        "chamfer_ratio": quality.measure(pair, st.normalized_result(), refs)["chamfer_ratio"],
    }
    print(json.dumps(row))
    rows = json.loads(args.out.read_text()) if args.out.exists() else []
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps([*rows, row], indent=1))


if __name__ == "__main__":
    main()

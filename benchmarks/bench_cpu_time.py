"""Time of the ``cpu`` preset against the mesh size: the table pair at 9.9k faces and subdivided.

    .venv/bin/python benchmarks/bench_cpu_time.py                 # 9,892 and 39,568 faces, seed 0
    .venv/bin/python benchmarks/bench_cpu_time.py --levels 0 --threads 1,2
    .venv/bin/python benchmarks/bench_cpu_time.py --levels 0,1,2 --sample 10   # up to 158k faces

The source of ``legs_longer`` (geostyle_lab/quality.py) is midpoint-subdivided ``level`` times
(each face into four, the shape unchanged, part labels inherited), then stylized with the full
``cpu`` preset (offline reference prior) toward the same references. Prints, per size, the
seconds of the run (Stylizer built and every iteration, the references' rendering excluded),
where they go (set-up; seconds per coarse and per fine iteration) and the Chamfer ratio to the
target, and writes benchmarks/results/bench_cpu_time.json. With ``--sample N`` only N iterations
of each stage run and the whole run is extrapolated from them (no quality figures then).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import replace
from datetime import date
from pathlib import Path

import numpy as np
import torch
import trimesh

from geostyle_lab.config import preset
from geostyle_lab.geometry.mesh import Mesh
from geostyle_lab.quality import build_pair_guidance, load_pair, measure, references_for
from geostyle_lab.run.stylizer import Stylizer

RESULTS = Path(__file__).resolve().parent / "results"


def subdivided(pair, level: int):
    """``pair`` with its source midpoint-subdivided ``level`` times (labels follow the faces)."""
    v, f, labels = pair.source.vertices, pair.source.faces, pair.face_labels
    for _ in range(level):
        v, f, children = trimesh.remesh.subdivide(v, f, return_index=True)  # {face: its new faces}
        parent = np.empty(len(f), np.int64)
        for face, new in children.items():
            parent[new] = face
        labels = labels[parent]
    return replace(pair, source=Mesh(vertices=np.asarray(v, np.float64), faces=np.asarray(f, np.int64)),
                   face_labels=np.asarray(labels, np.int64))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", default="0,1")
    parser.add_argument("--threads", default="1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS / "bench_cpu_time.json")
    parser.add_argument("--sample", type=int, default=0,
                        help="run only this many iterations of each stage and extrapolate the full "
                             "run from their per-iteration time (for meshes too large to run whole)")
    args = parser.parse_args(argv)
    base = load_pair("legs_longer")
    cfg = preset("cpu").override({"seed": args.seed})
    refs = references_for(base.name, 8, float(cfg.render.distance), float(cfg.render.fov))
    rows = []
    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        for level in [int(x) for x in args.levels.split(",")]:
            pair = subdivided(base, level)
            t0 = time.perf_counter()
            st = Stylizer(cfg, pair.source, build_pair_guidance(cfg, pair, "reference", refs),
                          face_labels=pair.face_labels, references=refs)
            build = time.perf_counter() - t0
            coarse = cfg.schedule.cage_end
            if args.sample:  # a few iterations of each stage, the rest extrapolated
                for _ in range(args.sample):
                    st.step()
                st.iteration = max(st.iteration, coarse)
                for _ in range(args.sample):
                    st.step()
            else:
                for _ in range(cfg.schedule.iters):
                    st.step()
            per = {k: [h["seconds"] for h in st.history if h["stage"] == k] for k in ("coarse", "fine")}
            per = {k: float(np.median(v)) if v else 0.0 for k, v in per.items()}
            if args.sample:
                seconds = build + coarse * per["coarse"] + (cfg.schedule.iters - coarse) * per["fine"]
            else:
                seconds = time.perf_counter() - t0
            row = {"faces": int(pair.source.num_faces), "threads": threads, "seconds": seconds,
                   "extrapolated": bool(args.sample), "build_seconds": build,
                   "coarse_iteration_seconds": per["coarse"], "fine_iteration_seconds": per["fine"]}
            if not args.sample:
                m = measure(pair, st.normalized_result())
                row.update(chamfer_ratio=m["chamfer_ratio"], inverted_faces=m["inverted_faces"])
            rows.append(row)
            quality = "" if args.sample else (f", Chamfer ratio {row['chamfer_ratio']:.3f}, "
                                              f"inverted {row['inverted_faces']}")
            print(f"{pair.source.num_faces:6d} faces, {threads} thread(s): {seconds:6.1f} s"
                  f"{' (extrapolated)' if args.sample else ''}; set-up {build:.1f} s, "
                  f"{per['coarse']:.3f} s per coarse and {per['fine']:.3f} s per fine iteration"
                  f"{quality}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"date": date.today().isoformat(), "machine": platform.machine(),
                                    "torch": torch.__version__, "iters": cfg.schedule.iters, "rows": rows},
                                   indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

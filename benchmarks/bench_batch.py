"""Throughput of ``geostyle batch`` on a local Ray instance: jobs per hour with 1 and 2 workers.

A fixed grid of 4 jobs — the ``table`` and ``quadruped`` samples × ``lambda_sym`` ∈ {1, 10} —
stylized toward 8 references rendered from ``table_tall``, each the demo-size run (the ``demo``
preset: 128² renders, 4 views per iteration) cut to 20 iterations. The grid runs once with a local
Ray instance of 1 CPU and once with 2 CPUs, ``--cpus-per-job 1`` (so 1 or 2 jobs at a time, each
with one torch thread), each into a fresh folder.

Columns: ``wall`` is the whole :func:`geostyle_lab.batch.run_batch` call (Ray start and shutdown,
worker start, the jobs, the summary table); ``jobs/h`` is 4 jobs over ``wall``; ``job mean`` the
mean of the jobs' own seconds (job.json); ``speedup`` jobs/h over the 1-worker run.

    python benchmarks/bench_batch.py            # 20 iterations per job (a few minutes on 2 cores)
    python benchmarks/bench_batch.py --quick    # 4 iterations at 64² (checks the script)
    python benchmarks/bench_batch.py --workers 1 2 4 --iters 40

Prints a table and writes benchmarks/results/bench_batch.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results" / "bench_batch.json"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 iterations at 64² (checks the script)")
    ap.add_argument("--iters", type=int, default=20, help="iterations per job (default 20)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="local Ray CPUs to compare")
    ap.add_argument("--out", type=Path, default=RESULTS, help="JSON results file")
    args = ap.parse_args(argv)

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    from geostyle_lab import batch
    from geostyle_lab.geometry.samples import load_sample
    from geostyle_lab.guidance.references_io import render_references

    overrides = {"iters": 4 if args.quick else args.iters, "turntable_frames": 4}
    if args.quick:
        overrides.update(resolution=64, reference_resolution=32)
    manifest_data = {
        "base": {"preset": "demo", "style": "refs", "overrides": overrides},
        "grid": {"mesh": ["sample:table", "sample:quadruped"], "overrides": {"lambda_sym": [1, 10]}},
    }
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench_batch_") as tmp:
        root = Path(tmp)
        render_references(load_sample("table_tall").mesh, n_views=8, out_dir=root / "refs", distance=3.5)
        manifest = batch.expand_manifest(manifest_data, source="bench_batch", root=root)
        n = len(manifest.jobs)
        for workers in args.workers:
            t0 = time.perf_counter()
            result = batch.run_batch(
                manifest, root / f"out_{workers}", local_cpus=workers, cpus_per_job=1, progress=False
            )
            wall = time.perf_counter() - t0
            if not result.ok:
                errors = "; ".join(f"{r['id']}: {r['error']}" for r in result.rows if r["status"] != "done")
                raise SystemExit(f"bench_batch: jobs failed: {errors}")
            job_seconds = [float(r["seconds"]) for r in result.rows]
            runs.append(
                {
                    "workers": workers,
                    "jobs": n,
                    "wall_s": round(wall, 2),
                    "jobs_per_hour": round(3600.0 * n / wall, 1),
                    "job_mean_s": round(statistics.mean(job_seconds), 2),
                    "job_max_s": round(max(job_seconds), 2),
                }
            )
    base = runs[0]["jobs_per_hour"]
    for r in runs:
        r["speedup"] = round(r["jobs_per_hour"] / base, 2)

    print(f"geostyle batch: {n} jobs, {overrides['iters']} iterations each (demo preset), local Ray")
    print(f"{'workers':>7} {'wall s':>8} {'jobs/h':>8} {'job mean s':>11} {'speedup':>8}")
    for r in runs:
        print(
            f"{r['workers']:>7} {r['wall_s']:>8.1f} {r['jobs_per_hour']:>8.1f} {r['job_mean_s']:>11.2f} "
            f"{r['speedup']:>8.2f}"
        )
    import ray
    import torch

    record = {
        "benchmark": "bench_batch",
        "quick": args.quick,
        "grid": manifest_data,
        "runs": runs,
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "ray": ray.__version__,
        },
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

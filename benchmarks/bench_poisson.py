"""Speed and memory of the Jacobian deformer: factorization, one optimization step, unfactored spsolve.

Setting: tori from trimesh of about 2k, 20k and 100k vertices (genus 1, no poles, one
component). For each mesh, in a fresh process (so that the peak memory is the mesh's own):

- ``setup_s``: building :class:`~geostyle_lab.geometry.deform.JacobianField` (welding, G, M, L, pins and
  the Cholesky factor); ``factor_s``: the factorization alone (rebuilt once more, timed).
- ``step_ms``: one step of the optimization loop: ``JacobianField.vertices()`` (right-hand side
  ``Gᵀ M vec(J)``, one solve with 3 right-hand sides, centring) and the backward of a scalar of
  the vertices (a second solve with the same factor, then the gradient to the Jacobians). Median
  over the timed steps, after warm-up.
- ``spsolve_step_ms``: the same step with scipy's unfactored ``spsolve`` in place of the factor
  (``solver="spsolve"``), in the same process, and ``speedup`` = spsolve / factored.
- ``peak_rss_mb``: growth of the process's peak resident memory (``ru_maxrss``) from before the
  mesh is deformed to after the factored steps (it counts CHOLMOD's and torch's native
  allocations, which tracemalloc would not see); the spsolve run comes afterwards.

Targets on a 2-core machine: 20k vertices <= 10 ms per step and >= 20x faster than spsolve;
factorization <= 1 s; 100k vertices within 2 GB.

    python benchmarks/bench_poisson.py            # 2k, 20k, 100k (the 100k spsolve step takes a while)
    python benchmarks/bench_poisson.py --quick    # 2k only, a smoke check

torch's intra-op threads (``--threads``; default torch's choice) matter on a shared machine:
when other processes hold the cores, every multi-threaded op waits for its slowest thread and a
step can take ten times longer with 2 threads than with 1. The JSON records the thread count.

Prints a table and writes benchmarks/results/bench_poisson.json (``--out`` to change).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results" / "bench_poisson.json"

# name -> (major_sections, minor_sections) of trimesh.creation.torus; vertices = product.
MESHES = {"2k": (64, 32), "20k": (200, 100), "100k": (448, 224)}
TARGETS = {"step_ms_20k": 10.0, "speedup_20k": 20.0, "factor_s": 1.0, "peak_rss_mb_100k": 2048.0}


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _timed_steps(field, weights, warmup: int, repeats: int) -> list[float]:
    def step():
        field.jacobians.grad = None
        (field.vertices() * weights).sum().backward()

    for _ in range(warmup):
        step()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return times


def run_worker(name: str, steps: int, spsolve_steps: int, dtype_name: str, threads: int | None) -> dict:
    """Measure one mesh in this process; returns the result row."""
    import numpy as np
    import torch
    import trimesh

    if threads:
        torch.set_num_threads(threads)
    from geostyle_lab.geometry.deform import JacobianField

    dtype = getattr(torch, dtype_name)
    major, minor = MESHES[name]
    mesh = trimesh.creation.torus(
        major_radius=1.0, minor_radius=0.35, major_sections=major, minor_sections=minor
    )
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    g = torch.Generator().manual_seed(0)
    weights = torch.randn(len(vertices), 3, generator=g, dtype=dtype)
    noise = 0.05 * torch.randn(len(faces), 3, 3, generator=g, dtype=dtype)
    rss_before = _maxrss_mb()

    start = time.perf_counter()
    field = JacobianField((vertices, faces), dtype=dtype)
    setup_s = time.perf_counter() - start
    solver = field.solver
    solver._factors.clear()  # time the factorization alone, on the same matrix
    start = time.perf_counter()
    solver.factor("cpu", dtype)
    factor_s = time.perf_counter() - start

    with torch.no_grad():
        field.jacobians.add_(noise)
    times = _timed_steps(field, weights, warmup=3, repeats=steps)
    peak_rss_mb = _maxrss_mb() - rss_before

    ref = JacobianField((vertices, faces), dtype=dtype, solver="spsolve")
    with torch.no_grad():
        ref.jacobians.copy_(field.jacobians)
    ref_times = _timed_steps(ref, weights, warmup=1, repeats=spsolve_steps)
    with torch.no_grad():
        diff = float((ref.vertices() - field.vertices()).abs().max())

    step_ms = 1e3 * float(np.median(times))
    spsolve_ms = 1e3 * float(np.median(ref_times))
    return {
        "mesh": f"torus {major}x{minor}",
        "name": name,
        "vertices": len(vertices),
        "faces": len(faces),
        "dtype": dtype_name,
        "backend": solver.backend,
        "setup_s": setup_s,
        "factor_s": factor_s,
        "step_ms": step_ms,
        "step_ms_mean": 1e3 * float(np.mean(times)),
        "steps": steps,
        "spsolve_step_ms": spsolve_ms,
        "spsolve_steps": spsolve_steps,
        "speedup": spsolve_ms / step_ms,
        "max_abs_diff_vs_spsolve": diff,
        "peak_rss_mb": peak_rss_mb,
        "torch_threads": torch.get_num_threads(),
    }


def run_in_subprocess(
    name: str, steps: int, spsolve_steps: int, dtype_name: str, threads: int | None
) -> dict:
    cmd = [sys.executable, __file__, "--worker", name, "--steps", str(steps)]
    cmd += ["--spsolve-steps", str(spsolve_steps), "--dtype", dtype_name]
    if threads:
        cmd += ["--threads", str(threads)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def check_targets(rows: list[dict]) -> dict:
    by_name = {r["name"]: r for r in rows}
    checks = {f"factor_s_{r['name']}": r["factor_s"] <= TARGETS["factor_s"] for r in rows}
    if "20k" in by_name:
        checks["step_ms_20k"] = by_name["20k"]["step_ms"] <= TARGETS["step_ms_20k"]
        checks["speedup_20k"] = by_name["20k"]["speedup"] >= TARGETS["speedup_20k"]
    if "100k" in by_name:
        checks["peak_rss_mb_100k"] = by_name["100k"]["peak_rss_mb"] <= TARGETS["peak_rss_mb_100k"]
    return checks


def print_table(rows: list[dict]) -> None:
    header = (
        f"{'mesh':>16} {'V':>7} {'F':>7} {'setup s':>8} {'factor s':>9} {'step ms':>8} "
        f"{'spsolve ms':>11} {'speedup':>8} {'peak MB':>8} {'threads':>7}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['mesh']:>16} {r['vertices']:>7} {r['faces']:>7} {r['setup_s']:>8.3f} {r['factor_s']:>9.3f} "
            f"{r['step_ms']:>8.2f} {r['spsolve_step_ms']:>11.1f} {r['speedup']:>7.1f}x "
            f"{r['peak_rss_mb']:>8.1f} {r['torch_threads']:>7}"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="only the 2k mesh, few steps (smoke check)")
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"JSON output (default {RESULTS})")
    parser.add_argument("--steps", type=int, default=None, help="timed factored steps per mesh")
    parser.add_argument("--spsolve-steps", type=int, default=None, help="timed spsolve steps per mesh")
    parser.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch intra-op threads (default: torch's; 1 on a busy machine)",
    )
    parser.add_argument("--worker", choices=list(MESHES), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:  # child process: one mesh, one JSON line on stdout
        steps = args.steps or 30
        row = run_worker(args.worker, steps, args.spsolve_steps or 3, args.dtype, args.threads)
        print(json.dumps(row))
        return 0

    names = ["2k"] if args.quick else list(MESHES)
    rows = []
    for name in names:
        steps = args.steps or (10 if args.quick else 50 if name != "100k" else 20)
        spsolve_steps = args.spsolve_steps or (2 if args.quick or name == "100k" else 5)
        rows.append(run_in_subprocess(name, steps, spsolve_steps, args.dtype, args.threads))
    print_table(rows)
    checks = check_targets(rows)
    print("targets:", ", ".join(f"{k} {'ok' if v else 'MISSED'}" for k, v in checks.items()))
    report = {
        "benchmark": "bench_poisson",
        "quick": args.quick,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "targets": TARGETS,
        "meets_targets": checks,
        "results": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

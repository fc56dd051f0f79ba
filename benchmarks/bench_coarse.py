"""Speed and memory of the coarse level: symmetry detection, the cage step, part segmentation.

Targets (the coarse level of docs/method.md §6, on a CPU):

- symmetry detection (:func:`geostyle_lab.geometry.symmetry.detect_symmetry`) of a 100k-vertex shape in
  <= 2 s and <= 1 GB peak memory (the official code's V x V distance matrix needs ~10 GB at 50k);
- one cage step at 20k vertices in <= 5 ms: forward + backward of
  :func:`geostyle_lab.geometry.cage.cage_loss` (not detached, so the gradient reaches the cage parameters),
  the transform of the auxiliary sphere centres, one Adam step on the cage parameters;
- segmentation (:func:`geostyle_lab.geometry.parts.segment_parts`) of a 20k-face mesh in <= 10 s ("n/a"
  when geostyle_lab.geometry.parts is missing).

Shapes: the "quadruped" sample subdivided three times and thinned to a mirror-closed subset of
100k vertices (random rotation and translation); a 20k-vertex point set with 8 spatial parts for
the cage step; a three-lobed icosphere of 20,480 faces for the segmentation.

    python benchmarks/bench_coarse.py            # full sizes
    python benchmarks/bench_coarse.py --quick    # small sizes, a few repeats (checks the script)

Prints a table and writes benchmarks/results/bench_coarse.json. Memory: ``tracemalloc`` peak of
the numpy/Python allocations during detection, and the growth of the process's peak RSS. On a
machine whose cores are busy with other processes, torch's intra-op threads wait for time slices
(milliseconds per parallel op: a 2 ms cage step becomes 40 ms); pass ``--threads 1`` there.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import torch

RESULTS = Path(__file__).resolve().parent / "results" / "bench_coarse.json"


def _rss_mb() -> float:
    scale = 1.0 / 1024.0 if sys.platform != "darwin" else 1.0 / 1024.0 / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale


def symmetric_points(target: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """At least ``target`` vertices of the subdivided quadruped, closed under its mirror plane, after
    a random rotation and translation; returns (vertices, true normal)."""
    import trimesh
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    try:
        from geostyle_lab.geometry.samples import load_sample

        sample = load_sample("quadruped")
        v, f = sample.mesh.vertices, sample.mesh.faces
        normal = np.asarray(sample.symmetry_normals[0], dtype=np.float64)
    except ImportError:  # no samples module: an icosphere ellipsoid (mirror x = 0)
        s = trimesh.creation.icosphere(subdivisions=4)
        v, f, normal = s.vertices * [1.0, 0.6, 0.3], s.faces, np.array([1.0, 0.0, 0.0])
    while len(v) < target:
        v, f = trimesh.remesh.subdivide(v, f)
    rng = np.random.default_rng(seed)
    mirror = v - 2.0 * (v @ normal)[:, None] * normal
    _, partner = cKDTree(v).query(mirror)
    order = rng.permutation(len(v))
    count = target // 2
    while True:  # a vertex and its partner; on-plane vertices are their own partners
        keep = np.unique(np.concatenate([order[:count], partner[order[:count]]]))
        if len(keep) >= target or count >= len(v):
            break
        count += (target - len(keep)) // 2 + 1
    rot = Rotation.random(random_state=seed).as_matrix()
    return v[keep] @ rot.T + rng.normal(size=3), rot @ normal


def bench_symmetry(target: int, repeats: int) -> dict:
    from geostyle_lab.geometry.symmetry import detect_symmetry

    v, truth = symmetric_points(target)
    detect_symmetry(v[:5000])  # warm-up (imports, allocator)
    times = []
    rss_before = _rss_mb()
    tracemalloc.start()
    for _ in range(repeats):
        start = time.perf_counter()
        planes = detect_symmetry(v)
        times.append(time.perf_counter() - start)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    err = min((np.degrees(np.arccos(min(1.0, abs(float(p.normal @ truth))))) for p in planes), default=None)
    return {
        "vertices": int(len(v)),
        "seconds": float(np.median(times)),
        "planes": len(planes),
        "normal_error_deg": err,
        "tracemalloc_peak_mb": peak / 2**20,
        "rss_growth_mb": _rss_mb() - rss_before,
    }


def bench_cage_step(num_vertices: int, num_parts: int, aux_samples: int, repeats: int) -> dict:
    from geostyle_lab.geometry.cage import Cages, build_aux_mesh, cage_loss

    g = torch.Generator().manual_seed(0)
    source = torch.randn(num_vertices, 3, generator=g) * torch.tensor([0.8, 0.5, 0.3])
    seeds = source[torch.randperm(num_vertices, generator=g)[:num_parts]]
    labels = torch.cdist(source, seeds).argmin(dim=1)
    start = time.perf_counter()
    cages = Cages.fit(source, labels)
    aux = build_aux_mesh(source, labels, num_samples=aux_samples)
    setup = time.perf_counter() - start
    vertices = (source + 0.01 * torch.randn(source.shape, generator=g)).requires_grad_(True)
    opt = torch.optim.Adam(cages.parameters(), lr=1e-4)

    def step():
        opt.zero_grad(set_to_none=True)
        vertices.grad = None
        centres = cages.transform_points(aux.centres, aux.labels)
        loss = cage_loss(vertices, labels, cages, detach_cage=False) + 1e-3 * centres.square().mean()
        loss.backward()
        opt.step()

    def jacobian_side():
        vertices.grad = None
        cage_loss(vertices, labels, cages).backward()

    out = {"vertices": num_vertices, "parts": num_parts, "aux_samples": aux.num_samples, "setup_s": setup}
    for name, fn in (("step", step), ("detached_loss", jacobian_side)):
        for _ in range(5):
            fn()
        start, cpu = time.perf_counter(), time.process_time()
        for _ in range(repeats):
            fn()
        out[f"{name}_ms"] = 1000.0 * (time.perf_counter() - start) / repeats
        out[f"{name}_cpu_ms"] = 1000.0 * (time.process_time() - cpu) / repeats  # all threads
    return out


def bench_segmentation(subdivisions: int, num_parts: int) -> dict:
    import trimesh

    try:
        from geostyle_lab.geometry.parts import segment_parts
    except ImportError:
        return {"faces": None, "seconds": None, "status": "n/a"}
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(s.vertices).copy()
    # three lobes along x: radius modulated so the segmentation has creases to find
    v *= (1.0 + 0.35 * np.cos(3.0 * np.pi * v[:, :1])) * np.array([1.6, 1.0, 1.0])
    start = time.perf_counter()
    labels = segment_parts((v, np.asarray(s.faces)), num_parts)
    return {"faces": int(len(s.faces)), "seconds": time.perf_counter() - start,
            "parts_found": int(len(np.unique(labels))), "status": "ok"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes and few repeats")
    parser.add_argument("--out", type=Path, default=RESULTS, help="JSON output path")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads (default: torch's); 1 avoids oversubscription on a busy machine")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.quick:
        sym = bench_symmetry(20_000, 1)
        cage = bench_cage_step(5_000, 8, 128, 20)
        seg = bench_segmentation(3, 4)
    else:
        sym = bench_symmetry(100_000, 3)
        cage = bench_cage_step(20_000, 8, 256, 200)
        seg = bench_segmentation(5, 6)

    print(f"coarse level, torch threads {torch.get_num_threads()}{' (quick)' if args.quick else ''}")
    rows = [
        ("symmetry detection", f"{sym['vertices']} vertices", f"{sym['seconds']:.3f} s",
         f"<= 2 s; peak {sym['tracemalloc_peak_mb']:.0f} MB traced, "
         f"+{sym['rss_growth_mb']:.0f} MB RSS (<= 1 GB)"),
        ("cage step", f"{cage['vertices']} vertices, {cage['parts']} parts", f"{cage['step_ms']:.2f} ms",
         f"<= 5 ms; CPU {cage['step_cpu_ms']:.2f} ms; "
         f"detached cage loss fwd+bwd {cage['detached_loss_ms']:.2f} ms"),
        ("segmentation", f"{seg['faces']} faces" if seg["faces"] else "-",
         f"{seg['seconds']:.2f} s" if seg["seconds"] is not None else "n/a", "<= 10 s"),
    ]
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    for r in rows:
        print("  ".join(f"{c:<{w}}" for c, w in zip(r, widths)))
    if sym["normal_error_deg"] is not None:
        print(f"symmetry: {sym['planes']} plane(s), normal error {sym['normal_error_deg']:.4f} deg")

    meta = {"quick": args.quick, "torch": torch.__version__, "numpy": np.__version__,
            "python": platform.python_version(), "machine": platform.machine(),
            "threads": torch.get_num_threads()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "symmetry": sym, "cage_step": cage,
                                    "segmentation": seg}, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

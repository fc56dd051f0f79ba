"""Speed of the offline reference prior: SDS evaluations (forward + backward to the images) per second.

Setting: a batch of 4 renders at 128², 12 references, pixel and latent space, view-conditioned
and view-agnostic, for several posterior resolutions r and bank sizes (references × (1 + K
augmented copies)). The cost of one evaluation is two matmuls of (B, C·r²) × (C·r², M) plus the
antialiased resize of the renders: it grows with r² · M. Larger r and larger banks make the
posterior sharper and more tolerant of misalignment, at that cost; r = 64 with K = 8 (the
defaults) is the kit's trade-off (target: >= 20 evaluations per second on a 2-core CPU).

    python benchmarks/bench_guidance.py            # full table
    python benchmarks/bench_guidance.py --quick    # one configuration per space, a few repeats

Prints a table and writes benchmarks/results/bench_guidance.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from types import SimpleNamespace

import torch

from geostyle_lab.guidance.reference import ReferenceGuidance

RESULTS = Path(__file__).resolve().parent / "results" / "bench_guidance.json"


def _references(n: int, size: int, generator: torch.Generator) -> torch.Tensor:
    """n RGBA images: random-colour discs of random radius on transparent backgrounds."""
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")
    out = torch.zeros(n, 4, size, size)
    for i in range(n):
        radius = 0.4 + 0.4 * float(torch.rand((), generator=generator))
        disc = ((xx**2 / radius**2 + yy**2 / 0.5) <= 1).float()
        out[i, :3] = torch.rand(3, 1, 1, generator=generator)
        out[i, 3] = disc
    return out


def bench_one(space: str, view_conditioned: bool, resolution: int, num_augment: int, repeats: int) -> dict:
    g = torch.Generator().manual_seed(0)
    from geostyle_lab.guidance.references_io import References

    n_refs = 12
    ref_views = SimpleNamespace(
        azimuth=torch.arange(n_refs) * 360.0 / n_refs, elevation=torch.full((n_refs,), 20.0)
    )
    refs = References(_references(n_refs, 256, g))
    build_start = time.perf_counter()
    guidance = ReferenceGuidance(
        refs,
        ref_views if view_conditioned else None,
        space=space,
        resolution=resolution,
        num_augment=num_augment,
    )
    build_s = time.perf_counter() - build_start
    images = torch.rand(4, 3, 128, 128, generator=g, requires_grad=True)
    views = SimpleNamespace(
        azimuth=torch.rand(4, generator=g) * 360, elevation=10 + 20 * torch.rand(4, generator=g)
    )

    def step():
        images.grad = None
        out = guidance(images, views, generator=g)
        out["sds"].backward()

    for _ in range(3):  # warm-up
        step()
    start = time.perf_counter()
    for _ in range(repeats):
        step()
    elapsed = time.perf_counter() - start
    return {
        "space": space,
        "view_conditioned": view_conditioned,
        "resolution": resolution,
        "num_augment": num_augment,
        "bank": int(guidance.bank.shape[0]),
        "batch": 4,
        "render": 128,
        "references": n_refs,
        "evals_per_s": repeats / elapsed,
        "ms_per_eval": 1000 * elapsed / repeats,
        "build_s": build_s,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one configuration per space, few repeats")
    parser.add_argument("--out", type=Path, default=RESULTS, help="JSON output path")
    args = parser.parse_args(argv)
    if args.quick:
        grid, repeats = [(64, 8)], 10
    else:
        grid, repeats = [(32, 8), (64, 0), (64, 8), (64, 16), (128, 8)], 50
    rows = []
    for resolution, num_augment in grid:
        for space in ("pixel", "latent"):
            for view_conditioned in (False, True):
                rows.append(bench_one(space, view_conditioned, resolution, num_augment, repeats))
    columns = (("space", 7), ("views", 6), ("r", 4), ("K", 3), ("bank", 5), ("evals/s", 9), ("ms/eval", 8))
    header = " ".join(f"{name:>{width}}" for name, width in (*columns, ("build s", 8)))
    print(f"reference prior SDS, batch 4 x 128^2, 12 references, torch threads {torch.get_num_threads()}")
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['space']:>7} {('yes' if r['view_conditioned'] else 'no'):>6} {r['resolution']:>4} "
            f"{r['num_augment']:>3} {r['bank']:>5} {r['evals_per_s']:>9.1f} {r['ms_per_eval']:>8.2f} "
            f"{r['build_s']:>8.2f}"
        )
    meta = {
        "quick": args.quick,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "target_evals_per_s": 20,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "results": rows}, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

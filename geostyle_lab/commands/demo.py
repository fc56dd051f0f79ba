"""``geostyle demo``: the offline demo — a sample table stylized toward a tall, narrow table.

The style references are rendered from another sample mesh (``geostyle references``), with their
views, and the view-conditioned reference prior guides the paper's coarse-to-fine loop on CPU.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import torch

from geostyle_lab.commands import COMMANDS
from geostyle_lab.commands.stylize import add_run_arguments, build_config, print_summary
from geostyle_lab.config import cpu_config
from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.io import save_mesh
from geostyle_lab.geometry.samples import load_sample
from geostyle_lab.guidance.references_io import render_references
from geostyle_lab.run.outputs import prepare_output_dir
from geostyle_lab.run.stylize import stylize


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help=COMMANDS["demo"], description=__doc__)
    p.add_argument("--out", default="demo_output", help="output folder (default: demo_output)")
    p.add_argument("--source", default="table", help="sample name of the source mesh")
    p.add_argument(
        "--style-sample", default="table_tall", help="sample name the references are rendered from"
    )
    p.add_argument("--ref-views", type=int, default=8, help="reference views rendered from the style sample")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (default 1: the run then matches the quality test and BENCHMARKS.md;"
        " float reductions differ between thread counts and the short run amplifies them)",
    )
    add_run_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    if args.threads < 1:

        raise ConfigError(f"--threads must be >= 1, got {args.threads}")
    if args.ref_views < 1:
        raise ConfigError(f"--ref-views must be >= 1, got {args.ref_views}")
    torch.set_num_threads(args.threads)
    t0 = time.time()
    cfg = build_config(args, base=cpu_config())  # every input checked before the folder is made
    source = load_sample(args.source)
    style = load_sample(args.style_sample)
    created = not Path(args.out).exists()
    out = prepare_output_dir(args.out, overwrite=args.overwrite, resume=args.resume)
    try:
        return _demo(args, cfg, source, style, out, t0)
    except BaseException:
        if created and not any((out / "checkpoints").glob("*.pt")):  # nothing worth keeping
            shutil.rmtree(out, ignore_errors=True)
        raise


def _demo(args, cfg, source, style, out: Path, t0: float) -> int:
    style_dir = out / "style"
    if not (style_dir / "views.json").is_file():
        render_references(
            style.mesh,
            n_views=args.ref_views,
            out_dir=style_dir,
            distance=cfg.render.distance,
            fov=cfg.render.fov,
            overwrite=True,
        )
    save_mesh(out / "source.obj", source.mesh)
    cfg = cfg.override({"style": str(style_dir)}, source="demo")
    print(
        f"demo: {args.source} ({source.mesh.num_faces} faces) -> style of {args.style_sample}, "
        f"{cfg.schedule.iters} iterations on {cfg.run.device}"
    )
    result = stylize(
        cfg,
        source.mesh,
        face_labels=source.face_labels,
        out_dir=out,
        overwrite=True,
        resume=args.resume,
        progress=not args.no_progress,
    )
    print_summary(result, out)
    print(f"demo finished in {time.time() - t0:.0f} s")
    return 130 if result.interrupted else 0

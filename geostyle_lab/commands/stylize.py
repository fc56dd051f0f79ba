"""``geostyle stylize``: stylize a mesh toward a style (SDXL + LoRA, or the reference prior)."""

from __future__ import annotations

import argparse
from pathlib import Path

from geostyle_lab.commands import COMMANDS
from geostyle_lab.config import StylizeConfig, configure, preset
from geostyle_lab.metrics import SUMMARY_KEYS as keys
from geostyle_lab.run.stylize import stylize_job

__all__ = ["add_run_arguments", "build_config", "run"]


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by ``stylize`` and ``demo``."""
    p.add_argument(
        "--config", help="YAML config (keys of StylizeConfig, optional 'preset: paper|official|demo|cpu')"
    )
    p.add_argument("--preset", choices=("paper", "official", "demo", "cpu"), help="start from a preset")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key, short or section.key (repeatable), e.g. --set lambda_sym=5 "
        "--set cages.aux_render=glued",
    )
    p.add_argument("--iters", type=int, help="total iterations")
    p.add_argument("--seed", type=int, help="random seed")
    p.add_argument("--device", choices=("cpu", "cuda"), help="device")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="start afresh in a non-empty output folder: the previous run's outputs and checkpoints are "
        "removed, other files kept",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from the newest intact checkpoint of the output folder (same mesh, seed and settings)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def register(subparsers) -> None:
    p = subparsers.add_parser("stylize", help=COMMANDS["stylize"], description=__doc__)
    p.add_argument("--mesh", required=True, help="source mesh (OBJ, PLY, OFF, STL, GLB) or sample:NAME")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--style", help="folder of reference images (views.json for view conditioning)")
    src.add_argument("--lora", help="style LoRA (diffusers safetensors) for SDXL guidance")
    p.add_argument("--model", help="SDXL model folder (diffusers layout) or a repo id in the local HF cache")
    p.add_argument(
        "--encoder", help="approximate encoder from 'geostyle fit-encoder' for this mesh and model"
    )
    p.add_argument("--prompt", help="SDS prompt (default 'A TOK style sculpture')")
    p.add_argument("--text", dest="text_condition", help="text condition replacing 'sculpture', e.g. giraffe")
    parts = p.add_mutually_exclusive_group()
    parts.add_argument("--parts", help="per-face part labels (.npy, PartField format)")
    parts.add_argument("--num-parts", type=int, help="built-in segmentation into K parts")
    p.add_argument("--symmetry", choices=("auto", "on", "off"))
    p.add_argument("--local-parts", help="comma-separated part ids: only their faces move")
    p.add_argument("--out", required=True, help="output folder")
    add_run_arguments(p)
    p.set_defaults(func=run)


def build_config(args, base=None):
    """The config: ``--preset`` (else ``base``, else the paper's defaults), then ``--config`` on
    top of it (a config naming another preset is refused), then explicit flags, then ``--set``;
    the schedule is fitted by :func:`geostyle_lab.config.configure`, as batch jobs are."""

    cfg = base if base is not None else StylizeConfig()
    name = getattr(args, "preset", None)
    if name:
        cfg = preset(name)
    if getattr(args, "config", None):
        cfg = StylizeConfig.from_yaml(args.config, base=cfg, base_name=name)
    flags = {}
    for key in (
        "style",
        "lora",
        "model",
        "encoder",
        "prompt",
        "text_condition",
        "parts",
        "num_parts",
        "symmetry",
        "iters",
        "seed",
        "device",
    ):
        value = getattr(args, key, None)
        if value is not None:
            flags[key] = value
    if getattr(args, "local_parts", None):
        flags["local_parts"] = args.local_parts
    return configure(cfg, (flags, "option"), (args.overrides, "--set"))


def run(args) -> int:
    cfg = build_config(args)
    result = stylize_job(cfg, args.mesh, args.out, overwrite=args.overwrite, resume=args.resume,
                         progress=not args.no_progress)
    print_summary(result, Path(args.out))
    return 130 if result.interrupted else 0


def print_summary(result, out) -> None:
    m = result.metrics
    width = max(len(k) for k in keys)
    for k in keys:
        v = m.get(k)
        print(f"  {k:<{width}}  {v:.4f}" if isinstance(v, float) else f"  {k:<{width}}  {v}")
    state = "interrupted; partial result" if result.interrupted else "done"
    print(f"{state}: results in {out} (stylized mesh, metrics.json, comparison.png, turntable.gif)")

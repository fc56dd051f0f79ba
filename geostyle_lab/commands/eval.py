"""``geostyle eval``: the metrics of metrics.json for a source mesh, a result and a style folder;
with ``--target`` (a mesh whose shape the result should reach) also the target-based metrics:
Chamfer distance result->target and source->target (each mesh normalized: bounding-box centre,
unit diagonal) and roughness against the target's. With ``--fid --inception PATH`` also the
paper's protocol: FID and KID between 16 renders of the result and the style images (the
Inception weights are read from PATH, never downloaded; ``--inception random-init`` uses random
weights of the same architecture, for tests: those numbers are not comparable to published FIDs)."""

from __future__ import annotations

import json

import torch

from geostyle_lab.commands import COMMANDS
from geostyle_lab.errors import ConfigError
from geostyle_lab.evaluation import PROTOCOL_VIEWS, evaluate_protocol
from geostyle_lab.fid import default_inception_path, load_inception, random_inception
from geostyle_lab.geometry.samples import load_source_mesh
from geostyle_lab.guidance.references_io import load_references
from geostyle_lab.run.outputs import json_safe

#: ``--inception`` value that builds a randomly initialized network (offline tests).
RANDOM_INIT = "random-init"


def register(subparsers) -> None:
    p = subparsers.add_parser("eval", help=COMMANDS["eval"], description=__doc__)
    p.add_argument("--source", required=True, help="source mesh, or sample:NAME")
    p.add_argument("--result", required=True, help="stylized mesh (same faces), or sample:NAME")
    p.add_argument("--style", help="reference folder (views.json for view-matched silhouettes)")
    p.add_argument("--target", help="target mesh (or sample:NAME) for chamfer_to_target and roughness")
    p.add_argument("--fid", action="store_true", help="FID and KID of 16 renders against the style images")
    p.add_argument(
        "--inception",
        metavar="PATH",
        help="FID Inception weights: pytorch-fid's pt_inception-2015-12-05 .pth, or the TorchScript "
        "inception-2015-12-05.pt that `make inception` fetches; 'random-init' for tests only",
    )
    p.add_argument(
        "--views", type=int, default=PROTOCOL_VIEWS, help="renders of the result for FID (paper: 16)"
    )
    p.add_argument("--resolution", type=int, default=256, help="side of the renders for FID, in pixels")
    p.add_argument("--seed", type=int, default=0, help="seed of the KID subsets")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def _inception(args):
    if not args.fid:
        return None
    if not args.inception:
        raise ConfigError(
            "--fid needs --inception PATH (a local weights file; nothing is downloaded at run time: "
            f"`make inception` puts one at {default_inception_path()})"
        )
    if not args.style:
        raise ConfigError("--fid needs --style (the images the renders are compared with)")
    if args.inception == RANDOM_INIT:
        return random_inception(args.seed)
    return load_inception(args.inception)


def run(args) -> int:
    src = load_source_mesh(args.source)[0]
    res = load_source_mesh(args.result)[0]
    net = _inception(args)
    refs = load_references(args.style) if args.style else None
    tgt = load_source_mesh(args.target)[0] if args.target else None
    metrics = evaluate_protocol(
        src,
        res,
        refs,
        target=tgt,
        inception=net,
        views=args.views,
        resolution=args.resolution,
        generator=torch.Generator().manual_seed(args.seed),
    )
    metrics = json_safe(metrics)
    if args.json:
        print(json.dumps(metrics, indent=2))
    else:
        width = max(len(k) for k in metrics)
        for k, v in metrics.items():
            print(f"{k:<{width}}  {v:.4f}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    return 0

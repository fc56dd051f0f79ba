"""``geostyle eval``: the metrics of metrics.json for a source mesh, a result and a style folder;
with ``--target`` (a mesh whose shape the result should reach) also the target-based metrics:
Chamfer distance result->target and source->target (each mesh normalized: bounding-box centre,
unit diagonal) and roughness against the target's."""

from __future__ import annotations

import json

from geostyle_lab.commands import COMMANDS
from geostyle_lab.geometry.mesh import normalize
from geostyle_lab.geometry.samples import load_source_mesh
from geostyle_lab.guidance.references_io import load_references
from geostyle_lab.metrics import chamfer_to_target, evaluate, roughness
from geostyle_lab.pipeline import _json_safe


def register(subparsers) -> None:
    p = subparsers.add_parser("eval", help=COMMANDS["eval"], description=__doc__)
    p.add_argument("--source", required=True, help="source mesh, or sample:NAME")
    p.add_argument("--result", required=True, help="stylized mesh (same faces), or sample:NAME")
    p.add_argument("--style", help="reference folder (views.json for view-matched silhouettes)")
    p.add_argument("--target", help="target mesh (or sample:NAME) for chamfer_to_target and roughness")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    src = load_source_mesh(args.source)[0]
    res = load_source_mesh(args.result)[0]

    vs, norm = normalize(src.vertices)
    vr = norm.apply(res.vertices)
    refs = None
    if args.style:

        refs = load_references(args.style)
    metrics = evaluate(vs, src.faces, vr, res.faces, refs)
    metrics["roughness_source"] = roughness(src.vertices, src.faces)
    metrics["roughness_result"] = roughness(res.vertices, res.faces)
    if args.target:
        tgt = load_source_mesh(args.target)[0]
        metrics["chamfer_to_target_source"] = chamfer_to_target(
            src.vertices, src.faces, tgt.vertices, tgt.faces)
        metrics["chamfer_to_target"] = chamfer_to_target(res.vertices, res.faces, tgt.vertices, tgt.faces)
        metrics["chamfer_to_target_ratio"] = metrics["chamfer_to_target"] / max(
            metrics["chamfer_to_target_source"], 1e-12)
        metrics["roughness_target"] = roughness(tgt.vertices, tgt.faces)
        metrics["roughness_ratio"] = metrics["roughness_result"] / max(metrics["roughness_target"], 1e-12)
    metrics = _json_safe(metrics)
    if args.json:
        print(json.dumps(metrics, indent=2))
    else:
        width = max(len(k) for k in metrics)
        for k, v in metrics.items():
            print(f"{k:<{width}}  {v:.4f}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    return 0

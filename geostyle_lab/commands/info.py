"""``geostyle info MESH [--json]``: counts, topology and bounding box of a mesh file.

Topology is computed on the welded mesh (UV seams are not boundaries); see
:func:`geostyle_lab.geometry.mesh.mesh_stats` for the definitions. See notebooks/00_quickstart.ipynb.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings

from geostyle_lab.commands import COMMANDS
from geostyle_lab.geometry.io import load_mesh
from geostyle_lab.geometry.mesh import mesh_stats
from geostyle_lab.geometry.samples import load_source_mesh, sample_name


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "info",
        help=COMMANDS["info"],
        description="Print vertex/face counts, topology (on the welded mesh) and bounding box of a mesh "
        "file (OBJ, PLY, OFF, STL, GLB, GLTF).",
    )
    p.add_argument("mesh", metavar="MESH", help="mesh file, or sample:NAME for a bundled sample")
    p.add_argument("--json", action="store_true", help="print a JSON object instead of a table")
    p.set_defaults(func=run)


def _format(value) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, list):
        return "(" + ", ".join(f"{x:.6g}" for x in value) + ")"
    return str(value)


def format_table(path: str, stats: dict) -> str:
    """The aligned two-column table that ``geostyle info`` prints."""
    rows = [("file", path)] + [(key, _format(value)) for key, value in stats.items()]
    width = max(len(key) for key, _ in rows)
    return "\n".join(f"{key:<{width}}  {value}" for key, value in rows)


def run(args: argparse.Namespace) -> int:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if sample_name(args.mesh) is not None:
            mesh = load_source_mesh(args.mesh)[0]
        else:
            mesh = load_mesh(args.mesh, warn=False)  # the table reports the topology itself
    for w in caught:
        print(f"geostyle info: warning: {w.message}", file=sys.stderr)
    stats = mesh_stats(mesh)
    if args.json:
        print(json.dumps(stats, indent=2))
    else:
        print(format_table(args.mesh, stats))
    return 0

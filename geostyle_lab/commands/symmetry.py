"""``geostyle symmetry``: detect the reflective symmetry planes of a mesh.

    geostyle symmetry MESH [--json] [--mode tolerant|official|paper] [--pair-tol T]
                           [--min-pair-fraction F] [--max-mean-tol M]

MESH is a mesh file or ``sample:NAME``. The vertices are normalized first
(:func:`geostyle_lab.geometry.mesh.normalize`: bounding-box centre at the origin, diagonal 2) and the planes
detected there (:func:`geostyle_lab.geometry.symmetry.detect_symmetry`); every reported ``point`` is mapped
back to the mesh's ORIGINAL coordinates (a point on the plane, the mean of the pair midpoints), the
unit ``normal`` is the same in both frames (normalization is a uniform scale and a translation).
``--json`` prints ``{"planes": [{"normal": [...], "point": [...], "pairs": N, "score": s}, ...]}``
(``pairs``: number of mirror pairs, ``score``: fraction of paired vertices); otherwise a table.
See notebooks/05_symmetry.ipynb.
"""

from __future__ import annotations

import json

import numpy as np

from geostyle_lab.commands import COMMANDS
from geostyle_lab.geometry.mesh import normalize
from geostyle_lab.geometry.samples import load_source_mesh
from geostyle_lab.geometry.symmetry import detect_symmetry


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "symmetry",
        help=COMMANDS["symmetry"],
        description=__doc__.splitlines()[0],
    )
    p.add_argument("mesh", metavar="MESH", help="mesh file (OBJ, PLY, OFF, STL, GLB) or sample:NAME")
    p.add_argument("--json", action="store_true", help="print the planes as JSON")
    p.add_argument("--mode", default="tolerant", choices=("tolerant", "official", "paper"),
                   help="acceptance rule (default tolerant; official: pair tolerance 0.001, >= 10%% paired)")
    p.add_argument("--pair-tol", type=float, default=None,
                   help="largest mirror distance of a pair, relative to the bounding-box diagonal")
    p.add_argument("--min-pair-fraction", type=float, default=None,
                   help="accept a plane when at least this fraction of the vertices pair")
    p.add_argument("--max-mean-tol", type=float, default=None,
                   help="largest mean mirror distance (relative to the diagonal) of an accepted plane")
    p.set_defaults(func=run)


def run(args) -> int:
    mesh = load_source_mesh(args.mesh)[0]
    vertices, normalization = normalize(mesh.vertices)
    planes = detect_symmetry(vertices, mode=args.mode, pair_tol=args.pair_tol,
                             min_pair_fraction=args.min_pair_fraction, max_mean_tol=args.max_mean_tol)
    rows = [
        {
            "normal": [float(x) for x in plane.normal],
            "point": [float(x) for x in normalization.invert(np.asarray(plane.point)[None])[0]],
            "pairs": int(len(plane.pairs)),
            "score": float(plane.score),
        }
        for plane in planes
    ]
    if args.json:
        print(json.dumps({"planes": rows}))
        return 0
    print(f"{args.mesh}: {mesh.num_vertices} vertices, {len(rows)} symmetry plane(s) ({args.mode} rule)")
    if rows:
        print(f"{'#':>2}  {'normal':>26}  {'point (original coordinates)':>32}  {'pairs':>7}  {'score':>6}")
        for k, r in enumerate(rows):
            normal = " ".join(f"{x:8.4f}" for x in r["normal"])
            point = " ".join(f"{x:10.4g}" for x in r["point"])
            print(f"{k:>2}  {normal:>26}  {point:>32}  {r['pairs']:>7}  {r['score']:>6.3f}")
    return 0

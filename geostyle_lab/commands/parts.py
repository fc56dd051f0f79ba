"""``geostyle parts``: segment a mesh into parts, write per-face labels (.npy) and a picture.

    geostyle parts MESH --num-parts K --out labels.npy [--seed 0] [--overwrite]

MESH is a mesh file or ``sample:NAME`` (a procedural sample, see geostyle_lab.geometry.samples). The
labels (F,) int64 follow the face order of the mesh file; a PNG of the coloured parts is written
beside them (labels.npy -> labels.png). Existing files are refused unless --overwrite. Labels
from PartField can be used instead of this segmentation: pass its .npy to ``--parts``.
See notebooks/04_parts_and_cages.ipynb (parts feed the cages).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from geostyle_lab.commands import COMMANDS
from geostyle_lab.errors import ConfigError, write_guard
from geostyle_lab.geometry.parts import save_parts_png, segment_parts
from geostyle_lab.geometry.samples import load_source_mesh


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "parts",
        help=COMMANDS["parts"],
        description=__doc__.splitlines()[0],
    )
    p.add_argument("mesh", metavar="MESH", help="mesh file (OBJ, PLY, OFF, STL, GLB) or sample:NAME")
    p.add_argument("--num-parts", type=int, required=True, help="number of parts K (>= 1)")
    p.add_argument("--out", required=True, help="output labels file (.npy); the PNG goes beside it")
    p.add_argument("--seed", type=int, default=0, help="seed of the segmentation (default 0)")
    p.add_argument("--overwrite", action="store_true", help="replace existing output files")
    p.set_defaults(func=run)


def run(args) -> int:
    out = Path(args.out)
    if out.suffix != ".npy":
        raise ConfigError(f"--out must end in .npy, got {out}")
    png = out.with_suffix(".png")
    for path in (out, png):
        if path.is_dir():
            raise ConfigError(f"{path}: is a folder; --out must name a .npy file")
    if not args.overwrite:
        for path in (out, png):
            if path.exists():
                raise ConfigError(f"{path} exists; pass --overwrite to replace it")
    if args.num_parts < 1:
        raise ConfigError(f"--num-parts must be >= 1, got {args.num_parts}")
    if not out.parent.is_dir():
        raise ConfigError(f"{out.parent}: output folder does not exist")

    mesh = load_source_mesh(args.mesh)[0]
    if args.num_parts > mesh.num_faces:
        raise ConfigError(f"--num-parts ({args.num_parts}) exceeds the mesh's {mesh.num_faces} faces")
    labels = segment_parts(mesh, args.num_parts, seed=args.seed)
    _write_both(out, png, labels, mesh)
    counts = np.bincount(labels, minlength=args.num_parts)
    summary = ", ".join(f"{k}: {int(c)}" for k, c in enumerate(counts))
    print(f"{args.mesh}: {mesh.num_faces} faces in {args.num_parts} parts (faces per part: {summary})")
    print(f"wrote {out} and {png}")
    return 0


def _write_both(out: Path, png: Path, labels: np.ndarray, mesh) -> None:
    """Write the labels and their picture to temporary files beside them, then rename both into
    place: a failed write (a full disk) leaves any earlier ``out`` and ``png`` as they were."""
    tmp_npy = out.with_name(f".{out.name}.tmp{os.getpid()}.npy")
    tmp_png = png.with_name(f".{png.name}.tmp{os.getpid()}.png")
    try:
        with write_guard(out):
            try:
                np.save(tmp_npy, labels)
            except OSError as exc:
                raise OSError(exc.errno, exc.strerror, str(out)) from None
        with write_guard(png):
            try:
                save_parts_png(tmp_png, mesh.vertices, mesh.faces, labels)
            except OSError as exc:
                raise OSError(exc.errno, exc.strerror, str(png)) from None
        with write_guard(out):
            os.replace(tmp_npy, out)
            os.replace(tmp_png, png)
    finally:
        tmp_npy.unlink(missing_ok=True)
        tmp_png.unlink(missing_ok=True)

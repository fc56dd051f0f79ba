"""``geostyle references``: render a style mesh into a reference folder (RGBA PNGs + views.json).

    geostyle references STYLE_MESH --views 8 --out DIR [--res 256] [--elevation 20]
                        [--shading clay|environment|normal] [--overwrite]

STYLE_MESH is a mesh file or a sample name ``sample:quadruped_giraffe``. The folder can be
given to the offline reference prior (``geostyle stylize --style DIR``), which then conditions
on the rendered views. ``--shading`` should be the run's ``render.shading`` (``environment`` for
the ``paper`` and ``official`` presets: the built-in studio light, turned per camera as the run
turns it). See notebooks/01_style_extraction.ipynb.
"""

from __future__ import annotations

from geostyle_lab.commands import COMMANDS
from geostyle_lab.errors import ConfigError
from geostyle_lab.guidance.references_io import render_references

#: Most views one command renders (each is a PNG; more is almost surely a typo).
MAX_VIEWS = 1000


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "references",
        help=COMMANDS["references"],
        description=__doc__.splitlines()[0],
    )
    p.add_argument("style_mesh", metavar="STYLE_MESH", help="mesh file, or sample:NAME")
    p.add_argument("--out", required=True, help="output folder (refused when non-empty unless --overwrite)")
    p.add_argument("--views", type=int, default=8, help="number of turntable views (default 8)")
    p.add_argument("--res", type=int, default=256, help="image resolution in pixels (default 256)")
    p.add_argument("--elevation", type=float, default=20.0, help="camera elevation in degrees (default 20)")
    p.add_argument("--distance", type=float, default=5.0, help="camera distance (default 5)")
    p.add_argument("--fov", type=float, default=30.0, help="vertical field of view in degrees (default 30)")
    p.add_argument(
        "--start", type=float, default=0.0, help="azimuth of the first view in degrees (default 0)"
    )
    p.add_argument("--shading", default="clay", choices=("clay", "environment", "normal"),
                   help="clay (default; the cpu preset), environment (paper, official presets) or normal")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty output folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    if not 1 <= args.views <= MAX_VIEWS:
        raise ConfigError(f"--views must lie in [1, {MAX_VIEWS}], got {args.views}")
    if not 8 <= args.res <= 4096:
        raise ConfigError(f"--res must lie in [8, 4096], got {args.res}")
    refs = render_references(
        args.style_mesh,
        n_views=args.views,
        out_dir=args.out,
        resolution=args.res,
        elevation=args.elevation,
        distance=args.distance,
        fov=args.fov,
        start_azimuth=args.start,
        shading=args.shading,
        overwrite=args.overwrite,
        progress=not args.no_progress,
    )
    print(f"wrote {len(refs)} reference views ({args.res}x{args.res}) and views.json to {args.out}")
    return 0

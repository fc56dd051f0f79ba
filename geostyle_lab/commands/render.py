"""``geostyle render``: turntable pictures of a mesh with the kit's differentiable renderer.

    geostyle render MESH --out DIR [--views 8] [--res 256] [--shading clay|environment|normal]
                         [--elevation 20] [--distance 5] [--fov 30] [--supersample 2]
                         [--background R,G,B] [--device cpu|cuda] [--overwrite]

MESH is a mesh file or ``sample:NAME``. The mesh is normalized first
(:func:`geostyle_lab.geometry.mesh.normalize`: bounding-box centre at the origin, diagonal 2), then
rendered from ``--views`` cameras evenly spaced in azimuth (azimuth 0 = camera on +Z) at a fixed
elevation. Writes ``view_000.png`` ... and an animated ``turntable.gif`` into DIR; an existing
non-empty DIR is refused unless ``--overwrite``. See notebooks/00_quickstart.ipynb.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from tqdm.auto import tqdm

from geostyle_lab.commands import COMMANDS
from geostyle_lab.errors import ConfigError, write_guard
from geostyle_lab.geometry.mesh import normalize
from geostyle_lab.geometry.samples import load_source_mesh
from geostyle_lab.render import Renderer, turntable_views
from geostyle_lab.render.io import save_gif, save_png

#: Most views one command renders (each is a PNG; more is almost surely a typo).
MAX_VIEWS = 1000


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "render",
        help=COMMANDS["render"],
        description=__doc__.splitlines()[0],
    )
    p.add_argument("mesh", metavar="MESH", help="mesh file (OBJ, PLY, OFF, STL, GLB) or sample:NAME")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (refused if non-empty)")
    p.add_argument("--views", type=int, default=8, help="number of turntable views (default 8)")
    p.add_argument("--res", type=int, default=256, help="image side in pixels (default 256)")
    p.add_argument("--shading", default="clay", choices=("clay", "environment", "normal"),
                   help="clay (default), environment (ivory under the built-in studio light, sRGB) or normal")
    p.add_argument("--elevation", type=float, default=20.0, help="camera elevation in degrees (default 20)")
    p.add_argument("--distance", type=float, default=5.0, help="camera distance (default 5)")
    p.add_argument("--fov", type=float, default=30.0, help="vertical field of view in degrees (default 30)")
    p.add_argument("--supersample", type=int, default=2, help="render this many times larger and downsample")
    p.add_argument("--background", default="1,1,1", help="background colour R,G,B in [0, 1] (default white)")
    p.add_argument("--fps", type=float, default=8.0, help="GIF frames per second (default 8)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty DIR, replacing files")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _background(text: str) -> tuple[float, float, float]:
    try:
        rgb = tuple(float(c) for c in text.split(","))
    except ValueError:
        rgb = ()
    if len(rgb) != 3 or not all(0.0 <= c <= 1.0 for c in rgb):
        raise ConfigError(f"--background must be three numbers in [0, 1] like 1,1,1, got {text!r}")
    return rgb


def run(args) -> int:
    if not 1 <= args.views <= MAX_VIEWS:
        raise ConfigError(f"--views must lie in [1, {MAX_VIEWS}], got {args.views}")
    if not (math.isfinite(args.fps) and 0 < args.fps <= 100):
        raise ConfigError(f"--fps must lie in (0, 100], got {args.fps:g}")
    if not (math.isfinite(args.elevation) and -90 <= args.elevation <= 90):
        raise ConfigError(f"--elevation must lie in [-90, 90], got {args.elevation:g}")
    if args.res < 8 or args.res > 4096:
        raise ConfigError(f"--res must lie in [8, 4096], got {args.res}")
    if args.supersample < 1 or args.supersample > 8:
        raise ConfigError(f"--supersample must lie in [1, 8], got {args.supersample}")
    if not (math.isfinite(args.distance) and args.distance > 0) or not 0 < args.fov < 180:
        raise ConfigError("--distance must be > 0 and --fov in (0, 180)")
    background = _background(args.background)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not args.overwrite:
        raise ConfigError(f"{out}: folder exists and is not empty (use --overwrite)")
    try:
        device = torch.device(args.device)
        torch.empty(0, device=device)
    except (RuntimeError, AssertionError) as exc:
        raise ConfigError(f"--device {args.device!r} is not available: {exc}") from None

    mesh = load_source_mesh(args.mesh)[0]
    vertices, _ = normalize(mesh.vertices)
    vertices = torch.as_tensor(vertices, dtype=torch.float32, device=device)
    faces = torch.as_tensor(mesh.faces, dtype=torch.long, device=device)
    views = turntable_views(
        args.views, elevation=args.elevation, distance=args.distance, fov=args.fov, device=device
    )
    renderer = Renderer(args.res, shading=args.shading, background=background, supersample=args.supersample)
    frames = []
    bar = None if args.no_progress else tqdm(total=len(views), desc="render", unit="view", dynamic_ncols=True)
    with torch.no_grad():
        for i in range(0, len(views), 4):
            frames.append(renderer(vertices, faces, views[i : i + 4])["rgb"].cpu())
            if bar is not None:
                bar.update(len(frames[-1]))
    if bar is not None:
        bar.close()
    frames = torch.cat(frames)
    with write_guard(out):
        out.mkdir(parents=True, exist_ok=True)
        for i, frame in enumerate(frames):
            save_png(out / f"view_{i:03d}.png", frame, overwrite=True)
        save_gif(out / "turntable.gif", frames, fps=args.fps, overwrite=True)
    print(f"wrote {len(frames)} views and turntable.gif to {out}")
    return 0

"""``geostyle fit-encoder``: fit the approximate SDXL VAE encoder (4x4 RGB -> latent map) for a mesh.

    geostyle fit-encoder --model PATH --mesh MESH --out FILE [--views 500] [--res 1024] [--device cuda]
                         [--shading clay|environment [--environment FILE]]

Renders random views of the mesh, encodes them with the model's real VAE and solves least squares
for the map (docs/method.md §3). ``--shading`` is the light of the renders (the run's
``render.shading``: the clay material, or the official diffuse ivory under an environment map,
docs/method.md §9); the printed R² per channel says how well a linear map of that look predicts
the VAE (fit once with each to compare). The file records the mesh and model it was fitted for; the stylize
pipeline refuses it for another mesh or model. See notebooks/02_approximate_encoder.ipynb.
"""

from __future__ import annotations

from pathlib import Path

import torch

from geostyle_lab.commands import COMMANDS
from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.io import load_mesh
from geostyle_lab.guidance.encoder import fit_linear_encoder
from geostyle_lab.guidance.sdxl_models import load_sdxl_components, resolve_model_folder
from geostyle_lab.render import Renderer
from geostyle_lab.render.environment import EnvironmentMaterial


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fit-encoder",
        help=COMMANDS["fit-encoder"],
        description=__doc__.splitlines()[0],
    )
    p.add_argument(
        "--model", required=True, help="SDXL model folder (diffusers layout) or id in the local HF cache"
    )
    p.add_argument("--mesh", required=True, help="mesh file (obj, ply, off, stl, glb, ...)")
    p.add_argument(
        "--out", required=True, help="output .safetensors file (refused when it exists unless --overwrite)"
    )
    p.add_argument("--views", type=int, default=500, help="random views to fit on (paper: 500)")
    p.add_argument("--res", type=int, default=1024,
                   help="render resolution fed to the VAE (official code: 1024)")
    p.add_argument("--view-distribution", choices=("kit", "official"), default="kit",
                   help="fitting views: kit (elevation U[10, 30], the optimization's) or official "
                        "(elevation 30 Beta(1, 5), azimuth U[0, 361))")
    p.add_argument("--frame", choices=("diagonal", "largest_side"), default="diagonal",
                   help="normalization the mesh is rendered in (the run's render.frame; "
                        "paper/official presets: largest_side)")
    p.add_argument("--resize", choices=("area", "bilinear_aa"), default="area",
                   help="render -> latent size filter (the run's encoder_resize; presets: bilinear_aa)")
    p.add_argument("--shading", choices=("clay", "environment"), default="clay",
                   help="the renders' light (the run's render.shading; paper/official presets: environment)")
    p.add_argument("--environment", default=None,
                   help="with --shading environment: the map (.hdr, .npy or image; default: built-in light)")
    p.add_argument("--light-rotations", type=int, default=32,
                   help="with --shading environment: fixed turns of the map (render.light_rotations)")
    p.add_argument("--batch-size", type=int, default=4, help="views per VAE call (default 4)")
    p.add_argument("--seed", type=int, default=0, help="seed of the views and VAE samples (default 0)")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    p.set_defaults(func=run)


def run(args) -> int:
    out = Path(args.out)
    if args.views < 1:
        raise ConfigError(f"--views must be >= 1, got {args.views}")
    if args.res < 8 or args.res % 8:
        raise ConfigError(f"--res must be a multiple of 8 (VAE downsampling), got {args.res}")
    if args.batch_size < 1:
        raise ConfigError(f"--batch-size must be >= 1, got {args.batch_size}")
    if out.exists() and not args.overwrite:
        raise ConfigError(f"{out}: exists (use --overwrite to replace it)")
    if out.suffix != ".safetensors":
        raise ConfigError(f"{out}: the output file must end in .safetensors")

    if args.shading == "clay" and args.environment:
        raise ConfigError("--environment needs --shading environment")
    if args.light_rotations < 1:
        raise ConfigError(f"--light-rotations must be >= 1, got {args.light_rotations}")
    renderer = None
    if args.shading == "environment":
        material = EnvironmentMaterial.from_environment(args.environment, args.light_rotations)
        renderer = Renderer(resolution=args.res, shading="environment", environment=material)
    model = resolve_model_folder(args.model)  # fail fast on a bad model folder
    mesh = load_mesh(args.mesh)
    components = load_sdxl_components(model, device=args.device)
    encoder = fit_linear_encoder(
        mesh,
        components,
        n_views=args.views,
        resolution=args.res,
        batch_size=args.batch_size,
        generator=torch.Generator().manual_seed(args.seed),
        progress=True,
        frame=args.frame,
        view_distribution=args.view_distribution,
        resize=args.resize,
        renderer=renderer,
    )
    encoder.save(out, extra={"mesh_file": str(Path(args.mesh).resolve()), "seed": args.seed,
                             "shading": args.shading})
    r2 = ", ".join(f"{x:.3f}" for x in encoder.metadata["r2"])
    print(
        f"wrote {out}: {encoder.latent_channels}x4 map fitted on {args.views} views at {args.res}px, "
        f"{args.shading} shading, R2 per channel {r2}"
    )
    return 0

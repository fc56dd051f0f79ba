"""``geostyle train-style``: DreamBooth LoRA on SDXL from a folder of style images.

    geostyle train-style --model PATH --images DIR --out DIR [--steps 800] [--rank 16] [--resolution 1024]

Writes ``DIR/pytorch_lora_weights.safetensors`` (diffusers format; ``geostyle stylize --lora``
and ``StableDiffusionXLPipeline.load_lora_weights`` load it) and ``DIR/train_config.json``.
Paper settings are the defaults (DESIGN.md §1). See notebooks/01_style_extraction.ipynb.
"""

from __future__ import annotations

from geostyle_lab.commands import COMMANDS
from geostyle_lab.guidance.lora import train_style_lora


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train-style",
        help=COMMANDS["train-style"],
        description=__doc__.splitlines()[0],
    )
    p.add_argument(
        "--model", required=True, help="SDXL model folder (diffusers layout) or id in the local HF cache"
    )
    p.add_argument("--images", required=True, help="folder of style images (png, jpg, webp, ...)")
    p.add_argument("--out", required=True, help="output folder (refused when non-empty unless --overwrite)")
    p.add_argument("--steps", type=int, default=800, help="training steps (paper: 800)")
    p.add_argument("--rank", type=int, default=16, help="LoRA rank (paper: 16)")
    p.add_argument("--resolution", type=int, default=1024, help="training resolution in pixels (SDXL: 1024)")
    p.add_argument("--lr", type=float, default=1e-4, help="learning rate (paper: 1e-4)")
    p.add_argument("--prompt", default="A photo of TOK sculpture", help="instance prompt (paper default)")
    p.add_argument("--batch-size", type=int, default=1, help="images per step (default 1)")
    p.add_argument("--train-text-encoder", action="store_true", help="also train LoRA on both text encoders")
    p.add_argument("--mixed-precision", choices=("no", "fp16", "bf16"), default="no", help="CUDA only")
    p.add_argument("--gradient-checkpointing", action="store_true", help="less memory, slower steps")
    p.add_argument("--random-crop", action="store_true", help="random crops instead of centre crops")
    p.add_argument("--no-flip", action="store_true", help="no random horizontal flips")
    p.add_argument("--checkpoint-every", type=int, default=None, help="also save a checkpoint every N steps")
    p.add_argument("--seed", type=int, default=0, help="seed of all randomness (default 0)")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty output folder")
    p.set_defaults(func=run)


def run(args) -> int:
    result = train_style_lora(
        args.images,
        args.model,
        rank=args.rank,
        steps=args.steps,
        lr=args.lr,
        prompt=args.prompt,
        resolution=args.resolution,
        batch_size=args.batch_size,
        train_text_encoder=args.train_text_encoder,
        mixed_precision=None if args.mixed_precision == "no" else args.mixed_precision,
        gradient_checkpointing=args.gradient_checkpointing,
        center_crop=not args.random_crop,
        random_flip=not args.no_flip,
        checkpoint_every=args.checkpoint_every,
        out_dir=args.out,
        seed=args.seed,
        device=args.device,
        overwrite=args.overwrite,
        progress=True,
    )
    print(f"wrote {result.path} ({args.steps} steps, rank {args.rank}, final loss {result.losses[-1]:.4f})")
    return 0

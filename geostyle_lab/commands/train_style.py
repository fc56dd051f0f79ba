"""``geostyle train-style``: DreamBooth LoRA on SDXL from a folder of style images.

    geostyle train-style --model PATH --images DIR --out DIR [--recipe kit|official] [--steps 800] ...

Writes ``DIR/pytorch_lora_weights.safetensors`` (diffusers format; ``geostyle stylize --lora``
and ``StableDiffusionXLPipeline.load_lora_weights`` load it) and ``DIR/train_config.json``.
Both recipes (:func:`geostyle_lab.config.training_recipe`) have the paper's rank 16, lr 1e-4 and
800 steps; what the paper does not state differs: ``kit`` (default) trains at 1024 px with centre
crops and flips, ``official`` as the authors' ``train.sh``. See docs/method.md (§2) and
notebooks/01_style_extraction.ipynb.
"""

from __future__ import annotations

import dataclasses

from geostyle_lab.commands import COMMANDS
from geostyle_lab.config import TRAINING_RECIPES, StyleTrainingConfig, training_recipe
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
    p.add_argument("--recipe", choices=TRAINING_RECIPES, default="kit",
                   help="kit (1024 px, centre crop, flips, UNet only) or official (the authors' train.sh: "
                        "512 px, random crop, no flips, text-encoder LoRA lr 5e-6 wd 1e-3); "
                        "the flags below override it")
    p.add_argument("--steps", type=int, default=None, help="training steps (paper: 800)")
    p.add_argument("--rank", type=int, default=None, help="LoRA rank (paper: 16)")
    p.add_argument("--resolution", type=int, default=None,
                   help="training resolution in pixels (kit: 1024; official: 512)")
    p.add_argument("--lr", type=float, default=None, help="learning rate (paper: 1e-4)")
    p.add_argument("--prompt", default="A photo of TOK sculpture", help="instance prompt (paper default)")
    p.add_argument("--batch-size", type=int, default=1, help="images per step (default 1)")
    p.add_argument("--train-text-encoder", action="store_true", default=None,
                   help="also train LoRA on both text encoders")
    p.add_argument("--text-encoder-lr", type=float, default=None,
                   help="learning rate of the text-encoder LoRA (official: 5e-6; default: --lr)")
    p.add_argument("--mixed-precision", choices=("no", "fp16", "bf16"), default="no", help="CUDA only")
    p.add_argument("--gradient-checkpointing", action="store_true", help="less memory, slower steps")
    p.add_argument("--random-crop", action="store_true", default=None,
                   help="random crops instead of centre crops")
    p.add_argument("--no-flip", action="store_true", default=None, help="no random horizontal flips")
    p.add_argument("--checkpoint-every", type=int, default=None, help="also save a checkpoint every N steps")
    p.add_argument("--seed", type=int, default=0, help="seed of all randomness (default 0)")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty output folder")
    p.set_defaults(func=run)


def recipe_of(args) -> StyleTrainingConfig:
    """The ``--recipe`` with the explicit flags applied."""
    recipe = training_recipe(args.recipe)
    changes = {k: getattr(args, k) for k in ("steps", "rank", "lr", "resolution", "train_text_encoder",
                                             "text_encoder_lr") if getattr(args, k) is not None}
    if args.random_crop:
        changes["center_crop"] = False
    if args.no_flip:
        changes["random_flip"] = False
    return dataclasses.replace(recipe, **changes)


def run(args) -> int:
    recipe = recipe_of(args)
    result = train_style_lora(
        args.images,
        args.model,
        **recipe.kwargs(),
        prompt=args.prompt,
        batch_size=args.batch_size,
        mixed_precision=None if args.mixed_precision == "no" else args.mixed_precision,
        gradient_checkpointing=args.gradient_checkpointing,
        checkpoint_every=args.checkpoint_every,
        out_dir=args.out,
        seed=args.seed,
        device=args.device,
        overwrite=args.overwrite,
        progress=True,
    )
    print(f"wrote {result.path} ({recipe.steps} steps, rank {recipe.rank}, "
          f"final loss {result.losses[-1]:.4f})")
    return 0

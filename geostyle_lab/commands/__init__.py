"""Sub-commands of the ``geostyle`` command line, one module each.

Each module defines ``register(subparsers)``, which adds its parser (with the one line of
:data:`COMMANDS`) and sets ``func=run``, where ``run(args) -> int`` returns the exit code. A module
imports what it needs at its top; the CLI imports only the module of the command that runs (or
whose ``--help`` is asked for), so ``geostyle --help`` stays fast.
"""

#: Command name -> its one line in ``geostyle --help``, in that order (module: the name with "_").
COMMANDS = {
    "info": "print vertex/face counts, topology and bounding box of a mesh",
    "render": "render turntable PNGs and a GIF of a mesh",
    "parts": "segment a mesh into K connected parts (labels .npy + PNG)",
    "symmetry": "detect reflective symmetry planes of a mesh",
    "references": "render a style mesh into reference images + views.json",
    "fit-encoder": "fit the approximate SDXL VAE encoder for a mesh",
    "train-style": "train a style LoRA (DreamBooth) on SDXL from style images",
    "stylize": "stylize a mesh toward a style",
    "demo": "offline demo on CPU (a few minutes)",
    "eval": "evaluate a stylized mesh",
    "batch": "run a manifest of stylization jobs on Ray",
}

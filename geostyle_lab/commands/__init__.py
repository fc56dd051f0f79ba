"""Sub-commands of the ``geostyle`` command line, one module each.

Each module defines ``register(subparsers)`` which adds its parser and sets
``func=run`` where ``run(args) -> int`` returns the exit code. Heavy imports happen inside
``run`` so that ``geostyle --help`` stays fast.
"""

"""The notebooks' problem size (``GEOSTYLE_NB_SIZE`` = ``ci`` | ``full``) and their first cell."""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping

import numpy as np
import torch

from geostyle_lab.errors import ConfigError

ENV_SIZE = "GEOSTYLE_NB_SIZE"
SIZES = ("ci", "full")


def notebook_size(environ: Mapping[str, str] | None = None) -> str:
    """``ci`` or ``full`` from ``GEOSTYLE_NB_SIZE`` (default ``ci``; case and spaces ignored)."""
    env = os.environ if environ is None else environ
    value = str(env.get(ENV_SIZE, "") or "").strip().lower() or "ci"
    if value not in SIZES:
        raise ConfigError(f"{ENV_SIZE}={env.get(ENV_SIZE)!r}: expected one of {', '.join(SIZES)}")
    return value


def by_size(ci, full, size: str | None = None):
    """``ci`` in CI size, ``full`` in full size (``size`` default: :func:`notebook_size`)."""
    size = notebook_size() if size is None else size
    if size not in SIZES:
        raise ConfigError(f"size {size!r}: expected one of {', '.join(SIZES)}")
    return ci if size == "ci" else full


def setup_notebook(seed: int = 0) -> str:
    """The first cell of every notebook: seeds, quiet warnings, off-screen matplotlib; returns the size.

    Seeds torch's and numpy's *global* generators only as a safety net: the kit itself takes
    explicit generators everywhere.
    """
    torch.manual_seed(seed)
    np.random.seed(seed)  # noqa: NPY002 (the legacy global generator, for user code in cells)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.filterwarnings("ignore", category=FutureWarning)
    warnings.filterwarnings("ignore", message=".*TypedStorage.*")
    return notebook_size()

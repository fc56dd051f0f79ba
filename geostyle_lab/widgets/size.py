"""The notebooks' problem size (``GEOSTYLE_NB_SIZE`` = ``cpu`` | ``ci`` | ``full``) and their first cell.

- ``cpu`` (the default): the real thing on a laptop — the ``cpu`` preset (or the preset a notebook
  is about) cut to about a minute per run on 2 cores, with a progress bar;
- ``ci``: the miniature CI runs (``make test``, ``make notebooks``, the browser test set it): a few
  seconds per run, enough to exercise every cell, not to see a result. The outputs stored in the
  notebooks are those of this size;
- ``full``: the full preset (the paper's on SDXL with ``GEOSTYLE_SDXL_MODEL``; a GPU).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping

import numpy as np
import torch

from geostyle_lab.errors import ConfigError

ENV_SIZE = "GEOSTYLE_NB_SIZE"
SIZES = ("cpu", "ci", "full")
DEFAULT_SIZE = "cpu"
_AS_CI = object()


def notebook_size(environ: Mapping[str, str] | None = None) -> str:
    """``cpu``, ``ci`` or ``full`` from ``GEOSTYLE_NB_SIZE`` (default ``cpu``; case and spaces ignored)."""
    env = os.environ if environ is None else environ
    value = str(env.get(ENV_SIZE, "") or "").strip().lower() or DEFAULT_SIZE
    if value not in SIZES:
        raise ConfigError(f"{ENV_SIZE}={env.get(ENV_SIZE)!r}: expected one of {', '.join(SIZES)}")
    return value


def by_size(ci, full, size: str | None = None, *, cpu=_AS_CI):
    """``ci`` in CI size, ``full`` in full size, ``cpu`` in the default size (``size`` default:
    :func:`notebook_size`). Without ``cpu`` the default size takes the CI value: the cheap steps of
    a notebook (a fit, a detection) are the same on a laptop as in CI."""
    size = notebook_size() if size is None else size
    if size not in SIZES:
        raise ConfigError(f"size {size!r}: expected one of {', '.join(SIZES)}")
    if size == "cpu":
        return ci if cpu is _AS_CI else cpu
    return ci if size == "ci" else full


def setup_notebook(seed: int = 0) -> str:
    """The first cell of every notebook: seeds, quiet warnings, off-screen matplotlib; returns the size.

    Seeds torch's and numpy's *global* generators only as a safety net: the kit itself takes
    explicit generators everywhere. Except in ``full`` size, torch runs on one thread (the ``cpu``
    preset's runs are measured, and reproducible, on one; see ``geostyle demo --threads``).
    """
    torch.manual_seed(seed)
    np.random.seed(seed)  # noqa: NPY002 (the legacy global generator, for user code in cells)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.filterwarnings("ignore", category=FutureWarning)
    warnings.filterwarnings("ignore", message=".*TypedStorage.*")
    size = notebook_size()
    if size != "full":
        torch.set_num_threads(1)
    return size

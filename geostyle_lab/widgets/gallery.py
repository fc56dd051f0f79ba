"""The quality benchmark's stored results in a notebook: gallery rows and their numbers (07).

``benchmarks/bench_quality.py`` writes ``benchmarks/results/quality{suffix}.json`` (every run) and
``quality_gallery{suffix}.png`` (one row of tiles per benchmark row and pair: source, one tile per
seed, target). These helpers read them back; in an installed package without the repository's
``benchmarks/`` folder they return None (a notebook then says so and goes on).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

RESULTS_DIR = Path(__file__).resolve().parents[2] / "benchmarks" / "results"


def stored_runs(suffix: str = "", pairs: Sequence[str] | None = None, *, folder: Path | None = None):
    """The runs of ``quality{suffix}.json`` (dicts: ``row``, ``pair``, ``seed``, ``chamfer_ratio``,
    ``affine_ratio``, ...), only those of ``pairs`` when given; None when the file is not there."""
    path = (folder or RESULTS_DIR) / f"quality{suffix}.json"
    if not path.is_file():
        return None
    runs = json.loads(path.read_text())["runs"]
    return [r for r in runs if pairs is None or r["pair"] in pairs]


def gallery_rows(suffix: str = "", pairs: Sequence[str] | None = None, *, folder: Path | None = None):
    """The rows of ``quality_gallery{suffix}.png`` for ``pairs`` (default all), ``(H, W, 3)``
    uint8, in the benchmark's order; None when the gallery or its JSON is not there.

    The gallery holds one block of equal height per (row, pair) of the JSON, in the order run.
    """
    folder = folder or RESULTS_DIR
    path = folder / f"quality_gallery{suffix}.png"
    runs = stored_runs(suffix, folder=folder)
    if runs is None or not path.is_file():
        return None
    image = np.asarray(Image.open(path).convert("RGB"))
    blocks = list(dict.fromkeys((r["row"], r["pair"]) for r in runs))
    height = image.shape[0] // len(blocks)
    keep = [k for k, (_, pair) in enumerate(blocks) if pairs is None or pair in pairs]
    if not keep:
        return None
    return np.concatenate([image[k * height:(k + 1) * height] for k in keep], axis=0)

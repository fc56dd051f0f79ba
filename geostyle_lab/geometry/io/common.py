"""Helpers the format modules share: the reader error, polygon fans, number tables, float text,
the seam-split warning."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from geostyle_lab.geometry.mesh import (
    GeoStyleWarning,
    Mesh,
)


class _Bad(Exception):
    """Raised inside readers with a message that :func:`load_mesh` prefixes with the file name."""


def _fan(sizes: np.ndarray) -> np.ndarray:
    """Fan triangulation of polygons given by corner counts: (T, 3) indices into the flat corners.

    A polygon with corners c0..c(n-1) becomes (c0, c1, c2), (c0, c2, c3), ..., in place.
    """
    sizes = np.asarray(sizes, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    ntri = sizes - 2
    poly = np.repeat(np.arange(len(sizes)), ntri)
    tri_start = np.concatenate([[0], np.cumsum(ntri)[:-1]]).astype(np.int64)
    k = np.arange(int(ntri.sum())) - tri_start[poly]
    base = starts[poly]
    return np.stack([base, base + k + 1, base + k + 2], axis=1)


def _triangle_starts(sizes: np.ndarray) -> np.ndarray:
    """First triangle of each polygon after :func:`_fan` (length P + 1)."""
    return np.concatenate([[0], np.cumsum(np.asarray(sizes, dtype=np.int64) - 2)])


def _number_table(rows: list[str], what: str, lineno: Callable[[int], int]) -> tuple[np.ndarray, np.ndarray]:
    """Whitespace-separated numbers of each row: ((n, w_max) float64 NaN-padded, widths (n,)).

    Uniform rows go through numpy's C parser; ragged rows or a bad number take the slow path, whose
    errors name the line (``lineno(i)`` gives the file line of row ``i``).
    """
    if not rows:
        return np.zeros((0, 0)), np.zeros(0, dtype=np.int64)
    try:
        table = np.loadtxt(rows, dtype=np.float64, ndmin=2, comments=None)
        if table.shape[0] == len(rows):
            return table, np.full(len(rows), table.shape[1], dtype=np.int64)
    except ValueError:
        pass
    tokens = [r.split() for r in rows]
    widths = np.fromiter(map(len, tokens), dtype=np.int64, count=len(tokens))
    table = np.full((len(rows), int(widths.max())), np.nan)
    for w in np.unique(widths[widths > 0]):
        idx = np.flatnonzero(widths == w)
        try:
            table[idx, :w] = np.array([tokens[i] for i in idx], dtype=np.float64).reshape(len(idx), w)
        except ValueError:
            for i in idx:
                try:
                    [float(t) for t in tokens[i]]
                except ValueError:
                    text = rows[i].strip()
                    raise _Bad(f"line {lineno(i)}: cannot read {what} {text!r} as numbers") from None
            raise
    return table, widths


def _require_width(widths: np.ndarray, need: int, what: str, lineno: Callable[[int], int]) -> None:
    if len(widths) and widths.min() < need:
        i = int(np.argmin(widths))
        raise _Bad(f"line {lineno(i)}: {what} needs {need} numbers, got {widths[i]}")


def _float_lines(prefix: str, values: np.ndarray) -> list[str]:
    # repr gives the shortest text that reads back to the identical float64.
    return [prefix + " ".join(map(repr, row)) for row in values.tolist()]


def _warn_split(mesh: Mesh, index: np.ndarray, fmt: str, path: Path) -> None:
    if len(index) != mesh.num_vertices:
        warnings.warn(
            f"{path.name}: {fmt} stores UVs and normals per vertex, so the {mesh.num_vertices} vertices "
            f"were split at seams into {len(index)}; save as .obj to keep the original vertex layout",
            GeoStyleWarning,
            stacklevel=5,
        )

"""Pictures with the kit's renderer and matplotlib, and the rounded numbers of checked cells."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib
import numpy as np
import torch

from geostyle_lab.method.objective import TERM_NAMES, cage_weight
from geostyle_lab.viz import turntable_images


def _pyplot():
    """``matplotlib.pyplot``, imported on first use and only here.

    Lazy because importing pyplot fixes the process's backend: it comes after the check, so that
    in IPython the notebook's own (inline) backend is kept and elsewhere (scripts, tests) Agg is
    chosen first and no window opens. The kit's other figures do not use pyplot at all.
    """
    if not _in_ipython():
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def import_ipython():
    """``IPython``, with ``IPython.display`` loaded; imported on first use and only here.

    Lazy because IPython comes with Jupyter (the notebooks extra), while the figures and panels
    also run headless in plain Python (tests, scripts) where it may be missing: an ImportError
    then, which :func:`_in_ipython` turns into False.
    """
    import IPython
    import IPython.display

    return IPython


def _in_ipython() -> bool:
    """True in an IPython shell or a Jupyter kernel (False where IPython is not installed)."""
    try:
        ipython = import_ipython()
    except ImportError:
        return False
    return ipython.get_ipython() is not None


def turntable_figure(
    rows: Mapping[str, tuple],
    *,
    frames: int = 4,
    resolution: int = 128,
    elevation: float = 20.0,
    references=None,
):
    """A matplotlib figure: one row of ``frames`` turntable renders per ``name -> (vertices, faces)``.

    Rendered with the kit's renderer (:func:`geostyle_lab.viz.turntable_images`); ``references``
    (a :class:`~geostyle_lab.guidance.references_io.References`) adds a row of style images.
    """

    plt = _pyplot()
    strips = {
        name: turntable_images(v, f, frames=frames, resolution=resolution, elevation=elevation)
        for name, (v, f) in rows.items()
    }
    if references is not None:
        strips["references"] = reference_tiles(references, frames, resolution)
    fig, axes = plt.subplots(len(strips), 1, figsize=(1.6 * frames, 1.75 * len(strips)), squeeze=False)
    for ax, (name, imgs) in zip(axes[:, 0], strips.items()):
        ax.imshow(np.concatenate(list(imgs), axis=1))
        ax.set_ylabel(name, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    return fig


def reference_tiles(references, count: int, resolution: int) -> np.ndarray:
    """``(count, R, R, 3)`` uint8 reference images composited on white (blank tiles pad)."""
    imgs = torch.as_tensor(references.images)[:count].float()
    rgb = imgs[:, :3] * imgs[:, 3:4] + (1 - imgs[:, 3:4])
    rgb = torch.nn.functional.interpolate(rgb, size=(resolution, resolution), mode="area")
    tiles = (rgb.clamp(0, 1).permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
    if len(tiles) < count:
        tiles = np.concatenate(
            [tiles, np.full((count - len(tiles), resolution, resolution, 3), 255, np.uint8)]
        )
    return tiles


def image_grid_figure(
    images: Mapping[str, Any],
    *,
    cols: int | None = None,
    size: float = 1.8,
    cmap: str | None = None,
    height: float | None = None,
):
    """A matplotlib figure of named images (``(H, W)``, ``(H, W, 3)`` or ``(3, H, W)`` arrays/tensors),
    one titled panel each (for one tiled array of images see :func:`geostyle_lab.render.io.image_grid`).

    ``size``: inches per panel, across; ``height``: inches per row (default ``size``; less for wide
    images)."""
    plt = _pyplot()
    n = len(images)
    cols = cols or n
    rows = math.ceil(n / cols)
    height = size if height is None else height
    fig, axes = plt.subplots(rows, cols, figsize=(size * cols, height * rows + 0.3), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (name, img) in zip(axes.ravel(), images.items()):
        a = _numpy(img, None)
        if a.ndim == 3 and a.shape[0] in (1, 3, 4) and a.shape[-1] not in (3, 4):
            a = np.moveaxis(a, 0, -1)
        if a.ndim == 3 and a.shape[-1] == 1:
            a = a[..., 0]
        ax.imshow(np.clip(a, 0, 1) if a.dtype.kind == "f" and a.ndim == 3 else a, cmap=cmap)
        ax.set_title(name, fontsize=9)
    fig.tight_layout()
    return fig


def plot_schedule(cfg, ax=None):
    """λ6(t) and the coarse / fine stages of a config against the iteration (matplotlib Axes)."""
    plt = _pyplot()
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 2.4))
    its = np.arange(cfg.schedule.iters)
    lam = np.array([cage_weight(cfg, int(i)) for i in its])
    ax.plot(its, lam, lw=1.5, label=r"$\lambda_6(t)$ (cage)")
    end = cfg.schedule.cage_end
    if end > 0:
        ax.axvspan(0, end, color="tab:orange", alpha=0.12, label="aux (cage) steps")
    ax.axvline(end, color="k", ls="--", lw=0.8)
    ax.set_xlabel("iteration")
    ax.set_ylabel(r"$\lambda_6$")
    sched = cfg.schedule
    ax.set_title(f"schedule={sched.kind}: coarse [0, {end}), fine [{end}, {sched.iters})", fontsize=9)
    ax.legend(fontsize=8, loc="upper right")
    return ax


def plot_history(
    history: Sequence[Mapping],
    keys: Sequence[str] = TERM_NAMES,
    cage_end: int | None = None,
):
    """Loss terms of a run against the iteration, one panel each (only the terms present)."""
    plt = _pyplot()
    keys = [k for k in keys if any(k in h for h in history)]
    fig, axes = plt.subplots(1, max(len(keys), 1), figsize=(2.6 * max(len(keys), 1), 2.2), squeeze=False)
    for ax, key in zip(axes[0], keys):
        pts = [(h["iteration"], h[key]) for h in history if key in h]
        ax.plot(*zip(*pts), lw=1)
        ax.set_title(key, fontsize=9)
        ax.set_xlabel("iteration", fontsize=8)
        if cage_end:
            ax.axvline(cage_end, color="k", ls="--", lw=0.8)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------------------------
# rounded numbers for checked cells
# --------------------------------------------------------------------------------------------
def rounded(x, sig: int = 3):
    """``x`` rounded to ``sig`` significant digits (floats, tensors, arrays, dicts, lists; recursive).

    Checked notebook cells print only rounded numbers, so that their output is the same on
    every re-execution; ``-0.0`` prints as ``0.0``.
    """
    if isinstance(x, Mapping):
        return {k: rounded(v, sig) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return type(x)(rounded(v, sig) for v in x)
    if torch.is_tensor(x):
        x = x.detach().cpu().numpy()
    if isinstance(x, np.ndarray):
        if x.ndim == 0:
            return rounded(x.item(), sig)
        return [rounded(v, sig) for v in x.tolist()]
    if isinstance(x, bool | np.bool_) or x is None or isinstance(x, str):
        return x
    if isinstance(x, int | np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        v = float(x)
        if not math.isfinite(v) or v == 0:
            return 0.0 if v == 0 else v
        digits = sig - 1 - math.floor(math.log10(abs(v)))
        r = round(v, digits)
        return 0.0 if r == 0 else float(f"{r:.{max(sig, 1)}g}")
    return x


def metrics_table(
    rows: Mapping[str, Mapping],
    keys: Sequence[str] | None = None,
    sig: int = 3,
    labels: Mapping[str, str] | None = None,
) -> str:
    """A fixed-width text table: one row per run, one column per metric, values rounded.

    ``labels`` renames columns (metric key -> header)."""
    keys = list(keys) if keys is not None else sorted({k for r in rows.values() for k in r})
    cells = [["run", *[(labels or {}).get(k, k) for k in keys]]]
    for name, r in rows.items():
        cells.append([name, *[_cell(r.get(k), sig) for k in keys]])
    widths = [max(len(row[i]) for row in cells) for i in range(len(cells[0]))]
    lines = [
        "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
        for row in cells
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _cell(value, sig: int) -> str:
    if value is None:
        return "-"
    v = rounded(value, sig)
    return f"{v:g}" if isinstance(v, float) else str(v)


def _numpy(x, dtype) -> np.ndarray:
    if torch.is_tensor(x):
        x = x.detach().cpu().numpy()
    return np.asarray(x) if dtype is None else np.asarray(x, dtype=dtype)

"""Pictures of a run: turntable strips and GIFs with the kit's renderer, loss curves, grids.

Everything renders offline with :class:`geostyle_lab.render.Renderer` (no OpenGL) and writes with
matplotlib / imageio. 3D interactive views for notebooks live in :mod:`geostyle_lab.widgets`.
See notebooks/00_quickstart.ipynb.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch


def _as_tensors(vertices, faces) -> tuple[torch.Tensor, torch.Tensor]:
    v = (
        torch.as_tensor(np.asarray(vertices) if not torch.is_tensor(vertices) else vertices)
        .detach()
        .float()
        .cpu()
    )
    f = torch.as_tensor(np.asarray(faces) if not torch.is_tensor(faces) else faces).long().cpu()
    return v, f


@torch.no_grad()
def turntable_images(
    vertices, faces, *, frames: int = 8, resolution: int = 192, elevation: float = 20.0, shading: str = "clay"
) -> np.ndarray:
    """``(frames, H, W, 3)`` uint8 renders around the vertical axis (normalized frame)."""
    from geostyle_lab.render import Renderer, turntable_views

    v, f = _as_tensors(vertices, faces)
    renderer = Renderer(resolution=resolution, sigma=0.0, shading=shading)
    views = turntable_views(frames, elevation=elevation)
    rgb = renderer(v, f, views)["rgb"].clamp(0, 1)
    return (rgb.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)


def render_turntable_strip(
    vertices, faces, path: str | Path, *, frames: int = 4, resolution: int = 192
) -> Path:
    """A PNG with ``frames`` views side by side."""
    from PIL import Image

    imgs = turntable_images(vertices, faces, frames=frames, resolution=resolution)
    Image.fromarray(np.concatenate(list(imgs), axis=1)).save(path)
    return Path(path)


def save_turntable_gif(vertices, faces, path: str | Path, *, frames: int = 24, resolution: int = 192) -> Path:
    """An animated GIF turning once around the mesh."""
    import imageio.v3 as iio

    imgs = turntable_images(vertices, faces, frames=frames, resolution=resolution)
    iio.imwrite(path, imgs, duration=80, loop=0)
    return Path(path)


def plot_loss_curves(history: Sequence[dict], path: str | Path | None = None, *, cage_end: int | None = None):
    """Loss terms against iterations, one panel each, the coarse/fine boundary dashed."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    keys = [
        k
        for k in ("sds", "aux_sds", "reg", "sym", "aux_sym", "cage", "total")
        if any(k in h for h in history)
    ]
    fig, axes = plt.subplots(1, max(len(keys), 1), figsize=(3.2 * max(len(keys), 1), 2.6), squeeze=False)
    for ax, key in zip(axes[0], keys):
        its = [h["iteration"] for h in history if key in h]
        vals = [h[key] for h in history if key in h]
        ax.plot(its, vals, lw=1)
        ax.set_title(key)
        ax.set_xlabel("iteration")
        if cage_end:
            ax.axvline(cage_end, color="k", ls="--", lw=0.8)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=100)
        plt.close(fig)
    return fig


def save_comparison_grid(
    source_vertices,
    result_vertices,
    faces,
    path: str | Path,
    *,
    references=None,
    frames: int = 4,
    resolution: int = 160,
) -> Path:
    """Rows labelled on the left: source, result, and (when given) up to ``frames`` references."""
    from PIL import Image, ImageDraw

    rows = [
        np.concatenate(
            list(turntable_images(source_vertices, faces, frames=frames, resolution=resolution)), axis=1
        ),
        np.concatenate(
            list(turntable_images(result_vertices, faces, frames=frames, resolution=resolution)), axis=1
        ),
    ]
    names = ["source", "result"]
    if references is not None:
        imgs = torch.as_tensor(references.images)[:frames].float()
        rgb, alpha = imgs[:, :3], imgs[:, 3:4]
        rgb = rgb * alpha + (1 - alpha)  # on white
        rgb = torch.nn.functional.interpolate(rgb, size=(resolution, resolution), mode="area")
        tiles = list((rgb.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8))
        while len(tiles) < frames:
            tiles.append(np.full_like(tiles[0], 255))
        rows.append(np.concatenate(tiles, axis=1))
        names.append("references")
    margin = 96
    labelled = []
    for name, row in zip(names, rows):
        column = Image.new("RGB", (margin, row.shape[0]), (255, 255, 255))
        ImageDraw.Draw(column).text((8, row.shape[0] // 2 - 6), name, fill=(40, 40, 40))
        labelled.append(np.concatenate([np.asarray(column), row], axis=1))
    rows = labelled
    Image.fromarray(np.concatenate(rows, axis=0)).save(path)
    return Path(path)

"""Save renders: PNG images, image grids and animated GIF turntables (Pillow / imageio).

Images are tensors or arrays in [0, 1] (values outside are clipped), either ``(3|4, H, W)`` /
``(1, H, W)`` (channels first, the renderer's layout) or ``(H, W, 3|4)`` / ``(H, W)``; a batch
is ``(B, C, H, W)``. Nothing here overwrites an existing file unless ``overwrite=True``.

See notebooks/00_quickstart.ipynb.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from geostyle_lab.errors import ConfigError, ShapeError

__all__ = ["image_grid", "save_gif", "save_png", "to_uint8"]


def to_uint8(image) -> np.ndarray:
    """``(H, W, C)`` (or ``(H, W)``) uint8 array of an image in [0, 1], channels first or last."""
    if isinstance(image, torch.Tensor):
        image = image.detach().float().cpu().numpy()
    arr = np.asarray(image)
    if arr.dtype == np.uint8:
        out = arr
    else:
        out = np.round(np.clip(np.nan_to_num(arr.astype(np.float64)), 0.0, 1.0) * 255.0).astype(np.uint8)
    if out.ndim == 3 and out.shape[0] in (1, 3, 4) and out.shape[-1] not in (1, 3, 4):
        out = np.moveaxis(out, 0, -1)
    if out.ndim == 3 and out.shape[-1] == 1:
        out = out[..., 0]
    if out.ndim not in (2, 3) or (out.ndim == 3 and out.shape[-1] not in (3, 4)):
        raise ShapeError(f"image must be (C, H, W) or (H, W, C) with C in 1, 3, 4, got {arr.shape}")
    return out


def _check_target(path: Path, overwrite: bool) -> Path:
    path = Path(path)
    if path.exists() and not overwrite:
        raise ConfigError(f"{path}: file exists (pass overwrite=True to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def save_png(path: str | Path, image, *, overwrite: bool = False) -> Path:
    """Write one image (see the module docstring for layouts) as a PNG; returns the path."""
    path = _check_target(Path(path), overwrite)
    Image.fromarray(to_uint8(image)).save(path, format="PNG")
    return path


def image_grid(images, nrow: int | None = None, pad: int = 0, fill: float = 1.0) -> np.ndarray:
    """Tile ``(B, C, H, W)`` images (or a sequence of images) into one ``(H', W', C)`` uint8 grid.

    ``nrow``: images per row (default: all in one row).
    """
    frames = [to_uint8(im) for im in (images if not isinstance(images, torch.Tensor) else images.unbind(0))]
    if not frames:
        raise ConfigError("image_grid needs at least one image")
    frames = [f if f.ndim == 3 else np.repeat(f[..., None], 3, -1) for f in frames]
    channels = max(f.shape[-1] for f in frames)
    frames = [
        f if f.shape[-1] == channels else np.concatenate([f, np.full_like(f[..., :1], 255)], -1)
        for f in frames
    ]
    h, w = frames[0].shape[:2]
    if any(f.shape[:2] != (h, w) for f in frames):
        raise ConfigError("image_grid images must share one size")
    nrow = len(frames) if nrow is None else max(1, int(nrow))
    ncol_rows = -(-len(frames) // nrow)
    value = int(round(np.clip(fill, 0, 1) * 255))
    grid = np.full((ncol_rows * (h + pad) - pad, nrow * (w + pad) - pad, channels), value, dtype=np.uint8)
    for i, f in enumerate(frames):
        r, c = divmod(i, nrow)
        grid[r * (h + pad) : r * (h + pad) + h, c * (w + pad) : c * (w + pad) + w] = f
    return grid


def save_gif(
    path: str | Path,
    frames: Sequence | torch.Tensor,
    *,
    fps: float = 12.0,
    loop: int = 0,
    overwrite: bool = False,
) -> Path:
    """Write ``frames`` (``(N, C, H, W)`` or a sequence of images) as an animated GIF (``loop=0``:
    forever); returns the path."""
    path = _check_target(Path(path), overwrite)
    images = [to_uint8(f) for f in (frames.unbind(0) if isinstance(frames, torch.Tensor) else frames)]
    if not images:
        raise ConfigError("save_gif needs at least one frame")
    pil = [Image.fromarray(im).convert("RGB") for im in images]
    duration = max(1, int(round(1000.0 / fps)))
    pil[0].save(path, format="GIF", save_all=True, append_images=pil[1:], duration=duration, loop=loop)
    return path

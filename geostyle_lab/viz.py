"""Pictures of a run: turntable strips and GIFs with the kit's renderer, loss curves, grids.

Everything renders offline with :class:`geostyle_lab.render.Renderer` (no OpenGL) and writes with
matplotlib / imageio. 3D interactive views for notebooks live in :mod:`geostyle_lab.widgets`.
See notebooks/00_quickstart.ipynb.
"""

from __future__ import annotations

import base64
import hashlib
import html
import io
import json
from collections.abc import Sequence
from pathlib import Path

import imageio.v3 as iio
import matplotlib
import matplotlib.colors as mcolors
import numpy as np
import torch
from matplotlib.figure import Figure
from PIL import Image, ImageDraw

from geostyle_lab.method.objective import TERM_NAMES
from geostyle_lab.render import Renderer, turntable_views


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

    v, f = _as_tensors(vertices, faces)
    renderer = Renderer(resolution=resolution, sigma=0.0, shading=shading)
    views = turntable_views(frames, elevation=elevation)
    rgb = renderer(v, f, views)["rgb"].clamp(0, 1)
    return (rgb.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)


def render_turntable_strip(
    vertices, faces, path: str | Path, *, frames: int = 4, resolution: int = 192
) -> Path:
    """A PNG with ``frames`` views side by side."""
    imgs = turntable_images(vertices, faces, frames=frames, resolution=resolution)
    Image.fromarray(np.concatenate(list(imgs), axis=1)).save(path)
    return Path(path)


def save_turntable_gif(vertices, faces, path: str | Path, *, frames: int = 24, resolution: int = 192) -> Path:
    """An animated GIF turning once around the mesh."""
    imgs = turntable_images(vertices, faces, frames=frames, resolution=resolution)
    iio.imwrite(path, imgs, duration=80, loop=0)
    return Path(path)


def plot_loss_curves(
    history: Sequence[dict], path: str | Path | None = None, *, cage_end: int | None = None
) -> Figure:
    """Loss terms against iterations, one panel each, the coarse/fine boundary dashed; written to
    ``path`` when given.

    The figure is a :class:`matplotlib.figure.Figure` of its own, not pyplot's: drawing it chooses
    no backend and changes none (a notebook keeps its inline backend) and leaves no figure open.
    """
    keys = [k for k in (*TERM_NAMES, "total") if any(k in h for h in history)]
    fig = Figure(figsize=(3.2 * max(len(keys), 1), 2.6))
    axes = fig.subplots(1, max(len(keys), 1), squeeze=False)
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


# --------------------------------------------------------------------------------------------
# interactive 3D view: self-contained HTML (a canvas and a small script, no library, offline)
# --------------------------------------------------------------------------------------------
_VIEW_COUNTER = [0]

VIEWER_JS = Path(__file__).parent / "data" / "viewer3d.js"
"""The viewer's script: draws depth-sorted shaded faces on a 2D canvas; drag turns, wheel zooms."""


def _b64(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii")


def _face_colors(scalars, n_vertices: int, faces: np.ndarray, cmap: str, clim) -> tuple[np.ndarray, list]:
    """(F,) uint8 palette indices and the palette (0-255 RGB) of per-vertex or per-face scalars."""
    s = np.asarray(scalars)
    if len(s) == n_vertices and len(s) != len(faces):
        s = s[faces].mean(axis=1)
    colormap = matplotlib.colormaps[cmap]
    if s.dtype.kind in "iub" and clim is None and getattr(colormap, "N", 256) <= 20:  # categorical labels
        levels = np.unique(s)
        index = np.searchsorted(levels, s).astype(np.uint8)
        palette = [colormap(int(v) % colormap.N) for v in levels]
    else:
        lo, hi = (float(s.min()), float(s.max())) if clim is None else map(float, clim)
        u = np.clip((s.astype(np.float64) - lo) / (hi - lo if hi > lo else 1.0), 0, 1)
        index = np.round(u * 255).astype(np.uint8)
        palette = [colormap(k / 255) for k in range(256)]
    return index, [[round(255 * c) for c in rgba[:3]] for rgba in palette]


def interactive_view_html(
    items: Sequence,
    *,
    width: int = 360,
    height: int = 300,
    poster: np.ndarray | None = None,
    azimuth: float = 30.0,
    elevation: float = 20.0,
    distance: float = 4.2,
    fov: float = 30.0,
) -> str:
    """Self-contained HTML that shows meshes side by side and turns them with the mouse (offline).

    ``items``: objects with ``vertices, faces, scalars, title, color, cmap, points, lines`` and
    optional ``clim`` (:class:`geostyle_lab.widgets.MeshItem`). The page embeds the meshes
    (vertices quantized to 16 bits, about 12 bytes per face in base64) and a short script that draws
    them on a 2D canvas (depth-sorted, shaded faces; no WebGL, no library, no network). Drag to
    turn (all views together), scroll to zoom. ``poster`` (the static picture, ``(H, W, 3)`` uint8,
    all items side by side) is shown where scripts do not run (an untrusted notebook, GitHub).
    """
    specs = []
    for it in items:
        v, f = (t.double().numpy() for t in _as_tensors(it.vertices, it.faces))
        f = f.astype(np.int64)
        lo, hi = v.min(0), v.max(0)
        q = np.round((v - lo) / np.where(hi > lo, hi - lo, 1.0) * 65535).astype(np.uint16)
        wide = len(v) > 65535
        spec = {
            "positions": _b64(q),
            "lo": lo.tolist(),
            "hi": hi.tolist(),
            "faces": _b64(f.astype(np.uint32 if wide else np.uint16)),
            "wide": wide,
            "color": [round(255 * c) for c in mcolors.to_rgb(it.color)],
            "title": it.title,
        }
        if it.scalars is not None:
            index, palette = _face_colors(it.scalars, len(v), f, it.cmap, getattr(it, "clim", None))
            spec["colors"], spec["palette"] = _b64(index), palette
        if it.lines:
            segs = [np.asarray(p, np.float32)[np.asarray(e, np.int64)].reshape(-1, 6) for p, e, _ in it.lines]
            spec["lines"] = _b64(np.concatenate(segs).astype(np.float32))
            spec["line_color"] = it.lines[0][2]
        if it.points is not None:
            spec["points"] = _b64(np.asarray(it.points, np.float32).reshape(-1, 3))
        specs.append(spec)
    payload = json.dumps(
        {
            "items": specs,
            "width": width,
            "height": height,
            "azimuth": azimuth,
            "elevation": elevation,
            "distance": distance,
            "fov": fov,
        },
        separators=(",", ":"),
    ).replace("<", "\\u003c")
    _VIEW_COUNTER[0] += 1
    view_id = f"gs3d-{hashlib.sha1(payload.encode()).hexdigest()[:10]}-{_VIEW_COUNTER[0]}"
    tiles = [None] * len(specs)
    if poster is not None:  # cut the side-by-side picture into one tile per item
        p = np.asarray(poster)
        step = p.shape[1] // max(len(specs), 1)
        for k in range(len(specs)):
            buf = io.BytesIO()
            Image.fromarray(p[:, k * step : (k + 1) * step]).save(buf, format="PNG", optimize=True)
            tiles[k] = base64.b64encode(buf.getvalue()).decode("ascii")
    figures = []
    for spec, tile in zip(specs, tiles):
        img = (
            f'<img src="data:image/png;base64,{tile}" width="{width}" height="{height}" alt="3D view">'
            if tile
            else ""
        )
        caption = html.escape(spec["title"]) if spec["title"] else "&nbsp;"
        figures.append(
            f'<figure style="margin:0;text-align:center">{img}'
            f'<figcaption style="font-size:12px">{caption}</figcaption></figure>'
        )
    return (
        f'<div id="{view_id}" class="gs3d-view" title="drag to turn, scroll to zoom">'
        f'<div style="display:flex;gap:6px;flex-wrap:wrap">{"".join(figures)}</div>'
        f'<script type="application/json">{payload}</script>'
        f"<script>{VIEWER_JS.read_text().replace('__VIEW_ID__', view_id)}</script></div>"
    )

"""Reference images of a style: loading a folder (with optional views.json), rendering a style mesh.

A reference set is a :class:`References`: ``images (N, 4, S, S)`` straight (not premultiplied)
RGBA in [0, 1], squared and resized to one size, the ``views`` they show (or None) and the
``files`` they came from.

Folder layout::

    style/
        view_000.png       any of .png .jpg .jpeg .webp .bmp .tif .tiff
        view_001.png
        views.json         optional

``views.json`` (written by :func:`render_references` and ``geostyle references``)::

    {"views": [{"file": "view_000.png", "azimuth": 0.0, "elevation": 20.0,
                "distance": 5.0, "fov": 30.0}, ...]}

Angles are in degrees in the kit's camera convention (azimuth 0 = camera on +Z, increasing
towards +X; elevation > 0 = camera above); ``distance`` and ``fov`` are optional (5 and 30).
When views.json is present it lists the references: every entry must name an existing image,
and every image in the folder must have an entry.

Background. Images with a real alpha channel keep it. Others (JPEG photos, opaque PNGs) get one
estimated from the border colour: the per-channel median of the border pixels is the background
colour, and the pixels within ``tol`` of it that connect to the border become transparent. When
fewer than half of the border pixels are close to that colour (a busy photo) the image stays
opaque. The guidance composites every reference on its render background.

See notebooks/01_style_extraction.ipynb.
"""

from __future__ import annotations

import io
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, ImageOps, UnidentifiedImageError
from scipy import ndimage
from tqdm.auto import tqdm

from geostyle_lab.errors import GuidanceError, ShapeError, write_guard
from geostyle_lab.geometry.mesh import normalize as normalize_vertices
from geostyle_lab.geometry.samples import load_source_mesh
from geostyle_lab.render import Renderer, Views, turntable_views

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")
VIEWS_FILE = "views.json"
MAX_SIZE = 512


@dataclass
class References:
    """A set of style reference images.

    ``images: (N, 4, S, S)`` float32 straight RGBA in [0, 1]; ``views``: the
    :class:`geostyle_lab.render.Views` (N entries) they were taken from, or None;
    ``files``: one name per image; ``alpha_estimated: (N,)`` bool, True where the alpha channel
    was estimated from the background colour.
    """

    images: torch.Tensor
    views: object | None = None
    files: list[str] = field(default_factory=list)
    alpha_estimated: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.images.dim() != 4 or self.images.shape[1] != 4:
            raise ShapeError(f"images must be (N, 4, S, S) RGBA, got {tuple(self.images.shape)}")
        n = self.images.shape[0]
        if not self.files:
            self.files = [f"<image {i}>" for i in range(n)]
        if self.alpha_estimated is None:
            self.alpha_estimated = torch.zeros(n, dtype=torch.bool)
        if self.views is not None and len(self.views.azimuth) != n:
            raise ValueError(f"views must have one entry per image (N={n}), got {len(self.views.azimuth)}")

    def __len__(self) -> int:
        return self.images.shape[0]

    def composite(self, background=(1.0, 1.0, 1.0)) -> torch.Tensor:
        """RGB images ``(N, 3, S, S)`` composited on ``background``."""
        rgb, a = self.images[:, :3], self.images[:, 3:]
        bg = torch.as_tensor(background, dtype=rgb.dtype).reshape(1, 3, 1, 1)
        return rgb * a + bg * (1 - a)


# --------------------------------------------------------------------------------------------
# alpha estimation and squaring


def estimate_alpha(rgb: torch.Tensor, tol: float = 0.08, border: int | None = None) -> torch.Tensor:
    """Alpha ``(1, H, W)`` of an RGB image ``(3, H, W)`` in [0, 1] from its border colour.

    Background = pixels whose largest channel difference to the median border colour is below
    ``tol`` and that are connected (4-neighbourhood) to the image border. Returns all ones when
    fewer than half of the border pixels match the border colour.
    """
    if rgb.dim() != 3 or rgb.shape[0] != 3:
        raise ShapeError(f"rgb must be (3, H, W), got {tuple(rgb.shape)}")
    img = rgb.detach().cpu().double().numpy()
    h, w = img.shape[1:]
    b = border if border is not None else max(1, round(0.01 * min(h, w)))
    frame = np.zeros((h, w), dtype=bool)
    frame[:b], frame[-b:], frame[:, :b], frame[:, -b:] = True, True, True, True
    colour = np.median(img[:, frame], axis=1)
    close = np.abs(img - colour[:, None, None]).max(axis=0) < tol
    if close[frame].mean() < 0.5:
        return torch.ones(1, h, w, dtype=rgb.dtype)
    labels, _ = ndimage.label(close)
    touching = np.unique(labels[frame & close])
    background = np.isin(labels, touching[touching > 0])
    return torch.from_numpy(~background).to(rgb.dtype)[None]


def square_resize(rgba: torch.Tensor, size: int) -> torch.Tensor:
    """Pad a straight RGBA image ``(4, H, W)`` to a centred square with transparent pixels, resize it
    (antialiased, premultiplied) to ``(4, size, size)``."""
    _, h, w = rgba.shape
    side = max(h, w)
    prem = torch.cat([rgba[:3] * rgba[3:], rgba[3:]])
    top, left = (side - h) // 2, (side - w) // 2
    prem = F.pad(prem, (left, side - w - left, top, side - h - top))
    if side != size:
        prem = F.interpolate(prem[None], size=(size, size), mode="bilinear", antialias=True)[0]
    prem = prem.clamp(0, 1)
    a = prem[3:]
    rgb = torch.where(a > 1e-6, prem[:3] / a.clamp_min(1e-6), torch.zeros_like(prem[:3])).clamp(0, 1)
    return torch.cat([rgb, a])


# --------------------------------------------------------------------------------------------
# loading


def read_image(path, *, alpha: bool = True) -> torch.Tensor:
    """The image file ``path`` as (C, H, W) float32 in [0, 1], upright (every image the package reads).

    The EXIF orientation tag is applied (a phone photo taken sideways comes out as it was seen).
    With ``alpha`` an image with transparency keeps it (C = 4), others give C = 3; without it the
    transparency is composited on white (C = 3, as DreamBooth training wants). An unreadable file
    raises :class:`GuidanceError` with one line naming it. Used by the reference prior
    (:func:`load_references`) and by LoRA training (:func:`geostyle_lab.guidance.lora.load_style_images`).
    """
    path = Path(path)
    try:
        with Image.open(path) as im:
            im.load()
            im = ImageOps.exif_transpose(im)
            if not alpha and _has_alpha(im):
                rgba = im.convert("RGBA")
                im = Image.alpha_composite(Image.new("RGBA", rgba.size, (255, 255, 255, 255)), rgba)
                im = im.convert("RGB")
            return _pil_to_chw(im)[0]
    except Image.DecompressionBombError:
        raise GuidanceError(f"{path}: image too large to read safely (more than "
                            f"{2 * (Image.MAX_IMAGE_PIXELS or 0):,} pixels); scale it down") from None
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError) as exc:
        reason = (str(exc).splitlines() or [type(exc).__name__])[0]
        raise GuidanceError(f"{path}: cannot read image ({reason})") from None


def _has_alpha(im) -> bool:
    return im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info)


def _is_pil(item) -> bool:
    return isinstance(item, Image.Image)


def _pil_to_chw(im) -> tuple[torch.Tensor, bool]:
    """A PIL image as (C, H, W) float32 in [0, 1], C = 4 when it has transparency, else 3.
    Grayscale images of more than 8 bits (16-bit PNG: modes ``I;16``, ``I``; float: ``F``) are
    scaled from their own range, not clipped by Pillow's conversion to 8 bits."""
    if im.mode.startswith("I;16") or im.mode in ("I", "F"):
        gray = np.asarray(im, dtype=np.float64)
        if im.mode != "F":
            top = 65535.0 if im.mode.startswith("I;16") or gray.max(initial=0) <= 65535 else 2.0**32 - 1
            gray = gray / top
        gray = np.clip(np.nan_to_num(gray), 0.0, 1.0).astype(np.float32)
        return torch.from_numpy(np.repeat(gray[None], 3, axis=0)), False
    has_alpha = _has_alpha(im)
    arr = np.asarray(im.convert("RGBA" if has_alpha else "RGB"), dtype=np.float32) / 255.0
    return torch.from_numpy(arr.copy()).permute(2, 0, 1), has_alpha


def _to_chw(item, name: str) -> torch.Tensor:
    """An array (H, W, C) / tensor (C, H, W), C in {3, 4}, or a PIL image, as float32 (C, H, W) in [0, 1]."""
    if _is_pil(item):
        if item.width < 1 or item.height < 1:
            raise GuidanceError(f"{name}: empty image")
        return _pil_to_chw(item)[0]
    if isinstance(item, np.ndarray):
        if item.ndim != 3 or item.shape[2] not in (3, 4):
            raise ShapeError(f"{name}: arrays must be (H, W, 3|4), got {item.shape}")
        scale = 255.0 if item.dtype == np.uint8 else 1.0
        t = torch.from_numpy(np.ascontiguousarray(item, dtype=np.float32) / scale).permute(2, 0, 1)
    elif isinstance(item, torch.Tensor):
        if item.dim() != 3 or item.shape[0] not in (3, 4):
            raise ShapeError(f"{name}: tensors must be (3|4, H, W), got {tuple(item.shape)}")
        t = item.detach().cpu().float() / (255.0 if item.dtype == torch.uint8 else 1.0)
    else:
        raise GuidanceError(f"{name}: expected a path, a PIL image, an array (H, W, C) or a tensor (C, H, W)")
    if not torch.isfinite(t).all() or float(t.min()) < -1e-3 or float(t.max()) > 1 + 1e-3:
        raise GuidanceError(f"{name}: values must be finite and in [0, 1] (or uint8)")
    return t.clamp(0, 1)


def _to_rgba(chw: torch.Tensor, tol: float) -> tuple[torch.Tensor, bool]:
    """(3|4, H, W) -> straight RGBA (4, H, W); estimates alpha for RGB and for all-opaque RGBA."""
    if chw.shape[0] == 4 and float(chw[3].min()) < 0.999:
        return chw, False
    rgb = chw[:3]
    return torch.cat([rgb, estimate_alpha(rgb, tol=tol)]), True


def _parse_views(path: Path, folder: Path) -> tuple[list[str], dict[str, list[float]]]:
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise GuidanceError(f"{path}: malformed views.json ({exc})") from exc
    entries = data.get("views") if isinstance(data, dict) else None
    if not isinstance(entries, list) or not entries:
        raise GuidanceError(f'{path}: malformed views.json (expected {{"views": [{{"file": ...}}, ...]}})')
    files: list[str] = []
    cols: dict[str, list[float]] = {"azimuth": [], "elevation": [], "distance": [], "fov": []}
    for i, e in enumerate(entries):
        if not isinstance(e, dict) or not isinstance(e.get("file"), str):
            raise GuidanceError(f'{path}: malformed views.json (entry {i} needs a "file" string)')
        for key, default in (("azimuth", None), ("elevation", None), ("distance", 5.0), ("fov", 30.0)):
            value = e.get(key, default)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
                raise GuidanceError(f"{path}: malformed views.json (entry {i} '{e['file']}': bad {key!r})")
            cols[key].append(float(value))
        where = f"{path}: entry {i} '{e['file']}'"
        if not -90.0 <= cols["elevation"][-1] <= 90.0:
            raise GuidanceError(f"{where}: elevation must lie in [-90, 90] degrees, "
                                f"got {cols['elevation'][-1]:g}")
        if not cols["distance"][-1] > 0:
            raise GuidanceError(f"{where}: distance must be positive, got {cols['distance'][-1]:g}")
        if not 0.0 < cols["fov"][-1] < 180.0:
            raise GuidanceError(f"{where}: fov must lie in (0, 180) degrees, got {cols['fov'][-1]:g}")
        if not (folder / e["file"]).resolve().is_relative_to(folder.resolve()):
            raise GuidanceError(f"{where}: names a file outside the style folder")
        if not (folder / e["file"]).is_file():
            raise GuidanceError(f"{path}: entry {i} names missing file '{e['file']}'")
        if e["file"] in files:
            raise GuidanceError(f"{path}: file '{e['file']}' is listed twice")
        files.append(e["file"])
    return files, cols


def _make_views(cols: dict[str, list[float]]):
    return Views(**{k: torch.tensor(v, dtype=torch.float32) for k, v in cols.items()})


def load_references(source, size: int | None = None, tol: float = 0.08) -> References:
    """Load style references.

    ``source``: a folder (images + optional views.json), a list of image paths, PIL images,
    arrays ``(H, W, 3|4)`` (uint8 or float in [0, 1]) or tensors ``(3|4, H, W)``, a tensor
    ``(N, 3|4, H, W)``, or a :class:`References` (returned as is, resized when ``size`` is given).
    Every image is padded to a centred square and resized to ``size`` (default: the largest
    side, at most 512). Raises :class:`GuidanceError` naming the file for a missing or empty
    folder, an unreadable image, or a malformed views.json.
    """
    if isinstance(source, References):
        if size is None or source.images.shape[-1] == size:
            return source
        images = torch.stack([square_resize(im, size) for im in source.images])
        return References(images, source.views, list(source.files), source.alpha_estimated.clone())

    cols = None
    items: list = []
    names: list[str] = []
    if isinstance(source, (str, Path)):
        folder = Path(source)
        if not folder.exists():
            raise GuidanceError(f"{folder}: no such reference folder")
        if folder.is_file():
            items, names = [folder], [str(folder)]
        else:
            found = sorted(p.name for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            views_path = folder / VIEWS_FILE
            if views_path.exists():
                listed, cols = _parse_views(views_path, folder)
                unlisted = sorted(set(found) - set(listed))
                if unlisted:
                    raise GuidanceError(f"{views_path}: image '{unlisted[0]}' has no entry in views.json")
                found = listed
            if not found:
                raise GuidanceError(f"{folder}: no reference images ({' '.join(IMAGE_SUFFIXES)}) in folder")
            items, names = [folder / f for f in found], [str(folder / f) for f in found]
    elif isinstance(source, torch.Tensor):
        if source.dim() != 4:
            raise ShapeError(f"reference tensor must be (N, 3|4, H, W), got {tuple(source.shape)}")
        items, names = list(source), [f"<image {i}>" for i in range(source.shape[0])]
    elif _is_pil(source):
        items, names = [source], ["<image 0>"]
    elif isinstance(source, (list, tuple)):
        items = list(source)
        names = [str(x) if isinstance(x, (str, Path)) else f"<image {i}>" for i, x in enumerate(items)]
    else:
        raise GuidanceError(
            f"references must be a folder, a list of images or a tensor, got {type(source).__name__}"
        )
    if not items:
        raise GuidanceError("no reference images given")

    rgba, estimated = [], []
    for item, name in zip(items, names):
        if isinstance(item, (str, Path)):
            p = Path(item)
            if not p.is_file():
                raise GuidanceError(f"{p}: no such image file")
            chw = read_image(p)
        else:
            chw = _to_chw(item, name)
        im, est = _to_rgba(chw, tol)
        if float(im[3].max()) < 0.5:
            what = "fully transparent" if not est else "all background (one flat colour)"
            raise GuidanceError(f"{name}: the reference shows no shape ({what}, {im.shape[2]}x{im.shape[1]} "
                                "pixels); give a picture of the object")
        rgba.append(im)
        estimated.append(est)
    if size is None:
        size = min(MAX_SIZE, max(max(im.shape[1:]) for im in rgba))
    images = torch.stack([square_resize(im, size) for im in rgba])
    views = _make_views(cols) if cols is not None else None
    return References(images, views, names, torch.tensor(estimated))


def save_references(refs: References, out_dir, overwrite: bool = False) -> list[Path]:
    """Write ``refs`` as RGBA PNGs ``view_000.png``... (+ views.json when they carry views).

    Refuses a non-empty ``out_dir`` unless ``overwrite``; a failed write raises
    :class:`~geostyle_lab.errors.OutputError` naming the path. Returns the written paths.
    """

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise GuidanceError(f"{out}: exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise GuidanceError(f"{out}: folder exists and is not empty (use --overwrite)")
    with write_guard(out):
        return _write_references(refs, out, overwrite)


def _write_references(refs: References, out: Path, overwrite: bool) -> list[Path]:
    """Encode every PNG (and views.json) in memory, write them into a temporary folder inside
    ``out``, then move them into place: a full disk or a kill leaves the folder as it was."""
    payloads: dict[str, bytes] = {}
    entries = []
    for i, im in enumerate(refs.images):
        name = f"view_{i:03d}.png"
        arr = (im.permute(1, 2, 0).clamp(0, 1).numpy() * 255.0 + 0.5).astype(np.uint8)
        buffer = io.BytesIO()
        Image.fromarray(arr).save(buffer, format="PNG")
        payloads[name] = buffer.getvalue()
        if refs.views is not None:
            v = refs.views
            entries.append(
                {
                    "file": name,
                    "azimuth": float(v.azimuth[i]),
                    "elevation": float(v.elevation[i]),
                    "distance": float(v.distance[i]),
                    "fov": float(v.fov[i]),
                }
            )
    if refs.views is not None:
        payloads[VIEWS_FILE] = (json.dumps({"views": entries}, indent=2) + "\n").encode()
    out.mkdir(parents=True, exist_ok=True)
    stage = out / f".references.tmp{os.getpid()}"
    try:
        shutil.rmtree(stage, ignore_errors=True)
        stage.mkdir()
        for name, data in payloads.items():
            _write_file(stage / name, data)
        # stale views of an earlier, larger set would break load_references
        stale = [*out.glob("view_[0-9][0-9][0-9].png"), out / VIEWS_FILE] if overwrite else []
        for name in payloads:  # views.json last: the set is complete when it appears
            os.replace(stage / name, out / name)
        for old in stale:
            if old.name not in payloads:
                old.unlink(missing_ok=True)
    except OSError as exc:  # name the final file, not the temporary one
        if exc.filename and str(stage) in str(exc.filename):
            exc.filename = str(out / Path(exc.filename).name)
        raise
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return [out / name for name in payloads]


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


# --------------------------------------------------------------------------------------------
# rendering a style mesh


def _style_geometry(style) -> tuple[torch.Tensor, torch.Tensor]:
    """``style`` (mesh file, "sample:NAME", Mesh, or (vertices, faces)) -> float32 / int64 tensors."""
    if isinstance(style, (str, Path)):
        text = str(style)

        style = load_source_mesh(text)[0]
    if hasattr(style, "vertices") and hasattr(style, "faces"):
        vertices, faces = style.vertices, style.faces
    elif isinstance(style, (tuple, list)) and len(style) == 2:
        vertices, faces = style
    else:
        raise GuidanceError(
            f"style mesh must be a file, 'sample:NAME', a Mesh or (vertices, faces), got {style!r}"
        )
    v = torch.as_tensor(np.asarray(vertices) if not isinstance(vertices, torch.Tensor) else vertices)
    f = torch.as_tensor(np.asarray(faces) if not isinstance(faces, torch.Tensor) else faces)
    if v.dim() != 2 or v.shape[1] != 3:
        raise ShapeError(f"style vertices must be (V, 3), got {tuple(v.shape)}")
    if f.dim() != 2 or f.shape[1] != 3:
        raise ShapeError(f"style faces must be (F, 3), got {tuple(f.shape)}")
    return v.detach().float(), f.long()


def render_references(
    style,
    n_views: int = 8,
    out_dir=None,
    resolution: int = 256,
    elevation: float = 20.0,
    distance: float = 5.0,
    fov: float = 30.0,
    *,
    start_azimuth: float = 0.0,
    normalize: bool = True,
    shading: str = "clay",
    supersample: int = 2,
    overwrite: bool = False,
    device=None,
    progress: bool = False,
) -> References:
    """Render a style mesh from ``n_views`` turntable views into view-tagged references.

    ``style``: a mesh file, ``"sample:NAME"`` (:func:`geostyle_lab.geometry.samples.load_sample`), a
    :class:`geostyle_lab.geometry.mesh.Mesh` or ``(vertices (V, 3), faces (F, 3))``. With ``normalize``
    the mesh is first normalized (bounding-box diagonal 2, centred), like every mesh the kit
    optimizes. Views: azimuth ``start_azimuth + 360 i / n``, fixed ``elevation``, ``distance``,
    ``fov``. Images are straight RGBA with the renderer's alpha (``shading`` "clay",
    "environment" or "normal"), rendered hard (``sigma=0``: interior alpha exactly 1, no soft-edge halo) and
    antialiased by ``supersample``. With ``out_dir`` they are written as PNGs plus views.json
    (a non-empty folder is refused unless ``overwrite``; a failed write raises
    :class:`~geostyle_lab.errors.OutputError` naming the path). ``progress``: a tqdm bar.
    Returns the :class:`References`.
    """

    if n_views < 1:
        raise GuidanceError(f"n_views must be >= 1, got {n_views}")
    out = Path(out_dir) if out_dir is not None else None
    if out is not None and out.exists() and not out.is_dir():
        raise GuidanceError(f"{out}: exists and is not a folder (choose a folder for --out)")
    if out is not None and out.is_dir() and any(out.iterdir()) and not overwrite:
        raise GuidanceError(f"{out}: folder exists and is not empty (use --overwrite)")
    vertices, faces = _style_geometry(style)
    if normalize:

        vertices, _ = normalize_vertices(vertices)
    vertices, faces = vertices.to(device), faces.to(device)
    views = turntable_views(
        n_views, elevation=elevation, distance=distance, fov=fov, device=vertices.device, start=start_azimuth
    )
    # A black background makes the renderer's rgb premultiplied: straight rgb = rgb / alpha.
    renderer = Renderer(
        resolution=resolution, sigma=0.0, background=(0.0, 0.0, 0.0), shading=shading, supersample=supersample
    )
    chunks = []
    bar = None
    if progress:
        bar = tqdm(total=n_views, desc="references", unit="view", dynamic_ncols=True)
    with torch.no_grad():
        for i in range(0, n_views, 4):
            r = renderer(vertices, faces, views[i : i + 4])
            if bar is not None:
                bar.update(len(views[i : i + 4]))
            a = r["alpha"].clamp(0, 1)
            rgb = torch.where(a > 1e-6, r["rgb"] / a.clamp_min(1e-6), torch.zeros_like(r["rgb"])).clamp(0, 1)
            chunks.append(torch.cat([rgb, a], dim=1).cpu().float())
    if bar is not None:
        bar.close()
    refs = References(torch.cat(chunks), views.to("cpu"), [f"view_{i:03d}.png" for i in range(n_views)])
    if out is not None:
        save_references(refs, out, overwrite=overwrite)
    return refs

"""Notebook helpers: ipywidgets panels, pyvista views, and the CI / full size switch.

The tutorial notebooks (``notebooks/``) keep their logic here, so that every cell is short and
every widget callback is a package function that a cell can also call in code. A panel runs
headless: set its widgets and call :meth:`Panel.run`::

    panel = stylize_panel(source, guidance, cfg)
    panel.sliders["lambda_sym"].value = 5.0
    result = panel.run()

Environment variables
---------------------
``GEOSTYLE_NB_SIZE`` = ``ci`` (default) | ``full``
    Problem sizes of the notebooks (:func:`notebook_size`, :func:`by_size`): ``ci`` is the
    miniature that runs on a 2-core CPU in CI; ``full`` is the paper's setting for a GPU.
``GEOSTYLE_PYVISTA_BACKEND`` = ``canvas`` (default) | ``static`` | ``trame`` | ``server`` | ``client``
    | ``html`` | ``none``
    How :func:`show_mesh` displays 3D views (:func:`select_pyvista_backend`). ``canvas`` is the
    kit's own interactive view (:func:`geostyle_lab.viz.interactive_view_html`): self-contained
    HTML that turns with the mouse in JupyterLab, offline and in a saved notebook, with the static
    picture as its fallback where scripts do not run. ``static`` renders off screen to a PNG only.
    The trame backends need ``pip install "pyvista[jupyter]"`` (a live kernel, or for ``html``
    several MB of vtk.js per view); without trame the canvas view is used, with a warning.
    ``none`` opens native VTK windows (a desktop with a display).
``GEOSTYLE_VTK_WINDOW``
    The VTK render window class (:func:`configure_vtk_window`). By default the kit sets
    ``VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow`` before pyvista is imported: EGL (e.g. Mesa's
    ``libegl``) renders off screen without an X server. Where EGL is missing but OSMesa is
    installed (``apt-get install libosmesa6``), set ``GEOSTYLE_VTK_WINDOW=vtkOSOpenGLRenderWindow``.
    An explicit ``VTK_DEFAULT_OPENGL_WINDOW`` is never overridden.

Turntables and before/after pictures use the kit's own differentiable renderer
(:mod:`geostyle_lab.viz`), not OpenGL, so they look the same on every machine.

See notebooks/00_quickstart.ipynb (and every notebook after it).
"""

from __future__ import annotations

import importlib.util
import math
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from geostyle_lab.errors import ConfigError, ShapeError

ENV_SIZE = "GEOSTYLE_NB_SIZE"
ENV_BACKEND = "GEOSTYLE_PYVISTA_BACKEND"
ENV_VTK_WINDOW = "GEOSTYLE_VTK_WINDOW"
SIZES = ("ci", "full")
PYVISTA_BACKENDS = ("canvas", "static", "trame", "server", "client", "html", "none")
TRAME_BACKENDS = ("trame", "server", "client", "html")
DEFAULT_VTK_WINDOW = "vtkEGLRenderWindow"
VTK_WINDOWS = (
    "vtkEGLRenderWindow",
    "vtkOSOpenGLRenderWindow",
    "vtkXOpenGLRenderWindow",
    "vtkWin32OpenGLRenderWindow",
    "vtkCocoaRenderWindow",
)


# --------------------------------------------------------------------------------------------
# sizes
# --------------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------------
# pyvista: render window and backend
# --------------------------------------------------------------------------------------------
def configure_vtk_window(environ: dict[str, str] | None = None) -> str | None:
    """Choose VTK's OpenGL window class before pyvista is imported; returns the class in effect.

    ``GEOSTYLE_VTK_WINDOW`` wins (e.g. ``vtkOSOpenGLRenderWindow`` for OSMesa); else an existing
    ``VTK_DEFAULT_OPENGL_WINDOW`` is kept; else EGL (headless) is chosen, except for the
    ``none`` backend (native windows on a display), which keeps VTK's own default (None).
    """
    env = os.environ if environ is None else environ
    chosen = (env.get(ENV_VTK_WINDOW) or "").strip()
    if chosen:
        if chosen not in VTK_WINDOWS:
            raise ConfigError(f"{ENV_VTK_WINDOW}={chosen!r}: expected one of {', '.join(VTK_WINDOWS)}")
        env["VTK_DEFAULT_OPENGL_WINDOW"] = chosen
        return chosen
    if env.get("VTK_DEFAULT_OPENGL_WINDOW"):
        return env["VTK_DEFAULT_OPENGL_WINDOW"]
    if (env.get(ENV_BACKEND) or "").strip().lower() == "none":
        return None
    env["VTK_DEFAULT_OPENGL_WINDOW"] = DEFAULT_VTK_WINDOW
    return DEFAULT_VTK_WINDOW


configure_vtk_window()  # before anything imports pyvista / vtk


def trame_available() -> bool:
    """True when pyvista's trame backends can load (``pip install "pyvista[jupyter]"``)."""
    return all(importlib.util.find_spec(m) is not None for m in ("trame", "trame_vtk", "trame_vuetify"))


def select_pyvista_backend(
    requested: str | None = None, environ: Mapping[str, str] | None = None, *, have_trame: bool | None = None
) -> str:
    """The 3D backend to use: ``requested``, else ``GEOSTYLE_PYVISTA_BACKEND``, else ``canvas``.

    A trame backend without trame installed falls back to ``canvas`` with a warning (a notebook
    must still show its pictures); an unknown name is a :class:`ConfigError`.
    """
    env = os.environ if environ is None else environ
    name = (requested if requested is not None else env.get(ENV_BACKEND, "")) or "canvas"
    name = str(name).strip().lower()
    if name not in PYVISTA_BACKENDS:
        raise ConfigError(
            f"pyvista backend {name!r} ({ENV_BACKEND}): expected one of {', '.join(PYVISTA_BACKENDS)}"
        )
    if name in TRAME_BACKENDS:
        ok = trame_available() if have_trame is None else have_trame
        if not ok:
            warnings.warn(
                f"pyvista backend {name!r} needs trame (pip install 'pyvista[jupyter]'); using 'canvas'",
                stacklevel=2,
            )
            return "canvas"
    return name


def import_pyvista():
    """Import pyvista with the headless window class configured (see :func:`configure_vtk_window`)."""
    configure_vtk_window()
    import pyvista as pv

    return pv


def to_polydata(vertices, faces, scalars=None, name: str = "values"):
    """A ``pyvista.PolyData`` of a triangle mesh; ``scalars`` per vertex (V,) or per face (F,)."""
    pv = import_pyvista()
    v = _numpy(vertices, np.float64)
    f = _numpy(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ShapeError(f"vertices must be (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ShapeError(f"faces must be (F, 3) int64, got {f.shape}")
    cells = np.hstack([np.full((len(f), 1), 3, dtype=np.int64), f]).ravel()
    poly = pv.PolyData(v, cells)
    if scalars is not None:
        s = _numpy(scalars, None)
        if len(s) == len(v):
            poly.point_data[name] = s
        elif len(s) == len(f):
            poly.cell_data[name] = s
        else:
            raise ConfigError(f"scalars must have V={len(v)} or F={len(f)} entries, got {len(s)}")
    return poly


@dataclass
class MeshItem:
    """One mesh of a 3D view: ``vertices (V, 3)``, ``faces (F, 3)``, optional scalars and style."""

    vertices: Any
    faces: Any
    scalars: Any = None
    title: str = ""
    color: str = "lightgray"
    cmap: str = "tab10"
    clim: tuple[float, float] | None = None
    """Colour range of the scalars (default: their min and max)."""
    opacity: float = 1.0
    show_edges: bool = False
    points: Any = None
    """Optional (P, 3) points drawn as spheres (e.g. symmetric pairs, cage samples)."""
    lines: list = field(default_factory=list)
    """Line overlays ``(points (P, 3), edges (E, 2), color)`` in the same subplot (e.g. cage boxes)."""


def mesh_plotter(
    items: Sequence[MeshItem], *, window_size=(360, 300), off_screen: bool = True, link: bool = True
):
    """A pyvista ``Plotter`` with one subplot per item, the kit's camera (azimuth 30°, elevation 20°)."""
    pv = import_pyvista()
    items = list(items)
    n = max(len(items), 1)
    plotter = pv.Plotter(
        shape=(1, n), off_screen=off_screen, window_size=(window_size[0] * n, window_size[1]), border=False
    )
    plotter.set_background("white")
    for i, it in enumerate(items):
        plotter.subplot(0, i)
        poly = to_polydata(it.vertices, it.faces, it.scalars)
        kwargs = dict(opacity=it.opacity, show_edges=it.show_edges, smooth_shading=True)
        if it.scalars is not None:
            plotter.add_mesh(
                poly, scalars="values", cmap=it.cmap, clim=it.clim, show_scalar_bar=False, **kwargs
            )
        else:
            plotter.add_mesh(poly, color=it.color, **kwargs)
        for pts, edges, color in it.lines:
            segments = pv.PolyData(
                _numpy(pts, np.float64), lines=np.hstack([np.full((len(edges), 1), 2), edges]).ravel()
            )
            plotter.add_mesh(segments, color=color, line_width=2)
        if it.points is not None:
            pts = _numpy(it.points, np.float64).reshape(-1, 3)
            plotter.add_points(pts, color="crimson", point_size=8, render_points_as_spheres=True)
        if it.title:
            plotter.add_text(it.title, font_size=10, color="black")
        _kit_camera(plotter)
    if link and n > 1:
        plotter.link_views()
    return plotter


def _kit_camera(plotter, azimuth: float = 30.0, elevation: float = 20.0, distance: float = 4.2) -> None:
    """The kit's camera convention: azimuth 0 on +Z towards +X, elevation above, Y up, looking at 0."""
    az, el = math.radians(azimuth), math.radians(elevation)
    eye = (
        distance * math.cos(el) * math.sin(az),
        distance * math.sin(el),
        distance * math.cos(el) * math.cos(az),
    )
    plotter.camera_position = [eye, (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)]
    plotter.camera.view_angle = 30.0


def show_mesh(
    *items,
    backend: str | None = None,
    window_size=(360, 300),
    display: bool = True,
    titles: Sequence[str] | None = None,
    **item_kwargs,
):
    """Show meshes side by side; with ``display=False``, return the static picture ``(H, W, 3)`` uint8.

    Items are :class:`MeshItem` or ``(vertices, faces)`` tuples (``item_kwargs`` then apply to each);
    ``titles`` labels them. The ``canvas`` backend (default) displays the kit's interactive view
    (drag to turn, :func:`geostyle_lab.viz.interactive_view_html`) with the off-screen pyvista
    picture as its fallback; ``static`` displays the picture only (CI, headless); a trame backend
    (``GEOSTYLE_PYVISTA_BACKEND``) returns the viewer pyvista builds.
    """
    meshes = [it if isinstance(it, MeshItem) else MeshItem(it[0], it[1], **item_kwargs) for it in items]
    for it, title in zip(meshes, titles or ()):
        it.title = title
    backend = select_pyvista_backend(backend)
    if backend in ("static", "canvas"):
        plotter = mesh_plotter(meshes, window_size=window_size, off_screen=True)
        image = plotter.screenshot(return_img=True)
        plotter.close()
        if display and backend == "static":
            _display_image(image)
        elif display:
            from IPython.display import display as ipy_display

            from geostyle_lab.viz import interactive_view_html

            view = interactive_view_html(meshes, width=window_size[0], height=window_size[1], poster=image)
            names = ", ".join(it.title or f"mesh {k}" for k, it in enumerate(meshes))
            ipy_display({"text/html": view, "text/plain": f"<3D view: {names}>"}, raw=True)
        return None if display else image
    plotter = mesh_plotter(meshes, window_size=window_size, off_screen=False)
    return plotter.show(jupyter_backend=backend)


def _display_image(image: np.ndarray) -> None:
    from IPython.display import display
    from PIL import Image

    display(Image.fromarray(np.asarray(image)))


# --------------------------------------------------------------------------------------------
# pictures with the kit's renderer and matplotlib
# --------------------------------------------------------------------------------------------
def _pyplot():
    import matplotlib

    if not _in_ipython():
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _in_ipython() -> bool:
    try:
        from IPython import get_ipython
    except ImportError:
        return False
    return get_ipython() is not None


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
    from geostyle_lab.viz import turntable_images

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
    images: Mapping[str, Any], *, cols: int | None = None, size: float = 1.8, cmap: str | None = None
):
    """A matplotlib figure of named images (``(H, W)``, ``(H, W, 3)`` or ``(3, H, W)`` arrays/tensors),
    one titled panel each (for one tiled array of images see :func:`geostyle_lab.render.io.image_grid`)."""
    plt = _pyplot()
    n = len(images)
    cols = cols or n
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(size * cols, size * rows + 0.3), squeeze=False)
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
    its = np.arange(cfg.iters)
    lam = np.array([cfg.cage_weight(int(i)) for i in its])
    ax.plot(its, lam, lw=1.5, label=r"$\lambda_6(t)$ (cage)")
    end = cfg.cage_end
    if end > 0:
        ax.axvspan(0, end, color="tab:orange", alpha=0.12, label="aux (cage) steps")
    ax.axvline(end, color="k", ls="--", lw=0.8)
    ax.set_xlabel("iteration")
    ax.set_ylabel(r"$\lambda_6$")
    ax.set_title(f"schedule={cfg.schedule}: coarse [0, {end}), fine [{end}, {cfg.iters})", fontsize=9)
    ax.legend(fontsize=8, loc="upper right")
    return ax


def plot_history(
    history: Sequence[Mapping],
    keys: Sequence[str] = ("sds", "reg", "sym", "cage", "aux_sds"),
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


# --------------------------------------------------------------------------------------------
# widgets
# --------------------------------------------------------------------------------------------
def slider(
    value: float,
    lo: float,
    hi: float,
    *,
    step: float | None = None,
    log: bool = False,
    integer: bool = False,
    description: str = "",
):
    """A slider with ``continuous_update=False`` (callbacks run on release, not while dragging).

    ``log=True`` gives a ``FloatLogSlider`` over ``[lo, hi]`` (both > 0) for weights spanning decades.
    """
    import ipywidgets as w

    style = {"description_width": "initial"}
    layout = w.Layout(width="420px")
    if integer:
        return w.IntSlider(
            value=int(value),
            min=int(lo),
            max=int(hi),
            step=int(step or 1),
            description=description,
            continuous_update=False,
            style=style,
            layout=layout,
        )
    if log:
        if lo <= 0 or hi <= 0:
            raise ConfigError(f"log slider {description!r}: bounds must be > 0, got [{lo}, {hi}]")
        return w.FloatLogSlider(
            value=max(value, lo),
            min=math.log10(lo),
            max=math.log10(hi),
            step=step or 0.1,
            base=10,
            description=description,
            continuous_update=False,
            style=style,
            layout=layout,
            readout_format=".3g",
        )
    return w.FloatSlider(
        value=value,
        min=lo,
        max=hi,
        step=step or (hi - lo) / 100,
        description=description,
        continuous_update=False,
        style=style,
        layout=layout,
        readout_format=".3g",
    )


def toggle(value: bool, description: str):
    """A checkbox (ablation switch)."""
    import ipywidgets as w

    return w.Checkbox(value=bool(value), description=description, indent=False)


class Progress:
    """A progress bar for long runs: an ``IntProgress`` and a label (no timings, so saved outputs are stable).

    Panels own one (``panel.progress``), shown in the panel while an action runs, so a run started
    by the Run button shows its progress in the notebook (a tqdm bar in a button callback has no
    cell to print to and ends in JupyterLab's log). ``begin(total)`` sizes it, ``advance(text)``
    moves it by one, ``finish(text)`` fills it. Outside IPython (scripts, tests) it only counts.
    """

    def __init__(self, description: str = "progress"):
        import ipywidgets as w

        self.bar = w.IntProgress(value=0, min=0, max=1, description=description, bar_style="info")
        self.label = w.Label(value="")
        self.widget = w.HBox([self.bar, self.label])

    @property
    def value(self) -> int:
        return int(self.bar.value)

    @property
    def total(self) -> int:
        return int(self.bar.max)

    def begin(self, total: int, text: str = "") -> Progress:
        self.bar.max = max(int(total), 1)
        self.bar.value = 0
        self.bar.bar_style = "info"
        self.label.value = text or f"0 / {self.bar.max}"
        self.widget.layout.display = None
        return self

    def advance(self, text: str = "") -> None:
        self.bar.value = min(self.bar.value + 1, self.bar.max)
        self.label.value = f"{self.bar.value} / {self.bar.max}" + (f" · {text}" if text else "")

    def finish(self, text: str = "done") -> None:
        self.bar.value = self.bar.max
        self.bar.bar_style = "success"
        self.label.value = f"{self.bar.max} / {self.bar.max} · {text}"
        if self._handle is not None:  # the output's text form, for viewers without widgets
            self._handle.update(self._bundle(), raw=True)

    _handle: Any = None

    def _bundle(self) -> dict:
        bundle = dict(self.widget._repr_mimebundle_() or {})
        bundle["text/plain"] = f"{self.bar.description}: {self.label.value}"
        return bundle

    def _ipython_display_(self) -> None:
        from IPython.display import display

        self._handle = display(self._bundle(), raw=True, display_id=True)


class Panel:
    """A headless-runnable widget panel: named controls, a Run button, a status line and an image.

    Args:
        title: heading shown above the controls.
        action: ``action(values) -> result`` with ``values`` the controls' current values by name;
            a package function (the panel adds no logic of its own).
        sliders / toggles / controls: named ipywidgets (sliders, checkboxes, anything else with
            ``.value``: dropdowns, text boxes, multi-selects).
        show: ``show(result) -> str | None`` after each run; a returned string is the status line.
        picture: ``picture(result) -> (H, W, 3) uint8`` for the panel's image widget (live in
            JupyterLab; headless cells display pictures explicitly).
        auto: re-run whenever a control changes (for fast actions, e.g. a Poisson solve); the
            panel then has no Run button. Otherwise the controls take effect when Run is pressed.

    ``panel.run()`` is what the button does; cells call it after setting values in code. Long
    actions report to ``panel.progress`` (a :class:`Progress` shown in the panel while they run).
    """

    def __init__(
        self,
        title: str,
        action: Callable[[dict], Any],
        *,
        sliders: Mapping[str, Any] | None = None,
        toggles: Mapping[str, Any] | None = None,
        controls: Mapping[str, Any] | None = None,
        show: Callable[[Any], str | None] | None = None,
        picture: Callable[[Any], np.ndarray] | None = None,
        auto: bool = False,
        run_label: str = "Run",
    ):
        import ipywidgets as w

        self.title = title
        self.action = action
        self.sliders = dict(sliders or {})
        self.toggles = dict(toggles or {})
        self.controls = dict(controls or {})
        names = list(self.sliders) + list(self.toggles) + list(self.controls)
        if len(set(names)) != len(names):
            raise ConfigError(f"panel {title!r}: control names must be unique, got {names}")
        self._show = show
        self._picture = picture
        self.result: Any = None
        self.runs = 0
        self.button = w.Button(description=run_label, button_style="primary")
        self.button.on_click(self._on_click)
        self.progress = Progress(title)
        self.progress.widget.layout.display = "none"
        self.status = w.HTML(value="")
        self.image = w.Image(format="png", layout=w.Layout(max_width="720px"))
        self.image.layout.display = "none"
        hint = (
            "updates when a control is released"
            if auto
            else f"set the controls, then press {run_label} (nothing runs before)"
        )
        children = [w.HTML(f"<b>{title}</b> <i style='color:#666'>({hint})</i>"), *self.sliders.values()]
        if self.toggles:
            children.append(w.HBox(list(self.toggles.values())))
        children += [*self.controls.values()]
        if not auto:
            children.append(self.button)
        children += [self.progress.widget, self.status, self.image]
        self.widget = w.VBox(children)
        self.auto = auto
        self._hold = False
        if auto:
            for ctl in self.all_controls().values():
                ctl.observe(self._on_change, names="value")

    def _on_change(self, _change) -> None:
        if not self._hold:
            self._run_from_widget()

    def _on_click(self, _button) -> None:
        self._run_from_widget()

    def _run_from_widget(self) -> None:
        """A run started by a widget: errors go to the status line (there is no cell to raise into)."""
        try:
            self.run()
        except Exception:  # shown in the status line by run()
            pass

    def hold(self):
        """A context in which control changes do not re-run an auto panel (one run after several changes)."""
        import contextlib

        @contextlib.contextmanager
        def held():
            previous, self._hold = self._hold, True
            try:
                yield self
            finally:
                self._hold = previous

        return held()

    def all_controls(self) -> dict[str, Any]:
        return {**self.sliders, **self.toggles, **self.controls}

    def values(self) -> dict[str, Any]:
        """The current value of every control, by name."""
        return {name: ctl.value for name, ctl in self.all_controls().items()}

    def set(self, **values) -> Panel:
        """Set controls by name (``panel.set(lambda_sym=5.0)``); unknown names are an error."""
        controls = self.all_controls()
        unknown = [name for name in values if name not in controls]
        if unknown:
            known = ", ".join(controls)
            raise ConfigError(f"panel {self.title!r} has no control {unknown[0]!r} (has: {known})")
        with self.hold():  # an auto panel runs once after all values are set, not once per value
            for name, value in values.items():
                controls[name].value = value
        if self.auto:
            self.run()
        return self

    def run(self) -> Any:
        """Call the action with the current values; update the status line and image; return the result."""
        self.button.disabled = True
        self.status.value = "running…"
        try:
            self.result = self.action(self.values())
        except Exception as exc:
            self.status.value = f"<span style='color:#b00'>{type(exc).__name__}: {exc}</span>"
            raise
        finally:
            self.button.disabled = False
        self.runs += 1
        text = self._show(self.result) if self._show is not None else None
        self.status.value = f"<pre>{text}</pre>" if text else f"done (run {self.runs})"
        if self._picture is not None:
            self.set_picture(self._picture(self.result))
        return self.result

    def set_picture(self, image: np.ndarray) -> None:
        """Show ``image`` ``(H, W, 3)`` uint8 in the panel's image widget."""
        self.image.value = png_bytes(image)
        self.image.layout.display = None

    def snapshot(self) -> None:
        """Display the panel's current picture as a separate static image."""
        if self.image.value:
            from IPython.display import Image, display

            display(Image(data=self.image.value, format="png"))

    def _ipython_display_(self) -> None:
        """The panel's widget; the bundle also carries its current picture as ``image/png``, which
        a viewer without live widgets (GitHub, an untrusted notebook) shows instead."""
        from IPython.display import display

        bundle = self.widget._repr_mimebundle_() or {}
        if self.image.value:
            import base64

            bundle["image/png"] = base64.b64encode(self.image.value).decode("ascii")
        bundle["text/plain"] = repr(self)
        display(bundle, raw=True)

    def __repr__(self) -> str:
        vals = ", ".join(
            f"{k}={_cell(v, 3) if isinstance(v, float) else repr(v)}" for k, v in self.values().items()
        )
        return f"Panel({self.title!r}: {vals})"


def png_bytes(image: np.ndarray) -> bytes:
    """PNG encoding of an ``(H, W, 3)`` uint8 image."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image)).save(buf, format="PNG")
    return buf.getvalue()


def _numpy(x, dtype) -> np.ndarray:
    if torch.is_tensor(x):
        x = x.detach().cpu().numpy()
    return np.asarray(x) if dtype is None else np.asarray(x, dtype=dtype)


# --------------------------------------------------------------------------------------------
# 03: Jacobians edited by hand (notebooks/03_jacobian_deformer.ipynb)
# --------------------------------------------------------------------------------------------
MATRIX_KEYS = tuple(f"J{r}{c}" for r in range(3) for c in range(3))


def matrix_from_values(values: Mapping[str, float], prefix: str = "J") -> np.ndarray:
    """The 3×3 matrix of slider values ``J00 … J22`` (row, column)."""
    return np.array([[float(values[f"{prefix}{r}{c}"]) for c in range(3)] for r in range(3)])


def matrix_sliders(prefix: str = "J", lo: float = -1.5, hi: float = 2.5) -> dict[str, Any]:
    """Nine sliders ``J00 … J22`` at the identity."""
    return {
        f"{prefix}{r}{c}": slider(1.0 if r == c else 0.0, lo, hi, step=0.05, description=f"{prefix}[{r},{c}]")
        for r in range(3)
        for c in range(3)
    }


class JacobianEditor:
    """A :class:`~geostyle_lab.geometry.deform.JacobianField` on a mesh with one matrix set on a region.

    ``deform(matrix, region)`` sets ``J_f = matrix`` on the region's faces (all faces, or one
    part of ``face_labels``), the identity elsewhere, and returns the Poisson-solved vertices
    ``(V, 3)`` float64. The solver is factored once, in the constructor.
    """

    def __init__(self, vertices, faces, face_labels=None, part_names: Sequence[str] | None = None):
        from geostyle_lab.geometry.deform import JacobianField

        self.vertices0 = _numpy(vertices, np.float64)
        self.faces = _numpy(faces, np.int64)
        self.face_labels = None if face_labels is None else _numpy(face_labels, np.int64)
        labels = [] if self.face_labels is None else sorted(set(self.face_labels.tolist()))
        names = list(part_names) if part_names is not None else [f"part {i}" for i in labels]
        self.regions = {"all": None, **{names[i]: i for i in labels}}
        self.field = JacobianField((self.vertices0, self.faces), dtype=torch.float64)

    def region_mask(self, region: str) -> np.ndarray:
        """(F,) bool faces of ``region`` (``"all"`` or a part name)."""
        if region not in self.regions:
            raise ConfigError(f"unknown region {region!r}; expected one of {', '.join(self.regions)}")
        label = self.regions[region]
        if label is None:
            return np.ones(len(self.faces), dtype=bool)
        return self.face_labels == label

    @torch.no_grad()
    def deform(self, matrix, region: str = "all") -> np.ndarray:
        mask = torch.as_tensor(self.region_mask(region))
        jac = torch.eye(3, dtype=torch.float64).repeat(len(self.faces), 1, 1)
        jac[mask] = torch.as_tensor(np.asarray(matrix, np.float64))
        self.field.jacobians.copy_(jac)
        return self.field.vertices().numpy()


def jacobian_panel(editor: JacobianEditor, *, auto: bool = True, window_size=(360, 300)) -> Panel:
    """Nine sliders for a Jacobian and a region picker; each change re-solves the Poisson system."""
    import ipywidgets as w

    sliders = matrix_sliders()
    region = w.Dropdown(options=list(editor.regions), value="all", description="region")

    def action(values):
        matrix = matrix_from_values(values)
        verts = editor.deform(matrix, values["region"])
        return {"vertices": verts, "matrix": matrix, "region": values["region"]}

    def picture(result):
        mask = editor.region_mask(result["region"]).astype(float)
        return show_mesh(
            MeshItem(result["vertices"], editor.faces, scalars=mask, cmap="coolwarm", clim=(0.0, 1.0)),
            window_size=window_size,
            display=False,
        )

    def show(result):
        det = float(np.linalg.det(result["matrix"]))
        ext = np.ptp(result["vertices"], axis=0)
        return f"det J = {det:.3g}   bbox extents x, y, z = {ext[0]:.3f}, {ext[1]:.3f}, {ext[2]:.3f}"

    return Panel(
        "Jacobian of a region",
        action,
        sliders=sliders,
        controls={"region": region},
        show=show,
        picture=picture,
        auto=auto,
    )


# --------------------------------------------------------------------------------------------
# 05: symmetry (notebooks/05_symmetry.ipynb)
# --------------------------------------------------------------------------------------------
def asymmetric_bump(vertices, amplitude: float, normal=(1.0, 0.0, 0.0), width: float = 0.35) -> np.ndarray:
    """``vertices (V, 3)`` with a smooth bump on the positive side of the plane ``normal · x = 0``.

    The vertices with ``normal · x > 0`` move by ``amplitude · exp(-|x - c|² / width²)`` along the
    normal, ``c`` the farthest vertex on that side: a deterministic break of the mirror symmetry.
    """
    v = _numpy(vertices, np.float64)
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    side = v @ n
    c = v[int(np.argmax(side))]
    weight = np.exp(-np.sum((v - c) ** 2, axis=1) / width**2) * (side > 0)
    return v + amplitude * weight[:, None] * n


def symmetrize(vertices, pairs, *, steps: int = 50, lr: float = 0.01) -> tuple[np.ndarray, list[dict]]:
    """Adam on the vertices minimizing L_sym alone (a demo of its gradient); returns (vertices, history)."""
    from geostyle_lab.geometry.symmetry import symmetry_loss

    v = torch.tensor(_numpy(vertices, np.float64), requires_grad=True)
    opt = torch.optim.Adam([v], lr=lr)
    history = []
    for it in range(steps):
        terms = symmetry_loss(v, pairs)
        history.append({"iteration": it, **{k: float(t.detach()) for k, t in terms.items()}})
        opt.zero_grad()
        terms["sym"].backward()
        opt.step()
    return v.detach().numpy(), history


def symmetry_panel(samples: Mapping[str, Any], *, window_size=(360, 300), auto: bool = True) -> Panel:
    """Detect mirror planes of a sample after an asymmetric bump; show the pairs of the best plane.

    ``samples``: name -> :class:`~geostyle_lab.geometry.samples.Sample`. Controls: the sample, the bump
    amplitude, the acceptance rule (``mode``) and the pair tolerance τ1; each change re-detects
    (``auto``). Choosing a rule resets τ1 to the rule's value.
    """
    import ipywidgets as w

    from geostyle_lab.geometry.symmetry import MODES, detect_symmetry

    controls = {
        "sample": w.Dropdown(options=list(samples), description="sample"),
        "mode": w.Dropdown(options=list(MODES), value="tolerant", description="mode"),
    }
    sliders = {
        "bump": slider(0.0, 0.0, 0.2, step=0.005, description="bump amplitude"),
        "pair_tol": slider(0.02, 0.001, 0.1, log=True, description="τ1 pair tolerance"),
    }

    panel: Panel

    def mode_default(change):  # a new rule set starts from its own tolerance (one detection, not two)
        with panel.hold():
            sliders["pair_tol"].value = MODES[change["new"]]["pair_tol"]

    controls["mode"].observe(mode_default, names="value")

    def action(values):
        s = samples[values["sample"]]
        verts = asymmetric_bump(s.mesh.vertices, values["bump"])
        planes = detect_symmetry(verts, mode=values["mode"], pair_tol=values["pair_tol"])
        return {"vertices": verts, "faces": s.mesh.faces, "planes": planes}

    def show(result):
        if not result["planes"]:
            return "no symmetry plane accepted"
        return "\n".join(
            f"plane {i}: n = {np.round(p.normal, 3).tolist()}, pairs = {len(p.pairs)}, score = {p.score:.3f}"
            for i, p in enumerate(result["planes"])
        )

    def picture(result):
        pts = None
        if result["planes"]:
            pairs = result["planes"][0].pairs
            pick = pairs[:: max(len(pairs) // 60, 1)]
            pts = result["vertices"][pick.ravel()]
        return show_mesh(
            MeshItem(result["vertices"], result["faces"], points=pts), window_size=window_size, display=False
        )

    panel = Panel(
        "Symmetry detection",
        action,
        sliders=sliders,
        controls=controls,
        show=show,
        picture=picture,
        auto=auto,
    )
    return panel


def planes_found(sample, bump: float, mode: str = "tolerant", pair_tol: float | None = None) -> int:
    """How many mirror planes ``detect_symmetry`` accepts on ``sample`` after :func:`asymmetric_bump`.

    ``pair_tol`` default: the rule's own τ1 (:data:`geostyle_lab.geometry.symmetry.MODES`).
    """
    from geostyle_lab.geometry.symmetry import detect_symmetry

    verts = asymmetric_bump(sample.mesh.vertices, bump)
    return len(detect_symmetry(verts, mode=mode, pair_tol=pair_tol))


# --------------------------------------------------------------------------------------------
# 04: parts and cages (notebooks/04_parts_and_cages.ipynb)
# --------------------------------------------------------------------------------------------
def box_lines(box) -> tuple[np.ndarray, np.ndarray]:
    """The 8 corners ``(8, 3)`` and 12 edges ``(12, 2)`` of one
    :class:`~geostyle_lab.geometry.cage.OrientedBox`."""
    corners = box.corners().detach().double().cpu().numpy().reshape(8, 3)
    # corner k has bits (k & 1, k >> 1 & 1, k >> 2 & 1) along the box axes: edges flip one bit
    edges = np.array([(k, k | 1 << a) for k in range(8) for a in range(3) if not k >> a & 1], dtype=np.int64)
    return corners, edges


def rotation_y(degrees: float) -> torch.Tensor:
    """(3, 3) rotation about +Y (counter-clockwise seen from +Y)."""
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float64)


def matrix_to_6d(rot: torch.Tensor) -> torch.Tensor:
    """The 6D parameters of ``rot: (3, 3)`` in the layout the kit's :class:`CageTransform` uses."""
    from geostyle_lab.geometry.cage import rotation_6d_to_matrix

    for candidate in (rot[:, :2].T.reshape(6), rot[:2, :].reshape(6)):
        if torch.allclose(rotation_6d_to_matrix(candidate[None].double())[0], rot.double(), atol=1e-9):
            return candidate
    raise ConfigError("cannot express the rotation in the 6D parametrization")


class CageEditor:
    """Auxiliary mesh and part cages of a sample, moved by hand (one part at a time).

    ``move(part, scale, angle, translation)`` sets that part's
    :class:`~geostyle_lab.geometry.cage.CageTransform`
    (uniform scale, rotation about +Y in degrees, translation) and returns the moved sphere
    centres ``(S, 3)``, the transformed boxes and the cage loss of the *source* vertices against
    the moved cages: what the Jacobian step has to pay before it follows the cage.
    """

    def __init__(self, sample, *, num_samples: int = 256, radius: float = 0.03, seed: int = 0):
        from geostyle_lab.geometry.cage import Cages, build_aux_mesh
        from geostyle_lab.geometry.parts import face_to_vertex_labels

        self.sample = sample
        self.vertices = torch.as_tensor(sample.mesh.vertices, dtype=torch.float64)
        self.faces = np.asarray(sample.mesh.faces, np.int64)
        self.vertex_labels = torch.as_tensor(
            face_to_vertex_labels(self.faces, sample.face_labels, len(self.vertices)), dtype=torch.long
        )
        self.aux = build_aux_mesh(
            self.vertices, self.vertex_labels, num_samples=num_samples, radius=radius, seed=seed
        )
        self.cages = Cages.fit(self.vertices, self.vertex_labels, sample.num_parts)

    @torch.no_grad()
    def move(self, part: str, scale: float = 1.0, angle: float = 0.0, translation=(0.0, 0.0, 0.0)) -> dict:
        from geostyle_lab.geometry.cage import cage_loss

        if part not in self.sample.part_names:
            raise ConfigError(f"unknown part {part!r}; expected one of {', '.join(self.sample.part_names)}")
        k = self.sample.part_names.index(part)
        t = self.cages.transform
        t.reset_parameters()
        if t.rotation_kind != "6d":
            raise ConfigError("CageEditor needs the 6D rotation parametrization")
        t.scale[k] = float(scale)
        t.rotation[k] = matrix_to_6d(rotation_y(angle)).to(t.rotation)
        t.translation[k] = torch.as_tensor(translation, dtype=t.translation.dtype)
        centres = self.cages.transform_points(self.aux.centres, self.aux.labels)
        loss = cage_loss(self.vertices, self.vertex_labels, self.cages)
        return {
            "part": part,
            "index": k,
            "centres": centres,
            "boxes": self.cages.transformed_boxes(),
            "cage_loss": float(loss),
        }

    def follow_cage(self, *, steps: int = 30, lr: float = 0.02) -> tuple[np.ndarray, list[float]]:
        """Adam on the Jacobians of a fresh :class:`~geostyle_lab.geometry.deform.JacobianField` minimizing
        L_cage alone against the cages as last moved; returns ``(vertices (V, 3), losses)``."""
        from geostyle_lab.geometry.cage import cage_loss
        from geostyle_lab.geometry.deform import JacobianField

        field = JacobianField((self.vertices.numpy(), self.faces), dtype=torch.float64)
        opt = torch.optim.Adam(field.parameters(), lr=lr)
        losses = []
        for _ in range(steps):
            loss = cage_loss(field.vertices(), self.vertex_labels, self.cages)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        with torch.no_grad():
            return field.vertices().numpy(), losses

    def picture(self, result: Mapping, *, window_size=(360, 300)) -> np.ndarray:
        """Source mesh with the edited box (left), moved auxiliary spheres with all boxes (right)."""
        k = result["index"]
        labels = np.asarray(self.sample.face_labels)
        box = box_lines(result["boxes"][k])
        left = MeshItem(
            self.vertices.numpy(),
            self.faces,
            scalars=(labels == k).astype(float),
            cmap="coolwarm",
            clim=(0.0, 1.0),
            lines=[(*box, "black")],
            title="mesh + cage",
        )
        aux_v = self.aux.mesh_vertices(result["centres"]).numpy()
        sphere_labels = np.repeat(self.aux.labels.numpy(), self.aux.template_vertices.shape[0])
        right = MeshItem(
            aux_v,
            self.aux.faces.numpy(),
            scalars=sphere_labels,
            title="aux mesh",
            lines=[(*box_lines(result["boxes"][i]), "gray") for i in range(self.cages.num_parts)],
        )
        return show_mesh(left, right, window_size=window_size, display=False)


def cage_panel(editor: CageEditor, *, auto: bool = True) -> Panel:
    """Part picker, scale, rotation about +Y and translation sliders for one part's cage.

    Each change moves the cage and redraws (``auto``; a move is a few milliseconds plus the picture).
    """
    import ipywidgets as w

    controls = {"part": w.Dropdown(options=list(editor.sample.part_names), description="part")}
    sliders = {
        "scale": slider(1.0, 0.5, 2.0, step=0.05, description="scale s"),
        "angle": slider(0.0, -90.0, 90.0, step=5.0, description="rotation about y (deg)"),
        "tx": slider(0.0, -0.5, 0.5, step=0.02, description="T x"),
        "ty": slider(0.0, -0.5, 0.5, step=0.02, description="T y"),
        "tz": slider(0.0, -0.5, 0.5, step=0.02, description="T z"),
    }

    def action(values):
        return editor.move(
            values["part"], values["scale"], values["angle"], (values["tx"], values["ty"], values["tz"])
        )

    return Panel(
        "Cage of one part",
        action,
        sliders=sliders,
        controls=controls,
        show=lambda r: f"cage loss of the source vertices: {r['cage_loss']:.4g}",
        picture=editor.picture,
        auto=auto,
    )


# --------------------------------------------------------------------------------------------
# 00, 06, 07, 08: the pipeline (notebooks/06_coarse_to_fine.ipynb)
# --------------------------------------------------------------------------------------------
LAMBDAS = {
    "lambda_aux_sds": ("λ1 SDS (aux)", 0.1, 100.0),
    "lambda_aux_sym": ("λ2 L_sym (aux)", 0.01, 100.0),
    "lambda_sds": ("λ3 SDS", 0.1, 100.0),
    "lambda_reg": ("λ4 L_reg", 1e-5, 1.0),
    "lambda_sym": ("λ5 L_sym", 0.01, 100.0),
    "lambda_cage": ("λ6 L_cage", 1.0, 1e4),
}
"""The six loss weights (docs/method.md §8): config field -> (label, slider min, slider max)."""


def notebook_config(size: str | None = None, **overrides):
    """The stylization config of the notebooks: a miniature of the demo in CI, the demo or SDXL in full.

    - ``ci``: :func:`geostyle_lab.config.demo_config` cut to 16 iterations (8 coarse), 2 views,
      64² renders, the reference posterior at 32², 48 spheres — a few seconds per iteration on a
      2-core CPU, enough to see the stages work, not to see a converged result.
    - ``full``: the paper's preset with SDXL when ``GEOSTYLE_SDXL_MODEL`` names a model (and
      ``GEOSTYLE_LORA`` a style LoRA; CUDA when available); else the full demo (160 iterations).
    """
    from geostyle_lab.config import demo_config, preset

    size = notebook_size() if size is None else size
    if size == "ci":
        cfg = demo_config().override(
            {
                "iters": 16,
                "coarse_iters": 8,
                "views_per_iter": 2,
                "resolution": 64,
                "reference_resolution": 32,
                "aux_samples": 48,
                "turntable_frames": 4,
            }
        )
    elif os.environ.get("GEOSTYLE_SDXL_MODEL"):
        cfg = preset("paper").override(
            {
                "guidance": "sdxl",
                "model": os.environ["GEOSTYLE_SDXL_MODEL"],
                "lora": os.environ.get("GEOSTYLE_LORA"),
                "device": "cuda" if torch.cuda.is_available() else "cpu",
            }
        )
    else:
        cfg = demo_config()
    return cfg.override(overrides) if overrides else cfg


@dataclass
class DemoSetup:
    """What the pipeline notebooks share: source and style samples, references, config, guidance."""

    source: Any
    style: Any
    references: Any
    cfg: Any
    guidance: Any

    def with_config(self, cfg) -> DemoSetup:
        """The same setup with another config. The guidance is kept when every field it is built
        from (:data:`geostyle_lab.pipeline.GUIDANCE_FIELDS`: seed, background, CFG, LoRA scale,
        encoder, style, ...) agrees, else rebuilt; a new ``style`` folder also reloads the references."""
        from geostyle_lab.guidance.references_io import load_references
        from geostyle_lab.pipeline import GUIDANCE_FIELDS, build_guidance

        if all(getattr(cfg, k) == getattr(self.cfg, k) for k in GUIDANCE_FIELDS):
            return DemoSetup(self.source, self.style, self.references, cfg, self.guidance)
        references = self.references
        if cfg.style != self.cfg.style and cfg.style:
            references = load_references(cfg.style)
        guidance = build_guidance(cfg, self.source.mesh, references)
        return DemoSetup(self.source, self.style, references, cfg, guidance)


def demo_setup(
    cfg=None,
    *,
    source: str = "quadruped",
    style: str = "quadruped_giraffe",
    ref_views: int | None = None,
    ref_resolution: int = 128,
) -> DemoSetup:
    """The offline demo: ``source`` stylized toward references rendered from the ``style`` sample.

    The references carry their views, so the reference prior is view-conditioned
    (docs/method.md §11). ``ref_views`` default: 8 (as ``geostyle demo``).
    """
    from geostyle_lab.geometry.samples import load_sample
    from geostyle_lab.guidance.references_io import render_references
    from geostyle_lab.pipeline import build_guidance

    cfg = notebook_config() if cfg is None else cfg
    src, sty = load_sample(source), load_sample(style)
    refs = render_references(sty.mesh, n_views=ref_views or 8, resolution=ref_resolution)
    return DemoSetup(src, sty, refs, cfg, build_guidance(cfg, src.mesh, refs))


@dataclass
class RunOutput:
    """A finished (or stopped) run: the stylizer, its history, final vertices (normalized) and metrics."""

    stylizer: Any
    history: list[dict]
    vertices: np.ndarray
    metrics: dict

    @property
    def faces(self) -> np.ndarray:
        return np.asarray(self.stylizer.mesh.faces)

    def final(self, keys: Sequence[str] = ("sds", "reg", "sym", "cage"), last: int = 4) -> dict[str, float]:
        """The mean of each loss term over the last ``last`` iterations where it was computed."""
        out = {}
        for k in keys:
            vals = [h[k] for h in self.history if k in h][-last:]
            if vals:
                out[k] = float(np.mean(vals))
        return out


def run_stylizer(
    setup: DemoSetup,
    *,
    progress: bool | Progress = True,
    preview: Callable[[Any], None] | None = None,
    preview_every: int = 0,
    metrics: bool = True,
) -> RunOutput:
    """Run ``setup.cfg`` through the pipeline's own loop (:func:`geostyle_lab.pipeline.stylize`,
    no output folder) with a progress bar; its callback drives the bar and the previews.

    Every random draw is seeded by ``setup.cfg.seed``, as in ``geostyle stylize`` (torch's global
    generator is left alone), and the kit's warnings (e.g. a skipped non-finite step) are shown.
    ``progress``: ``True`` displays a new :class:`Progress` bar in the cell's output (in IPython;
    a tqdm bar on stderr elsewhere), a :class:`Progress` reports to that bar (a panel's: a
    full bar is restarted, a partly filled one continues, so that several runs share one bar),
    ``False`` none. ``preview(stylizer)`` is called every ``preview_every`` iterations (live
    pictures in a panel). ``metrics``: keep the run's metrics (``False``: an empty dict).
    """
    from geostyle_lab.pipeline import stylize

    iters = setup.cfg.iters
    bar: Any = None
    if isinstance(progress, Progress):
        bar = progress
        if bar.value == 0 or bar.value >= bar.total:
            bar.begin(iters)
    elif progress and _in_ipython():
        bar = Progress("stylize").begin(iters)
        from IPython.display import display

        display(bar)
    elif progress:
        from tqdm.auto import tqdm

        bar = _TqdmProgress(tqdm(total=iters, desc="stylize", unit="it"))

    stylizers: list = []

    def on_step(st, record: dict) -> None:
        if not stylizers:
            stylizers.append(st)
        if bar is not None:
            bar.advance(f"{record['stage']} stage")
        if preview is not None and preview_every and st.iteration % preview_every == 0:
            preview(st)

    result = stylize(
        setup.cfg,
        setup.source.mesh,
        guidance=setup.guidance,
        references=setup.references,
        face_labels=setup.source.face_labels,
        callbacks=[on_step],
        progress=False,
    )
    st = stylizers[0]
    if bar is not None and bar.value >= bar.total:
        bar.finish(f"{st.iteration} iterations")
    with torch.no_grad():
        verts = st.vertices().double().cpu().numpy()
    return RunOutput(st, result.history, verts, result.metrics if metrics else {})


class _TqdmProgress:
    """The :class:`Progress` interface on a tqdm bar (runs outside IPython)."""

    def __init__(self, bar):
        self._bar = bar

    @property
    def value(self) -> int:
        return int(self._bar.n)

    @property
    def total(self) -> int:
        return int(self._bar.total)

    def advance(self, text: str = "") -> None:
        self._bar.set_postfix_str(text, refresh=False)
        self._bar.update(1)

    def finish(self, text: str = "") -> None:
        self._bar.close()


def config_from_values(base, values: Mapping[str, Any]):
    """A config from panel values: λ sliders, ``iters``, toggles ``cage`` / ``symmetry``, ``encoder``,
    ``local_parts``, ``text``.

    ``cage=False`` removes the coarse stage (no cage loss, no auxiliary steps): every iteration is
    a fine one. ``symmetry=False`` sets ``symmetry="off"``. A new ``iters`` keeps the coarse /
    cage fractions of ``base``.
    """
    changes: dict[str, Any] = {k: float(values[k]) for k in LAMBDAS if k in values}
    if "iters" in values:
        iters = int(values["iters"])
        changes["iters"] = iters
        changes["coarse_iters"] = round(base.coarse_iters * iters / base.iters)
        changes["cage_iters"] = round(base.cage_iters * iters / base.iters)
    if "cage" in values and not values["cage"]:
        changes.update(coarse_iters=0, cage_iters=0, lambda_cage=0.0)
    if "symmetry" in values:
        changes["symmetry"] = base.symmetry if values["symmetry"] else "off"
    if "encoder" in values:
        changes["encoder_mode"] = values["encoder"]
    if "local_parts" in values:
        parts = [int(p) for p in values["local_parts"]]
        changes["local_parts"] = parts or None
    if "text" in values:
        changes["text_condition"] = str(values["text"]).strip() or None
    return base.override(changes, source="panel")


def stylize_panel(
    setup: DemoSetup, *, preview_every: int | None = None, frames: int = 4, resolution: int = 96
) -> Panel:
    """Sliders for λ1…λ6 and the iterations, cage / symmetry toggles, Run: the whole pipeline.

    Each run builds a fresh :class:`~geostyle_lab.pipeline.Stylizer` from
    :func:`config_from_values` and shows a turntable preview every ``preview_every`` iterations.
    """
    cfg = setup.cfg
    sliders = {
        k: slider(getattr(cfg, k), lo, hi, log=True, description=label)
        for k, (label, lo, hi) in LAMBDAS.items()
    }
    sliders["iters"] = slider(cfg.iters, 1, max(4 * cfg.iters, 8), integer=True, description="iterations N2")
    toggles = {
        "cage": toggle(True, "coarse stage (cages)"),
        "symmetry": toggle(cfg.symmetry != "off", "symmetry"),
    }
    panel: Panel

    def strip(vertices) -> np.ndarray:
        from geostyle_lab.viz import turntable_images

        return np.concatenate(
            list(turntable_images(vertices, setup.source.mesh.faces, frames=frames, resolution=resolution)),
            axis=1,
        )

    def action(values):
        run_setup = setup.with_config(config_from_values(cfg, values))
        every = preview_every if preview_every is not None else max(run_setup.cfg.iters // 4, 1)
        return run_stylizer(
            run_setup,
            progress=panel.progress,
            preview=lambda st: panel.set_picture(strip(st.vertices().detach())),
            preview_every=every,
        )

    def show(result: RunOutput) -> str:
        m = result.metrics
        return (
            f"{len(result.history)} iterations; final losses {rounded(result.final(), 3)}; silhouette IoU "
            f"{m.get('silhouette_iou_source', 0):.3f} -> {m.get('silhouette_iou_result', 0):.3f}"
        )

    panel = Panel(
        "GeoStyle coarse-to-fine",
        action,
        sliders=sliders,
        toggles=toggles,
        show=show,
        picture=lambda r: strip(r.vertices),
    )
    return panel


ABLATIONS = {
    "full method": {},
    "no cage loss": {"cage": False},
    "no symmetry": {"symmetry": False},
}
"""The ablations of 07_ablations: name -> panel values changed from the full method."""

ABLATION_KEYS = (
    "silhouette_iou_result",
    "chamfer_to_source",
    "normal_consistency_result",
    "jacobian_distortion_mean",
    "inverted_faces",
)


ABLATION_LABELS = {
    "silhouette_iou_result": "IoU(style)↑",
    "chamfer_to_source": "Chamfer(src)",
    "normal_consistency_result": "normals↑",
    "jacobian_distortion_mean": "distortion↓",
    "inverted_faces": "inverted↓",
}
"""Short column names of :func:`ablation_table` (the table fits a narrow notebook column)."""


def run_ablations(
    setup: DemoSetup, variants: Mapping[str, Mapping] | None = None, *, progress: bool | Progress = True
) -> dict[str, RunOutput]:
    """One run per variant (``name -> values`` for :func:`config_from_values`), same seed and views.

    One progress bar covers all runs (``progress``: as :func:`run_stylizer`).
    """
    variants = ABLATIONS if variants is None else variants
    configs = {name: config_from_values(setup.cfg, values) for name, values in variants.items()}
    total = sum(cfg.iters for cfg in configs.values())
    bar: Any = progress
    if progress is True and _in_ipython():
        from IPython.display import display

        bar = Progress("ablations")
        display(bar)
    if isinstance(bar, Progress):
        bar.begin(total)
    out = {}
    for name, cfg in configs.items():
        if isinstance(bar, Progress):
            bar.label.value = f"{bar.value} / {bar.total} · {name}"
        out[name] = run_stylizer(setup.with_config(cfg), progress=bar)
    return out


def ablation_table(runs: Mapping[str, RunOutput], keys: Sequence[str] = ABLATION_KEYS, sig: int = 3) -> str:
    """:func:`metrics_table` of the runs' metrics, with the short column names of ``ABLATION_LABELS``."""
    return metrics_table({name: r.metrics for name, r in runs.items()}, keys, sig, labels=ABLATION_LABELS)


def ablation_panel(setup: DemoSetup, variants: Mapping[str, Mapping] | None = None) -> Panel:
    """One toggle per ablation; Run runs the checked ones and shows the metrics table."""
    variants = dict(ABLATIONS if variants is None else variants)
    toggles = {name: toggle(True, name) for name in variants}

    def action(values):
        chosen = {name: variants[name] for name in variants if values[name]}
        return run_ablations(setup, chosen, progress=panel.progress)

    panel = Panel("Ablations", action, toggles=toggles, show=ablation_table)
    return panel


# --------------------------------------------------------------------------------------------
# 01, 02: what SDS sees, and the two encoders (notebooks/01_style_extraction.ipynb, 02_...)
# --------------------------------------------------------------------------------------------
def _tile(image, size: int) -> np.ndarray:
    """``(3, H, W)`` / ``(H, W, 3)`` float in [0, 1] -> ``(size, size, 3)`` uint8 (nearest)."""
    a = _numpy(image, np.float64)
    if a.ndim == 3 and a.shape[0] in (3, 4) and a.shape[-1] not in (3, 4):
        a = np.moveaxis(a, 0, -1)
    a = a[..., :3]
    rows = (np.arange(size) * a.shape[0] // size).clip(0, a.shape[0] - 1)
    cols = (np.arange(size) * a.shape[1] // size).clip(0, a.shape[1] - 1)
    return (np.clip(a[rows][:, cols], 0, 1) * 255).round().astype(np.uint8)


def noise_panel(image, *, size: int = 160, seed: int = 0) -> Panel:
    """A time-step slider over SDXL's noise schedule: the clean image, the noise, and the noisy
    image ``x_t = sqrt(ᾱ_t) x + sqrt(1 - ᾱ_t) ε`` that SDS denoises at ``t``, with the weight
    ``w(t) = 1 - ᾱ_t`` (in pixels here, for the picture; SDS works on latents)."""
    from geostyle_lab.guidance.sds import ddpm_alphas_cumprod

    abar = ddpm_alphas_cumprod()
    x = _numpy(image, np.float64)
    x = np.moveaxis(x, -1, 0) if x.ndim == 3 and x.shape[-1] in (3, 4) else x
    x = x[:3] * 2 - 1  # [-1, 1], as the models see images
    eps = np.random.default_rng(seed).standard_normal(x.shape)
    sliders = {"t": slider(500, 20, 980, step=10, integer=True, description="time step t")}

    def action(values):
        t = int(values["t"])
        a = float(abar[t])
        xt = np.sqrt(a) * x + np.sqrt(1 - a) * eps
        return {"t": t, "alpha_bar": a, "weight": 1 - a, "x_t": xt}

    def picture(result):
        tiles = [_tile((im + 1) / 2, size) for im in (x, eps / 3, result["x_t"])]
        gap = np.full((size, 6, 3), 255, np.uint8)
        return np.concatenate([tiles[0], gap, tiles[1], gap, tiles[2]], axis=1)

    def show(result):
        return (
            f"t = {result['t']}: sqrt(ᾱ_t) = {np.sqrt(result['alpha_bar']):.3f} (signal), "
            f"sqrt(1 - ᾱ_t) = {np.sqrt(1 - result['alpha_bar']):.3f} (noise), "
            f"w(t) = 1 - ᾱ_t = {result['weight']:.3f}\npictures: x, ε, x_t"
        )

    return Panel("The noisy input of SDS", action, sliders=sliders, show=show, picture=picture, auto=True)


def latent_tiles(components, encoder, mesh, *, azimuth: float, elevation: float = 20.0, resolution: int = 64):
    """The latents of one view of ``mesh`` through the VAE (top row) and the fitted map (bottom),
    channel by channel, each scaled to [0, 1]: a ``(2 × 64, C × 64, 3)`` uint8 picture and the
    per-view R² of the fitted map against the VAE."""
    import matplotlib

    from geostyle_lab.guidance.encoder import encode_latents
    from geostyle_lab.render import Renderer, sample_views

    view = sample_views(1, azimuth=float(azimuth), elevation=float(elevation))
    verts = torch.as_tensor(np.asarray(mesh.vertices)).float()
    rgb = Renderer(resolution=resolution)(verts, torch.as_tensor(np.asarray(mesh.faces)), view)["rgb"]
    with torch.no_grad():
        z_vae = encode_latents(components.vae, rgb, generator=torch.Generator().manual_seed(0))[0]
        z_lin = encoder(rgb, latent_size=z_vae.shape[-1])[0]
    cmap = matplotlib.colormaps["magma"]
    rows = []
    for z in (z_vae, z_lin):
        tiles = []
        for c in range(z.shape[0]):
            v = z[c].double().numpy()
            v = (v - v.min()) / (v.max() - v.min() + 1e-8)
            tiles.append(_tile(cmap(v)[..., :3], 64))
        rows.append(np.concatenate(tiles, axis=1))
    resid = ((z_vae - z_lin) ** 2).sum()
    total = ((z_vae - z_vae.mean((1, 2), keepdim=True)) ** 2).sum()
    return np.concatenate(rows, axis=0), float(1 - resid / total)


def latent_panel(components, encoder, mesh) -> Panel:
    """Azimuth and elevation sliders: the latents of that view through the VAE and through the fitted map."""
    sliders = {
        "azimuth": slider(30.0, 0.0, 360.0, step=15.0, description="azimuth (deg)"),
        "elevation": slider(20.0, 10.0, 30.0, step=5.0, description="elevation (deg)"),
    }

    def action(values):
        image, r2 = latent_tiles(
            components, encoder, mesh, azimuth=values["azimuth"], elevation=values["elevation"]
        )
        return {"image": image, "r2": r2}

    return Panel(
        "Latents of one view: VAE (top) and the fitted map A (bottom), channels 0-3",
        action,
        sliders=sliders,
        show=lambda r: f"R² of A against the VAE on this view: {r['r2']:.3f}",
        picture=lambda r: r["image"],
        auto=True,
    )


def quiet_hf_progress() -> None:
    """Switch off the progress bars of huggingface_hub, transformers and diffusers (they print
    timings to stderr, which stored notebook outputs must not contain)."""
    os.environ["HF_HUB_DISABLE_PROGRESS_BARS"] = "1"
    import diffusers.utils.logging
    import huggingface_hub.utils
    import transformers.utils.logging

    huggingface_hub.utils.disable_progress_bars()
    transformers.utils.logging.disable_progress_bar()
    transformers.utils.logging.set_verbosity_error()  # e.g. "requires torchvision" notices on stderr
    diffusers.utils.logging.disable_progress_bar()


def sdxl_components(seed: int = 0, size: str | None = None):
    """The SDXL components of the notebooks: a tiny random-weight SDXL in CI size, else the folder
    named by ``GEOSTYLE_SDXL_MODEL`` (the tiny model when it is unset).

    The tiny model (:func:`geostyle_lab.guidance.build_tiny_sdxl`) is written to a new temporary
    folder and loaded by the same code as the real one; progress bars are switched off.
    """
    import tempfile

    from geostyle_lab.guidance import build_tiny_sdxl
    from geostyle_lab.guidance.sdxl_models import load_sdxl_components

    quiet_hf_progress()
    size = notebook_size() if size is None else size
    model = os.environ.get("GEOSTYLE_SDXL_MODEL") if size == "full" else None
    if model is None:
        model = build_tiny_sdxl(tempfile.mkdtemp() + "/tiny_sdxl", seed=seed)
    return load_sdxl_components(model)


def encoder_sds_steps(mesh, *, resolution: int = 64, seed: int = 0) -> dict[str, dict]:
    """One SDS step on a render of ``mesh`` through the approximate encoder and through the VAE.

    Runs on a tiny random-weight SDXL (:func:`geostyle_lab.guidance.build_tiny_sdxl`): the code
    paths a GPU run compares with ``--set encoder_mode=vae``. Returns, per encoder, the latent
    shape and the norm of the gradient reaching the vertices.
    """
    from geostyle_lab.guidance import SDXLGuidance, fit_linear_encoder
    from geostyle_lab.render import Renderer, sample_views

    def gen():
        return torch.Generator().manual_seed(seed)

    components = sdxl_components(seed, size="ci")
    approx = fit_linear_encoder(mesh, components, n_views=4, resolution=resolution, generator=gen())
    encoders = {
        "approx": SDXLGuidance(components, encoder=approx, latent_size=resolution // 8),
        "vae": SDXLGuidance(components, encoder="vae", vae_resolution=resolution),
    }
    views = sample_views(2, generator=gen())
    out = {}
    for name, guidance in encoders.items():
        verts = torch.tensor(np.asarray(mesh.vertices), dtype=torch.float32, requires_grad=True)
        render = Renderer(resolution=resolution)(verts, torch.as_tensor(np.asarray(mesh.faces)), views)["rgb"]
        step = guidance(render, views, generator=gen())
        step["sds"].backward()
        out[name] = {"latents": tuple(step["latents"].shape), "grad_norm": float(verts.grad.norm())}
    return out


def part_picker_panel(setup: DemoSetup) -> Panel:
    """Pick the parts that may move (localized deformation) and a text condition; Run stylizes."""
    import ipywidgets as w

    names = setup.source.part_names
    controls = {
        "local_parts": w.SelectMultiple(
            options=[(n, i) for i, n in enumerate(names)],
            value=(),
            rows=min(len(names), 8),
            description="parts",
        ),
        "text": w.Text(value="", placeholder="e.g. giraffe", description="text"),
    }

    def action(values):
        run_setup = setup.with_config(config_from_values(setup.cfg, values))
        return run_stylizer(run_setup, progress=panel.progress)

    def show(result: RunOutput) -> str:
        cfg = result.stylizer.cfg
        moved = moved_parts(result, names)
        return f"prompt: {cfg.full_prompt!r}; local parts {cfg.local_parts}; parts that moved: {moved}"

    panel = Panel("Localized deformation and text", action, controls=controls, show=show)
    return panel


def edge_change_by_part(result: RunOutput, part_names: Sequence[str] | None = None) -> dict[str, float]:
    """Mean relative change of the edge vectors of each part's faces, ``|e' - e| / |e|`` (0 = rigidly kept).

    Faces outside the picked parts of a localized run keep ``J = I``; the Poisson solve still
    spreads a little of the picked parts' change over them (a least-squares fit), so their value
    is small but not exactly 0.
    """
    st = result.stylizer
    v0, v1, f = np.asarray(st.mesh.vertices), result.vertices, np.asarray(st.mesh.faces)
    e0 = v0[f[:, [1, 2, 0]]] - v0[f]
    e1 = v1[f[:, [1, 2, 0]]] - v1[f]
    rel = np.linalg.norm(e1 - e0, axis=2).sum(1) / np.maximum(np.linalg.norm(e0, axis=2).sum(1), 1e-12)
    labels = np.asarray(st.face_labels)
    out = {}
    for p in sorted(set(labels.tolist())):
        out[part_names[p] if part_names is not None else str(p)] = float(rel[labels == p].mean())
    return out


def moved_parts(result: RunOutput, part_names: Sequence[str] | None = None, tol: float = 0.02) -> list[str]:
    """The parts whose edges changed by more than ``tol`` on average (see :func:`edge_change_by_part`)."""
    return [name for name, change in edge_change_by_part(result, part_names).items() if change > tol]

"""3D views: the VTK render window, the pyvista backend, meshes shown in a notebook."""

from __future__ import annotations

import importlib.util
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from PIL import Image

from geostyle_lab.errors import ConfigError, ShapeError
from geostyle_lab.viz import interactive_view_html
from geostyle_lab.widgets.figures import _numpy, import_ipython

ENV_BACKEND = "GEOSTYLE_PYVISTA_BACKEND"
ENV_VTK_WINDOW = "GEOSTYLE_VTK_WINDOW"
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
    """Import pyvista with the headless window class configured (see :func:`configure_vtk_window`).

    Imported on first use and only here: pyvista is the notebooks extra and heavy (VTK), and the
    VTK window class must be chosen before it is imported.
    """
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
    if len(f) and (f.min() < 0 or f.max() >= len(v)):  # VTK would read past the vertices and crash
        raise ShapeError(f"faces index vertices 0..{len(v) - 1}, got indices {f.min()}..{f.max()}")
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
            view = interactive_view_html(meshes, width=window_size[0], height=window_size[1], poster=image)
            names = ", ".join(it.title or f"mesh {k}" for k, it in enumerate(meshes))
            bundle = {"text/html": view, "text/plain": f"<3D view: {names}>"}
            import_ipython().display.display(bundle, raw=True)
        return None if display else image
    plotter = mesh_plotter(meshes, window_size=window_size, off_screen=False)
    return plotter.show(jupyter_backend=backend)


def _display_image(image: np.ndarray) -> None:
    import_ipython().display.display(Image.fromarray(np.asarray(image)))

"""geostyle_lab: image-guided geometric stylization of 3D meshes (GeoStyle, CVPR 2026).

Sub-packages, following the data flow (each imports only those before it; see README, Layout)::

    geometry (mesh, io, parts, cage, symmetry, deform, samples) -> render -> guidance
        -> objective / pipeline -> front ends (cli, commands, batch, widgets)

Import the pieces you need, e.g. ``from geostyle_lab.geometry.io import load_mesh``. The
stylization API is also here (``import geostyle_lab as gl; gl.stylize(cfg, mesh, ...)``), imported
on first use, so that front ends (the notebooks, ``geostyle_lab.widgets``) need not know which
module holds it.
"""

import importlib

from geostyle_lab.errors import ConfigError, GeoStyleError, GuidanceError, MeshError, PartsError

__version__ = "0.1.0"

#: name -> module of the stylization API, imported on first access (``gl.Stylizer``).
_LAZY = {
    "GUIDANCE_FIELDS": "geostyle_lab.pipeline",
    "Stylizer": "geostyle_lab.pipeline",
    "StylizeResult": "geostyle_lab.pipeline",
    "build_guidance": "geostyle_lab.pipeline",
    "stylize": "geostyle_lab.pipeline",
    "cage_weight": "geostyle_lab.objective",
}

__all__ = ["ConfigError", "GeoStyleError", "GuidanceError", "MeshError", "PartsError", "__version__", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)  # not cached: follows the module
    raise AttributeError(f"module 'geostyle_lab' has no attribute {name!r}")

"""geostyle_lab: image-guided geometric stylization of 3D meshes (GeoStyle, CVPR 2026).

Sub-packages, following the data flow (each imports only those before it; see README, Layout)::

    geometry (mesh, io, parts, cage, symmetry, deform, samples) -> render -> guidance
        -> method (objective, optim) -> run (stylizer, stylize) -> front ends (cli, commands,
        batch, widgets)

Import the pieces you need, e.g. ``from geostyle_lab.geometry.io import load_mesh``.
"""

from geostyle_lab.errors import ConfigError, GeoStyleError, GuidanceError, MeshError, PartsError

__version__ = "0.1.0"

__all__ = ["ConfigError", "GeoStyleError", "GuidanceError", "MeshError", "PartsError", "__version__"]

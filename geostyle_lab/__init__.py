"""geostyle_lab: image-guided geometric stylization of 3D meshes (GeoStyle, CVPR 2026).

Sub-packages, following the data flow::

    mesh -> parts / cage / symmetry -> deform (Jacobians + Poisson) -> render -> guidance -> pipeline

Import the pieces you need, e.g. ``from geostyle_lab.geometry.io import load_mesh``.
"""

from geostyle_lab.errors import ConfigError, GeoStyleError, GuidanceError, MeshError, PartsError

__version__ = "0.1.0"

__all__ = ["ConfigError", "GeoStyleError", "GuidanceError", "MeshError", "PartsError", "__version__"]

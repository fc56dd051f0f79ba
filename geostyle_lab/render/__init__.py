"""Differentiable mesh rendering in pure PyTorch (CPU and CUDA): cameras, soft rasterizer, shading.

    from geostyle_lab.render import Renderer, sample_views
    views = sample_views(4, generator=torch.Generator().manual_seed(0))
    out = Renderer(128)(vertices, faces, views)   # rgb, alpha, normals, depth

See notebooks/00_quickstart.ipynb.
"""

from geostyle_lab.render.cameras import Views, encoder_fit_views, look_at, sample_views, turntable_views
from geostyle_lab.render.rasterizer import Fragments, rasterize
from geostyle_lab.render.renderer import Renderer
from geostyle_lab.render.shading import ClayMaterial, Light, vertex_normals

__all__ = [
    "ClayMaterial",
    "Fragments",
    "Light",
    "Renderer",
    "Views",
    "look_at",
    "rasterize",
    "encoder_fit_views",
    "sample_views",
    "turntable_views",
    "vertex_normals",
]

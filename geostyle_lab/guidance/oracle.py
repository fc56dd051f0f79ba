"""The oracle guidance: the known target shape, rendered from the very cameras of each step.

Not a prior: a ceiling. For pairs whose target is known (the quality benchmark), the oracle
replaces the score by the exact image-space answer, the L2 to the target's render::

    loss = ½ mean((x − x_target)²),     ∂loss/∂x = (x − x_target) / N

with ``x_target`` rendered with the same renderer, from the same views, on the same background.
A run that fails with the oracle fails because of the optimization, not of the prior, so the
benchmark measures every preset against it. See benchmarks/bench_quality.py.
"""

from __future__ import annotations

import torch

from geostyle_lab.errors import GuidanceError
from geostyle_lab.guidance.base import Guidance, check_images
from geostyle_lab.guidance.sds import blur_gradient
from geostyle_lab.render import Renderer


class OracleGuidance(Guidance):
    """L2 to the target mesh rendered from the same views (a guidance for tests and benchmarks).

    Args:
        vertices: ``(V, 3)`` target vertices, in the frame the optimized mesh is rendered in (for
            the kit: normalized, bounding-box diagonal 2, centred;
            see ``geostyle_lab.geometry.mesh.normalize``).
        faces: ``(F, 3)`` target faces.
        renderer: the :class:`~geostyle_lab.render.Renderer` of the run (same resolution, edge
            softness and background), or None for a default one.

    Called as every guidance: ``guidance(images (B, 3, H, W), views, generator=None)``; returns
    ``{"sds", "t", "grad_norm", "target"}``. ``t`` is all zeros (there is no noise level).
    """

    def __init__(self, vertices, faces, renderer: Renderer | None = None) -> None:
        super().__init__()
        v = torch.as_tensor(vertices, dtype=torch.float32)
        f = torch.as_tensor(faces, dtype=torch.long)
        if v.dim() != 2 or v.shape[1] != 3 or f.dim() != 2 or f.shape[1] != 3:
            raise GuidanceError(f"oracle target must be vertices (V, 3) and faces (F, 3), "
                                f"got {tuple(v.shape)} and {tuple(f.shape)}")
        self.register_buffer("vertices", v)
        self.register_buffer("faces", f)
        self.renderer = renderer if renderer is not None else Renderer()

    def forward(self, images: torch.Tensor, views=None, generator: torch.Generator | None = None) -> dict:
        check_images(images)
        if views is None:
            raise GuidanceError("the oracle guidance needs the views the images were rendered from")
        with torch.no_grad():
            target = self.renderer(self.vertices.to(images), self.faces.to(images.device), views)["rgb"]
        if target.shape != images.shape:
            raise GuidanceError(f"oracle target renders {tuple(target.shape)}, "
                                f"images are {tuple(images.shape)}")
        g = blur_gradient((images - target).detach(), self.blur)
        loss = 0.5 * (images - (images - g).detach()).square().mean()  # d loss / d images = g / N
        return {
            "sds": loss,
            "t": torch.zeros(images.shape[0], dtype=torch.long, device=images.device),
            "grad_norm": float(g.norm()),
            "target": target,
        }

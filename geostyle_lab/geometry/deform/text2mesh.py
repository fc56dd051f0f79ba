"""Text2Mesh-style baseline: a neural field of Fourier features gives each vertex a displacement
along its normal.

Text2Mesh (Michel et al. 2022) predicts, from a vertex's source position ``p``, a displacement
``s(p) n(p)`` along the source vertex normal, with ``s = scale · tanh(MLP(γ(p)))`` and random Fourier
features ``γ(p) = [p, cos 2πBp, sin 2πBp]`` (``B: (K, 3)`` drawn from N(0, σ²)). Its style terms are
a separate colour branch, which a geometry-only comparison leaves out; it has no geometric
regularizer. The MLP's last layer starts at zero, so the run starts from the source (Text2Mesh's
random start would add noise to every method's first render).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from geostyle_lab.geometry.deform.offset_field import OffsetField
from geostyle_lab.geometry.deform.vertex_ops import vertex_normals


class Text2MeshField(OffsetField):
    """``x = x0 + free · scale · tanh(MLP(γ(x0))) · n0`` on the welded vertices.

    Args (beyond :class:`OffsetField`'s):
        features: K, the number of Fourier frequencies (Text2Mesh: 256).
        sigma: standard deviation of the frequencies ``B`` (Text2Mesh: 5, for a mesh in the unit
            box; the kit's meshes have a bounding-box diagonal of 2).
        width, depth: hidden layers of the MLP (Text2Mesh: 256 × 4 shared, ReLU).
        scale: the largest displacement (Text2Mesh: 0.1 of its unit box, ~0.2 here).
        seed: the draw of ``B`` and of the initial weights (a generator of its own).
    """

    def __init__(
        self,
        mesh,
        *,
        features: int = 256,
        sigma: float = 5.0,
        width: int = 256,
        depth: int = 4,
        scale: float = 0.2,
        seed: int = 0,
        **kwargs,
    ):
        super().__init__(mesh, **kwargs)
        del self.offsets  # the parameters are the MLP's
        dtype, device = self.eye.dtype, self.eye.device
        g = torch.Generator().manual_seed(int(seed))
        self.scale = float(scale)
        self.register_buffer(
            "frequencies",
            (torch.randn(features, 3, generator=g, dtype=torch.float64) * sigma).to(
                dtype=dtype, device=device
            ),
        )
        dims = [3 + 2 * features] + [width] * depth
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [_linear(a, b, g, dtype, device), nn.ReLU()]
        self.mlp = nn.Sequential(*layers)
        self.head = nn.Linear(width, 1, dtype=dtype, device=device)
        with torch.no_grad():
            self.head.weight.zero_()
            self.head.bias.zero_()
        with torch.no_grad():
            self.register_buffer(
                "rest_normals", vertex_normals(self.rest, self.welded_faces), persistent=False
            )

    def encoding(self) -> torch.Tensor:
        """``γ(x0): (W, 3 + 2K)``."""
        phase = 2 * math.pi * self.rest @ self.frequencies.T
        return torch.cat([self.rest, phase.cos(), phase.sin()], dim=1)

    def displacement(self) -> torch.Tensor:
        """``(W, 1)`` signed displacement along the source normal (0 where pinned)."""
        return self.scale * torch.tanh(self.head(self.mlp(self.encoding()))) * self.free

    def welded_vertices(self) -> torch.Tensor:
        return self.rest + self.displacement() * self.rest_normals

    def regularization(self, reduction: str = "face") -> torch.Tensor:
        """0: Text2Mesh has no geometric regularizer (the normal direction and ``scale`` bound it)."""
        return self.head.bias.sum() * 0.0

    @torch.no_grad()
    def reset(self) -> None:
        self.head.weight.zero_()
        self.head.bias.zero_()

    def extra_repr(self) -> str:
        return f"text2mesh K={len(self.frequencies)}, scale={self.scale}, " + super().extra_repr()


def _linear(a: int, b: int, g: torch.Generator, dtype, device) -> nn.Linear:
    """``nn.Linear(a, b)`` with PyTorch's default initialization drawn from ``g``."""
    layer = nn.Linear(a, b, dtype=dtype, device=device)
    bound = 1.0 / math.sqrt(a)
    with torch.no_grad():
        layer.weight.copy_((torch.rand(b, a, generator=g, dtype=torch.float64) * 2 - 1) * bound)
        layer.bias.copy_((torch.rand(b, generator=g, dtype=torch.float64) * 2 - 1) * bound)
    return layer

"""Paparazzi-style baseline: per-vertex displacements stepped by the image gradient, the
displacement filtered after every step.

Paparazzi (Liu, Tao, Jacobson 2018) moves each vertex by the gradient of an image loss taken
through a differentiable renderer and keeps the surface clean with a filter applied after each
step (and remeshing, which a method that keeps the topology and vertex order cannot use). Here
the parameters are the displacements ``d: (W, 3)`` of the welded vertices, ``x = x0 + d``; the
loss has no regularizer, and after every optimizer step :meth:`PaparazziField.after_step` filters
the step's displacement: ``d ← d₀ + (I + λ L)⁻¹ (d − d₀)``, ``d₀`` the displacement before the step,
``L`` the uniform vertex Laplacian, λ = ``filter_strength`` (an implicit smoothing step whose reach
grows like √λ edges; a translation passes through it unchanged). Filtering the whole displacement
every step instead would diffuse it 300 times over a run and undo any non-rigid change.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.deform.offset_field import OffsetField
from geostyle_lab.geometry.deform.vertex_ops import uniform_laplacian


class PaparazziField(OffsetField):
    """Displacements of the welded vertices, filtered by ``(I + λ L)⁻¹`` after every step.

    Same arguments as :class:`OffsetField`, plus ``filter_strength`` (λ ≥ 0; 0: no filter).
    Pinned vertices (``face_mask``) keep displacement 0 through the filter. The displacement after
    the last filter, ``d₀``, is the buffer ``filtered_offsets`` (saved with the state).
    """

    def __init__(self, mesh, *, filter_strength: float = 1.0, **kwargs):
        super().__init__(mesh, **kwargs)
        if not float(filter_strength) >= 0.0:
            raise ConfigError(f"filter_strength must be >= 0, got {filter_strength}")
        self.filter_strength = float(filter_strength)
        s = self.solver
        self._filter = None
        if self.filter_strength > 0:
            lap = uniform_laplacian(s.faces, s.num_vertices)
            self._filter = spla.factorized((sp.identity(s.num_vertices) + self.filter_strength * lap).tocsc())
        self.register_buffer("filtered_offsets", torch.zeros_like(self.offsets.detach()))

    def filtered(self, d: torch.Tensor) -> torch.Tensor:
        """``(I + λ L)⁻¹ d`` for ``d: (W, 3)`` (no gradient; same dtype and device)."""
        if self._filter is None:
            return d
        x = d.detach().double().cpu().numpy()
        out = np.stack([self._filter(x[:, k]) for k in range(x.shape[1])], axis=1)
        return torch.from_numpy(out).to(d)

    def regularization(self, reduction: str = "face") -> torch.Tensor:
        """0: Paparazzi regularizes by filtering (:meth:`after_step`), not by a loss term."""
        return self.offsets.sum() * 0.0

    @torch.no_grad()
    def after_step(self) -> None:
        """The filter of the last step's displacement, run by the pipeline after each optimizer step."""
        step = (self.offsets - self.filtered_offsets) * self.free
        self.offsets.copy_(self.filtered_offsets + self.filtered(step) * self.free)
        self.filtered_offsets.copy_(self.offsets)

    @torch.no_grad()
    def reset(self) -> None:
        super().reset()
        self.filtered_offsets.zero_()

    def extra_repr(self) -> str:
        return f"paparazzi filter λ={self.filter_strength}, " + super().extra_repr()

"""Vertex offsets with a Laplacian regularizer: the baseline the Jacobian field is compared with.

The classic way to optimize a mesh's shape from images (e.g. the mesh-deformation baselines of
Text2Mesh, TextDeformer and "Large Steps"): one free offset per vertex, ``x = x0 + d``, with a
smoothness penalty on the offsets, ``mean_i ‖(L d)_i‖²`` (cotangent Laplacian ``L`` of the source).
:class:`OffsetField` has the interface of :class:`~geostyle_lab.geometry.deform.JacobianField`, so the
pipeline runs it unchanged (``StylizeConfig.deformer = "offsets"``); the quality benchmark's
``offsets`` row measures it against the Jacobians.

Its :meth:`~OffsetField.effective_jacobians` are the per-face Jacobians of the current
deformation, ``J_f = Σ_c x_c ⊗ ∇B_c + n_f ⊗ n_f`` (the surface gradient of the deformed positions,
completed with the source normal so that the undeformed mesh gives exactly the identity), which is
what the Jacobian-space cage loss compares with the cage maps.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from geostyle_lab.geometry.deform.jacobian_field import JacobianField
from geostyle_lab.geometry.deform.operators import hat_gradients


class OffsetField(JacobianField):
    """Per-vertex offsets ``d: (W, 3)`` on the welded mesh (parameters ``offsets``), zero at start.

    Same arguments as :class:`JacobianField` (the Poisson solver it builds is kept for
    :meth:`integrate`, which the glued cage render uses). With a ``face_mask`` the vertices of the
    frozen faces keep offset 0 (their gradient is exactly zero). It has no ``jacobians``
    parameter; :meth:`effective_jacobians` gives the Jacobians of the current deformation.
    """

    def __init__(self, mesh, **kwargs):
        super().__init__(mesh, **kwargs)
        del self.jacobians  # the parameters are the offsets
        self.motion = None  # free offsets move each component themselves: no null space to choose
        dtype, device = self.eye.dtype, self.eye.device
        s = self.solver
        self.offsets = nn.Parameter(torch.zeros(s.num_vertices, 3, dtype=dtype, device=device))
        self.register_buffer("rest", torch.as_tensor(s.source, dtype=dtype, device=device), persistent=False)
        self.register_buffer("welded_faces", torch.as_tensor(s.faces, device=device), persistent=False)
        grads = hat_gradients(s.source, s.faces)  # (F, 3 corners, 3 axes)
        e1 = s.source[s.faces[:, 1]] - s.source[s.faces[:, 0]]
        e2 = s.source[s.faces[:, 2]] - s.source[s.faces[:, 0]]
        n = np.cross(e1, e2)
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        self.register_buffer("hat", torch.as_tensor(grads, dtype=dtype, device=device), persistent=False)
        self.register_buffer("normal_part", torch.as_tensor(n[:, :, None] * n[:, None, :], dtype=dtype,
                                                            device=device), persistent=False)
        free = np.ones((s.num_vertices, 1))
        free[s.fixed] = 0.0
        self.register_buffer("free", torch.as_tensor(free, dtype=dtype, device=device), persistent=False)
        lap = s.laplacian.tocoo()
        self.register_buffer("lap", torch.sparse_coo_tensor(
            np.stack([lap.row, lap.col]), lap.data, lap.shape, dtype=dtype, device=device,
            check_invariants=True).coalesce(),
            persistent=False)

    def welded_vertices(self) -> torch.Tensor:
        """``(W, 3)`` deformed vertices of the welded mesh."""
        return self.rest + self.offsets * self.free

    def effective_jacobians(self) -> torch.Tensor:
        """``(F, 3, 3)`` Jacobians of the current deformation: ``Σ_c x_c ⊗ ∇B_c + n n^T``."""
        x = self.welded_vertices()[self.welded_faces]  # (F, 3 corners, 3 coords)
        return torch.einsum("fcd,fca->fda", x, self.hat) + self.normal_part

    def vertices(self) -> torch.Tensor:
        """Deformed vertices ``(V, 3)`` in the mesh's original layout."""
        w = self.welded_vertices()
        return w.index_select(0, self.index) if self._welds else w

    def regularization(self, reduction: str = "face") -> torch.Tensor:
        """``mean_i ‖(L d)_i‖²`` over the welded vertices (cotangent Laplacian of the source).
        ``reduction`` is accepted for the Jacobian field's signature; ``"entry"`` divides by 3."""
        d = self.offsets * self.free
        value = torch.sparse.mm(self.lap, d).square().sum(1).mean()
        return value / 3.0 if reduction == "entry" else value

    @torch.no_grad()
    def reset(self) -> None:
        self.offsets.zero_()

    def extra_repr(self) -> str:
        return "offsets, " + super().extra_repr()

"""Neural 3D Mesh Renderer-style baseline: free per-vertex offsets with its Laplacian and flatten
regularizers.

N3MR (Kato, Ushiku, Harada 2018) deforms a mesh by free vertex offsets under a silhouette loss,
kept smooth by a Laplacian loss ``Σ_i ‖(L x)_i‖²`` (uniform Laplacian) and a flatten loss
``Σ_e (1 + cos θ_e)²`` over the edges, ``θ_e`` the angle between the two faces' planes seen from
the edge (−1 when flat). Both were written for a template sphere; applied to a designed shape
they would smooth its creases away, so here they act on the *change*: the Laplacian of the
offsets ``L d``, and the change of each interior edge's dihedral cosine from the source,
``(n_a · n_b − n⁰_a · n⁰_b)²`` (the same as N3MR's term for a flat source). Weights: N3MR's
example (0.03 Laplacian, 0.0005 flatten) fixes their ratio, ``flatten_ratio``; ``lambda_reg`` scales
the sum.
"""

from __future__ import annotations

import numpy as np
import torch

from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.deform.offset_field import OffsetField
from geostyle_lab.geometry.deform.vertex_ops import face_normals, interior_edge_faces, uniform_laplacian

#: N3MR's flatten weight over its Laplacian weight (its example: 0.0005 / 0.03).
FLATTEN_RATIO = 0.0005 / 0.03


class N3MRField(OffsetField):
    """Free offsets ``d: (W, 3)`` of the welded vertices (as :class:`OffsetField`), regularized by
    ``mean_i ‖(L_u d)_i‖² + flatten_ratio · mean_e (cos θ_e − cos θ⁰_e)²``."""

    def __init__(self, mesh, *, flatten_ratio: float = FLATTEN_RATIO, **kwargs):
        super().__init__(mesh, **kwargs)
        if not float(flatten_ratio) >= 0.0:
            raise ConfigError(f"flatten_ratio must be >= 0, got {flatten_ratio}")
        self.flatten_ratio = float(flatten_ratio)
        s = self.solver
        dtype, device = self.eye.dtype, self.eye.device
        lap = uniform_laplacian(s.faces, s.num_vertices).tocoo()
        self.register_buffer(
            "umbrella",
            torch.sparse_coo_tensor(
                np.stack([lap.row, lap.col]),
                lap.data,
                lap.shape,
                dtype=dtype,
                device=device,
                check_invariants=True,
            ).coalesce(),
            persistent=False,
        )
        pairs = interior_edge_faces(s.faces)
        self.register_buffer("edge_faces", torch.as_tensor(pairs, device=device), persistent=False)
        with torch.no_grad():
            self.register_buffer("cos_source", self.dihedral_cosines(self.rest), persistent=False)

    def dihedral_cosines(self, welded: torch.Tensor) -> torch.Tensor:
        """``(E,)`` cosine between the normals of the two faces of each interior edge."""
        n = face_normals(welded, self.welded_faces)
        return (n[self.edge_faces[:, 0]] * n[self.edge_faces[:, 1]]).sum(1)

    def laplacian_term(self) -> torch.Tensor:
        d = self.offsets * self.free
        return torch.sparse.mm(self.umbrella, d).square().sum(1).mean()

    def flatten_term(self) -> torch.Tensor:
        if len(self.edge_faces) == 0:
            return self.offsets.sum() * 0.0
        return (self.dihedral_cosines(self.welded_vertices()) - self.cos_source).square().mean()

    def regularization(self, reduction: str = "face") -> torch.Tensor:
        """Laplacian + ``flatten_ratio`` × flatten (``reduction`` accepted for the signature;
        ``"entry"`` divides by 3, as :class:`OffsetField`)."""
        value = self.laplacian_term() + self.flatten_ratio * self.flatten_term()
        return value / 3.0 if reduction == "entry" else value

    def extra_repr(self) -> str:
        return f"n3mr flatten_ratio={self.flatten_ratio:.4g}, " + super().extra_repr()

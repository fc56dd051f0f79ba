"""Neural Jacobian Fields: per-face Jacobians as parameters, vertices by a Poisson solve (docs/method.md §5).

:class:`JacobianField` owns one 3×3 Jacobian per face, initialised to the identity. Its
:meth:`~JacobianField.vertices` integrates them with the prefactored :class:`PoissonSolver` on the
*welded* mesh (UV seams and other coincident duplicates merged, so a seam cannot tear) and
returns the vertices in the mesh's original layout, seam duplicates at identical positions.

See notebooks/03_jacobian_deformer.ipynb.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from geostyle_lab.errors import ConfigError, ShapeError
from geostyle_lab.geometry.deform.components import ComponentMotion
from geostyle_lab.geometry.deform.operators import DEGENERATE_EPS, as_mesh_arrays
from geostyle_lab.geometry.deform.poisson import BACKENDS, CENTERS, PoissonSolver
from geostyle_lab.geometry.mesh import weld


class JacobianField(nn.Module):
    """Per-face Jacobians ``J: (F, 3, 3)`` and the vertices they integrate to.

    Args:
        mesh: a ``geostyle_lab.geometry.mesh.Mesh`` (anything with ``.vertices (V, 3)`` and ``.faces
            (F, 3)``) or a ``(vertices, faces)`` tuple of numpy arrays or torch tensors.
        face_mask: optional ``(F,)`` bool; only these faces deform (localized deformation,
            docs/method.md §10). The others use the identity whatever their parameter holds, so their
            gradient is exactly zero, and every vertex of theirs is pinned in the Poisson solve
            (bitwise at its source position, seam duplicates included): the unselected parts do
            not move at all, and the selected faces deform with the shared boundary held.
        dtype: float32 or float64 of the parameters and of the output.
        device: where the parameters live; default: the mesh's device when it is given as torch
            tensors, else CPU. The module follows ``.to()``; the solver's factor for a new device
            or dtype is built on first use.
        solver: a backend name from :data:`~geostyle_lab.geometry.deform.poisson.BACKENDS`.
        center: ``"component"`` (each connected component keeps its source centroid) or
            ``"mean"`` (one global translation, as the official code; see ``poisson.py``).
        weld: merge coincident vertices (``geostyle_lab.geometry.mesh.weld``) before building the
            operators: ``True`` merges bit-identical positions, a float merges vertices closer than
            that fraction of the bounding-box diagonal (each group then takes its first vertex's
            position, so identity Jacobians return the welded positions), ``False`` keeps every
            vertex (then each UV-seam duplicate is a separate boundary and seams open).
        eps: degenerate-face threshold (``operators.DEGENERATE_EPS``).
        contact: on a mesh of several connected components, the contact distance (a fraction of
            the bounding-box diagonal) of :class:`~geostyle_lab.geometry.deform.components.ComponentMotion`:
            :meth:`vertices` and :meth:`integrate` then take ``anchors`` that move each component
            (touching components stay touching). None: every component keeps its centroid.

    Convention: ``jacobians[f, d, a] = ∂phi_d/∂x_a`` on face ``f``. ``J_f = A`` on every face
    gives ``A @ v`` up to translation; the identity (the initial value) gives the source.
    """

    def __init__(
        self,
        mesh,
        *,
        face_mask=None,
        dtype: torch.dtype = torch.float32,
        device=None,
        solver: str = "auto",
        center: str = "component",
        weld: bool | float = True,
        eps: float = DEGENERATE_EPS,
        contact: float | None = None,
    ):
        super().__init__()
        vertices, faces = _mesh_arrays(mesh)
        if device is None:
            device = getattr(vertices, "device", None) if isinstance(vertices, torch.Tensor) else None
        device = torch.device("cpu") if device is None else torch.device(device)
        if dtype not in (torch.float32, torch.float64):
            raise ConfigError(f"JacobianField dtype must be torch.float32 or torch.float64, got {dtype}")
        if solver not in BACKENDS:
            raise ConfigError(f"solver must be one of {', '.join(BACKENDS)}; got {solver!r}")
        if center not in CENTERS:
            raise ConfigError(f"center must be one of {', '.join(CENTERS)}; got {center!r}")
        v, f = as_mesh_arrays(vertices, faces)
        if weld is not False:
            welded, index = _weld(v, f, None if weld is True else float(weld))
        else:
            welded, index = v, np.arange(len(v), dtype=np.int64)
        self.center = center
        num_faces = len(f)
        mask = _face_mask(face_mask, num_faces)
        fixed = None
        if mask is not None:  # localized edit: every vertex of a frozen face stays exactly put
            fixed = np.zeros(len(welded), dtype=bool)
            fixed[index[f[~mask]].reshape(-1)] = True
        self.solver = PoissonSolver(welded, index[f], backend=solver, eps=eps, fixed=fixed)
        self.solver.factor(device, dtype)  # factor (and the constants) now, not in the first step
        self.solver.tensors(device, dtype)

        self.jacobians = nn.Parameter(torch.eye(3, dtype=dtype, device=device).repeat(num_faces, 1, 1))
        # Non-persistent: derived from the mesh and the constructor arguments, not state to save.
        self.register_buffer("eye", torch.eye(3, dtype=dtype, device=device), persistent=False)
        # (F, 3, 3) identity for torch.where without broadcasting (masked faces only).
        identity = None if mask is None else self.jacobians.detach().clone()
        self.register_buffer("identity", identity, persistent=False)
        self.register_buffer(
            "face_mask", None if mask is None else torch.as_tensor(mask, device=device), persistent=False
        )
        self.register_buffer("index", torch.as_tensor(index, device=device), persistent=False)
        self.register_buffer("faces", torch.as_tensor(f, device=device), persistent=False)
        self.num_vertices, self.num_faces = len(v), num_faces
        self._num_active = num_faces if mask is None else int(mask.sum())  # faces that can deform
        self._welds = not np.array_equal(index, np.arange(len(v)))  # False: welded layout = original
        # where the components go (None: each keeps its centroid); not with a face mask, whose
        # frozen faces hold their components in place
        self.motion = None
        if contact is not None and mask is None and self.solver.num_components > 1:
            diag = float(np.linalg.norm(welded.max(0) - welded.min(0))) if len(welded) else 0.0
            self.motion = ComponentMotion(welded, index[f], self.solver.labels, contact * diag)
            first = np.unique(index, return_index=True)[1]  # an original vertex of each welded one
            self.register_buffer("_representative", torch.as_tensor(first, device=device), persistent=False)

    def effective_jacobians(self) -> torch.Tensor:
        """(F, 3, 3) the parameters where the face mask is set, the identity elsewhere."""
        if self.face_mask is None:
            return self.jacobians
        return torch.where(self.face_mask[:, None, None], self.jacobians, self.identity)

    def vertices(self, anchors: torch.Tensor | None = None) -> torch.Tensor:
        """Deformed vertices ``(V, 3)`` in the mesh's original layout (dtype/device of the module).

        ``anchors: (V, 3)``: where the cages take each vertex; with ``contact`` set on a mesh of
        several components, each component is translated toward them (:attr:`motion`)."""
        return self._integrate(self.effective_jacobians(), anchors)

    def integrate(self, jacobians: torch.Tensor, anchors: torch.Tensor | None = None) -> torch.Tensor:
        """Vertices ``(V, 3)`` that the given Jacobians ``(F, 3, 3)`` integrate to (the same solve as
        :meth:`vertices`, differentiable in ``jacobians`` and ``anchors``; masked faces keep the
        identity)."""
        if self.face_mask is not None:
            jacobians = torch.where(self.face_mask[:, None, None], jacobians, self.identity.to(jacobians))
        return self._integrate(jacobians, anchors)

    def _integrate(self, jacobians: torch.Tensor, anchors: torch.Tensor | None = None) -> torch.Tensor:
        welded = self.solver.vertices(jacobians, center=self.center)  # (W, 3)
        if self.motion is not None and anchors is not None:
            if anchors.shape != (self.num_vertices, 3):
                raise ShapeError(f"anchors must be ({self.num_vertices}, 3), got {tuple(anchors.shape)}")
            welded = self.motion.apply(welded, anchors.to(welded).index_select(0, self._representative))
        if self._welds:
            return welded.index_select(0, self.index)
        return welded

    def forward(self) -> torch.Tensor:
        """Same as :meth:`vertices`."""
        return self.vertices()

    def regularization(self, reduction: str = "face") -> torch.Tensor:
        """``mean_f ‖J_f - I‖²_F`` (TextDeformer's L_reg, docs/method.md §5), scalar.

        Args:
            reduction: ``"face"`` (default): the squared Frobenius norm, averaged over faces.
                ``"entry"``: averaged over the 9 entries too (one ninth of ``"face"``), as the
                official code's ``((J - I) ** 2).mean()``; its weight 0.001 refers to this one.

        The mean runs over the faces that can deform (all faces without a mask, the masked ones
        with a mask), so the per-face strength does not depend on the mask's size; 0 when no
        face can deform.
        """
        if reduction not in ("face", "entry"):
            raise ConfigError(f"reduction must be 'face' or 'entry', got {reduction!r}")
        total = (self.effective_jacobians() - self.eye).square().sum()
        count = max(self._num_active, 1) * (9 if reduction == "entry" else 1)
        return total / count

    @torch.no_grad()
    def reset(self) -> None:
        """Set every Jacobian back to the identity."""
        self.jacobians.copy_(self.eye.expand_as(self.jacobians))

    def extra_repr(self) -> str:
        s = self.solver
        return (
            f"vertices={self.num_vertices}, welded={s.num_vertices}, faces={self.num_faces}, "
            f"components={s.num_components}, solver={s.backend!r}, center={self.center!r}"
        )


# --- helpers -------------------------------------------------------------------------------------


def _mesh_arrays(mesh):
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        return mesh.vertices, mesh.faces
    if isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        return mesh[0], mesh[1]
    raise ConfigError(f"mesh must be a Mesh or a (vertices, faces) tuple, got {type(mesh).__name__}")


def _face_mask(face_mask, num_faces: int) -> np.ndarray | None:
    if face_mask is None:
        return None
    m = face_mask.detach().cpu().numpy() if isinstance(face_mask, torch.Tensor) else np.asarray(face_mask)
    if m.shape != (num_faces,) or m.dtype != np.bool_:
        raise ShapeError(f"face_mask must be (F,) bool with F = {num_faces}, got {m.shape} {m.dtype}")
    return m


def _weld(vertices: np.ndarray, faces: np.ndarray, tol: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Welded vertices (W, 3) and the map (V,) original -> welded (``geostyle_lab.geometry.mesh.weld``)."""

    w = weld(vertices, faces, tol=tol)
    return np.asarray(w.vertices, dtype=np.float64), np.asarray(w.index, dtype=np.int64)

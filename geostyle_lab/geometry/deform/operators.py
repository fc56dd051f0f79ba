"""Discrete differential operators on a triangle mesh: per-face gradient, face-area mass, Laplacian.

All operators are built in float64 with numpy/scipy (docs/method.md §5):

- ``G = grad_operator(V, F)``: (3F, V). Row ``3 f + a`` is the derivative along world axis ``a``
  of a piecewise-linear function on face ``f``, so ``(G @ phi).reshape(F, 3)`` is the per-face
  gradient of a scalar field ``phi: (V,)``.
- ``M = mass_matrix(V, F)``: (3F, 3F) diagonal, each face's area repeated for its three rows.
- ``L = laplacian(V, F) = Gᵀ M G``: (V, V) the cotangent Laplacian with the positive semidefinite
  sign, ``L_ij = -(cot α_ij + cot β_ij) / 2`` for an edge ij and ``L_ii = -Σ_j L_ij``.

Degenerate faces (zero area, e.g. collinear corners or a repeated vertex) have no well-defined
gradient. They get zero gradient rows and zero weight, so they add nothing to ``L`` and never
produce NaN or infinity; a face counts as degenerate by
:func:`geostyle_lab.geometry.mesh.is_degenerate`: ``2 area <= eps * longest_edge²`` (a scale-free shape
test; :data:`~geostyle_lab.geometry.mesh.DEGENERATE_EPS` by default). A vertex used only by degenerate faces
becomes its own connected component of ``L``, which the Poisson solver pins (see ``poisson.py``).

See notebooks/03_jacobian_deformer.ipynb.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from geostyle_lab.errors import MeshError, ShapeError
from geostyle_lab.geometry.mesh import DEGENERATE_EPS, degenerate_faces  # noqa: F401 - re-exported by deform
from geostyle_lab.geometry.mesh import _degenerate_mask as _degenerate


def as_mesh_arrays(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Check and convert a mesh to numpy: ``vertices: (V, 3) float64``, ``faces: (F, 3) int64``.

    Accepts numpy arrays, torch tensors or nested lists. Raises :class:`ShapeError` naming the bad
    dimension, e.g. ``faces must be (F, 3) int64, got (F, 4)``.
    """
    v = _to_numpy(vertices)
    f = _to_numpy(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ShapeError(f"vertices must be (V, 3) float, got {_shape_str(v.shape, 'V')}")
    if not np.issubdtype(v.dtype, np.floating) and not np.issubdtype(v.dtype, np.integer):
        raise ShapeError(f"vertices must be (V, 3) float, got dtype {v.dtype}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ShapeError(f"faces must be (F, 3) int64, got {_shape_str(f.shape, 'F')}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise ShapeError(f"faces must be (F, 3) int64, got dtype {f.dtype}")
    v = np.ascontiguousarray(v, dtype=np.float64)
    f = np.ascontiguousarray(f, dtype=np.int64)
    if not np.all(np.isfinite(v)):
        raise MeshError("vertices contain NaN or infinite coordinates")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise MeshError(f"faces index vertices out of range [0, {len(v)}): min {f.min()}, max {f.max()}")
    return v, f


def face_areas(vertices, faces) -> np.ndarray:
    """Triangle areas ``(F,)`` float64 (exact zero for a face with a repeated vertex)."""
    v, f = as_mesh_arrays(vertices, faces)
    return _areas(v, f)


def hat_gradients(vertices, faces, eps: float = DEGENERATE_EPS) -> np.ndarray:
    """Gradients of the three linear hat functions of every face, ``(F, 3, 3)`` float64.

    ``out[f, c, a]`` is ``∂B_c/∂x_a`` on face ``f``, with ``B_c`` the hat function of corner ``c``
    (1 at ``faces[f, c]``, 0 at the other two corners). With ``n = (p1 - p0) × (p2 - p0)`` and
    ``e_c`` the edge opposite corner ``c`` (oriented counter-clockwise),
    ``∇B_c = (n × e_c) / |n|²``. Degenerate faces get zero rows.
    """
    v, f = as_mesh_arrays(vertices, faces)
    return _hat_gradients(v, f, _degenerate(v, f, eps))


def grad_operator(vertices, faces, eps: float = DEGENERATE_EPS) -> sp.csr_matrix:
    """Per-face gradient operator ``G``: scipy.sparse CSR ``(3F, V)`` float64.

    Row ``3 f + a`` holds ``∂/∂x_a`` on face ``f``: for a field ``phi: (V, k)``,
    ``(G @ phi).reshape(F, 3, k)[f, a, d] = ∂phi_d/∂x_a``. Degenerate faces have zero rows.
    See notebooks/03_jacobian_deformer.ipynb.
    """
    return discrete_operators(vertices, faces, eps).grad


def mass_matrix(vertices, faces, eps: float = DEGENERATE_EPS) -> sp.dia_matrix:
    """Face-area mass ``M``: diagonal ``(3F, 3F)`` float64, ``M[3f + a, 3f + a] = area_f``.

    Degenerate faces get weight 0. ``‖G phi - J‖²_M = Σ_f area_f ‖∇_f phi - J_f‖²`` is the
    Poisson energy of docs/method.md §5.
    """
    v, f = as_mesh_arrays(vertices, faces)
    return _mass(np.where(_degenerate(v, f, eps), 0.0, _areas(v, f)))


def laplacian(vertices, faces, eps: float = DEGENERATE_EPS) -> sp.csr_matrix:
    """Cotangent Laplacian ``L = Gᵀ M G``: scipy.sparse CSR ``(V, V)`` float64, symmetric PSD.

    Constants are in its null space (one dimension per connected component of non-degenerate
    faces, plus one per vertex that no such face uses). See notebooks/03_jacobian_deformer.ipynb.
    """
    return discrete_operators(vertices, faces, eps).laplacian


@dataclass(frozen=True, eq=False)
class Operators:
    """The operators of one mesh, from :func:`discrete_operators`.

    Attributes:
        grad: ``G`` (3F, V) CSR. mass: ``M`` (3F, 3F) diagonal. laplacian: ``L = Gᵀ M G`` (V, V) CSR.
        grad_t_mass: ``Gᵀ M`` (V, 3F) CSR (the Poisson right-hand side operator).
        degenerate: (F,) bool faces with zero weight.
    """

    grad: sp.csr_matrix
    mass: sp.dia_matrix
    laplacian: sp.csr_matrix
    grad_t_mass: sp.csr_matrix
    degenerate: np.ndarray


def discrete_operators(vertices, faces, eps: float = DEGENERATE_EPS) -> Operators:
    """``G``, ``M``, ``Gᵀ M`` and ``L = Gᵀ M G`` in one pass (one geometry evaluation)."""
    v, f = as_mesh_arrays(vertices, faces)
    bad = _degenerate(v, f, eps)
    grad = _assemble_grad(_hat_gradients(v, f, bad), f, len(v))
    area = np.where(bad, 0.0, _areas(v, f))
    mass = _mass(area)
    grad_t_mass = (grad.T @ mass).tocsr()
    grad_t_mass.sort_indices()
    lap = (grad_t_mass @ grad).tocsr()
    lap = (0.5 * (lap + lap.T)).tocsr()  # exact symmetry (the product is symmetric up to rounding)
    lap.sort_indices()
    return Operators(grad, mass, lap, grad_t_mass, bad)


# --- helpers -------------------------------------------------------------------------------------


def _areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)


def _hat_gradients(v: np.ndarray, f: np.ndarray, bad: np.ndarray) -> np.ndarray:
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(p1 - p0, p2 - p0)  # (F, 3), |n| = 2 area
    edges = np.stack([p2 - p1, p0 - p2, p1 - p0], axis=1)  # (F, 3 corners, 3): edge opposite each corner
    n2 = np.einsum("fa,fa->f", n, n)
    inv = np.where(bad, 0.0, 1.0 / np.where(bad, 1.0, n2))  # guarded division
    return np.cross(n[:, None, :], edges) * inv[:, None, None]


def _assemble_grad(grads: np.ndarray, f: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """G from the hat gradients ``(F, 3 corners, 3 axes)``: entry ``[3 f + a, faces[f, c]]``."""
    num_faces = len(f)
    rows = np.broadcast_to(3 * np.arange(num_faces)[:, None, None] + np.arange(3), (num_faces, 3, 3))
    cols = np.broadcast_to(f[:, :, None], (num_faces, 3, 3))
    g = sp.coo_matrix((grads.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * num_faces, num_vertices))
    g = g.tocsr()  # sums the entries of a face with a repeated vertex
    g.eliminate_zeros()
    return g


def _mass(area: np.ndarray) -> sp.dia_matrix:
    return sp.diags(np.repeat(area, 3), format="dia")


def _to_numpy(x) -> np.ndarray:
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # torch tensor, without importing torch here
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _shape_str(shape: tuple, first: str) -> str:
    if len(shape) == 2:
        return f"({first}, {shape[1]})"
    return str(tuple(shape))

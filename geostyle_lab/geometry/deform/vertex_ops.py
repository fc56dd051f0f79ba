"""Small operators on the welded mesh that the vertex-space baselines share.

- :func:`uniform_laplacian` — the graph Laplacian ``D − A`` of the vertices (umbrella operator).
- :func:`interior_edge_faces` — the two faces of each edge that has exactly two.
- :func:`vertex_normals` — area-weighted unit vertex normals, differentiable.
- :func:`face_normals` — unit face normals, differentiable.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from geostyle_lab.errors import ShapeError

__all__ = ["face_normals", "interior_edge_faces", "uniform_laplacian", "vertex_normals"]


def _check_faces(faces: np.ndarray) -> np.ndarray:
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ShapeError(f"faces must be (F, 3), got {f.shape}")
    return f


def uniform_laplacian(faces: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """``D − A`` ``(V, V)``: two vertices adjacent when they share an edge. Rows sum to 0;
    ``(L x)_i`` is ``deg_i`` times ``x_i`` minus the mean of its neighbours."""
    f = _check_faces(faces)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(num_vertices, num_vertices)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64)
    return (sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj).tocsr()


def interior_edge_faces(faces: np.ndarray) -> np.ndarray:
    """``(E, 2)`` the face pairs of the edges with exactly two faces (boundary and non-manifold
    edges are left out)."""
    f = _check_faces(faces)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(len(f)), 3)
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    e, o = edges[order], owner[order]
    same = np.all(e[1:] == e[:-1], axis=1)
    prev = np.concatenate([[False], same[:-1]])
    nxt = np.concatenate([same[1:], [False]])
    two = np.flatnonzero(same & ~prev & ~nxt)
    return np.stack([o[two], o[two + 1]], axis=1)


def face_normals(vertices: torch.Tensor, faces: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Unit normals ``(F, 3)`` of ``vertices: (V, 3)``, ``faces: (F, 3)`` (0 for degenerate faces)."""
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    n = torch.linalg.cross(v1 - v0, v2 - v0)
    return n / n.norm(dim=1, keepdim=True).clamp_min(eps)


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Unit vertex normals ``(V, 3)``: the sum of the area-weighted normals of the incident faces."""
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    n = torch.linalg.cross(v1 - v0, v2 - v0)  # (F, 3), length = twice the area
    out = torch.zeros_like(vertices)
    for k in range(3):
        out = out.index_add(0, faces[:, k], n)
    return out / out.norm(dim=1, keepdim=True).clamp_min(eps)

"""The official code's mesh clean-up, with the map back to the user's mesh.

The authors' code cleans every source mesh before it starts (pymeshlab): vertices at the same
position are merged, vertices no face uses are dropped, and connected components whose
bounding-box diagonal is under 80 % of the whole mesh's are deleted. Its PartField label files
therefore count the faces of the *cleaned* mesh. The kit keeps the user's mesh as it is by default
(``preprocess="none"``); ``preprocess="official"`` runs :func:`official_cleanup` and optimizes the
cleaned mesh, and :meth:`Cleanup.restore` gives the result in the user's layout: every vertex in
its place and order, merged duplicates at their representative's position, the vertices of deleted
components where they were (nothing moved them).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from geostyle_lab.errors import MeshError, PartsError, ShapeError
from geostyle_lab.geometry.mesh import Mesh

__all__ = ["Cleanup", "official_cleanup"]

#: Components whose bounding-box diagonal is below this fraction of the mesh's are deleted.
MIN_COMPONENT_FRACTION = 0.8


@dataclasses.dataclass
class Cleanup:
    """A cleaned mesh and where its elements came from.

    Attributes:
        mesh: the cleaned :class:`Mesh` (positions and faces only; the user's UVs, normals and
            colours stay with the user's mesh).
        vertex_index: ``(V', )`` int64 the user's index of each kept vertex (its first duplicate).
        vertex_of: ``(V, )`` int64 the cleaned index of each user vertex (its representative's for
            a duplicate), −1 for a vertex that was dropped (unused, or in a deleted component).
        face_index: ``(F', )`` int64 the user's index of each kept face.
        num_faces: F, the user's face count.
    """

    mesh: Mesh
    vertex_index: np.ndarray
    vertex_of: np.ndarray
    face_index: np.ndarray
    num_faces: int

    @property
    def changed(self) -> bool:
        """Whether the clean-up removed or merged anything."""
        return len(self.face_index) != self.num_faces or len(self.vertex_index) != len(self.vertex_of)

    def face_labels(self, labels: np.ndarray, source: str = "part labels") -> np.ndarray:
        """Per-face ``labels`` of the user's ``(F,)`` faces or of the cleaned ``(F',)`` ones (as the
        official code's PartField files count them), as labels of the cleaned faces."""
        labels = np.asarray(labels)
        if labels.shape == (self.num_faces,):
            return labels[self.face_index]
        if labels.shape == (len(self.face_index),):
            return labels
        raise PartsError(f"{source}: {labels.shape[0] if labels.ndim == 1 else labels.shape} labels "
                         f"match neither the mesh's {self.num_faces} faces nor the "
                         f"{len(self.face_index)} faces left by the official clean-up")

    def restore(self, user: Mesh, vertices: np.ndarray) -> Mesh:
        """The user's mesh with the cleaned mesh's new ``vertices (V', 3)``: kept and merged
        vertices take their cleaned vertex's position, dropped ones keep the user's."""
        v = np.asarray(vertices, dtype=np.float64)
        if v.shape != (len(self.vertex_index), 3):
            raise ShapeError(f"vertices must be ({len(self.vertex_index)}, 3), got {v.shape}")
        out = np.array(user.vertices, dtype=np.float64, copy=True)
        kept = self.vertex_of >= 0
        out[kept] = v[self.vertex_of[kept]]
        return user.with_vertices(out)


def _component_labels(num_vertices: int, faces: np.ndarray) -> np.ndarray:
    rows = np.repeat(faces[:, 0], 2)
    cols = faces[:, 1:].reshape(-1)
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(num_vertices, num_vertices))
    return connected_components(graph, directed=False)[1]


def official_cleanup(mesh: Mesh, min_component_fraction: float = MIN_COMPONENT_FRACTION) -> Cleanup:
    """Merge coincident vertices, delete components whose bounding-box diagonal is below
    ``min_component_fraction`` of the mesh's (official: 0.8), drop unreferenced vertices.

    Kept vertices and faces stay in the user's order; a merged vertex is represented by its first
    occurrence. Raises :class:`MeshError` when nothing is left.
    """
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    # 1. coincident vertices -> their first occurrence
    _, first, inverse = np.unique(v, axis=0, return_index=True, return_inverse=True)
    rep = first[inverse.reshape(-1)]  # (V,) representative user index
    faces = rep[f]
    # 2. connected components (over the merged vertices) smaller than the fraction
    comp = _component_labels(len(v), faces)
    face_comp = comp[faces[:, 0]]
    used = np.unique(faces)
    lo, hi = v[used].min(0), v[used].max(0)
    diag = float(np.linalg.norm(hi - lo))
    keep_face = np.zeros(len(f), dtype=bool)
    for c in np.unique(face_comp):
        members = np.unique(faces[face_comp == c])
        size = float(np.linalg.norm(v[members].max(0) - v[members].min(0)))
        if size >= min_component_fraction * diag:
            keep_face |= face_comp == c
    if not keep_face.any():
        raise MeshError("the official clean-up left no faces")
    face_index = np.nonzero(keep_face)[0]
    # 3. vertices used by the kept faces, in the user's order
    vertex_index = np.unique(faces[face_index])
    new_of_rep = np.full(len(v), -1, dtype=np.int64)
    new_of_rep[vertex_index] = np.arange(len(vertex_index))
    vertex_of = new_of_rep[rep]
    cleaned = Mesh(vertices=v[vertex_index], faces=new_of_rep[faces[face_index]],
                   mtllib=mesh.mtllib, source=mesh.source)
    return Cleanup(cleaned, vertex_index, vertex_of, face_index, len(f))

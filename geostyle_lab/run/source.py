"""The mesh a run works on: the user's mesh, cleaned (``preprocess=official``), compacted to the
vertices its faces use and normalized, once per run (:func:`prepare_mesh`)."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from geostyle_lab.geometry.mesh import Mesh, Normalization, normalize
from geostyle_lab.geometry.preprocess import Cleanup, official_cleanup

__all__ = ["RunMesh", "prepare_mesh"]


@dataclass(frozen=True)
class RunMesh:
    """The meshes of one run, from the user's to the normalized one the method deforms.

    Attributes:
        user_mesh: the mesh as given, at the user's scale.
        cleanup: the official clean-up (``cages.preprocess="official"``), None otherwise.
        source: the mesh the run works on (``user_mesh``, or the cleaned one), at the user's scale.
        used: ``(V_used,)`` indices of the ``source`` vertices some face uses; None when all are.
        mesh: ``source`` without its unused vertices, normalized (``render.frame``).
        normalization: maps the used ``source`` vertices to ``mesh`` (and back with ``invert``).
        face_labels: the given part labels mapped to ``source``'s faces (None when none were given).
    """

    user_mesh: Mesh
    cleanup: Cleanup | None
    source: Mesh
    used: np.ndarray | None
    mesh: Mesh
    normalization: Normalization
    face_labels: np.ndarray | None = None


def prepare_mesh(mesh: Mesh, *, frame: str, preprocess: str = "none", face_labels=None) -> RunMesh:
    """The :class:`RunMesh` of ``mesh`` (the official clean-up when ``preprocess="official"``, with a
    warning naming what it removed); ``face_labels`` may count the user's or the cleaned faces."""
    user_mesh, cleanup = mesh, None
    if preprocess == "official":
        cleanup = official_cleanup(mesh)
        cleaned = cleanup.mesh
        if cleanup.changed:
            warnings.warn(
                f"preprocess=official: {mesh.num_faces - cleaned.num_faces} of "
                f"{mesh.num_faces} faces and {mesh.num_vertices - cleaned.num_vertices} "
                f"of {mesh.num_vertices} vertices removed (duplicates, unused vertices, "
                "components under 80 % of the diagonal); they keep their places in the result",
                stacklevel=3)
        if face_labels is not None:
            face_labels = cleanup.face_labels(face_labels, source="face_labels")
        mesh = cleaned
    # vertices no face uses take no part in the run and stay where they are (Stylizer.result_vertices)
    used = np.unique(mesh.faces)
    if len(used) == mesh.num_vertices:
        verts_n, normalization = normalize(mesh.vertices, frame=frame)
        return RunMesh(user_mesh, cleanup, mesh, None, mesh.with_vertices(verts_n), normalization,
                       face_labels)
    remap = np.full(mesh.num_vertices, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    verts_n, normalization = normalize(mesh.vertices[used], frame=frame)
    return RunMesh(user_mesh, cleanup, mesh, used, Mesh(vertices=verts_n, faces=remap[mesh.faces]),
                   normalization, face_labels)

"""Mesh I/O that keeps the file's layout, welding for computation, normalization.

GeoStyle deforms a mesh without changing its topology, so that UV maps and rigs stay valid. This
module is where that promise starts and ends:

- :func:`load_mesh` reads OBJ, PLY, OFF, STL, GLB and GLTF into a :class:`Mesh` whose vertices and
  faces are in *exactly* the file's order (no merging, no reordering; polygons become triangle fans
  in place). UVs and normals are kept per face corner, so seams survive.
- :func:`weld` merges vertices that share a position (the copies a UV seam makes), for computations
  that need a connected surface (Laplacian, Poisson solve); ``Welding.index`` maps every original
  vertex to its welded vertex, so results map back without a crack along the seams.
- :func:`normalize` moves the bounding-box centre to the origin and scales the bounding-box diagonal
  to 2; :class:`Normalization` maps results back to the user's scale and position.
- :func:`save_mesh` writes OBJ (lossless), OFF, PLY, STL and GLB.
- :func:`mesh_stats` gives the numbers that ``geostyle info`` prints.

Bad files raise :class:`~geostyle_lab.errors.MeshError` with one line naming the file and the
problem. Meshes that are usable but imperfect (degenerate or duplicate faces, open boundaries,
non-manifold edges, several connected components) load with one :class:`GeoStyleWarning` that
counts what was found.

See notebooks/00_quickstart.ipynb.
"""

from __future__ import annotations

import base64
import hashlib
import itertools
import json
import math
import os
import re
import struct
import sys
import urllib.parse
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geostyle_lab.errors import MeshError, ShapeError

__all__ = [
    "GeoStyleWarning",
    "Mesh",
    "MeshError",
    "Normalization",
    "READ_FORMATS",
    "WRITE_FORMATS",
    "Welding",
    "DEGENERATE_EPS",
    "degenerate_faces",
    "face_normals",
    "from_trimesh",
    "is_degenerate",
    "load_mesh",
    "mesh_hash",
    "mesh_stats",
    "normalize",
    "save_mesh",
    "split_seams",
    "to_trimesh",
    "vertex_normals",
    "weld",
]

#: File extensions :func:`load_mesh` reads.
READ_FORMATS = (".obj", ".ply", ".off", ".stl", ".glb", ".gltf")
#: File extensions :func:`save_mesh` writes.
WRITE_FORMATS = (".obj", ".ply", ".off", ".stl", ".glb")

#: The kit's one tolerance for a degenerate face: see :func:`is_degenerate`.
DEGENERATE_EPS = 1e-12


class GeoStyleWarning(UserWarning):
    """A mesh (or other input) is usable but imperfect; the message says what was found."""


# ----------------------------------------------------------------------------------------------
# The Mesh container
# ----------------------------------------------------------------------------------------------


def _is_torch(x: Any) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def _to_numpy(x: Any) -> np.ndarray:
    if _is_torch(x):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _check_points(x: Any, name: str, dim: int, letter: str) -> np.ndarray:
    arr = np.asarray(_to_numpy(x), dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ShapeError(f"{name} must be ({letter}, {dim}), got shape {tuple(arr.shape)}")
    return arr


def _check_index(x: Any, name: str, num_targets: int, target: str) -> np.ndarray:
    arr = np.asarray(_to_numpy(x))
    if arr.size == 0 and arr.ndim <= 2:
        arr = arr.reshape(0, 3)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.dtype.kind not in "iu":
        raise ShapeError(f"{name} must be (F, 3) int64, got shape {tuple(arr.shape)} {arr.dtype}")
    arr = arr.astype(np.int64, copy=False)
    if arr.size and (arr.min() < 0 or arr.max() >= num_targets):
        raise ValueError(
            f"{name} index out of range: values in [{arr.min()}, {arr.max()}] but there are "
            f"{num_targets} {target}"
        )
    return arr


@dataclass(eq=False)
class Mesh:
    """A triangle mesh in its file's layout, with optional per-corner UVs and normals.

    Attributes:
        vertices: (V, 3) float64 positions, in the file's order.
        faces: (F, 3) int64 vertex indices, in the file's order (polygons fan-triangulated in place).
        uvs: (T, 2) float64 texture coordinates, or None. OBJ convention: v = 0 at the bottom.
        face_uvs: (F, 3) int64 per-corner indices into ``uvs`` (None without UVs). Two corners of
            one vertex may use different UVs: that is a seam.
        normals: (N, 3) float64 normals, or None.
        face_normals: (F, 3) int64 per-corner indices into ``normals`` (None without normals).
        vertex_colors: (V, 3) or (V, 4) float64 colours, or None. Integer colours (PLY, GLB, OFF)
            are divided by their maximum (255 for 8 bits); OBJ colours are kept as written. A
            fully opaque alpha channel is dropped on reading.
        mtllib: the OBJ ``mtllib`` argument (material library file name), or None.
        usemtl: the OBJ ``usemtl`` statements as ``(first face, material name)`` pairs, in file
            order, or None.
        source: the file the mesh was read from, or None.

    See notebooks/00_quickstart.ipynb.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray | None = None
    face_uvs: np.ndarray | None = None
    normals: np.ndarray | None = None
    face_normals: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    mtllib: str | None = None
    usemtl: list[tuple[int, str]] | None = None
    source: Path | None = None

    def __post_init__(self) -> None:
        self.vertices = _check_points(self.vertices, "vertices", 3, "V")
        n = len(self.vertices)
        self.faces = _check_index(self.faces, "faces", n, "vertices")
        for values, index, name, dim, letter in (
            ("uvs", "face_uvs", "uvs", 2, "T"),
            ("normals", "face_normals", "normals", 3, "N"),
        ):
            vals, idx = getattr(self, values), getattr(self, index)
            if (vals is None) != (idx is None):
                raise ValueError(f"{values} and {index} must both be given or both be None")
            if vals is None:
                continue
            vals = _check_points(vals, name, dim, letter)
            idx = _check_index(idx, index, len(vals), name)
            if len(idx) != len(self.faces):
                raise ShapeError(f"{index} must be (F, 3) with F = {len(self.faces)}, got {idx.shape}")
            setattr(self, values, vals)
            setattr(self, index, idx)
        if self.vertex_colors is not None:
            c = np.asarray(_to_numpy(self.vertex_colors), dtype=np.float64)
            if c.ndim != 2 or c.shape[0] != n or c.shape[1] not in (3, 4):
                raise ShapeError(f"vertex_colors must be (V, 3) or (V, 4) with V = {n}, got {c.shape}")
            self.vertex_colors = c
        if self.usemtl is not None:
            self.usemtl = [(int(f), str(name)) for f, name in self.usemtl]
        if self.source is not None:
            self.source = Path(self.source)

    @property
    def num_vertices(self) -> int:
        """V, the number of vertices."""
        return len(self.vertices)

    @property
    def num_faces(self) -> int:
        """F, the number of triangles."""
        return len(self.faces)

    def with_vertices(self, vertices: Any) -> Mesh:
        """A copy with new positions (V, 3) (numpy or torch); faces, UVs, normals, colours kept.

        Use it to export a deformed mesh in the source's layout. Normals are copied as they are
        (they describe the source shape); recompute them with :func:`vertex_normals` if needed.
        """
        v = _check_points(vertices, "vertices", 3, "V")
        if len(v) != self.num_vertices:
            raise ShapeError(f"vertices must be (V, 3) with V = {self.num_vertices}, got {v.shape}")

        def copy(a):
            return None if a is None else a.copy()

        return Mesh(
            vertices=v.copy(),
            faces=self.faces.copy(),
            uvs=copy(self.uvs),
            face_uvs=copy(self.face_uvs),
            normals=copy(self.normals),
            face_normals=copy(self.face_normals),
            vertex_colors=copy(self.vertex_colors),
            mtllib=self.mtllib,
            usemtl=None if self.usemtl is None else list(self.usemtl),
            source=self.source,
        )

    def __repr__(self) -> str:
        extras = [
            name for name, a in (("uvs", self.uvs), ("normals", self.normals),
                                 ("vertex_colors", self.vertex_colors)) if a is not None
        ]
        src = f", source={self.source.name!r}" if self.source is not None else ""
        return f"Mesh(V={self.num_vertices}, F={self.num_faces}, with={extras}{src})"


# ----------------------------------------------------------------------------------------------
# Welding
# ----------------------------------------------------------------------------------------------


@dataclass(eq=False)
class Welding:
    """Result of :func:`weld`.

    Attributes:
        vertices: (W, 3) welded positions (the position of each group's first vertex).
        faces: (F, 3) int64, the original faces re-indexed into the welded vertices.
        index: (V,) int64, original vertex -> welded vertex.
        first: (W,) int64, welded vertex -> its first original vertex (``index[first] == arange(W)``).
    """

    vertices: np.ndarray
    faces: np.ndarray
    index: np.ndarray
    first: np.ndarray

    @property
    def num_vertices(self) -> int:
        return len(self.vertices)

    def unweld(self, values: Any) -> Any:
        """Per-welded-vertex values (W, ...) -> per-original-vertex values (V, ...); numpy or torch.

        Seam copies of a vertex receive the same value, so a deformed mesh has no crack.
        """
        if _is_torch(values):
            import torch

            return values[torch.as_tensor(self.index, device=values.device)]
        return np.asarray(values)[self.index]


def weld(vertices: Any, faces: Any, tol: float | None = None) -> Welding:
    """Merge vertices with the same position; deterministic, in first-occurrence order.

    Args:
        vertices: (V, 3) positions.
        faces: (F, 3) integer vertex indices.
        tol: None or 0 merges only bit-identical positions (``-0.0 == 0.0``). A positive value merges
            vertices closer than ``tol`` times the bounding-box diagonal, transitively (chains of
            close vertices form one group).

    Returns:
        :class:`Welding`. Welded vertex ``k`` is the ``k``-th distinct position in the original
        order, so a mesh without duplicates welds to itself (``index == arange(V)``).

    See notebooks/00_quickstart.ipynb.
    """
    v = _check_points(vertices, "vertices", 3, "V")
    f = _check_index(faces, "faces", len(v), "vertices")
    n = len(v)
    if n == 0:
        empty = np.zeros(0, dtype=np.int64)
        return Welding(v.copy(), f.copy(), empty, empty.copy())
    if tol is None or tol == 0:
        # + 0.0 turns -0.0 into 0.0 so both weld together.
        _, first_sorted, inverse = np.unique(v + 0.0, axis=0, return_index=True, return_inverse=True)
        inverse = inverse.reshape(-1)
    else:
        if tol < 0:
            raise ValueError(f"tol must be >= 0, got {tol}")
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components
        from scipy.spatial import cKDTree

        radius = float(tol) * _diagonal(v)
        pairs = cKDTree(v).query_pairs(radius, output_type="ndarray") if radius > 0 else np.zeros((0, 2))
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        _, inverse = connected_components(graph, directed=False)
        inverse = inverse.astype(np.int64)
        first_sorted = np.full(inverse.max() + 1, n, dtype=np.int64)
        np.minimum.at(first_sorted, inverse, np.arange(n))
    # Relabel groups by their first occurrence.
    order = np.argsort(first_sorted, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    index = rank[inverse].astype(np.int64)
    first = np.asarray(first_sorted)[order].astype(np.int64)
    return Welding(vertices=v[first].copy(), faces=index[f], index=index, first=first)


# ----------------------------------------------------------------------------------------------
# Normalization
# ----------------------------------------------------------------------------------------------


def _diagonal(v: np.ndarray) -> float:
    if len(v) == 0:
        return 0.0
    return float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))


@dataclass(frozen=True, eq=False)
class Normalization:
    """World <-> normalized coordinates: ``normalized = (world - center) * scale``.

    Attributes:
        center: (3,) float64, the bounding-box centre of the source in world coordinates.
        scale: 2 / (bounding-box diagonal of the source).

    :meth:`apply` and :meth:`invert` take (..., 3) numpy arrays or torch tensors and follow their
    dtype and device; torch results are differentiable.

    See notebooks/00_quickstart.ipynb.
    """

    center: np.ndarray
    scale: float

    def __post_init__(self) -> None:
        c = np.asarray(self.center, dtype=np.float64).reshape(-1)
        if c.shape != (3,):
            raise ShapeError(f"center must be (3,), got {c.shape}")
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale must be a positive finite number, got {self.scale}")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "scale", float(self.scale))

    def _center_like(self, v: Any) -> Any:
        if _is_torch(v):
            import torch

            return torch.as_tensor(self.center, dtype=v.dtype, device=v.device)
        return self.center.astype(v.dtype if v.dtype.kind == "f" else np.float64)

    def apply(self, vertices: Any) -> Any:
        """World (..., 3) -> normalized (..., 3)."""
        v = vertices if _is_torch(vertices) else np.asarray(vertices)
        return (v - self._center_like(v)) * self.scale

    def invert(self, vertices: Any) -> Any:
        """Normalized (..., 3) -> world (..., 3)."""
        v = vertices if _is_torch(vertices) else np.asarray(vertices)
        return v / self.scale + self._center_like(v)

    def to_dict(self) -> dict:
        """JSON-serializable form (exact: Python floats round-trip through JSON)."""
        return {"center": [float(c) for c in self.center], "scale": self.scale}

    @classmethod
    def from_dict(cls, data: dict) -> Normalization:
        return cls(center=np.asarray(data["center"], dtype=np.float64), scale=float(data["scale"]))

    def __repr__(self) -> str:
        return f"Normalization(center={self.center.tolist()}, scale={self.scale!r})"


def normalize(vertices: Any) -> tuple[Any, Normalization]:
    """Centre the bounding box at the origin and scale its diagonal to 2.

    Args:
        vertices: (V, 3) numpy array or torch tensor.

    Returns:
        ``(normalized (V, 3) of the same kind, Normalization)``. Every normalized vertex lies in
        the unit ball; ``normalization.invert(result)`` brings a result back to world coordinates.

    Raises:
        MeshError: the bounding box has zero size, or coordinates are not finite.
    """
    v = _check_points(vertices, "vertices", 3, "V")
    if len(v) == 0:
        raise MeshError("cannot normalize an empty vertex array")
    if not np.isfinite(v).all():
        raise MeshError("cannot normalize vertices with NaN or infinite coordinates")
    lo, hi = v.min(axis=0), v.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    if not diag > 0:
        raise MeshError("cannot normalize: all vertices are at the same position (zero-size bounding box)")
    norm = Normalization(center=(lo + hi) / 2.0, scale=2.0 / diag)
    return norm.apply(vertices if _is_torch(vertices) else v), norm


# ----------------------------------------------------------------------------------------------
# Geometry helpers
# ----------------------------------------------------------------------------------------------


def _face_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]  # (F, 3, 3)
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def is_degenerate(twice_area, longest_edge_sq, eps: float = DEGENERATE_EPS, floor: float = 0.0):
    """The kit's one definition of a degenerate triangle: ``2 area <= floor + eps * longest_edge²``.

    A scale-free shape test (the ratio ``2 area / longest_edge²`` is about the sine of the smallest
    angle): a triangle whose corners coincide or are collinear is degenerate at any size, a small
    well-shaped one is not. Elementwise on numpy arrays or torch tensors of the same shape.
    ``eps`` is :data:`DEGENERATE_EPS` (1e-12) for float64 geometry, where rounding of exactly
    collinear corners gives about 1e-16 and a sliver this thin has cotangent weights of about 1e12.
    The rasterizer applies the same test to the float32 screen-space triangle with the tolerance
    float32 needs (``floor`` in px², see ``render/rasterizer.py``).
    Used by :func:`degenerate_faces` (mesh statistics, the load-time warning, the differential
    operators of ``deform/``) and by the rasterizer.
    """
    return twice_area <= floor + eps * longest_edge_sq


def degenerate_faces(vertices: Any, faces: Any, eps: float = DEGENERATE_EPS) -> np.ndarray:
    """Mask ``(F,)`` bool of the degenerate faces (:func:`is_degenerate`), e.g. with coincident
    or collinear corners. A face with a repeated vertex index is degenerate too."""
    v = _check_points(vertices, "vertices", 3, "V")
    f = _check_index(faces, "faces", len(v), "vertices")
    return _degenerate_mask(v, f, eps)


def _degenerate_mask(v: np.ndarray, f: np.ndarray, eps: float = DEGENERATE_EPS) -> np.ndarray:
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    twice_area = np.linalg.norm(np.cross(p1 - p0, p2 - p0), axis=1)
    longest_sq = np.stack([((p1 - p0) ** 2).sum(1), ((p2 - p1) ** 2).sum(1), ((p0 - p2) ** 2).sum(1)]).max(0)
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    return repeated | is_degenerate(twice_area, longest_sq, eps)


def face_normals(vertices: Any, faces: Any) -> np.ndarray:
    """Unit normals (F, 3) of the triangles (counter-clockwise = front); zero for degenerate faces."""
    v = _check_points(vertices, "vertices", 3, "V")
    f = _check_index(faces, "faces", len(v), "vertices")
    n = _face_cross(v, f)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def vertex_normals(vertices: Any, faces: Any) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3); zero for vertices that no face uses.

    On a seamed mesh, weld first (:func:`weld`) and unweld the result, otherwise the copies of a
    seam vertex get one-sided normals.
    """
    v = _check_points(vertices, "vertices", 3, "V")
    f = _check_index(faces, "faces", len(v), "vertices")
    n = _face_cross(v, f)  # length = 2 * area: area weighting
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, f[:, k], n)
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return np.divide(out, length, out=np.zeros_like(out), where=length > 0)


def mesh_hash(mesh: Mesh) -> str:
    """SHA-256 hex digest of the vertex positions (float64) and faces (int64), with their shapes.

    Stable across platforms and runs; UVs, normals and colours do not enter. Use it to refuse a
    cached result (e.g. a fitted encoder) that was made for another mesh.
    """
    h = hashlib.sha256()
    v = np.ascontiguousarray(mesh.vertices, dtype="<f8")
    f = np.ascontiguousarray(mesh.faces, dtype="<i8")
    h.update(f"geostyle-mesh V={len(v)} F={len(f)};".encode())
    h.update(v.tobytes())
    h.update(f.tobytes())
    return h.hexdigest()


def _topology(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Counts of the welded mesh used by :func:`mesh_stats` and the load-time warning."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    w = weld(vertices, faces)
    f = w.faces
    nw = w.num_vertices
    distinct = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    degenerate = _degenerate_mask(w.vertices, f) if len(f) else np.zeros(0, dtype=bool)
    unique_faces = np.unique(np.sort(f, axis=1), axis=0) if len(f) else f
    edges = f[distinct][:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    edges = np.sort(edges, axis=1)
    _, counts = np.unique(edges[:, 0] * nw + edges[:, 1], return_counts=True)
    referenced = np.zeros(nw, dtype=bool)
    referenced[f.reshape(-1)] = True
    if len(edges):
        graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(nw, nw))
        _, labels = connected_components(graph, directed=False)
        components = len(np.unique(labels[referenced]))
    else:
        components = int(referenced.sum())
    boundary = int((counts == 1).sum())
    non_manifold = int((counts > 2).sum())
    return {
        "welded_vertices": nw,
        "unreferenced_vertices": int((~referenced).sum()),
        "connected_components": int(components),
        "boundary_edges": boundary,
        "non_manifold_edges": non_manifold,
        "degenerate_faces": int(degenerate.sum()),
        "duplicate_faces": int(len(f) - len(unique_faces)),
        "euler_characteristic": int(referenced.sum()) - len(counts) + len(f),
        "watertight": bool(len(f) > 0 and boundary == 0 and non_manifold == 0),
    }


def mesh_stats(mesh: Mesh) -> dict:
    """The numbers ``geostyle info`` prints, as a JSON-serializable dict.

    Topology (``connected_components`` onwards) is computed on the welded mesh (:func:`weld`), so
    UV seams do not count as boundaries. ``euler_characteristic`` is V - E + F over the welded
    vertices that faces use (2 for a closed sphere-like surface). ``watertight`` means no boundary
    and no non-manifold edge. A face is degenerate when two of its corners weld together or its
    shape is (:func:`is_degenerate`: twice the area <= 1e-12 * longest edge²); a face is a
    duplicate when an earlier face uses the same three welded vertices. ``unreferenced_vertices``
    (a key beyond the list in the contract) counts welded vertices that no face uses.
    """
    topo = _topology(mesh.vertices, mesh.faces)
    v = mesh.vertices
    return {
        "vertices": mesh.num_vertices,
        "faces": mesh.num_faces,
        "welded_vertices": topo["welded_vertices"],
        "unreferenced_vertices": topo["unreferenced_vertices"],
        "connected_components": topo["connected_components"],
        "boundary_edges": topo["boundary_edges"],
        "non_manifold_edges": topo["non_manifold_edges"],
        "degenerate_faces": topo["degenerate_faces"],
        "duplicate_faces": topo["duplicate_faces"],
        "euler_characteristic": topo["euler_characteristic"],
        "watertight": topo["watertight"],
        "bbox_min": [float(x) for x in v.min(axis=0)] if len(v) else [],
        "bbox_max": [float(x) for x in v.max(axis=0)] if len(v) else [],
        "has_uvs": mesh.uvs is not None,
        "has_normals": mesh.normals is not None,
        "has_vertex_colors": mesh.vertex_colors is not None,
    }


def _count(n: int, what: str) -> str:
    return f"{n} {what}" + ("" if n == 1 else "s")


def _warn_topology(mesh: Mesh, name: str, stacklevel: int = 3) -> None:
    topo = _topology(mesh.vertices, mesh.faces)
    found = []
    if topo["degenerate_faces"]:
        found.append(_count(topo["degenerate_faces"], "degenerate face"))
    if topo["duplicate_faces"]:
        found.append(_count(topo["duplicate_faces"], "duplicate face"))
    if topo["non_manifold_edges"]:
        found.append(_count(topo["non_manifold_edges"], "non-manifold edge"))
    if topo["boundary_edges"]:
        found.append(_count(topo["boundary_edges"], "boundary edge") + " (open surface)")
    if topo["connected_components"] > 1:
        found.append(_count(topo["connected_components"], "connected component"))
    unused = topo["unreferenced_vertices"]
    if unused:
        found.append(("1 vertex" if unused == 1 else f"{unused} vertices") + " used by no face")
    if found:
        warnings.warn(
            f"{name}: mesh accepted with " + ", ".join(found) + " (counted on the welded mesh)",
            GeoStyleWarning,
            stacklevel=stacklevel,
        )


# ----------------------------------------------------------------------------------------------
# Per-corner attributes and trimesh conversion
# ----------------------------------------------------------------------------------------------


def split_seams(mesh: Mesh) -> tuple[Mesh, np.ndarray]:
    """Split vertices so that UVs and normals become per-vertex (what PLY, GLB, trimesh need).

    Every distinct (vertex, uv, normal) corner combination becomes one vertex. New vertices come
    in the order of the original vertex they copy, then of first use, so a mesh whose attributes
    are already per-vertex comes back unchanged (same layout) and ``index == arange(V)``.

    Returns:
        ``(mesh with face_uvs == faces and face_normals == faces, index (V',) new -> original)``.
    """
    keys = [mesh.faces.reshape(-1)]
    if mesh.face_uvs is not None:
        keys.append(mesh.face_uvs.reshape(-1))
    if mesh.face_normals is not None:
        keys.append(mesh.face_normals.reshape(-1))
    corners = np.stack(keys, axis=1)  # (3F, k)
    n = mesh.num_vertices
    if len(corners):
        uniq, first_corner, inverse = np.unique(corners, axis=0, return_index=True, return_inverse=True)
        inverse = inverse.reshape(-1)
    else:
        uniq = corners
        first_corner = inverse = np.zeros(0, dtype=np.int64)
    unused = np.setdiff1d(np.arange(n), uniq[:, 0])
    owner = np.concatenate([uniq[:, 0], unused])
    when = np.concatenate([first_corner, np.full(len(unused), -1)])
    order = np.lexsort((when, owner))
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    index = owner[order].astype(np.int64)
    faces = rank[inverse].reshape(-1, 3).astype(np.int64)

    def per_vertex(values, column):
        out = np.zeros((len(index), values.shape[1]))
        used = rank[: len(uniq)]
        out[used] = values[uniq[:, column]]
        return out

    col = 1
    uvs = normals = None
    if mesh.face_uvs is not None:
        uvs = per_vertex(mesh.uvs, col)
        col += 1
    if mesh.face_normals is not None:
        normals = per_vertex(mesh.normals, col)
    colors = None if mesh.vertex_colors is None else mesh.vertex_colors[index]
    split = Mesh(
        vertices=mesh.vertices[index],
        faces=faces,
        uvs=uvs,
        face_uvs=None if uvs is None else faces.copy(),
        normals=normals,
        face_normals=None if normals is None else faces.copy(),
        vertex_colors=colors,
        mtllib=mesh.mtllib,
        usemtl=mesh.usemtl,
        source=mesh.source,
    )
    return split, index


def _colors_uint8(colors: np.ndarray) -> np.ndarray:
    c = np.round(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8)
    if c.shape[1] == 3:
        c = np.concatenate([c, np.full((len(c), 1), 255, dtype=np.uint8)], axis=1)
    return c


def to_trimesh(mesh: Mesh):
    """A ``trimesh.Trimesh`` with the same vertices and faces (``process=False``).

    UVs and normals are attached only when they are per-vertex already (no seams); use
    :func:`split_seams` first to carry seamed UVs at the cost of extra vertices. Vertex colours
    become 8-bit RGBA.
    """
    import trimesh

    split, index = split_seams(mesh)
    per_vertex = len(index) == mesh.num_vertices
    kwargs: dict = {}
    if per_vertex and split.normals is not None:
        kwargs["vertex_normals"] = split.normals
    tm = trimesh.Trimesh(vertices=mesh.vertices.copy(), faces=mesh.faces.copy(), process=False, **kwargs)
    colors = None if mesh.vertex_colors is None else _colors_uint8(mesh.vertex_colors)
    if per_vertex and split.uvs is not None:
        tm.visual = trimesh.visual.TextureVisuals(uv=split.uvs)
        if colors is not None:
            tm.visual.vertex_attributes["color"] = colors
    elif colors is not None:
        tm.visual = trimesh.visual.ColorVisuals(tm, vertex_colors=colors)
    return tm


def from_trimesh(tm, *, normals: bool = False) -> Mesh:
    """A :class:`Mesh` from a ``trimesh.Trimesh``, same vertices and faces.

    Per-vertex UVs (``TextureVisuals``) and vertex colours are kept; ``normals=True`` also takes
    ``tm.vertex_normals`` (computed by trimesh when the mesh has none).
    """
    v = np.asarray(tm.vertices, dtype=np.float64)
    f = np.asarray(tm.faces, dtype=np.int64)
    kwargs: dict = {}
    visual = getattr(tm, "visual", None)
    uv = getattr(visual, "uv", None)
    if uv is not None and len(uv) == len(v):
        kwargs["uvs"] = np.asarray(uv, dtype=np.float64)[:, :2]
        kwargs["face_uvs"] = f.copy()
    colors = None
    if visual is not None and visual.kind == "vertex":
        colors = visual.vertex_colors
    elif visual is not None and "color" in getattr(visual, "vertex_attributes", {}):
        colors = visual.vertex_attributes["color"]
    if colors is not None and len(colors) == len(v):
        kwargs["vertex_colors"] = _colors_from_file(np.asarray(colors))
    if normals:
        kwargs["normals"] = np.asarray(tm.vertex_normals, dtype=np.float64)
        kwargs["face_normals"] = f.copy()
    return Mesh(vertices=v, faces=f, **kwargs)


def _colors_from_file(colors: np.ndarray) -> np.ndarray:
    """Integer colours -> [0, 1] (unsigned: / max value, signed: / 255); an opaque alpha is dropped."""
    c = np.asarray(colors)
    if c.dtype.kind == "u":
        c = c.astype(np.float64) / float(np.iinfo(c.dtype).max)
    elif c.dtype.kind == "i":
        c = c.astype(np.float64) / 255.0
    c = np.asarray(c, dtype=np.float64)
    if c.shape[1] == 4 and np.all(c[:, 3] == 1.0):
        c = c[:, :3]
    return c


# ----------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------


class _Bad(Exception):
    """Raised inside readers with a message that :func:`load_mesh` prefixes with the file name."""


def _fan(sizes: np.ndarray) -> np.ndarray:
    """Fan triangulation of polygons given by corner counts: (T, 3) indices into the flat corners.

    A polygon with corners c0..c(n-1) becomes (c0, c1, c2), (c0, c2, c3), ..., in place.
    """
    sizes = np.asarray(sizes, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    ntri = sizes - 2
    poly = np.repeat(np.arange(len(sizes)), ntri)
    tri_start = np.concatenate([[0], np.cumsum(ntri)[:-1]]).astype(np.int64)
    k = np.arange(int(ntri.sum())) - tri_start[poly]
    base = starts[poly]
    return np.stack([base, base + k + 1, base + k + 2], axis=1)


def _triangle_starts(sizes: np.ndarray) -> np.ndarray:
    """First triangle of each polygon after :func:`_fan` (length P + 1)."""
    return np.concatenate([[0], np.cumsum(np.asarray(sizes, dtype=np.int64) - 2)])


def _number_table(rows: list[str], what: str, lineno: Callable[[int], int]) -> tuple[np.ndarray, np.ndarray]:
    """Whitespace-separated numbers of each row: ((n, w_max) float64 NaN-padded, widths (n,)).

    Uniform rows go through numpy's C parser; ragged rows or a bad number take the slow path, whose
    errors name the line (``lineno(i)`` gives the file line of row ``i``).
    """
    if not rows:
        return np.zeros((0, 0)), np.zeros(0, dtype=np.int64)
    try:
        table = np.loadtxt(rows, dtype=np.float64, ndmin=2, comments=None)
        if table.shape[0] == len(rows):
            return table, np.full(len(rows), table.shape[1], dtype=np.int64)
    except ValueError:
        pass
    tokens = [r.split() for r in rows]
    widths = np.fromiter(map(len, tokens), dtype=np.int64, count=len(tokens))
    table = np.full((len(rows), int(widths.max())), np.nan)
    for w in np.unique(widths[widths > 0]):
        idx = np.flatnonzero(widths == w)
        try:
            table[idx, :w] = np.array([tokens[i] for i in idx], dtype=np.float64).reshape(len(idx), w)
        except ValueError:
            for i in idx:
                try:
                    [float(t) for t in tokens[i]]
                except ValueError:
                    text = rows[i].strip()
                    raise _Bad(f"line {lineno(i)}: cannot read {what} {text!r} as numbers") from None
            raise
    return table, widths


def _require_width(widths: np.ndarray, need: int, what: str, lineno: Callable[[int], int]) -> None:
    if len(widths) and widths.min() < need:
        i = int(np.argmin(widths))
        raise _Bad(f"line {lineno(i)}: {what} needs {need} numbers, got {widths[i]}")


# The OBJ reader works on the text with a leading newline and no indentation, so that a statement
# is "\n" + key + (whitespace or end of line), a literal prefix that the regex engine finds fast.


def _obj_lines(text: str, key: str) -> list[str]:
    """The rest of every ``key`` statement line, in file order."""
    return re.findall(rf"\n{key}(?![^ \t\n])([^\n]*)", text)


def _obj_positions(text: str, key: str) -> np.ndarray:
    """Character offsets of the ``key`` statement lines (slow path only: errors, negative indices)."""
    starts = [m.start() for m in re.finditer(rf"\n{key}(?![^ \t\n])", text)]
    return np.array(starts, dtype=np.int64)


def _obj_lineno(text: str, key: str) -> Callable[[int], int]:
    cache: dict[str, np.ndarray] = {}

    def lineno(i: int) -> int:
        if "pos" not in cache:
            cache["pos"] = _obj_positions(text, key)
        return text.count("\n", 0, int(cache["pos"][i]) + 1)

    return lineno


#: Face corner forms: v, v/vt, v//vn, v/vt/vn -> (regex, has vt, has vn).
_OBJ_CORNERS = {
    1: (r"-?\d+", False, False),
    2: (r"-?\d+/-?\d+", True, False),
    -2: (r"-?\d+//-?\d+", False, True),
    3: (r"-?\d+/-?\d+/-?\d+", True, True),
}


def _obj_corner_form(token: str) -> int:
    parts = token.split("/")
    if len(parts) == 3 and parts[1] == "":
        return -2
    return len(parts)


def _obj_faces_fast(rows: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Faces whose corners all have one form and whose lines all have one size, via numpy's parser.

    Returns (sizes (P,), v (C,), vt (C,) or empty, vn (C,) or empty) raw OBJ indices, or None when
    the file needs the general path.
    """
    first = rows[0].split()
    if not first:
        return None
    form = _obj_corner_form(first[0])
    if form not in _OBJ_CORNERS:
        return None
    corner, has_t, has_n = _OBJ_CORNERS[form]
    block = "\n".join(rows)
    line = rf"[ \t]*{corner}(?:[ \t]+{corner})*[ \t]*"
    if not re.fullmatch(rf"{line}(?:\n{line})*", block):
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            table = np.loadtxt(block.replace("/", " ").split("\n"), dtype=np.int64, ndmin=2, comments=None)
    except ValueError:  # lines with different corner counts
        return None
    k = 1 + has_t + has_n
    sizes = np.full(len(rows), table.shape[1] // k, dtype=np.int64)
    flat = table.reshape(-1, k)
    empty = np.zeros(0, dtype=np.int64)
    return sizes, flat[:, 0], flat[:, 1] if has_t else empty, flat[:, k - 1] if has_n else empty


def _obj_faces_general(rows: list[str], lineno: Callable[[int], int]):
    """Any mix of corner forms and polygon sizes; 0 marks a missing vt or vn."""
    tokens = [r.split() for r in rows]
    sizes = np.fromiter(map(len, tokens), dtype=np.int64, count=len(tokens))
    vi, ti, ni = [], [], []
    for tok in itertools.chain.from_iterable(tokens):
        a, _, rest = tok.partition("/")
        b, _, c = rest.partition("/")
        vi.append(a)
        ti.append(b or "0")
        ni.append(c or "0")
    poly = np.repeat(np.arange(len(sizes)), sizes)
    if "" in vi:
        raise _Bad(f"line {lineno(int(poly[vi.index('')]))}: a face corner has no vertex index")
    out = []
    for values in (vi, ti, ni):
        try:
            out.append(np.array(values).astype(np.int64) if values else np.zeros(0, dtype=np.int64))
        except ValueError:
            bad = next(i for i, t in enumerate(values) if not t.lstrip("-").isdigit())
            raise _Bad(f"line {lineno(int(poly[bad]))}: bad face index {values[bad]!r}") from None
    return sizes, out[0], out[1], out[2]


def _read_obj(path: Path) -> dict:
    data = path.read_bytes()
    if b"\x00" in data[:4096]:
        raise _Bad("binary data, not a text OBJ file")
    text = data.decode("utf-8", errors="replace")
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    if "#" in text:
        text = re.sub(r"#[^\n]*", "", text)
    if "\\\n" in text:
        text = text.replace("\\\n", " ")  # line continuation
    text = "\n" + text
    if re.search(r"\n[ \t]", text):
        text = re.sub(r"\n[ \t]+", "\n", text)
    rows = {key: _obj_lines(text, key) for key in ("v", "vt", "vn", "f")}
    if not rows["v"] and not rows["f"]:
        raise _Bad("no 'v' or 'f' statements (not an OBJ file?)" if text.strip() else "empty file")
    linenos = {key: _obj_lineno(text, key) for key in rows}

    table, widths = _number_table(rows["v"], "'v'", linenos["v"])
    _require_width(widths, 3, "'v'", linenos["v"])
    vertices = table[:, :3] if len(widths) else np.zeros((0, 3))
    colors = None
    if len(widths) and widths.min() >= 6:
        colors = table[:, 3:7] if (widths == 7).all() else table[:, 3:6]
    elif (widths >= 6).any():
        warnings.warn(f"{path.name}: only some 'v' lines carry a colour; vertex colours dropped",
                      GeoStyleWarning, stacklevel=3)
    attrs = {}
    for key, need in (("vt", 2), ("vn", 3)):
        table, widths = _number_table(rows[key], f"'{key}'", linenos[key])
        _require_width(widths, need, f"'{key}'", linenos[key])
        attrs[key] = table[:, :need] if len(widths) else None

    f_rows = rows["f"]
    parsed = _obj_faces_fast(f_rows) if f_rows else None
    if parsed is None:
        parsed = _obj_faces_general(f_rows, linenos["f"])
    sizes, cv, ct, cn = parsed
    if len(sizes) and sizes.min() < 3:
        bad = int(np.argmin(sizes))
        raise _Bad(f"line {linenos['f'](bad)}: a face needs at least 3 vertices, got {sizes[bad]}")
    poly = np.repeat(np.arange(len(sizes)), sizes)
    corner_count = {"v": len(vertices), "vt": 0, "vn": 0}
    corner_count.update({k: len(a) for k, a in attrs.items() if a is not None})

    def resolve(raw: np.ndarray, key: str, what: str) -> np.ndarray:
        """Raw OBJ indices -> 0-based; negative ones count back from the statements seen so far."""
        total = corner_count[key]
        idx = raw - 1
        negative = raw < 0
        if negative.any():
            before = np.searchsorted(_obj_positions(text, key), _obj_positions(text, "f"))
            idx = np.where(negative, before[poly] + raw, idx)
        present = raw != 0
        wrong = present & ((idx < 0) | (idx >= total))
        if wrong.any():
            k = int(np.argmax(wrong))
            raise _Bad(f"line {linenos['f'](int(poly[k]))}: face {what} index {int(raw[k])} is out of range "
                       f"(the file has {total} '{key}' lines)")
        return np.where(present, idx, -1)

    cv = resolve(cv, "v", "vertex")
    if (cv < 0).any():
        k = int(np.argmax(cv < 0))
        raise _Bad(f"line {linenos['f'](int(poly[k]))}: vertex index 0 is invalid (OBJ counts from 1)")
    tri = _fan(sizes)
    faces = cv[tri]
    poly_starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)

    def per_face(raw: np.ndarray, key: str, what: str) -> np.ndarray | None:
        if len(raw) == 0 or not (raw != 0).any():
            return None
        corner = resolve(raw, key, what)
        per_poly = np.add.reduceat((corner >= 0).astype(np.int64), poly_starts)
        mixed = (per_poly > 0) & (per_poly < sizes)
        if mixed.any():
            raise _Bad(f"line {linenos['f'](int(np.argmax(mixed)))}: some corners of this face have a {what} "
                       "index and some do not")
        if (per_poly == 0).any():
            warnings.warn(f"{path.name}: {int((per_poly == 0).sum())} of {len(sizes)} faces have no {what} "
                          f"index; {what}s dropped", GeoStyleWarning, stacklevel=4)
            return None
        return corner[tri]

    face_uvs = per_face(ct, "vt", "texture coordinate")
    face_nrm = per_face(cn, "vn", "normal")

    mtllib = [r.strip() for r in _obj_lines(text, "mtllib") if r.strip()]
    usemtl = None
    if _obj_lines(text, "usemtl"):
        # Count the faces before each usemtl line: split the text at usemtl lines.
        pieces = re.split(r"\nusemtl(?![^ \t\n])([^\n]*)", text)
        tri_starts = _triangle_starts(sizes)
        polygons = np.cumsum([len(_obj_lines(p, "f")) for p in pieces[0::2]])
        usemtl = [(int(tri_starts[polygons[i]]), name.strip()) for i, name in enumerate(pieces[1::2])]
    return {
        "vertices": vertices,
        "faces": faces,
        "uvs": None if face_uvs is None else attrs["vt"],
        "face_uvs": face_uvs,
        "normals": None if face_nrm is None else attrs["vn"],
        "face_normals": face_nrm,
        "vertex_colors": colors,
        "mtllib": " ".join(mtllib) if mtllib else None,
        "usemtl": usemtl,
    }


def _read_off(path: Path) -> dict:
    data = path.read_bytes()
    if b"\x00" in data[:4096]:
        raise _Bad("binary data, not a text OFF file")
    text = data.decode("utf-8", errors="replace")
    if "#" in text:
        text = re.sub(r"#[^\n]*", "", text)
    all_lines = text.splitlines()
    keep = [i for i, line in enumerate(all_lines) if line and not line.isspace()]
    if not keep:
        raise _Bad("empty file")
    lines = [all_lines[i] for i in keep]
    head = lines[0].split()
    keyword = head[0].upper()
    match = re.fullmatch(r"(ST)?(C)?(N)?OFF", keyword)
    if match is None:
        if keyword.endswith("OFF"):
            raise _Bad(f"unsupported OFF variant {head[0]!r} (supported: [ST][C][N]OFF)")
        raise _Bad(f"does not start with an OFF header (found {head[0][:20]!r})")
    has_st, has_c, has_n = (g is not None for g in match.groups())
    pos = 1
    counts = head[1:]
    if not counts:
        if len(lines) < 2:
            raise _Bad("missing the vertex/face count line")
        counts, pos = lines[1].split(), 2
    try:
        nv, nf = int(counts[0]), int(counts[1])
    except (ValueError, IndexError):
        raise _Bad(f"line {keep[pos - 1] + 1}: expected 'vertices faces edges' counts") from None
    if len(lines) < pos + nv + nf:
        raise _Bad(f"header announces {nv} vertices and {nf} faces but the file ends early")

    def lineno_from(start: int) -> Callable[[int], int]:
        return lambda i: keep[start + i] + 1

    table, widths = _number_table(lines[pos : pos + nv], "vertex", lineno_from(pos))
    width = 3 + 3 * has_n + 2 * has_st
    _require_width(widths, width, "a vertex line", lineno_from(pos))
    out: dict = {"vertices": table[:, :3] if nv else np.zeros((0, 3))}
    if has_c:
        ncol = np.unique(widths - width)
        if len(ncol) != 1 or ncol[0] not in (3, 4):
            raise _Bad("COFF vertex lines must carry 3 or 4 colour values each")
        start = 3 + 3 * has_n
        stop = start + int(ncol[0])
        colors = table[:, start:stop]
        tokens = itertools.chain.from_iterable(r.split()[start:stop] for r in lines[pos : pos + nv])
        if not any("." in t or "e" in t or "E" in t for t in tokens):
            colors = colors / 255.0  # integer colours are 0..255
        out["vertex_colors"] = _colors_from_file(colors)
    face_rows = lines[pos + nv : pos + nv + nf]
    ftable, fwidths = _number_table(face_rows, "face", lineno_from(pos + nv))
    sizes = ftable[:, 0].astype(np.int64) if nf else np.zeros(0, dtype=np.int64)
    if nf and (sizes.min() < 3 or (fwidths < sizes + 1).any()):
        i = int(np.argmax((sizes < 3) | (fwidths < sizes + 1)))
        raise _Bad(f"line {keep[pos + nv + i] + 1}: a face needs a count >= 3 and that many vertex indices")
    k = np.arange(ftable.shape[1])[None, :]
    corner = ftable[(k >= 1) & (k <= sizes[:, None])]  # row-major: polygons in order
    if not np.array_equal(corner, np.round(corner)):
        raise _Bad("face indices must be integers")
    faces = corner.astype(np.int64)[_fan(sizes)]
    out["faces"] = faces
    if has_n:
        out.update(normals=table[:, 3:6], face_normals=faces.copy())
    if has_st:
        end = widths[:, None] - np.array([2, 1])[None, :]
        out.update(uvs=np.take_along_axis(table, end, axis=1), face_uvs=faces.copy())
    return out


# -- PLY -------------------------------------------------------------------------------------------
# trimesh's PLY reader re-orders mixed triangle/quad faces (triangles first) and misreads binary
# files whose polygons have different sizes, so PLY is parsed here; trimesh writes it.

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass
class _PlyProperty:
    name: str
    dtype: np.dtype  # item type
    count: np.dtype | None = None  # list length type; None for a scalar property


@dataclass
class _PlyElement:
    name: str
    rows: int
    props: list[_PlyProperty]


def _ply_header(data: bytes) -> tuple[str, list[_PlyElement], int]:
    if not data.startswith(b"ply"):
        raise _Bad("does not start with 'ply' (not a PLY file)")
    end = data.find(b"end_header")
    if end < 0:
        raise _Bad("PLY header has no 'end_header' line")
    body = data.index(b"\n", end) + 1 if b"\n" in data[end : end + 16] else end + len(b"end_header")
    fmt = None
    elements: list[_PlyElement] = []
    for number, raw in enumerate(data[:end].decode("ascii", errors="replace").splitlines(), 1):
        words = raw.split()
        if not words or words[0] in ("ply", "comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
                if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
                    raise _Bad(f"unknown PLY format {fmt!r}")
            elif words[0] == "element":
                elements.append(_PlyElement(words[1], int(words[2]), []))
            elif words[0] == "property":
                order = "<" if fmt != "binary_big_endian" else ">"
                if words[1] == "list":
                    prop = _PlyProperty(words[4], np.dtype(order + _PLY_TYPES[words[3]]),
                                        np.dtype(order + _PLY_TYPES[words[2]]))
                else:
                    prop = _PlyProperty(words[2], np.dtype(order + _PLY_TYPES[words[1]]))
                elements[-1].props.append(prop)
            else:
                raise _Bad(f"header line {number}: unknown keyword {words[0]!r}")
        except (IndexError, KeyError, ValueError):
            raise _Bad(f"header line {number}: cannot read {raw.strip()!r}") from None
    if fmt is None:
        raise _Bad("PLY header has no 'format' line")
    return fmt, elements, body


def _ply_binary_element(data: bytes, offset: int, el: _PlyElement) -> tuple[dict, int]:
    """Values of one element: scalars (R,), lists (flat items, counts (R,)); and the end offset."""
    n = el.rows
    has_lists = any(p.count is not None for p in el.props)
    # Fast path: every list as long as in the first row (always true for triangle-only meshes).
    fields, lengths, pos = [], [], offset
    for i, p in enumerate(el.props):
        if p.count is None:
            fields.append((f"v{i}", p.dtype))
            pos += p.dtype.itemsize
            continue
        k = int(np.frombuffer(data, p.count, 1, pos)[0]) if n and pos + p.count.itemsize <= len(data) else 0
        fields += [(f"c{i}", p.count), (f"v{i}", p.dtype, (k,))]
        lengths.append((i, k))
        pos += p.count.itemsize + k * p.dtype.itemsize
    dtype = np.dtype(fields)
    end = offset + dtype.itemsize * n
    if end <= len(data):
        rows = np.frombuffer(data, dtype, n, offset)
        if all((rows[f"c{i}"] == k).all() for i, k in lengths):
            out: dict = {}
            for i, p in enumerate(el.props):
                values = rows[f"v{i}"].reshape(-1).copy()
                out[p.name] = values if p.count is None else (values, np.full(n, len(values) // max(n, 1)))
            return out, end
    if not has_lists:
        raise _Bad(f"file ends before its {n} '{el.name}' rows")
    # Slow path: ragged lists. Walk the rows for the offsets (sequential), then gather with numpy.
    starts = np.zeros((len(el.props), n), dtype=np.int64)
    counts = np.zeros((len(el.props), n), dtype=np.int64)
    order = "big" if el.props[0].dtype.byteorder == ">" else "little"
    plan = [(i, p.dtype.itemsize, p.count.itemsize if p.count is not None else 0,
             p.count is not None and p.count.kind == "i") for i, p in enumerate(el.props)]
    if any(p.count is not None and p.count.kind not in "iu" for p in el.props):
        raise _Bad(f"a list of the '{el.name}' element has a non-integer length type")
    pos = offset
    for r in range(n):
        for i, size, csize, signed in plan:
            if csize == 0:
                starts[i, r] = pos
                pos += size
            else:
                k = int.from_bytes(data[pos : pos + csize], order, signed=signed)
                counts[i, r] = k
                starts[i, r] = pos + csize
                pos += csize + k * size
        if pos > len(data):
            raise _Bad(f"file ends before its {n} '{el.name}' rows")
    raw = np.frombuffer(data, np.uint8)
    out = {}
    for i, p in enumerate(el.props):
        size = p.dtype.itemsize
        if p.count is None:
            at = starts[i]
        else:
            c = counts[i]
            k = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
            at = np.repeat(starts[i], c) + k * size
        values = raw[at[:, None] + np.arange(size)].copy().view(p.dtype).reshape(-1)
        out[p.name] = values if p.count is None else (values, counts[i].copy())
    return out, pos


def _ply_ascii_element(lines: list[str], start: int, el: _PlyElement, lineno: Callable[[int], int]) -> dict:
    rows = lines[start : start + el.rows]
    if len(rows) < el.rows:
        raise _Bad(f"file ends before its {el.rows} '{el.name}' rows")

    def row_line(i: int) -> int:
        return lineno(start + i)

    table, widths = _number_table(rows, f"a '{el.name}' row", row_line)
    n = el.rows
    col = np.zeros(n, dtype=np.int64)
    r = np.arange(n)
    out: dict = {}
    for p in el.props:
        if (widths <= col).any():
            raise _Bad(f"line {row_line(int(np.argmax(widths <= col)))}: '{el.name}' row has too few values")
        if p.count is None:
            out[p.name] = table[r, col].astype(p.dtype)
            col = col + 1
            continue
        c = table[r, col].astype(np.int64)
        if (widths < col + 1 + c).any():
            i = int(np.argmax(widths < col + 1 + c))
            raise _Bad(f"line {row_line(i)}: '{el.name}' list {p.name!r} is shorter than its count")
        k = np.arange(table.shape[1])[None, :]
        mask = (k > col[:, None]) & (k <= (col + c)[:, None])
        out[p.name] = (table[mask].astype(p.dtype), c)
        col = col + 1 + c
    return out


def _ply_elements(path: Path) -> dict[str, dict]:
    """The parsed elements up to and including 'vertex' and 'face' (later ones are not read)."""
    data = path.read_bytes()
    fmt, elements, body = _ply_header(data)
    out: dict[str, dict] = {}
    if fmt == "ascii":
        first = data[:body].count(b"\n") + 1
        all_lines = data[body:].decode("ascii", errors="replace").splitlines()
        keep = [i for i, ln in enumerate(all_lines) if ln.strip()]
        lines = [all_lines[i] for i in keep]
        start = 0
        for el in elements:
            out[el.name] = _ply_ascii_element(lines, start, el, lambda i: first + keep[i])
            start += el.rows
            if "vertex" in out and "face" in out:
                break
    else:
        offset = body
        for el in elements:
            out[el.name], offset = _ply_binary_element(data, offset, el)
            if "vertex" in out and "face" in out:
                break
    return out


def _read_ply(path: Path) -> dict:
    elements = _ply_elements(path)
    vertex = elements.get("vertex")
    if vertex is None:
        return {"vertices": np.zeros((0, 3)), "faces": np.zeros((0, 3), dtype=np.int64)}
    if not {"x", "y", "z"} <= set(vertex):
        raise _Bad(f"the vertex element has no x, y, z properties (has {sorted(vertex)})")
    out: dict = {"vertices": np.column_stack([vertex[k] for k in "xyz"]).astype(np.float64)}
    face = elements.get("face", {})
    key = next((k for k in ("vertex_indices", "vertex_index") if isinstance(face.get(k), tuple)), None)
    if key is None:
        if face:
            raise _Bad(f"the face element has no vertex_indices list (has {sorted(face)})")
        out["faces"] = np.zeros((0, 3), dtype=np.int64)
        return out
    flat, sizes = face[key]
    if len(sizes) and sizes.min() < 3:
        raise _Bad(f"face {int(np.argmax(sizes < 3))} has fewer than 3 vertices")
    tri = _fan(sizes)
    faces = flat.astype(np.int64)[tri]
    out["faces"] = faces
    if isinstance(face.get("texcoord"), tuple):
        tflat, tsizes = face["texcoord"]
        if not np.array_equal(tsizes, 2 * sizes):
            raise _Bad("per-face texcoord lists do not match the face sizes")
        out["uvs"] = tflat.astype(np.float64).reshape(-1, 2)
        out["face_uvs"] = tri.copy()
    else:
        for u, v in (("texture_u", "texture_v"), ("u", "v"), ("s", "t"), ("texture_s", "texture_t")):
            if u in vertex and v in vertex:
                out["uvs"] = np.column_stack([vertex[u], vertex[v]]).astype(np.float64)
                out["face_uvs"] = faces.copy()
                break
    if {"nx", "ny", "nz"} <= set(vertex):
        out["normals"] = np.column_stack([vertex[k] for k in ("nx", "ny", "nz")]).astype(np.float64)
        out["face_normals"] = faces.copy()
    for names in (("red", "green", "blue", "alpha"), ("r", "g", "b", "a"),
                  ("diffuse_red", "diffuse_green", "diffuse_blue", "diffuse_alpha")):
        if all(k in vertex for k in names[:3]):
            cols = [vertex[k] for k in names if k in vertex]
            out["vertex_colors"] = _colors_from_file(np.column_stack(cols))
            break
    return out


def _read_stl(path: Path) -> dict:
    from trimesh.exchange.stl import load_stl

    with open(path, "rb") as fh:
        try:
            kw = load_stl(fh)
        except Exception:
            raise _Bad("neither a binary STL (its size does not match its triangle count) nor an ASCII STL "
                       "('solid' ... 'facet normal' ... text)") from None
    v = np.asarray(kw["vertices"], dtype=np.float64).reshape(-1, 3)
    f = np.asarray(kw["faces"], dtype=np.int64).reshape(-1, 3)
    return {"vertices": v, "faces": f}


# -- glTF 2.0 ----------------------------------------------------------------------------------
# trimesh's glTF loader walks the node tree with a stack, so scene order comes back reversed;
# this small reader keeps primitives in the file's scene order (depth-first, children in order).

_GLTF_DTYPES = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_GLTF_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_GLTF_UNSUPPORTED = ("KHR_draco_mesh_compression", "EXT_meshopt_compression", "KHR_meshopt_compression")


def _gltf_document(path: Path) -> tuple[dict, list[bytes]]:
    data = path.read_bytes()
    bin_chunk = None
    if data[:4] == b"glTF":
        if len(data) < 20:
            raise _Bad("truncated GLB header")
        _, version, _ = struct.unpack_from("<4sII", data, 0)
        if version != 2:
            raise _Bad(f"GLB version {version}; only glTF 2.0 is supported")
        offset, tree = 12, None
        while offset + 8 <= len(data):
            length, kind = struct.unpack_from("<II", data, offset)
            chunk = data[offset + 8 : offset + 8 + length]
            if len(chunk) < length:
                raise _Bad("truncated GLB chunk")
            if kind == 0x4E4F534A:
                tree = json.loads(chunk.rstrip(b"\0 ").decode("utf-8"))
            elif kind == 0x004E4942 and bin_chunk is None:
                bin_chunk = chunk
            offset += 8 + length
        if tree is None:
            raise _Bad("GLB has no JSON chunk")
    else:
        if path.suffix.lower() == ".glb":
            raise _Bad("does not start with the 'glTF' magic bytes (not a GLB file)")
        try:
            tree = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise _Bad(f"not a glTF JSON document ({exc})") from None
    if not isinstance(tree, dict):
        raise _Bad("not a glTF document")
    version = str(tree.get("asset", {}).get("version", "2.0"))
    if not version.startswith("2"):
        raise _Bad(f"glTF version {version}; only 2.0 is supported")
    used = set(tree.get("extensionsUsed", [])) | set(tree.get("extensionsRequired", []))
    for ext in _GLTF_UNSUPPORTED:
        if ext in used:
            raise _Bad(f"uses {ext}, which geostyle_lab cannot decode; re-export without compression")
    buffers = []
    for i, buf in enumerate(tree.get("buffers", [])):
        uri = buf.get("uri")
        if uri is None:
            if i != 0 or bin_chunk is None:
                raise _Bad(f"buffer {i} has no uri and there is no GLB binary chunk")
            buffers.append(bin_chunk)
        elif uri.startswith("data:"):
            buffers.append(base64.b64decode(uri.split(",", 1)[1]))
        else:
            target = path.parent / urllib.parse.unquote(uri)
            if not target.is_file():
                raise _Bad(f"buffer file {uri!r} not found next to the glTF file")
            buffers.append(target.read_bytes())
    return tree, buffers


def _gltf_accessor(tree: dict, buffers: list[bytes], index: int) -> np.ndarray:
    acc = tree["accessors"][index]
    dtype = np.dtype(_GLTF_DTYPES[acc["componentType"]])
    width = _GLTF_WIDTH.get(acc["type"])
    if width is None:
        raise _Bad(f"accessor {index} has unsupported type {acc['type']}")
    count = int(acc["count"])

    def view_array(view_index: int, offset: int, n: int, dt: np.dtype, w: int) -> np.ndarray:
        view = tree["bufferViews"][view_index]
        buf = buffers[view["buffer"]]
        view_start = int(view.get("byteOffset", 0))
        start = view_start + offset
        stride = int(view.get("byteStride") or dt.itemsize * w)
        end = start + stride * (n - 1) + dt.itemsize * w if n else start
        if end > len(buf) or end > view_start + int(view["byteLength"]):
            raise _Bad(f"accessor {index} reads past the end of its buffer view")
        return np.ndarray((n, w), dtype=dt, buffer=buf, offset=start, strides=(stride, dt.itemsize)).copy()

    if "bufferView" in acc:
        arr = view_array(acc["bufferView"], int(acc.get("byteOffset", 0)), count, dtype, width)
    else:
        arr = np.zeros((count, width), dtype=dtype)
    sparse = acc.get("sparse")
    if sparse:
        n = int(sparse["count"])
        ind, val = sparse["indices"], sparse["values"]
        where = view_array(ind["bufferView"], int(ind.get("byteOffset", 0)), n,
                           np.dtype(_GLTF_DTYPES[ind["componentType"]]), 1)[:, 0]
        arr[where.astype(np.int64)] = view_array(val["bufferView"], int(val.get("byteOffset", 0)), n, dtype,
                                                 width)
    if acc.get("normalized") and dtype.kind in "iu":
        top = float(np.iinfo(dtype).max)
        arr = np.maximum(arr.astype(np.float64) / top, -1.0)
    return arr


def _gltf_local_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T  # column-major
    x, y, z, w = node.get("rotation", [0.0, 0.0, 0.0, 1.0])
    rot = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    m = np.eye(4)
    m[:3, :3] = rot * np.asarray(node.get("scale", [1.0, 1.0, 1.0]), dtype=np.float64)[None, :]
    m[:3, 3] = node.get("translation", [0.0, 0.0, 0.0])
    return m


def _gltf_instances(tree: dict) -> list[tuple[int, np.ndarray]]:
    """(mesh index, world matrix) for every mesh instance, in scene order (depth-first)."""
    nodes = tree.get("nodes", [])
    scenes = tree.get("scenes", [])
    if scenes:
        roots = scenes[int(tree.get("scene", 0))].get("nodes", [])
    elif nodes:
        children = {c for n in nodes for c in n.get("children", [])}
        roots = [i for i in range(len(nodes)) if i not in children]
    else:
        return [(i, np.eye(4)) for i in range(len(tree.get("meshes", [])))]
    out = []
    seen: set[int] = set()
    stack = [(r, np.eye(4)) for r in reversed(roots)]
    while stack:
        i, parent = stack.pop()
        if i in seen:
            raise _Bad(f"node {i} appears twice in the scene hierarchy (not a tree)")
        seen.add(i)
        world = parent @ _gltf_local_matrix(nodes[i])
        if "mesh" in nodes[i]:
            out.append((int(nodes[i]["mesh"]), world))
        stack.extend((c, world) for c in reversed(nodes[i].get("children", [])))
    return out


def _gltf_triangles(mode: int, count: int) -> np.ndarray | None:
    """Corner indices (T, 3) into the primitive's index list for triangle modes, None otherwise."""
    if mode == 4:
        if count % 3:
            raise _Bad(f"a triangle primitive has {count} indices, not a multiple of 3")
        return np.arange(count).reshape(-1, 3)
    if mode == 5:  # strip: p_i = (v_i, v_{i+1+i%2}, v_{i+2-i%2})
        i = np.arange(max(count - 2, 0))
        return np.stack([i, i + 1 + i % 2, i + 2 - i % 2], axis=1)
    if mode == 6:  # fan: p_i = (v_{i+1}, v_{i+2}, v_0)
        i = np.arange(max(count - 2, 0))
        return np.stack([i + 1, i + 2, np.zeros_like(i)], axis=1)
    return None


def _read_gltf(path: Path) -> dict:
    tree, buffers = _gltf_document(path)
    parts: list[dict] = []
    offset = 0
    skipped = 0
    for mesh_index, world in _gltf_instances(tree):
        linear = world[:3, :3]
        flip = np.linalg.det(linear) < 0
        normal_matrix = np.linalg.inv(linear).T if abs(np.linalg.det(linear)) > 0 else linear
        for prim in tree["meshes"][mesh_index].get("primitives", []):
            attrs = prim.get("attributes", {})
            if "POSITION" not in attrs:
                raise _Bad(f"a primitive of mesh {mesh_index} has no POSITION attribute")
            pos = _gltf_accessor(tree, buffers, attrs["POSITION"]).astype(np.float64)
            if "indices" in prim:
                indices = _gltf_accessor(tree, buffers, prim["indices"])[:, 0].astype(np.int64)
            else:
                indices = np.arange(len(pos))
            tri = _gltf_triangles(int(prim.get("mode", 4)), len(indices))
            if tri is None:
                skipped += 1
                continue
            faces = indices[tri]
            if flip:  # a mirroring node transform reverses the winding (glTF spec)
                faces = faces[:, [0, 2, 1]]
            if faces.size and (faces.min() < 0 or faces.max() >= len(pos)):
                raise _Bad(f"a primitive of mesh {mesh_index} has indices out of range of its "
                           f"{len(pos)} vertices")
            part = {"vertices": pos @ world[:3, :3].T + world[:3, 3], "faces": faces + offset}
            if "NORMAL" in attrs:
                n = _gltf_accessor(tree, buffers, attrs["NORMAL"]).astype(np.float64) @ normal_matrix.T
                length = np.linalg.norm(n, axis=1, keepdims=True)
                part["normals"] = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
            if "TEXCOORD_0" in attrs:
                uv = _gltf_accessor(tree, buffers, attrs["TEXCOORD_0"]).astype(np.float64)
                uv[:, 1] = 1.0 - uv[:, 1]  # glTF's v points down; OBJ's (ours) points up
                part["uvs"] = uv
            if "COLOR_0" in attrs:
                part["colors"] = _gltf_accessor(tree, buffers, attrs["COLOR_0"]).astype(np.float64)
            parts.append(part)
            offset += len(pos)
    if skipped:
        warnings.warn(f"{path.name}: {skipped} point or line primitives skipped", GeoStyleWarning,
                      stacklevel=3)
    if not parts:
        return {"vertices": np.zeros((0, 3)), "faces": np.zeros((0, 3), dtype=np.int64)}
    out = {
        "vertices": np.concatenate([p["vertices"] for p in parts]),
        "faces": np.concatenate([p["faces"] for p in parts]).astype(np.int64),
    }
    for key, field, index_field in (("uvs", "uvs", "face_uvs"), ("normals", "normals", "face_normals"),
                                    ("colors", "vertex_colors", None)):
        have = [key in p for p in parts]
        if all(have):
            values = [p[key] for p in parts]
            if key == "colors":
                if len({v.shape[1] for v in values}) > 1:  # mixed RGB and RGBA: pad RGB with alpha 1
                    values = [v if v.shape[1] == 4 else np.column_stack([v, np.ones(len(v))]) for v in values]
                out[field] = _colors_from_file(np.concatenate(values))
            else:
                out[field] = np.concatenate(values)
                out[index_field] = out["faces"].copy()
        elif any(have):
            label = {"uvs": "texture coordinates", "normals": "normals", "colors": "vertex colours"}[key]
            warnings.warn(f"{path.name}: only some primitives have {label}; {label} dropped", GeoStyleWarning,
                          stacklevel=3)
    return out


_READERS = {
    ".obj": ("OBJ", _read_obj),
    ".ply": ("PLY", _read_ply),
    ".off": ("OFF", _read_off),
    ".stl": ("STL", _read_stl),
    ".glb": ("GLB", _read_gltf),
    ".gltf": ("glTF", _read_gltf),
}


def _one_line(text: str, limit: int = 200) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def load_mesh(path: str | os.PathLike, *, warn: bool = True) -> Mesh:
    """Read a triangle mesh in exactly the file's vertex and face order.

    Formats by extension:

    - OBJ: ``v`` (optionally ``v x y z r g b``), ``vt``, ``vn``, ``f`` with ``v``, ``v/vt``,
      ``v//vn``, ``v/vt/vn`` and negative indices; ``mtllib`` and ``usemtl`` are kept. Groups,
      objects and smoothing groups are ignored.
    - PLY (ASCII and binary): x y z, nx ny nz, colours, per-vertex (s t / u v) or per-corner
      (``texcoord`` list) UVs. Read here because trimesh re-orders mixed polygon files.
    - OFF: ``[ST][C][N]OFF``, integer colours divided by 255.
    - STL (trimesh's reader): a triangle soup, 3 vertices per face; :func:`weld` connects it.
    - GLB / GLTF: every triangle primitive in scene order (depth-first through the node tree,
      children in order), node transforms applied (a mirroring transform flips the winding),
      UVs flipped to the OBJ convention. Compressed (Draco, meshopt) files are refused.

    Polygons become triangle fans in place: (c0, c1, c2), (c0, c2, c3), ...

    Args:
        path: the mesh file.
        warn: emit one :class:`GeoStyleWarning` counting degenerate or duplicate faces,
            non-manifold and boundary edges, extra connected components and unused vertices.

    Raises:
        MeshError: missing or unreadable file, unknown extension, garbage content, no vertices,
            no faces (a point cloud), NaN or infinite coordinates, face indices out of range.

    See notebooks/00_quickstart.ipynb.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _READERS:
        shown = suffix or "(no extension)"
        raise MeshError(f"{path}: unknown mesh format {shown!r}; supported: {', '.join(READ_FORMATS)}")
    if not path.exists():
        raise MeshError(f"{path}: no such file")
    if not path.is_file():
        raise MeshError(f"{path}: not a regular file")
    fmt, reader = _READERS[suffix]
    try:
        if path.stat().st_size == 0:
            raise _Bad("empty file")
        raw = reader(path)
    except _Bad as exc:
        raise MeshError(f"{path}: {_one_line(exc)}") from None
    except OSError as exc:
        raise MeshError(f"{path}: cannot read file ({_one_line(exc.strerror or exc)})") from None
    except Exception as exc:  # a third-party parser choking on a broken file
        reason = f"{type(exc).__name__}: {_one_line(exc)}"
        raise MeshError(f"{path}: not a readable {fmt} file ({reason})") from None
    vertices = np.asarray(raw["vertices"], dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(raw["faces"], dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0:
        raise MeshError(f"{path}: empty mesh (no vertices)")
    if len(faces) == 0:
        raise MeshError(f"{path}: has {len(vertices)} vertices but no faces (a point cloud?); a triangle "
                        "mesh is needed")
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        count = "1 vertex has" if bad.sum() == 1 else f"{int(bad.sum())} vertices have"
        raise MeshError(f"{path}: {count} NaN or infinite coordinates (first: vertex {int(np.argmax(bad))})")
    if faces.min() < 0 or faces.max() >= len(vertices):
        k = int(np.argmax((faces < 0).any(axis=1) | (faces >= len(vertices)).any(axis=1)))
        raise MeshError(f"{path}: face {k} references vertices {faces[k].tolist()} but the file has "
                        f"{len(vertices)} vertices")
    for values, index, what in (("uvs", "face_uvs", "texture coordinates"), ("normals", "face_normals",
                                                                              "normals")):
        if raw.get(values) is None:
            raw[values] = raw[index] = None
            continue
        vals = np.asarray(raw[values], dtype=np.float64)
        idx = np.asarray(raw[index], dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= len(vals)):
            raise MeshError(f"{path}: {what} indices out of range (the file has {len(vals)})")
        if not np.isfinite(vals).all():
            if values == "uvs":
                raise MeshError(f"{path}: texture coordinates contain NaN or infinite values")
            warnings.warn(f"{path.name}: normals contain NaN or infinite values; normals dropped",
                          GeoStyleWarning, stacklevel=2)
            raw[values] = raw[index] = None
    colors = raw.get("vertex_colors")
    if colors is not None and len(colors) != len(vertices):
        colors = None
    mesh = Mesh(
        vertices=vertices,
        faces=faces,
        uvs=raw.get("uvs"),
        face_uvs=raw.get("face_uvs"),
        normals=raw.get("normals"),
        face_normals=raw.get("face_normals"),
        vertex_colors=colors,
        mtllib=raw.get("mtllib"),
        usemtl=raw.get("usemtl"),
        source=path,
    )
    if warn:
        _warn_topology(mesh, path.name)
    return mesh


# ----------------------------------------------------------------------------------------------
# Saving
# ----------------------------------------------------------------------------------------------


def _float_lines(prefix: str, values: np.ndarray) -> list[str]:
    # repr gives the shortest text that reads back to the identical float64.
    return [prefix + " ".join(map(repr, row)) for row in values.tolist()]


def _obj_text(mesh: Mesh) -> str:
    lines = ["# written by geostyle_lab"]
    if mesh.mtllib:
        lines.append(f"mtllib {mesh.mtllib}")
    if mesh.vertex_colors is not None:
        lines += _float_lines("v ", np.concatenate([mesh.vertices, mesh.vertex_colors], axis=1))
    else:
        lines += _float_lines("v ", mesh.vertices)
    if mesh.uvs is not None:
        lines += _float_lines("vt ", mesh.uvs)
    if mesh.normals is not None:
        lines += _float_lines("vn ", mesh.normals)
    cols = [mesh.faces + 1]
    if mesh.face_uvs is not None and mesh.face_normals is not None:
        corner = "{}/{}/{}"
        cols += [mesh.face_uvs + 1, mesh.face_normals + 1]
    elif mesh.face_uvs is not None:
        corner = "{}/{}"
        cols.append(mesh.face_uvs + 1)
    elif mesh.face_normals is not None:
        corner = "{}//{}"
        cols.append(mesh.face_normals + 1)
    else:
        corner = "{}"
    # (F, 3 corners, k) -> "f a/b/c a/b/c a/b/c"
    fmt = "f " + " ".join([corner] * 3)
    table = np.stack(cols, axis=2).reshape(len(mesh.faces), -1).tolist()
    face_lines = [fmt.format(*row) for row in table]
    materials = sorted(mesh.usemtl or [], key=lambda m: m[0])
    k = 0
    for i, line in enumerate(face_lines):
        while k < len(materials) and materials[k][0] == i:
            lines.append(f"usemtl {materials[k][1]}")
            k += 1
        lines.append(line)
    lines += [f"usemtl {name}" for _, name in materials[k:]]
    return "\n".join(lines) + "\n"


def _off_text(mesh: Mesh, path: Path) -> str:
    split, index = split_seams(mesh)
    _warn_split(mesh, index, "OFF", path)
    has_n = split.normals is not None
    has_c = split.vertex_colors is not None
    has_st = split.uvs is not None
    keyword = ("ST" if has_st else "") + ("C" if has_c else "") + ("N" if has_n else "") + "OFF"
    cols = [split.vertices]
    if has_n:
        cols.append(split.normals)
    if has_c:
        c = split.vertex_colors
        cols.append(c if c.shape[1] == 4 else np.column_stack([c, np.ones(len(c))]))
    if has_st:
        cols.append(split.uvs)
    lines = [keyword, f"{split.num_vertices} {split.num_faces} 0"]
    lines += _float_lines("", np.concatenate(cols, axis=1))
    lines += ["3 {} {} {}".format(*row) for row in split.faces.tolist()]
    return "\n".join(lines) + "\n"


def _warn_split(mesh: Mesh, index: np.ndarray, fmt: str, path: Path) -> None:
    if len(index) != mesh.num_vertices:
        warnings.warn(
            f"{path.name}: {fmt} stores UVs and normals per vertex, so the {mesh.num_vertices} vertices "
            f"were split at seams into {len(index)}; save as .obj to keep the original vertex layout",
            GeoStyleWarning,
            stacklevel=5,
        )


def _ply_bytes(mesh: Mesh, path: Path) -> bytes:
    import trimesh

    split, index = split_seams(mesh)
    _warn_split(mesh, index, "PLY", path)
    kwargs = {} if split.normals is None else {"vertex_normals": split.normals}
    tm = trimesh.Trimesh(vertices=split.vertices, faces=split.faces, process=False, **kwargs)
    if split.uvs is not None:
        tm.visual = trimesh.visual.TextureVisuals(uv=split.uvs)
    if split.vertex_colors is not None:
        c = np.round(np.clip(split.vertex_colors, 0.0, 1.0) * 255.0).astype(np.uint8)
        for k, name in enumerate(("red", "green", "blue", "alpha")[: c.shape[1]]):
            tm.vertex_attributes[name] = c[:, k]
    return tm.export(file_type="ply", vertex_normal=split.normals is not None)


def _glb_bytes(mesh: Mesh, path: Path) -> bytes:
    split, index = split_seams(mesh)
    _warn_split(mesh, index, "GLB", path)
    tm = to_trimesh(split)
    return tm.export(file_type="glb", include_normals=split.normals is not None)


def _stl_bytes(mesh: Mesh, path: Path) -> bytes:
    soup = np.array_equal(mesh.faces.reshape(-1), np.arange(mesh.num_vertices))
    lost = [n for n, a in (("UVs", mesh.uvs), ("normals", mesh.normals), ("colours", mesh.vertex_colors))
            if a is not None]
    if not soup or lost:
        warnings.warn(
            f"{path.name}: STL stores a triangle soup (3 float32 vertices per face)"
            + (f" without {', '.join(lost)}" if lost else "")
            + "; the vertex layout is not kept",
            GeoStyleWarning,
            stacklevel=3,
        )
    import trimesh

    tm = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, process=False)
    return tm.export(file_type="stl")


def save_mesh(path: str | os.PathLike, mesh: Mesh, overwrite: bool = True) -> Path:
    """Write a mesh; the format comes from the extension.

    - ``.obj``: lossless. Vertices (and colours) written with ``repr`` floats, which read back to
      the identical float64; ``vt``/``vn`` with per-corner ``f v/vt/vn`` indices; ``mtllib`` and
      ``usemtl`` lines kept (the .mtl file itself is not copied).
    - ``.ply`` (trimesh, binary) and ``.glb`` (trimesh): per-vertex attributes only, float32
      positions, 8-bit colours. Seamed UVs or normals split vertices (:func:`split_seams`) with a
      :class:`GeoStyleWarning`; the vertex order then differs from the source. Materials are not
      written.
    - ``.off``: text, ``repr`` floats, per-vertex attributes (split like PLY).
    - ``.stl``: a float32 triangle soup; connectivity, UVs, normals and colours are lost.

    Args:
        path: destination file; its directory must exist.
        mesh: the mesh.
        overwrite: when False, an existing file is refused with a MeshError.

    Returns:
        The path written. The whole file is built in memory first, so a conversion error never
        leaves a half-written mesh.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in WRITE_FORMATS:
        shown = suffix or "(no extension)"
        raise MeshError(f"{path}: cannot write format {shown!r}; supported: {', '.join(WRITE_FORMATS)}")
    if path.exists() and not overwrite:
        raise MeshError(f"{path}: file exists; pass overwrite=True (or --overwrite) to replace it")
    if path.is_dir():
        raise MeshError(f"{path}: is a directory")
    if not path.parent.is_dir():
        raise MeshError(f"{path}: directory {path.parent} does not exist")
    if suffix == ".obj":
        payload: bytes = _obj_text(mesh).encode("utf-8")
    elif suffix == ".off":
        payload = _off_text(mesh, path).encode("utf-8")
    elif suffix == ".ply":
        payload = _ply_bytes(mesh, path)
    elif suffix == ".glb":
        payload = _glb_bytes(mesh, path)
    else:
        payload = _stl_bytes(mesh, path)
    try:
        path.write_bytes(payload)
    except OSError as exc:
        raise MeshError(f"{path}: cannot write file ({exc.strerror or exc})") from None
    return path

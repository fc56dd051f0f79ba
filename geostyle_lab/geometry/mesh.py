"""The mesh type that keeps the file's layout, welding for computation, normalization.

GeoStyle deforms a mesh without changing its topology, so that UV maps and rigs stay valid. This
module is where that promise starts and ends:

- :class:`Mesh` holds vertices and faces in *exactly* the file's order (no merging, no
  reordering); UVs and normals are kept per face corner, so seams survive. Files are read and
  written by :mod:`geostyle_lab.geometry.io` (``load_mesh``, ``save_mesh``).
- :func:`weld` merges vertices that share a position (the copies a UV seam makes), for computations
  that need a connected surface (Laplacian, Poisson solve); ``Welding.index`` maps every original
  vertex to its welded vertex, so results map back without a crack along the seams.
- :func:`normalize` moves the bounding-box centre to the origin and scales the bounding-box diagonal
  to 2; :class:`Normalization` maps results back to the user's scale and position.
- :func:`mesh_stats` gives the numbers that ``geostyle info`` prints.

Meshes that are usable but imperfect (degenerate or duplicate faces, open boundaries,
non-manifold edges, several connected components) load with one :class:`GeoStyleWarning` that
counts what was found.

See notebooks/00_quickstart.ipynb.
"""

from __future__ import annotations

import hashlib
import math
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from geostyle_lab.errors import ConfigError, MeshError, ShapeError

__all__ = [
    "GeoStyleWarning",
    "Mesh",
    "MeshError",
    "Normalization",
    "Welding",
    "DEGENERATE_EPS",
    "FRAMES",
    "degenerate_faces",
    "face_normals",
    "from_trimesh",
    "is_degenerate",
    "mesh_hash",
    "mesh_stats",
    "normalize",
    "split_seams",
    "to_trimesh",
    "vertex_normals",
    "weld",
]

#: The default tolerance of :func:`is_degenerate` (relative to the longest edge squared).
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
            return values[self.index]  # torch indexes with the int64 array (moved to the device)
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
            return v.new_tensor(self.center)  # v's dtype and device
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


#: How :func:`normalize` sizes a mesh: its bounding-box diagonal or its largest side to 2.
FRAMES = ("diagonal", "largest_side")


def normalize(vertices: Any, frame: str = "diagonal") -> tuple[Any, Normalization]:
    """Centre the bounding box at the origin and scale its diagonal (or its largest side) to 2.

    Args:
        vertices: (V, 3) numpy array or torch tensor.
        frame: ``diagonal`` (kit: bounding-box diagonal 2, every vertex in the unit ball) or
            ``largest_side`` (the official code, nvdiffrec's ``unit_size``: the longest side of
            the bounding box 2, every vertex in the cube [-1, 1]³; a mesh is up to √3 times larger
            than in the ``diagonal`` frame).

    Returns:
        ``(normalized (V, 3) of the same kind, Normalization)``;
        ``normalization.invert(result)`` brings a result back to world coordinates.

    Raises:
        MeshError: the bounding box has zero size, or coordinates are not finite.
    """
    v = _check_points(vertices, "vertices", 3, "V")
    if len(v) == 0:
        raise MeshError("cannot normalize an empty vertex array")
    if not np.isfinite(v).all():
        raise MeshError("cannot normalize vertices with NaN or infinite coordinates")
    if frame not in FRAMES:
        raise ConfigError(f"frame must be one of {FRAMES}, got {frame!r}")
    lo, hi = v.min(axis=0), v.max(axis=0)
    size = float(np.linalg.norm(hi - lo)) if frame == "diagonal" else float((hi - lo).max())
    if not size > 0:
        raise MeshError("cannot normalize: all vertices are at the same position (zero-size bounding box)")
    norm = Normalization(center=(lo + hi) / 2.0, scale=2.0 / size)
    return norm.apply(vertices if _is_torch(vertices) else v), norm


# ----------------------------------------------------------------------------------------------
# Geometry helpers
# ----------------------------------------------------------------------------------------------


def _face_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]  # (F, 3, 3)
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def is_degenerate(twice_area, longest_edge_sq, eps: float = DEGENERATE_EPS, floor: float = 0.0):
    """Whether a triangle is degenerate: ``2 area <= floor + eps * longest_edge²`` (mesh statistics,
    the differential operators and the rasterizer all use this test).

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

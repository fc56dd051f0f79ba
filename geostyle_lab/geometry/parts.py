"""Semantic parts of a mesh: per-face labels from a file, a built-in segmentation, pictures.

GeoStyle fits one oriented bounding box (a cage) per semantic part. The paper segments with
PartField, whose output is one integer label per face. PartField needs its own model, which
cannot be downloaded here, so the kit reads its labels from a file and has an offline default:

* **Labels from PartField (or any tool).** Run PartField on the mesh, save its per-face labels
  with ``numpy.save("labels.npy", labels)`` (shape (F,), integers, in the face order of the mesh
  file) and pass ``--parts labels.npy`` to the commands (or :func:`load_part_labels` in Python).
  Per-vertex labels (shape (V,)) are accepted too and converted to per-face labels: each face
  takes the majority label of its 3 corners, a three-way tie takes the lowest label. When
  F == V the array is read as per-face. Labels are relabelled to 0..K-1 keeping the sorted order
  of the original values (label 7 < label 12 stay in that order), so a tool's label ids keep
  their meaning up to the gaps.
* **Built-in segmentation** (:func:`segment_parts`): offline, deterministic, the number of parts
  chosen by the user, every part connected. Spectral clustering of the face-adjacency graph
  (Shi & Malik's normalized cut relaxation, Ng-Jordan-Weiss embedding): an edge between two
  faces has weight ``length * exp(-concave_angle / sigma)``, so concave creases — where a limb
  joins a body, as in the boolean unions of :mod:`geostyle_lab.geometry.samples` — are nearly cut,
  while convex and flat edges keep their full weight (the minima rule of part perception).

  1. The ``2 * num_parts`` smallest eigenvectors of the normalized Laplacian
     (``scipy.sparse.linalg.eigsh`` in shift-invert mode from a seeded start vector) embed the
     faces; area-weighted k-means (farthest-point start plus a seeded k-means++ restart, lowest
     inertia wins) cuts the row-normalized embedding into ``2 * num_parts`` pieces.
  2. Clean-up: each label keeps its largest connected piece (and pieces that are whole
     connected components of the mesh); every other piece joins the adjacent part with which
     it shares the longest border.
  3. Greedy merging down to ``num_parts``: the adjacent pair whose merge lowers the normalized
     cut most goes first, so the halves of one smooth part merge while pieces separated by a
     crease stay apart. Over-segmenting and merging makes the result robust to vertex noise
     and sliver triangles, whose random creases fool a direct ``num_parts``-way clustering.

:func:`part_miou` scores a segmentation against ground truth (Hungarian matching);
:func:`save_parts_png` and :func:`part_colors` draw the parts.

See notebooks/04_parts_and_cages.ipynb (parts feed the cages).
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from mpl_toolkits.mplot3d.art3d import Poly3DCollection
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from geostyle_lab.errors import ConfigError, PartsError, ShapeError
from geostyle_lab.geometry.mesh import weld

__all__ = [
    "SEGMENTATION_SEED",
    "AutoParts",
    "auto_parts",
    "face_adjacency",
    "face_to_vertex_labels",
    "load_part_labels",
    "part_colors",
    "part_miou",
    "save_parts_png",
    "segment_parts",
    "spectral_part_count",
    "vertex_to_face_labels",
]

#: Scale (radians) of the concave-angle penalty: a 90 degree concave crease keeps exp(-5.2) of its
#: weight. Chosen on the samples with and without vertex noise (0.1 cuts too eagerly at the random
#: creases of noisy slivers; 0.5 merges shallow junctions).
CONCAVE_SIGMA = 0.3
#: The spectral step over-segments into OVERSEGMENT * num_parts pieces before the greedy merge.
OVERSEGMENT = 2


# ---------------------------------------------------------------------------------------------
# input checks
# ---------------------------------------------------------------------------------------------


def _as_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, faces (F, 3) int64) from a Mesh or a (vertices, faces) pair."""
    if isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        vertices, faces = mesh
    elif hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        vertices, faces = mesh.vertices, mesh.faces
    else:
        raise TypeError(f"expected a Mesh or a (vertices, faces) pair, got {type(mesh).__name__}")
    vertices = _to_numpy(vertices)
    faces = _to_numpy(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ShapeError(f"vertices must be (V, 3), got {tuple(vertices.shape)}")
    _check_faces(faces, len(vertices))
    return np.asarray(vertices, np.float64), np.asarray(faces, np.int64)


def _to_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _check_faces(faces: np.ndarray, num_vertices: int) -> None:
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ShapeError(f"faces must be (F, 3) int64, got {tuple(faces.shape)} {faces.dtype}")
    if faces.size and (faces.min() < 0 or faces.max() >= num_vertices):
        raise ValueError(f"faces index vertices outside 0..{num_vertices - 1}")


def _check_labels(labels, num_faces: int, what: str = "face_labels") -> np.ndarray:
    labels = _to_numpy(labels)
    if labels.shape != (num_faces,) or not np.issubdtype(labels.dtype, np.integer):
        raise ShapeError(f"{what} must be ({num_faces},) int64, got {tuple(labels.shape)} {labels.dtype}")
    return labels.astype(np.int64)


# ---------------------------------------------------------------------------------------------
# label files and label conversions
# ---------------------------------------------------------------------------------------------


def vertex_to_face_labels(faces: np.ndarray, vertex_labels: np.ndarray) -> np.ndarray:
    """Per-face labels (F,) int64: the majority label of each face's 3 corners; a 3-way tie takes the lowest.

    ``faces``: (F, 3) int64; ``vertex_labels``: (V,) non-negative integers.
    """
    faces = _to_numpy(faces)
    vertex_labels = _to_numpy(vertex_labels).astype(np.int64)
    corner = np.sort(vertex_labels[faces], axis=1)  # (F, 3) ascending
    # a value held by two corners is the middle one after sorting; otherwise all differ -> the lowest
    two_equal = (corner[:, 0] == corner[:, 1]) | (corner[:, 1] == corner[:, 2])
    return np.where(two_equal, corner[:, 1], corner[:, 0]).astype(np.int64)


def face_to_vertex_labels(faces: np.ndarray, face_labels: np.ndarray, num_vertices: int) -> np.ndarray:
    """Per-vertex labels (V,) int64: the majority label of the faces around each vertex.

    Ties take the lowest label; vertices no face uses get -1. ``faces``: (F, 3) int64,
    ``face_labels``: (F,) non-negative int64. Used to assign cage vertices to parts.
    """
    faces = _to_numpy(faces)
    _check_faces(faces, num_vertices)
    face_labels = _check_labels(face_labels, len(faces))
    out = np.full(num_vertices, -1, np.int64)
    if not len(faces):
        return out
    if face_labels.min() < 0:
        raise ValueError("face_labels must be non-negative")
    k = int(face_labels.max()) + 1
    rows = faces.ravel()
    cols = np.repeat(face_labels, 3)
    counts = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(num_vertices, k)).tocsr()
    counts.sum_duplicates()
    dense_rows = np.flatnonzero(np.diff(counts.indptr) > 0)
    # argmax on the dense (V_used, K) block: the first maximum is the lowest label
    block = counts[dense_rows].toarray()
    out[dense_rows] = block.argmax(axis=1)
    return out


def load_part_labels(path: str | Path, mesh, *, return_ids: bool = False):
    """Read part labels from a ``.npy`` file: (F,) int64 per-face labels relabelled to 0..K-1.

    With ``return_ids``, returns ``(labels, ids)``: ``ids: (K,)`` int64 the file's own label of
    each renumbered part (``ids[labels]`` are the file's per-face labels), so that part ids a user
    gives (``--local-parts``) can be read in the file's numbering (:func:`local_part_mask`).

    The array holds one integer per face (PartField's format) or one per vertex (converted with
    :func:`vertex_to_face_labels`; when F == V it is read as per-face). Labels are renumbered
    0..K-1 in the sorted order of the original values. Float arrays are accepted when every value
    is a whole number. Raises :class:`~geostyle_lab.errors.PartsError` naming the file for a
    missing or unreadable file, a non-1-D array, non-integer, NaN or negative values, or a length
    that matches neither the faces nor the vertices.
    """
    path = Path(path)
    vertices, faces = _as_arrays(mesh)
    if not path.is_file():
        raise PartsError(f"{path}: part label file not found")
    try:
        labels = np.load(path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - any failure to parse is the user's file
        reason = f"{exc.__class__.__name__}: {exc}".splitlines()[0]
        raise PartsError(f"{path}: cannot read part labels as a .npy array ({reason})") from None
    if not isinstance(labels, np.ndarray):
        raise PartsError(f"{path}: expected one .npy array of labels, got an archive of several")
    if labels.ndim != 1:
        raise PartsError(f"{path}: part labels must be a 1-D array, got shape {labels.shape}")
    if labels.dtype == np.bool_ or not (
        np.issubdtype(labels.dtype, np.integer) or np.issubdtype(labels.dtype, np.floating)
    ):
        raise PartsError(f"{path}: part labels must be integers, got dtype {labels.dtype}")
    if np.issubdtype(labels.dtype, np.floating):
        if not np.isfinite(labels).all():
            raise PartsError(f"{path}: part labels contain NaN or infinite values")
        if not (labels == np.round(labels)).all():
            raise PartsError(f"{path}: part labels must be integers, got non-integer values")
    if labels.size and labels.min() < 0:
        raise PartsError(f"{path}: part labels must be non-negative, got minimum {labels.min()}")
    labels = labels.astype(np.int64)
    num_faces, num_vertices = len(faces), len(vertices)
    if len(labels) == num_faces:
        face_labels = labels
    elif len(labels) == num_vertices:
        face_labels = vertex_to_face_labels(faces, labels)
    else:
        raise PartsError(
            f"{path}: {len(labels)} labels match neither the mesh's {num_faces} faces "
            f"nor its {num_vertices} vertices"
        )
    ids, relabelled = np.unique(face_labels, return_inverse=True)
    relabelled = relabelled.reshape(-1).astype(np.int64)
    return (relabelled, ids.astype(np.int64)) if return_ids else relabelled


def local_part_mask(face_labels, local_parts, ids=None) -> np.ndarray:
    """(F,) bool: the faces whose part is in ``local_parts``.

    ``face_labels: (F,)`` int; ``ids: (K,)`` maps those labels to the user's part ids (from
    :func:`load_part_labels` with ``return_ids``; None: the labels are the ids). Raises
    :class:`PartsError` listing the known ids (plain ints) for an unknown one.
    """
    labels = np.asarray(face_labels, dtype=np.int64)
    user = labels if ids is None else np.asarray(ids, dtype=np.int64)[labels]
    known = sorted(int(k) for k in np.unique(user))
    wanted = sorted({int(k) for k in local_parts})
    unknown = [k for k in wanted if k not in set(known)]
    if unknown:
        raise PartsError(f"local_parts {unknown} not among the mesh's parts {known}")
    return np.isin(user, wanted)


# ---------------------------------------------------------------------------------------------
# face graph
# ---------------------------------------------------------------------------------------------


def face_adjacency(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of faces sharing an edge, and that edge.

    ``faces``: (F, 3) int64 of a welded mesh. Returns ``pairs`` (E, 2) int64 (face indices,
    ``pairs[:, 0] < pairs[:, 1]`` not guaranteed) and ``edges`` (E, 2) int64 (vertex indices of
    the shared edge). An edge used by more than two faces links them in a chain in sorted order.

    Not ``trimesh.graph.face_adjacency``: that one drops every edge with more than two faces, which
    would cut the face graph (segmentation, connected parts) at non-manifold edges.
    """
    faces = _to_numpy(faces).astype(np.int64)
    num_faces = len(faces)
    half = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])  # (3F, 2)
    face_of = np.tile(np.arange(num_faces), 3)
    key = np.sort(half, axis=1)
    order = np.lexsort((face_of, key[:, 1], key[:, 0]))
    key, face_of = key[order], face_of[order]
    same = (key[1:] == key[:-1]).all(axis=1) & (face_of[1:] != face_of[:-1])
    pairs = np.stack([face_of[:-1][same], face_of[1:][same]], axis=1)
    return pairs, key[:-1][same]


def _face_normals_areas(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    normals = cross / np.maximum(double_area, 1e-300)[:, None]
    return normals, 0.5 * double_area


def _crease_weights(vertices, faces, pairs, edges, normals, sigma: float) -> np.ndarray:
    """Edge weights ``length * exp(-concave_angle / sigma)`` of the face graph (E,)."""
    f0, f1 = pairs[:, 0], pairs[:, 1]
    cos = np.clip((normals[f0] * normals[f1]).sum(axis=1), -1.0, 1.0)
    angle = np.arccos(cos)
    # the corner of f1 opposite to the shared edge lies on the normal side of f0 for a concave edge
    opposite = faces[f1].sum(axis=1) - edges.sum(axis=1)
    height = ((vertices[opposite] - vertices[edges[:, 0]]) * normals[f0]).sum(axis=1)
    concave = np.where(height > 0.0, angle, 0.0)
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    return length * np.exp(-concave / sigma)


# ---------------------------------------------------------------------------------------------
# segmentation
# ---------------------------------------------------------------------------------------------


def _normalized_laplacian(num_faces: int, pairs: np.ndarray, weights: np.ndarray) -> sp.csc_matrix:
    """``I - D^-1/2 W D^-1/2`` of the weighted face graph, CSC ``(F, F)``."""
    w = sp.coo_matrix(
        (np.concatenate([weights, weights]), (np.concatenate(pairs.T[::-1]), np.concatenate(pairs.T))),
        shape=(num_faces, num_faces),
    ).tocsr()
    degree = np.asarray(w.sum(axis=1)).ravel()
    degree = degree + 1e-12 * max(float(degree.mean()), 1e-300)  # isolated faces stay finite
    d = sp.diags(1.0 / np.sqrt(degree))
    return (sp.identity(num_faces, format="csr") - d @ w @ d).tocsc()


def _smallest_eigenpairs(lap: sp.csc_matrix, k: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` smallest eigenvalues ``(k,)`` (ascending) and eigenvectors ``(F, k)`` of ``lap``."""
    n = lap.shape[0]
    if n <= max(200, 4 * k):
        vals, vecs = np.linalg.eigh(lap.toarray())
        return vals[:k], vecs[:, :k]
    v0 = np.random.default_rng(seed).standard_normal(n)
    # Shift-invert just below 0 (L is PSD, so L + 1e-5 I factors stably): eigenvalues near 0
    # become huge and well separated. A few extra vectors make ARPACK resolve the nearly
    # degenerate cluster of almost-disconnected parts reliably.
    extra = min(k + 4, n - 2)
    ncv = min(n - 1, 2 * extra + 8)
    vals, vecs = spla.eigsh(lap, k=extra, sigma=-1e-5, which="LM", v0=v0, ncv=ncv)
    order = np.argsort(vals, kind="stable")[:k]
    return vals[order], vecs[:, order]


def _spectral_embedding(num_faces: int, pairs: np.ndarray, weights: np.ndarray, k: int, seed: int):
    """Rows of the k smallest eigenvectors of the normalized Laplacian, unit length (F, k)."""
    _, vecs = _smallest_eigenpairs(_normalized_laplacian(num_faces, pairs, weights), k, seed)
    rows = vecs / np.maximum(np.linalg.norm(vecs, axis=1, keepdims=True), 1e-300)
    return rows


def _kmeans(x: np.ndarray, weights: np.ndarray, k: int, seed: int, n_init: int = 2, iters: int = 60):
    """Weighted Lloyd's k-means of the rows of x (N, D); returns labels (N,) int64.

    Run 0 starts from farthest points (the first: the point farthest from the weighted mean);
    the other runs from seeded k-means++ draws. The run with the lowest inertia wins.
    """
    rng = np.random.default_rng(seed)
    n = len(x)
    p = weights / weights.sum()
    xx = (x * x).sum(axis=1)
    rows = np.arange(n)
    best, best_inertia = None, math.inf
    for run in range(n_init):
        if run == 0:
            first = int(np.argmax(((x - p @ x) ** 2).sum(axis=1)))
        else:
            first = int(rng.choice(n, p=p))
        picks = [first]
        dist = ((x - x[first]) ** 2).sum(axis=1)
        for _ in range(1, k):
            q = p * dist
            if run == 0 or q.sum() <= 0:
                nxt = int(np.argmax(dist))
            else:
                nxt = int(rng.choice(n, p=q / q.sum()))
            picks.append(nxt)
            dist = np.minimum(dist, ((x - x[nxt]) ** 2).sum(axis=1))
        c = x[picks].copy()
        labels = None
        for _ in range(iters):
            d2 = xx[:, None] - 2.0 * (x @ c.T) + (c * c).sum(axis=1)[None, :]
            new = np.argmin(d2, axis=1)
            if labels is not None and np.array_equal(new, labels):
                break
            labels = new
            mass = np.bincount(labels, weights=weights, minlength=k)
            empty = np.flatnonzero(mass <= 0)
            if len(empty):  # an empty cluster takes the worst-fitting points
                worst = np.argsort(-d2[rows, labels], kind="stable")[: len(empty)]
                labels[worst] = empty
                mass = np.bincount(labels, weights=weights, minlength=k)
            onehot = sp.csr_matrix((weights, (labels, rows)), shape=(k, n))
            c = (onehot @ x) / np.maximum(mass, 1e-300)[:, None]
        d2 = xx[:, None] - 2.0 * (x @ c.T) + (c * c).sum(axis=1)[None, :]
        inertia = float((weights * np.maximum(d2[rows, labels], 0.0)).sum())
        if best is None or inertia < best_inertia:
            best, best_inertia = labels.copy(), inertia
    return best.astype(np.int64)


def _components(num_faces: int, pairs: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Connected components (F,) of the face graph restricted to the edges in ``mask``."""
    p = pairs if mask is None else pairs[mask]
    graph = sp.coo_matrix((np.ones(len(p)), (p[:, 0], p[:, 1])), shape=(num_faces, num_faces))
    return connected_components(graph, directed=False)[1].astype(np.int64)


def _make_connected(labels: np.ndarray, pairs: np.ndarray, border: np.ndarray, areas: np.ndarray):
    """Keep each label's largest connected piece (and whole mesh components); merge the rest.

    A stray piece joins the neighbouring kept piece with the longest shared border (ties: the
    lowest label), repeated until every label is connected or made of whole mesh components.
    """
    labels = labels.copy()
    num_faces = len(labels)
    mesh_comp = _components(num_faces, pairs)
    mesh_size = np.bincount(mesh_comp)
    while True:
        comp = _components(num_faces, pairs, labels[pairs[:, 0]] == labels[pairs[:, 1]])
        n_comp = int(comp.max()) + 1
        comp_label = np.zeros(n_comp, np.int64)
        comp_label[comp] = labels
        comp_area = np.bincount(comp, weights=areas, minlength=n_comp)
        comp_size = np.bincount(comp, minlength=n_comp)
        comp_mesh = np.zeros(n_comp, np.int64)
        comp_mesh[comp] = mesh_comp
        kept = comp_size == mesh_size[comp_mesh]  # whole mesh components
        # the largest piece of each label (by area, ties: lowest component id)
        order = np.lexsort((np.arange(n_comp), -comp_area, comp_label))
        first = np.ones(n_comp, bool)
        first[1:] = comp_label[order][1:] != comp_label[order][:-1]
        kept[order[first]] = True
        if kept.all():
            return labels
        c0, c1 = comp[pairs[:, 0]], comp[pairs[:, 1]]
        stray_rows, stray_targets, stray_len = [], [], []
        for a, b in ((c0, c1), (c1, c0)):
            sel = ~kept[a] & kept[b]
            stray_rows.append(a[sel])
            stray_targets.append(comp_label[b[sel]])
            stray_len.append(border[sel])
        rows = np.concatenate(stray_rows)
        targets = np.concatenate(stray_targets)
        lengths = np.concatenate(stray_len)
        if not len(rows):  # pragma: no cover - a stray piece always touches something
            return labels
        k = int(labels.max()) + 1
        key = rows * k + targets
        uniq, inv = np.unique(key, return_inverse=True)
        total = np.bincount(inv.reshape(-1), weights=lengths)
        u_comp, u_label = uniq // k, uniq % k
        # per stray component: the label with the longest border, lowest label on ties
        order = np.lexsort((u_label, -total, u_comp))
        first = np.ones(len(order), bool)
        first[1:] = u_comp[order][1:] != u_comp[order][:-1]
        new_label = comp_label.copy()
        new_label[u_comp[order][first]] = u_label[order][first]
        labels = new_label[comp]


def _merge_to(labels: np.ndarray, pairs: np.ndarray, weights: np.ndarray, areas: np.ndarray, k: int):
    """Greedy normalized-cut agglomeration of connected pieces (labels 0..K-1) down to ``k`` parts.

    Each step merges the adjacent pair (a, b) with the largest cut(a, b) * (1/vol(a) + 1/vol(b)),
    the pair whose merge lowers the normalized cut most (vol: the summed weighted degree). Pieces
    joined across a concave crease have a tiny cut and stay apart; two halves of one smooth part
    or small islands merge first. Without adjacent pairs left (separate mesh components), the two
    smallest pieces by area merge. Ties go to the lowest labels.
    """
    labels = np.unique(labels, return_inverse=True)[1].reshape(-1).astype(np.int64)
    num_faces = len(labels)
    degree = np.bincount(pairs.ravel(), weights=np.repeat(weights, 2), minlength=num_faces)
    while True:
        n = int(labels.max()) + 1
        if n <= k:
            return labels
        la, lb = labels[pairs[:, 0]], labels[pairs[:, 1]]
        cross = la != lb
        if cross.any():
            lo = np.minimum(la[cross], lb[cross])
            hi = np.maximum(la[cross], lb[cross])
            key, inv = np.unique(lo * n + hi, return_inverse=True)
            cut = np.bincount(inv.reshape(-1), weights=weights[cross])
            vol = np.maximum(np.bincount(labels, weights=degree, minlength=n), 1e-300)
            a, b = key // n, key % n
            best = int(np.argmax(cut * (1.0 / vol[a] + 1.0 / vol[b])))
            keep, gone = int(a[best]), int(b[best])
        else:
            area = np.bincount(labels, weights=areas, minlength=n)
            keep, gone = sorted(int(i) for i in np.lexsort((np.arange(n), area))[:2])
        labels[labels == gone] = keep
        labels[labels > gone] -= 1


def _first_appearance(labels: np.ndarray) -> np.ndarray:
    """Renumber labels 0..K-1 in the order of their first face."""
    _, first = np.unique(labels, return_index=True)
    rank = np.empty(int(labels.max()) + 1, np.int64)
    present = np.unique(labels)
    rank[present[np.argsort(first)]] = np.arange(len(present))
    return rank[labels]


def segment_parts(mesh, num_parts: int, *, seed: int = 0, sigma: float = CONCAVE_SIGMA) -> np.ndarray:
    """Segment a mesh into ``num_parts`` connected parts: (F,) int64 labels 0..num_parts-1.

    ``mesh``: a :class:`geostyle_lab.geometry.mesh.Mesh` or a (vertices (V, 3), faces (F, 3)) pair; UV-seam
    duplicates are welded first (:func:`geostyle_lab.geometry.mesh.weld`), labels follow the input face
    order. Spectral clustering of the crease-weighted face graph into ``2 * num_parts``
    connected pieces, then greedy normalized-cut merging down to ``num_parts`` (see the module
    docstring); ``sigma`` is the concave-angle scale in radians; ``seed`` fixes the eigen-solver
    start vector and the k-means restarts, so equal inputs give equal labels. Labels are
    numbered in the order of their first face. When the mesh has more connected components than
    ``num_parts``, a part may consist of several whole components.
    """
    vertices, faces = _as_arrays(mesh)
    if isinstance(num_parts, bool) or not isinstance(num_parts, (int, np.integer)) or num_parts < 1:
        raise ConfigError(f"num_parts must be a positive integer, got {num_parts!r}")
    num_faces = len(faces)
    if num_parts > num_faces:
        raise ConfigError(f"num_parts ({num_parts}) exceeds the number of faces ({num_faces})")
    if num_parts == 1:
        return np.zeros(num_faces, np.int64)

    welded = weld(vertices, faces)
    wv = np.asarray(welded.vertices, np.float64)
    wf = np.asarray(welded.faces, np.int64)
    pairs, edges = face_adjacency(wf)
    normals, areas = _face_normals_areas(wv, wf)
    weights = _crease_weights(wv, wf, pairs, edges, normals, sigma)
    pieces = min(num_faces, OVERSEGMENT * num_parts)
    embedding = _spectral_embedding(num_faces, pairs, weights, pieces, seed)
    mass = np.maximum(areas, 1e-12 * max(float(areas.mean()), 1e-300))
    labels = _kmeans(embedding, mass, pieces, seed)
    border = np.linalg.norm(wv[edges[:, 0]] - wv[edges[:, 1]], axis=1)
    labels = _make_connected(labels, pairs, border, mass)
    labels = _merge_to(labels, pairs, weights, mass, num_parts)
    return _first_appearance(labels)


#: The seed with which a run segments its mesh (``num_parts`` auto or a count), whatever the
#: run's own seed: the parts are a function of the mesh alone, so runs that differ only in their
#: seed (the noise of the guidance, the views) cut the mesh the same way and draw the same
#: ``parts.png``. Another segmentation: ``geostyle parts MESH --num-parts K --seed S``, then
#: ``--parts``.
SEGMENTATION_SEED = 0

#: Range of part counts :func:`auto_parts` chooses from on a single-component mesh.
AUTO_PART_RANGE = (3, 8)
#: At most this many parts on a mesh of many components (the smallest join their nearest).
AUTO_MAX_PARTS = 16
#: A component under this share of the surface area joins its nearest component's part.
AUTO_MIN_COMPONENT_AREA = 0.005


@dataclass(frozen=True)
class AutoParts:
    """What :func:`auto_parts` chose: ``labels (F,)`` int64, their count, and why, in words."""

    labels: np.ndarray
    num_parts: int
    reason: str


def spectral_part_count(mesh, *, seed: int = 0, parts_range: tuple[int, int] = AUTO_PART_RANGE,
                        sigma: float = CONCAVE_SIGMA) -> tuple[int, np.ndarray]:
    """Part count of a connected mesh from the eigengap of its crease-weighted face graph.

    With eigenvalues ``0 = λ_0 ≤ λ_1 ≤ …`` of the normalized Laplacian, ``k`` nearly separate
    parts give ``k`` small eigenvalues followed by a jump; the count is the ``k`` in
    ``parts_range`` with the largest ratio ``λ_k / λ_{k-1}``. Returns ``(k, eigenvalues)``.
    Only the largest connected component is examined.
    """
    lo, hi = parts_range
    if not 2 <= lo <= hi:
        raise ConfigError(f"parts_range must satisfy 2 <= lo <= hi, got {parts_range}")
    vertices, faces = _as_arrays(mesh)
    welded = weld(vertices, faces)
    wv = np.asarray(welded.vertices, np.float64)
    wf = np.asarray(welded.faces, np.int64)
    pairs, edges = face_adjacency(wf)
    comp = _components(len(wf), pairs)
    main = np.flatnonzero(comp == np.bincount(comp).argmax())
    if len(main) <= hi + 2:
        return 1, np.zeros(1)
    remap = np.full(len(wf), -1, np.int64)
    remap[main] = np.arange(len(main))
    keep = (remap[pairs[:, 0]] >= 0) & (remap[pairs[:, 1]] >= 0)
    normals, _ = _face_normals_areas(wv, wf)
    weights = _crease_weights(wv, wf, pairs[keep], edges[keep], normals, sigma)
    lap = _normalized_laplacian(len(main), remap[pairs[keep]], weights)
    vals, _ = _smallest_eigenpairs(lap, hi + 1, seed)
    vals = np.maximum(vals, 0.0)
    ks = np.arange(lo, hi + 1)
    ratios = vals[ks] / np.maximum(vals[ks - 1], 1e-12 * max(float(vals[-1]), 1e-300))
    return int(ks[int(np.argmax(ratios))]), vals


def _merge_components(vertices: np.ndarray, faces: np.ndarray, comp: np.ndarray, areas: np.ndarray,
                      min_share: float, max_parts: int) -> np.ndarray:
    """Component labels ``(F,)`` with small components merged into their nearest neighbour:
    every part keeps at least ``min_share`` of the area (unless it stands alone), at most
    ``max_parts`` parts; the smallest part goes first, to the part with the nearest vertex."""
    labels = comp.copy()
    total = float(areas.sum()) or 1.0
    while True:
        ids, inv = np.unique(labels, return_inverse=True)
        if len(ids) <= 1:
            return labels
        area = np.bincount(inv, weights=areas)
        small = int(np.argmin(area))
        if area[small] >= min_share * total and len(ids) <= max_parts:
            return labels
        inside = inv == small
        mine = np.unique(faces[inside])
        other_faces = faces[~inside]
        tree = cKDTree(vertices[other_faces.reshape(-1)])
        dist, idx = tree.query(vertices[mine])
        nearest_face = np.flatnonzero(~inside)[idx[int(np.argmin(dist))] // 3]
        labels[inside] = labels[nearest_face]


def auto_parts(mesh, *, seed: int = 0) -> AutoParts:
    """Parts of an unlabelled mesh, chosen automatically (the default of ``num_parts="auto"``).

    A mesh of several connected components (separate legs, wheels, eyes) is cut along them:
    each component is a part, components under ``AUTO_MIN_COMPONENT_AREA`` of the area join
    their nearest component, and at most ``AUTO_MAX_PARTS`` parts are kept. A mesh with one
    significant component is segmented by :func:`segment_parts` into the count that
    :func:`spectral_part_count` reads off its spectrum. Deterministic for a given ``seed``.
    """
    vertices, faces = _as_arrays(mesh)
    welded = weld(vertices, faces)
    wv = np.asarray(welded.vertices, np.float64)
    wf = np.asarray(welded.faces, np.int64)
    pairs, _ = face_adjacency(wf)
    _, areas = _face_normals_areas(wv, wf)
    comp = _components(len(wf), pairs)
    n_comp = int(comp.max()) + 1 if len(comp) else 0
    merged = _merge_components(wv, wf, comp, areas, AUTO_MIN_COMPONENT_AREA, AUTO_MAX_PARTS)
    n_merged = len(np.unique(merged))
    if n_merged >= 2:
        labels = _first_appearance(merged)
        reason = f"{n_comp} connected components -> {n_merged} parts (small components joined their nearest)"
        return AutoParts(labels, n_merged, reason)
    k, vals = spectral_part_count((wv, wf), seed=seed)
    k = min(k, len(wf))
    labels = segment_parts((wv, wf), k, seed=seed)
    gap = ""
    if k > 1:
        gap = f" (eigengap: lambda_{k}/lambda_{k - 1} = {vals[k] / max(vals[k - 1], 1e-300):.2f})"
    what = "1 connected component" if n_comp == 1 else f"{n_comp} components, one significant"
    return AutoParts(labels, int(labels.max()) + 1, f"{what} -> {k} parts from the spectral gap{gap}")


# ---------------------------------------------------------------------------------------------
# evaluation and pictures
# ---------------------------------------------------------------------------------------------


def part_miou(pred: np.ndarray, gt: np.ndarray, face_areas: np.ndarray | None = None) -> float:
    """Mean IoU between a predicted and a ground-truth part labelling, parts matched one-to-one.

    ``pred``, ``gt``: (F,) non-negative int labels; ``face_areas``: (F,) weights (None: face
    counts). The matching maximizes the total IoU (Hungarian, ``linear_sum_assignment``); the
    mean runs over the ground-truth parts, an unmatched one (more GT than predicted parts)
    counting 0.
    """
    pred = _to_numpy(pred).astype(np.int64)
    gt = _to_numpy(gt).astype(np.int64)
    if pred.shape != gt.shape or pred.ndim != 1:
        raise ShapeError(f"pred and gt must be (F,) with equal F, got {pred.shape} and {gt.shape}")
    w = np.ones(len(gt)) if face_areas is None else np.asarray(face_areas, np.float64)
    if w.shape != gt.shape:
        raise ShapeError(f"face_areas must be ({len(gt)},), got {w.shape}")
    kp, kg = int(pred.max()) + 1, int(gt.max()) + 1
    inter = np.bincount(pred * kg + gt, weights=w, minlength=kp * kg).reshape(kp, kg)
    size_p = inter.sum(axis=1)
    size_g = inter.sum(axis=0)
    union = size_p[:, None] + size_g[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1e-300), 0.0)
    present = size_g > 0
    rows, cols = linear_sum_assignment(-iou[:, present])
    return float(iou[:, present][rows, cols].sum() / present.sum())


#: matplotlib's tab10 palette: distinct, colour-blind aware; later parts use golden-ratio hues.
_TAB10 = (
    (0.122, 0.467, 0.706), (1.000, 0.498, 0.055), (0.173, 0.627, 0.173), (0.839, 0.153, 0.157),
    (0.580, 0.404, 0.741), (0.549, 0.337, 0.294), (0.890, 0.467, 0.761), (0.498, 0.498, 0.498),
    (0.737, 0.741, 0.133), (0.090, 0.745, 0.812),
)


def part_colors(k: int) -> np.ndarray:
    """A stable palette: (k, 3) float64 RGB in [0, 1]; color i never depends on k."""
    cols = [_TAB10[i] if i < len(_TAB10) else colorsys.hsv_to_rgb((i * 0.618033988749895) % 1.0, 0.65, 0.9)
            for i in range(k)]
    return np.array(cols, np.float64).reshape(k, 3)


def save_parts_png(
    path: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    face_labels: np.ndarray,
    *,
    azimuths: tuple[float, ...] = (30.0, 210.0),
    elevation: float = 20.0,
    size: int = 400,
    part_names: list[str] | None = None,
) -> Path:
    """Draw the coloured parts from a few azimuths (degrees, kit convention) into a PNG; returns the path.

    ``vertices``: (V, 3), ``faces``: (F, 3) int64, ``face_labels``: (F,) int64. Offline
    matplotlib picture (Poly3DCollection, Y up, Lambert-shaded colours of :func:`part_colors`).
    """
    matplotlib.use("Agg", force=False)

    vertices, faces = _as_arrays((vertices, faces))
    face_labels = _check_labels(face_labels, len(faces))
    k = int(face_labels.max()) + 1 if len(face_labels) else 0
    normals, _ = _face_normals_areas(vertices, faces)
    # kit world (x, y up, z) -> matplotlib (x, -z, y up): a rotation, handedness kept
    to_mpl = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    v = vertices @ to_mpl.T
    n = normals @ to_mpl.T
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre, half = 0.5 * (lo + hi), 0.5 * float((hi - lo).max())
    base = part_colors(max(k, 1))[face_labels] if k else np.zeros((0, 3))
    dpi = 100
    fig = Figure(figsize=(size * len(azimuths) / dpi, size / dpi), dpi=dpi)
    legend = part_names is not None and k > 0
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.12 if legend else 0.0, top=1.0, wspace=0.0)
    for i, az in enumerate(azimuths):
        ax = fig.add_subplot(1, len(azimuths), i + 1, projection="3d")
        # kit azimuth 0 = camera on +Z (matplotlib -Y, mpl azim -90); counter-clockwise from +Y
        mpl_azim = -90.0 + az
        el, a = math.radians(elevation), math.radians(mpl_azim)
        light = np.array([math.cos(el) * math.cos(a), math.cos(el) * math.sin(a), math.sin(el)])
        shade = 0.35 + 0.65 * np.clip(n @ light, 0.0, 1.0)
        colors = np.clip(base * shade[:, None], 0.0, 1.0)
        # edges in the face colour close the hairline gaps antialiasing leaves between triangles
        coll = Poly3DCollection(v[faces], facecolors=colors, edgecolors=colors, linewidths=0.3)
        ax.add_collection3d(coll)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(centre[2] - half, centre[2] + half)
        ax.set_box_aspect((1, 1, 1), zoom=1.2)
        ax.view_init(elev=elevation, azim=mpl_azim)
        ax.set_axis_off()
    if legend:
        palette = part_colors(k)
        handles = [Patch(color=palette[j], label=part_names[j]) for j in range(min(k, len(part_names)))]
        fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 5), fontsize=8, frameon=False)
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    return path

"""Translations of the connected components of a mesh, the null space of the Poisson solve.

The Poisson solve fixes each connected component's shape from the Jacobians but not its
position: a component can be translated freely (``poisson.py`` keeps every component's centroid
where it was). On a mesh of several components (separate legs, wheels, eyes) that pins each
piece in place, so a leg that must grow longer grows about its own centre, and a part that
must move cannot. :class:`ComponentMotion` chooses the translations instead:

* each component ``c`` is drawn toward an *anchor* translation ``a_c``: the mean, over its
  vertices, of where its cages move them minus where the solve put them (so a component follows
  its cage);
* components that touch in the source (a vertex ``i`` closer than ``tol`` to the surface of
  another component, at the point ``j`` of one of its triangles: the *contacts*) are kept
  touching: the change of each contact's offset,
  ``r_ij = (x_i + t_c(i) − x_j − t_c(j)) − (s_i − s_j)`` with ``s`` the source and ``x_j`` the
  same barycentric point of the deformed triangle, is penalized with a weight that dominates the
  anchors.

The translations minimize ``Σ_c μ w_c ‖t_c − a_c‖² + Σ_(i,j) ρ_ij ‖r_ij‖²``
with ``w_c`` the component's share of the surface area and ``ρ_ij`` one over the number of contacts
between the two components (each touching pair counts once), a ``(C, C)`` linear system, solved
in closed form and differentiable in ``x`` and the anchors. With no contacts the result is
``t = a``: every component's centroid goes where its cage takes it; the source with anchors at
the source gives ``t = 0`` exactly.

See notebooks/04_parts_and_cages.ipynb.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from geostyle_lab.errors import ConfigError, ShapeError

__all__ = ["ComponentMotion", "closest_on_triangles", "contact_pairs"]

#: Above this many (vertex, nearby triangle) candidates (meshes of long slivers), contacts are
#: found between vertices only.
MAX_CANDIDATES = 5_000_000

#: Weight μ of the anchors against the contacts (contacts dominate: touching parts stay touching).
ANCHOR_WEIGHT = 1e-2


def closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Barycentric coordinates ``(N, 3)`` of the point of triangle ``(a, b, c)`` closest to ``p``
    (all ``(N, 3)``), by the Voronoi regions of its vertices, edges and face."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    tiny = 1e-300
    denom = np.maximum(va + vb + vc, tiny)
    out = np.stack([va, vb, vc], axis=1) / denom[:, None]  # inside the face
    regions = [  # (mask, barycentric), later ones win where they overlap
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
         lambda w: np.stack([0 * w, 1 - w, w], 1), (d4 - d3) / np.maximum((d4 - d3) + (d5 - d6), tiny)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0),
         lambda w: np.stack([1 - w, 0 * w, w], 1), d2 / np.maximum(d2 - d6, tiny)),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0),
         lambda w: np.stack([1 - w, w, 0 * w], 1), d1 / np.maximum(d1 - d3, tiny)),
    ]
    for mask, make, w in regions:
        out[mask] = make(w)[mask]
    for mask, k in (((d6 >= 0) & (d5 <= d6), 2), ((d3 >= 0) & (d4 <= d3), 1), ((d1 <= 0) & (d2 <= 0), 0)):
        out[mask] = np.eye(3)[k]
    return out


def contact_pairs(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, tol: float,
                  max_per_pair: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contacts between components: vertices closer than ``tol`` to another component's surface.

    ``vertices: (W, 3)``, ``faces: (F, 3)``, ``labels: (W,)`` component of each vertex. Returns
    ``(vertex (P,), corners (P, 3), weights (P, 3))``: contact ``p`` joins vertex ``vertex[p]`` to
    the point ``Σ_k weights[p, k] vertices[corners[p, k]]`` of a triangle of another component,
    the closest one. For every ordered pair of touching components at most ``max_per_pair``
    closest contacts are kept.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    labels = np.asarray(labels, np.int64)
    empty = (np.zeros(0, np.int64), np.zeros((0, 3), np.int64), np.zeros((0, 3)))
    if tol <= 0 or labels.max(initial=0) == 0 or not len(f):
        return empty
    tri = v[f]  # (F, 3, 3)
    centre = tri.mean(1)
    radius = np.linalg.norm(tri - centre[:, None], axis=2).max(1)  # (F,) circumscribing radius
    face_label = labels[f[:, 0]]
    # the vertices near each triangle (within its own radius + tol of its centre): a large
    # triangle does not widen every other triangle's search
    tree = cKDTree(v)
    counts = tree.query_ball_point(centre, radius + tol, return_length=True)
    if counts.sum() > MAX_CANDIDATES:  # long slivers everywhere: vertex-to-vertex contacts only
        pairs = tree.query_pairs(float(tol), output_type="ndarray")
        pairs = pairs[labels[pairs[:, 0]] != labels[pairs[:, 1]]]
        pairs = np.concatenate([pairs, pairs[:, ::-1]])  # both ways, as the triangle search
        first_face = np.full(len(v), -1, np.int64)
        first_face[f[::-1].reshape(-1)] = np.repeat(np.arange(len(f))[::-1], 3)
        pairs = pairs[first_face[pairs[:, 1]] >= 0]
        rows, cand = pairs[:, 0], first_face[pairs[:, 1]]
        # the contact point is the other vertex itself: its corner of that face
        bary = (f[cand] == pairs[:, 1:2]).astype(np.float64)
        point = v[pairs[:, 1]]
        dist = np.linalg.norm(v[rows] - point, axis=1)
        return _closest_per_pair(rows, cand, bary, dist, labels, face_label, f, max_per_pair)
    hits = tree.query_ball_point(centre, radius + tol)
    cand = np.repeat(np.arange(len(f)), counts)
    rows = np.fromiter((i for h in hits for i in h), np.int64, count=len(cand))
    keep = face_label[cand] != labels[rows]
    rows, cand = rows[keep], cand[keep]
    if not len(rows):
        return empty
    bary = closest_on_triangles(v[rows], *(tri[cand, k] for k in range(3)))
    point = np.einsum("pk,pkd->pd", bary, tri[cand])
    dist = np.linalg.norm(v[rows] - point, axis=1)
    near = dist < tol
    rows, cand, bary, dist = rows[near], cand[near], bary[near], dist[near]
    if not len(rows):
        return empty
    return _closest_per_pair(rows, cand, bary, dist, labels, face_label, f, max_per_pair)


def _closest_per_pair(rows, cand, bary, dist, labels, face_label, f, max_per_pair):
    """The closest triangle per (vertex, other component), then at most ``max_per_pair`` contacts
    per ordered component pair, the closest first."""
    if not len(rows):
        return np.zeros(0, np.int64), np.zeros((0, 3), np.int64), np.zeros((0, 3))
    key = rows * (labels.max() + 1) + face_label[cand]
    order = np.lexsort((cand, dist, key))
    first = np.r_[True, np.diff(key[order]) != 0]
    sel = order[first]
    rows, cand, bary, dist = rows[sel], cand[sel], bary[sel], dist[sel]
    pair_key = labels[rows] * (labels.max() + 1) + face_label[cand]
    order = np.lexsort((rows, dist, pair_key))
    pk = pair_key[order]
    start = np.r_[0, np.flatnonzero(np.diff(pk)) + 1]
    rank = np.arange(len(pk)) - np.repeat(start, np.diff(np.r_[start, len(pk)]))
    sel = order[rank < max_per_pair]
    return rows[sel], f[cand[sel]], bary[sel]


class ComponentMotion:
    """Per-component translations ``(C, 3)`` from anchors and contacts (module docstring).

    Args:
        vertices: ``(W, 3)`` source vertices (the solve's welded layout).
        faces: ``(F, 3)`` faces into ``vertices`` (the surfaces contacts are measured to).
        labels: ``(W,)`` int64 connected component of each vertex, ``0..C-1``.
        tol: contact distance in the units of ``vertices`` (0: no contacts).
        anchor_weight: μ of the module docstring.
    """

    def __init__(self, vertices, faces, labels, tol: float, anchor_weight: float = ANCHOR_WEIGHT):
        v = np.asarray(vertices, np.float64)
        lab = np.asarray(labels, np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or lab.shape != (len(v),):
            raise ShapeError(f"vertices must be (W, 3) and labels (W,), got {v.shape} and {lab.shape}")
        if anchor_weight <= 0:
            raise ConfigError(f"anchor_weight must be > 0, got {anchor_weight}")
        self.num_components = int(lab.max()) + 1 if len(lab) else 0
        self.labels = torch.as_tensor(lab)
        self.counts = torch.as_tensor(np.bincount(lab, minlength=self.num_components))
        vertex, corners, weights = contact_pairs(v, faces, lab, tol)
        self.vertex = torch.as_tensor(vertex)
        self.corners = torch.as_tensor(corners)
        self.corner_weights = torch.as_tensor(weights)
        # s_i − Σ_k β_k s_k, the source offset of each contact, (P, 3)
        self._source_offset = torch.as_tensor(v[vertex] - np.einsum("pk,pkd->pd", weights, v[corners]))
        c = self.num_components
        c = self.num_components
        f = np.asarray(faces, np.int64).reshape(-1, 3)
        area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
        share = np.bincount(lab[f[:, 0]], weights=area, minlength=c) / max(float(area.sum()), 1e-300)
        share = np.maximum(share, 1e-6)  # a component of no area (stray vertices) still has an anchor
        weight = anchor_weight * torch.as_tensor(share)
        system = torch.diag(weight)
        a, b = lab[vertex], lab[corners[:, 0]]
        per_pair = np.zeros((c, c))
        np.add.at(per_pair, (a, b), 1.0)
        rho = np.zeros(len(a)) if not len(a) else 1.0 / per_pair[a, b]
        lap = np.zeros((c, c))
        np.add.at(lap, (a, a), rho)
        np.add.at(lap, (b, b), rho)
        np.add.at(lap, (a, b), -rho)
        np.add.at(lap, (b, a), -rho)
        system = system + torch.as_tensor(lap)
        self._system = system
        self._weight = weight
        self._rho = torch.as_tensor(rho)
        self._a, self._b = torch.as_tensor(a), torch.as_tensor(b)

    @property
    def num_contacts(self) -> int:
        return int(self.vertex.shape[0])

    def component_mean(self, x: torch.Tensor) -> torch.Tensor:
        """Mean of ``x: (W, k)`` over each component, ``(C, k)``."""
        labels = self.labels.to(x.device)
        sums = x.new_zeros(self.num_components, x.shape[1]).index_add_(0, labels, x)
        return sums / self.counts.to(x)[:, None]

    def translations(self, positions: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """``(C, 3)`` translations for ``positions: (W, 3)`` (the solve's output) and ``anchors:
        (W, 3)`` (where the cages take each vertex). Differentiable in both."""
        if positions.shape != anchors.shape or positions.shape[0] != len(self.labels):
            raise ShapeError(f"positions and anchors must be ({len(self.labels)}, 3), got "
                             f"{tuple(positions.shape)} and {tuple(anchors.shape)}")
        dtype, device = positions.dtype, positions.device
        target = self.component_mean(anchors - positions)  # a_c
        rhs = self._weight.to(device, dtype)[:, None] * target
        if self.num_contacts:
            i = self.vertex.to(device)
            corners = positions[self.corners.to(device)]  # (P, 3, 3)
            other = torch.einsum("pk,pkd->pd", self.corner_weights.to(device, dtype), corners)
            offset = positions[i] - other - self._source_offset.to(device, dtype)
            delta = offset * self._rho.to(device, dtype)[:, None]  # ρ ((x_i − x_j) − (s_i − s_j))
            rhs = rhs.index_add(0, self._a.to(device), -delta).index_add(0, self._b.to(device), delta)
        return torch.linalg.solve(self._system.to(device, dtype), rhs)

    def apply(self, positions: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """``positions`` with every component moved by its translation, ``(W, 3)``."""
        t = self.translations(positions, anchors)
        return positions + t.index_select(0, self.labels.to(positions.device))

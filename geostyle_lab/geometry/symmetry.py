"""Reflective symmetry: plane detection and the symmetry losses (docs/method.md §7).

Detection (:func:`detect_symmetry`) looks for mirror planes of a vertex set. Candidate normals are
the principal axes of the vertices (for an exactly symmetric point set every mirror normal is an
eigenvector of the covariance and every mirror plane passes through the centroid), their pairwise
bisectors, and, where two or three variances are nearly equal (the eigenvectors are then arbitrary
inside that eigenspace), a fan or a sphere of directions inside the degenerate eigenspace. Each
candidate is refined by a mirrored ICP on a vertex subset: mirror the vertices, pair each with its
nearest vertex (``scipy.spatial.cKDTree``: memory O(V), never a V x V matrix), refit the plane to
the pairs (midpoint plane by SVD, disambiguated by the pair directions), repeat; the survivors are
polished by a pattern search on the mean mirror distance and refitted to all their pairs. A plane
is accepted by thresholds relative to the bounding-box diagonal ("extent"); three rule sets are
available (``mode``):

- ``"tolerant"`` (default): pair tolerance 0.02 * extent, accept when >= 90 % of the vertices pair,
  EVERY vertex's mirror image lies within tau1 = 0.035 * extent of a vertex, and the mean mirror
  distance is <= 0.015 * extent. Finds the planes (to well under 1 degree) with Gaussian vertex
  noise of sigma = 0.5 % of the extent (mean mirror distance about 0.01 * extent, largest about
  0.023 * extent); rejects a plane that some part breaks (a head forward of the body, an extra
  part on one side) as soon as that part's mirror image is farther than tau1 from the surface.
- ``"official"``: the official code's rule, pair tolerance 0.001 * extent, accept when >= 10 % of
  the vertices pair. Exact meshes only.
- ``"paper"``: every mirror distance < tau1 (``pair_tol`` = ``max_tol``, default 0.01) and their
  sum < tau2, written as a mean (``max_mean_tol``, default 0.005); the paper does not state tau1, tau2.

Pairs convention: ``SymmetryPlane.pairs`` is (P, 2) int64, each unordered pair once with
``i <= j``; a vertex whose mirror image is itself (a vertex on the plane) gives a self-pair
``(i, i)``. Self-pairs constrain the midpoint term (the vertex stays on the plane) and are left out
of the direction term. Pairs are not required to be mutual nearest neighbours.

Losses (:func:`symmetry_loss`) over the pairs (i, j) of ONE plane (midpoints of pairs of different
planes do not lie on one plane: pass a list, one pairs array per plane, to sum the planes' terms)::

    m_ij = (v_i + v_j) / 2,  v_bar = mean_ij m_ij,  n = normal of the plane fitted to all m_ij (SVD)
    L_mid = mean_ij |n^T (m_ij - v_bar)|^2          (= smallest eigenvalue of the midpoint covariance)
    L_dir = mean_ij (1 - |n^T d_ij / |d_ij||),  d_ij = v_i - v_j  (self-pairs / zero-length excluded)
    L_sym = L_mid + L_dir

The same function serves mesh vertices and auxiliary sphere centres. See notebooks/05_symmetry.ipynb.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from geostyle_lab.errors import ConfigError, GeoStyleError, MeshError, ShapeError

__all__ = [
    "MODES",
    "symmetry_planes",
    "SymmetryPlane",
    "detect_symmetry",
    "mirror_pairs",
    "symmetry_excess",
    "reflect_points",
    "symmetry_loss",
]

#: Acceptance rules: pair tolerance, minimum fraction of paired vertices, largest mirror distance
#: allowed for any vertex (tau1), maximum mean mirror distance (tau2 / V); the tolerances are
#: relative to the bounding-box diagonal. ``None``: not checked.
MODES: dict[str, dict[str, float | None]] = {
    # kit default: robust to noise of 0.5 % of the extent (mean mirror distance ~ 2.3 sigma,
    # largest ~ 4.6 sigma), every vertex must have a mirror partner within 0.035
    "tolerant": {"pair_tol": 0.02, "min_pair_fraction": 0.9, "max_tol": 0.035, "max_mean_tol": 0.015},
    # official code (its own procedure, :func:`_official_planes`): the three PCA planes through the
    # centroid, no refinement; tolerances relative to the LARGEST SIDE of the bounding box: a
    # pair is a vertex and its nearest neighbour's mirror within 0.001 (self-pairs dropped); accept
    # when the distinct pairs number at least V // 10 and their mean error is below 0.001
    "official": {"pair_tol": 0.001, "min_pair_fraction": 0.1, "max_tol": None, "max_mean_tol": 0.001},
    # paper: every mirror distance < tau1 and sum < tau2 (values not stated in the paper)
    "paper": {"pair_tol": 0.01, "min_pair_fraction": 1.0, "max_tol": 0.01, "max_mean_tol": 0.005},
}


@dataclass(frozen=True)
class SymmetryPlane:
    """A mirror plane ``{x : normal . (x - point) = 0}`` with the vertex pairs it maps onto each other.

    Attributes:
        normal: (3,) float64 unit normal; sign fixed so that its largest-magnitude component is > 0.
        point: (3,) float64 point on the plane (mean of the pair midpoints), in the input coordinates.
        pairs: (P, 2) int64 mirror pairs, ``i <= j``, self-pairs ``(i, i)`` for vertices on the plane.
        score: fraction of the vertices whose mirror image has a vertex within the pair tolerance.
        mean_distance: mean mirror distance over all vertices, relative to the bounding-box diagonal.
        max_distance: largest mirror distance, relative to the bounding-box diagonal.
    """

    normal: np.ndarray
    point: np.ndarray
    pairs: np.ndarray
    score: float
    mean_distance: float
    max_distance: float

    def reflect(self, points: np.ndarray) -> np.ndarray:
        """Mirror ``points: (N, 3)`` across the plane."""
        return reflect_points(points, self.normal, self.point)


def reflect_points(points, normal, point=None):
    """Mirror ``points: (N, 3)`` (numpy or torch) across the plane through ``point`` with ``normal``.

    ``point`` defaults to the origin; ``normal`` need not be unit length.
    """
    if isinstance(points, torch.Tensor):
        n = torch.as_tensor(normal, dtype=points.dtype, device=points.device)
        n = n / n.norm()
        p = torch.zeros_like(n) if point is None else torch.as_tensor(point, dtype=points.dtype,
                                                                      device=points.device)
        return points - 2.0 * ((points - p) @ n)[..., None] * n
    pts = np.asarray(points, dtype=np.float64)
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    p = np.zeros(3) if point is None else np.asarray(point, dtype=np.float64)
    return pts - 2.0 * ((pts - p) @ n)[..., None] * n


# ----------------------------------------------------------------------------------------------
# detection
# ----------------------------------------------------------------------------------------------


def _as_vertices(vertices) -> np.ndarray:
    if isinstance(vertices, torch.Tensor):
        vertices = vertices.detach().cpu().numpy()
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ShapeError(f"vertices must be (V, 3), got {tuple(v.shape)}")
    if v.shape[0] < 2:
        raise MeshError(f"symmetry detection needs at least 2 vertices, got {v.shape[0]}")
    if not np.all(np.isfinite(v)):
        raise MeshError("vertices contain NaN or infinite values")
    return v


def _canonical_sign(n: np.ndarray) -> np.ndarray:
    n = n / np.linalg.norm(n)
    return -n if n[np.argmax(np.abs(n))] < 0 else n


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two sign-free unit normals, in degrees."""
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)))))


def _fibonacci_hemisphere(count: int) -> np.ndarray:
    """``count`` roughly uniform unit directions on the hemisphere z >= 0 (normals are sign-free)."""
    k = np.arange(count) + 0.5
    z = 1.0 - k / count
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


class _MirrorMatcher:
    """Nearest-vertex queries of mirrored points against one KD-tree of the vertices (memory O(V))."""

    def __init__(self, vertices: np.ndarray, workers: int):
        self.vertices = vertices
        self.tree = cKDTree(vertices)
        self.workers = workers

    def query(self, points: np.ndarray, normal: np.ndarray, point: np.ndarray,
              bound: float = math.inf, eps: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Distances (inf beyond ``bound``) and indices of the nearest vertex of each mirrored point;
        with ``eps`` > 0 a vertex within (1 + eps) times the nearest distance (much faster for points
        far from the surface, exact for exact mirror partners).

        Small queries run on one thread (thread start-up would dominate); large ones on ``workers``.
        """
        workers = self.workers if len(points) > 20000 else 1
        return self.tree.query(reflect_points(points, normal, point), k=1, workers=workers,
                               distance_upper_bound=bound, eps=eps)

    def prescore(self, points: np.ndarray, normals: np.ndarray, point: np.ndarray,
                 bound: float) -> np.ndarray:
        """Mean mirror distance (the closest 90 %, clipped at ``bound``) for each of ``normals: (K, 3)``."""
        keep = max(1, int(0.9 * len(points)))
        out = np.empty(len(normals))
        for k, n in enumerate(normals):
            dist, _ = self.query(points, n, point, bound, eps=1.0)
            out[k] = np.partition(np.minimum(dist, bound), keep - 1)[:keep].mean()
        return out


def _candidate_normals(axes: np.ndarray, variances: np.ndarray, degenerate_tol: float,
                       matcher: _MirrorMatcher, probe: np.ndarray, centroid: np.ndarray,
                       bound: float) -> np.ndarray:
    """Candidate mirror normals.

    The principal axes (``axes``: (3, 3) rows, ``variances``: (3,)) and their pairwise bisectors.
    Inside a near-degenerate eigenspace (two variances within ``degenerate_tol``) a 2-degree fan of
    directions is pre-scored on the ``probe`` vertices and its local minima (up to 8) are kept; when
    all three variances are alike, 1500 directions of the hemisphere are pre-scored and the 24 best,
    at least 6 degrees apart, are kept. On regularly sampled meshes the mirrored ICP only converges
    from within about a vertex spacing of the true plane, hence the dense pre-scoring.
    """
    cands = [axes[0], axes[1], axes[2]]
    degenerate = 0
    for a, b in ((0, 1), (0, 2), (1, 2)):
        cands.extend([(axes[a] + axes[b]) / math.sqrt(2.0), (axes[a] - axes[b]) / math.sqrt(2.0)])
        if abs(variances[a] - variances[b]) <= degenerate_tol * max(variances[a], variances[b], 1e-300):
            degenerate += 1
            angles = np.deg2rad(np.arange(0.0, 180.0, 2.0))
            fan = np.cos(angles)[:, None] * axes[a] + np.sin(angles)[:, None] * axes[b]
            score = matcher.prescore(probe, fan, centroid, bound)
            minima = np.nonzero((score <= np.roll(score, 1)) & (score <= np.roll(score, -1)))[0]
            cands.extend(fan[minima[np.argsort(score[minima])][:8]])
    if degenerate >= 2:  # all three variances alike: any direction may be a mirror normal
        sphere = _fibonacci_hemisphere(1500) @ axes
        score = matcher.prescore(probe[:500], sphere, centroid, bound)
        chosen: list[np.ndarray] = []
        for k in np.argsort(score):
            if all(_angle_deg(sphere[k], c) > 6.0 for c in chosen):
                chosen.append(sphere[k])
            if len(chosen) == 24:
                break
        cands.extend(chosen)
    cands = np.asarray(cands, dtype=np.float64)
    cands /= np.linalg.norm(cands, axis=1, keepdims=True)
    return np.asarray(_suppress_duplicates(list(cands), key=lambda c: c, max_angle_deg=0.5))


def _fit_plane(a: np.ndarray, b: np.ndarray, previous: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plane of the mirror pairs ``a[k] <-> b[k]``: through the mean midpoint, normal minimizing the
    midpoint spread along it while maximizing the alignment with the pair directions.

    The normal is the eigenvector of ``cov(midpoints) - mean(d d^T)`` with the smallest eigenvalue,
    ``d = a - b``: for exact pairs the first term vanishes along the normal (the plane fit of the
    midpoints, by SVD) and the second is largest along it; isotropic vertex noise shifts both
    matrices by multiples of the identity and leaves the eigenvector unchanged. The direction term
    disambiguates midpoints that lie on a line (thin shapes).
    """
    mid = 0.5 * (a + b)
    point = mid.mean(axis=0)
    centred = mid - point
    d = a - b
    _, vecs = np.linalg.eigh((centred.T @ centred - d.T @ d) / len(mid))
    normal = vecs[:, 0]
    return (-normal if normal @ previous < 0 else normal), point


def _suppress_duplicates(items: list, key, max_angle_deg: float = 3.0) -> list:
    """Keep, in order, the items whose normal ``key(item)`` is more than ``max_angle_deg`` from every
    normal kept before (so sort the items best first)."""
    kept: list = []
    for item in items:
        if all(_angle_deg(key(item), key(k)) > max_angle_deg for k in kept):
            kept.append(item)
    return kept


def _refine(matcher: _MirrorMatcher, points: np.ndarray, normal: np.ndarray, point: np.ndarray,
            tol_abs: float, bound: float, iterations: int,
            min_fraction: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Mirrored ICP on ``points``: pair each mirrored point with its (approximately) nearest vertex,
    keep the closest 60 % (at least all pairs within ``tol_abs``), refit the plane
    (:func:`_fit_plane`), repeat. Gives up (None) when after 2 iterations fewer than
    ``min_fraction`` of the points have a partner within ``4 tol_abs``."""
    for it in range(iterations):
        dist, idx = matcher.query(points, normal, point, bound, eps=0.5)
        if it == 2 and float(np.mean(dist <= 4.0 * tol_abs)) < min_fraction:
            return None
        keep = np.isfinite(dist) & (dist <= max(float(np.quantile(dist, 0.6, method="lower")), tol_abs))
        if keep.sum() < 3:
            break
        new_normal, point = _fit_plane(points[keep], matcher.vertices[idx[keep]], normal)
        change = _angle_deg(new_normal, normal)
        normal = new_normal
        if change < 1e-3:
            break
    return normal, point


def _polish(matcher: _MirrorMatcher, points: np.ndarray, normal: np.ndarray, point: np.ndarray,
            bound: float, scale: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Pattern search on the mean (clipped) mirror distance of ``points``: tilt the normal by 2, 1,
    0.5, 0.25, 0.1 degrees towards 8 tangent directions (45 degrees apart) and shift the plane by
    the matching fraction of ``scale``, keeping the moves that lower the mean.

    On regularly sampled meshes the ICP has fixed points a couple of degrees off the true plane
    (the nearest-vertex pairs shift by one sample spacing consistently); the distance itself is
    lowest at the true plane, so a direct search on it gets out of them. Returns (normal, point,
    mean distance).
    """

    def cost(n: np.ndarray, p: np.ndarray) -> float:
        dist, _ = matcher.query(points, n, p, bound)
        return float(np.minimum(dist, bound).mean())

    best = cost(normal, point)
    for step in (2.0, 1.0, 0.5, 0.25, 0.1):
        t = math.tan(math.radians(step))
        for _ in range(3):
            helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
            t1 = np.cross(normal, helper)
            t1 /= np.linalg.norm(t1)
            t2 = np.cross(normal, t1)
            moves = [(normal + t * (math.cos(a) * t1 + math.sin(a) * t2), point)
                     for a in np.arange(8) * (math.pi / 4)]
            moves += [(normal, point + sign * 0.5 * t * scale * normal) for sign in (1.0, -1.0)]
            scored = [(cost(n / np.linalg.norm(n), p), n / np.linalg.norm(n), p) for n, p in moves]
            c, n, p = min(scored, key=lambda x: x[0])
            if c >= best:
                break
            best, normal, point = c, n, p
    return normal, point, best


def _unordered_pairs(i: np.ndarray, j: np.ndarray, num_vertices: int) -> np.ndarray:
    """Unique unordered pairs (P, 2) int64 with ``i <= j`` (self-pairs kept), sorted."""
    lo, hi = np.minimum(i, j).astype(np.int64), np.maximum(i, j).astype(np.int64)
    keys = np.unique(lo * num_vertices + hi)
    return np.stack([keys // num_vertices, keys % num_vertices], axis=1)


def mirror_pairs(vertices, normal, point=None, *, pair_tol: float = 0.02,
                 workers: int = -1) -> tuple[np.ndarray, np.ndarray]:
    """Mirror pairs of ``vertices: (V, 3)`` under the plane through ``point`` (default: origin) with
    ``normal``.

    Each vertex is mirrored and paired with its nearest vertex when their distance is at most
    ``pair_tol`` times the bounding-box diagonal. Returns ``pairs: (P, 2)`` int64 (``i <= j``, each
    unordered pair once, self-pairs ``(i, i)`` for vertices on the plane) and ``distances: (V,)``,
    every vertex's absolute mirror distance.
    """
    v = _as_vertices(vertices)
    return _mirror_pairs(_MirrorMatcher(v, workers), v, normal, point, pair_tol)


def _mirror_pairs(matcher, v, normal, point, pair_tol):
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    point = np.zeros(3) if point is None else np.asarray(point, np.float64)
    normal = np.asarray(normal, np.float64)
    dist, idx = matcher.query(v, normal / np.linalg.norm(normal), point)
    ok = dist <= pair_tol * diag
    return _unordered_pairs(np.nonzero(ok)[0], idx[ok], len(v)), dist


def detect_symmetry(
    vertices,
    *,
    mode: str = "tolerant",
    pair_tol: float | None = None,
    min_pair_fraction: float | None = None,
    max_mean_tol: float | None = None,
    max_tol: float | None = None,
    refine_iterations: int = 8,
    final_iterations: int = 2,
    degenerate_tol: float = 0.15,
    max_planes: int | None = None,
    subset_size: int = 3000,
    seed: int = 0,
    workers: int = -1,
) -> list[SymmetryPlane]:
    """Find the reflective symmetry planes of ``vertices: (V, 3)`` (numpy or torch).

    Args:
        mode: ``"tolerant"`` (default), ``"official"`` or ``"paper"``: the acceptance rules of
            :data:`MODES`. ``pair_tol``, ``min_pair_fraction``, ``max_tol`` and ``max_mean_tol``
            override single values (``math.inf`` switches the max or mean test off).
        pair_tol: tau1, the largest mirror distance of a pair, relative to the bounding-box diagonal.
            Vertex-to-vertex: it must exceed the vertex noise and, for meshes whose triangulation is
            not itself symmetric, half the vertex spacing.
        min_pair_fraction: accept when at least this fraction of the vertices pair.
        max_mean_tol: accept only when the mean mirror distance over all vertices (tau2 / V) is at
            most this, relative to the bounding-box diagonal.
        max_tol: tau1, accept only when EVERY vertex's mirror image lies within this distance of a
            vertex (relative to the bounding-box diagonal): one part that breaks the plane rejects
            it. In ``paper`` mode it equals ``pair_tol`` (unless given).
        refine_iterations: mirrored-ICP iterations per candidate, on ``subset_size`` vertices drawn
            with ``seed``; an accepted plane is then polished by a pattern search on the mean mirror
            distance and refitted ``final_iterations`` times to all its pairs within ``pair_tol``.
        degenerate_tol: two principal variances within this relative difference count as equal (their
            eigenvectors are then arbitrary inside the eigenspace) and a fan of candidates is searched.
        max_planes: keep at most this many planes (highest score first); ``None``: all.
        workers: threads for the nearest-neighbour queries over all vertices (``-1``: all cores).

    Returns:
        The accepted planes, highest score first, no two normals within 3 degrees; empty when the
        shape has no mirror symmetry under the rule. Coordinates are those of the input (thresholds
        are relative to the bounding-box diagonal, so no normalization is needed). Memory is O(V).
    """
    if mode not in MODES:
        raise ConfigError(f"symmetry mode must be one of {sorted(MODES)}, got {mode!r}")
    if mode == "official":
        rule = MODES["official"]
        given = {"pair_tol": pair_tol, "max_mean_tol": max_mean_tol, "min_pair_fraction": min_pair_fraction}
        tol, mean_tol, fraction = (rule[k] if v is None else v for k, v in given.items())
        planes = _official_planes(_as_vertices(vertices), tol, mean_tol, fraction, workers)
        return planes if max_planes is None else planes[:max_planes]
    rule = _rule(mode, pair_tol, min_pair_fraction, max_mean_tol, max_tol)
    v = _as_vertices(vertices)
    n = len(v)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    if diag == 0.0:
        return []
    tol_abs = rule["pair_tol"] * diag
    mean_abs = math.inf if rule["max_mean_tol"] is None else rule["max_mean_tol"] * diag
    max_abs = math.inf if rule["max_tol"] is None else rule["max_tol"] * diag
    search_bound = max(0.05 * diag, 4.0 * tol_abs)  # ICP / pre-score horizon; far points don't pair

    def accepted(dist: np.ndarray, slack: float, final: bool = False) -> bool:
        """The rule on mirror distances (inf: beyond the query bound); ``slack`` < 1 loosens it.
        The every-vertex test (tau1) is applied to the ``final`` (polished, refitted) plane only."""
        if float(np.mean(dist <= tol_abs)) < slack * rule["min_pair_fraction"]:
            return False
        if final and float(np.max(dist)) > max_abs:
            return False
        return float(np.minimum(dist, search_bound).mean()) <= mean_abs / slack

    centroid = v.mean(axis=0)
    variances, vecs = np.linalg.eigh((v - centroid).T @ (v - centroid) / n)
    order = np.argsort(variances)[::-1]
    matcher = _MirrorMatcher(v, workers)
    subset = v[np.random.default_rng(seed).permutation(n)[:subset_size]]
    candidates = _candidate_normals(vecs[:, order].T, variances[order], degenerate_tol, matcher,
                                    subset[:600], centroid, search_bound)

    # 1) mirrored ICP of every candidate on the subset; keep the best of near-duplicates
    refined = []
    for cand in candidates:
        fit = _refine(matcher, subset, cand, centroid, tol_abs, search_bound, refine_iterations,
                      0.5 * rule["min_pair_fraction"])
        if fit is None:
            continue
        normal, point = fit
        dist, _ = matcher.query(subset, normal, point, search_bound)
        if accepted(dist, 0.7 if len(subset) < n else 1.0):
            refined.append((float(np.minimum(dist, search_bound).mean()), normal, point))
    refined.sort(key=lambda r: r[0])
    # 2) polish the distinct survivors by a direct search on the mirror distance
    polished = [_polish(matcher, subset[:1000], normal, point, search_bound, diag)
                for _, normal, point in _suppress_duplicates(refined, key=lambda r: r[1])]
    polished.sort(key=lambda r: r[2])
    # 3) refit each to all its pairs within tolerance, then score it on every vertex
    planes: list[SymmetryPlane] = []
    for normal, point, _ in _suppress_duplicates(polished, key=lambda r: r[0]):
        for _ in range(final_iterations):
            dist, idx = matcher.query(v, normal, point, tol_abs * (1.0 + 1e-9))
            ok = np.isfinite(dist)
            if ok.sum() < 3:
                break
            normal, point = _fit_plane(v[ok], v[idx[ok]], normal)
        normal = _canonical_sign(normal)
        pairs, dist = _mirror_pairs(matcher, v, normal, point, rule["pair_tol"])
        if accepted(dist, 1.0, final=True):
            planes.append(SymmetryPlane(
                normal=normal, point=point, pairs=pairs, score=float(np.mean(dist <= tol_abs)),
                mean_distance=float(dist.mean()) / diag, max_distance=float(dist.max()) / diag,
            ))
    planes.sort(key=lambda p: p.mean_distance)
    planes = _suppress_duplicates(planes, key=lambda p: p.normal)
    planes.sort(key=lambda p: (-p.score, p.mean_distance))
    return planes if max_planes is None else planes[:max_planes]


def _rule(mode: str, pair_tol, min_pair_fraction, max_mean_tol, max_tol) -> dict:
    """The acceptance rule of ``mode`` (``tolerant`` or ``paper``, :data:`MODES`) with the values given
    (not None) in its place; refuses values no plane could meet."""
    rule = dict(MODES[mode])
    for key, value in (("pair_tol", pair_tol), ("min_pair_fraction", min_pair_fraction),
                       ("max_mean_tol", max_mean_tol), ("max_tol", max_tol)):
        if value is not None:
            rule[key] = value
    if mode == "paper" and pair_tol is not None and max_tol is None:
        rule["max_tol"] = pair_tol
    if rule["max_tol"] is not None and not rule["max_tol"] > 0:
        raise ConfigError(f"max_tol must be > 0, got {rule['max_tol']}")
    if not rule["pair_tol"] > 0:
        raise ConfigError(f"pair_tol must be > 0, got {rule['pair_tol']}")
    if not 0.0 <= rule["min_pair_fraction"] <= 1.0:
        raise ConfigError(f"min_pair_fraction must be in [0, 1], got {rule['min_pair_fraction']}")
    return rule


def _official_planes(v: np.ndarray, pair_tol: float, plane_tol: float, min_pair_fraction: float,
                     workers: int = -1) -> list[SymmetryPlane]:
    """The official code's symmetry rule on ``v: (V, 3)``, with a KD-tree (O(V) memory) instead
    of its V×V distance matrix.

    Candidates: the three principal axes of the vertices (covariance eigenvectors), each a plane
    through the centroid, tried as they are. For each, every vertex is mirrored and matched to its
    nearest vertex; a match within ``pair_tol`` × the largest bounding-box side that is not the
    vertex itself is a pair. The plane is accepted when the distinct unordered pairs number at
    least ``min_pair_fraction`` × V (official: ``V // 10``) and the mean distance of the matches is
    below ``plane_tol`` × the largest side. Planes in the order of the axes (smallest variance
    first, as ``eigh`` returns them); ``score`` is the fraction of vertices in a pair.
    """
    if not pair_tol > 0 or not plane_tol > 0:
        raise ConfigError(f"pair_tol and max_mean_tol must be > 0, got {pair_tol}, {plane_tol}")
    n = len(v)
    extent = v.max(0) - v.min(0)
    side, diag = float(extent.max()), float(np.linalg.norm(extent))
    if side == 0.0 or n < 2:
        return []
    centroid = v.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((v - centroid).T))
    matcher = _MirrorMatcher(v, workers)
    planes = []
    for axis in vecs.T:
        dist, idx = matcher.query(v, axis, centroid)
        own = np.arange(n)
        ok = (dist < pair_tol * side) & (idx != own)
        pairs = _unordered_pairs(own[ok], idx[ok], n)
        if len(pairs) < int(min_pair_fraction * n) or not ok.any():
            continue
        if not float(dist[ok].mean()) < plane_tol * side:
            continue
        planes.append(SymmetryPlane(
            normal=_canonical_sign(axis), point=centroid, pairs=pairs,
            score=float(np.isin(own, pairs).mean()), mean_distance=float(dist.mean()) / diag,
            max_distance=float(dist.max()) / diag,
        ))
    return planes


def mirrored_view_pairs(azimuth, elevation, normal, max_angle: float = 3.0) -> list[tuple[int, int]]:
    """Pairs ``(i, j)`` of views whose cameras are each other's mirror images across the plane
    through the origin with unit ``normal (3,)`` (within ``max_angle`` degrees), ``i <= j``.

    Only vertical planes (normal within 6 degrees of horizontal) are paired: the kit's cameras keep
    +y up, and the mirror image of such a camera is again an upright camera, whose picture of the
    mirrored shape is the horizontal flip of the original picture. ``azimuth, elevation: (N,)``
    degrees, as in :class:`geostyle_lab.render.Views`.
    """
    n = np.asarray(normal, dtype=np.float64).reshape(3)
    n = n / np.linalg.norm(n)
    if abs(n[1]) > math.sin(math.radians(6.0)):
        return []
    az, el = np.radians(np.asarray(azimuth, np.float64)), np.radians(np.asarray(elevation, np.float64))
    d = np.stack([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)], axis=-1)  # (N, 3)
    m = d - 2.0 * (d @ n)[:, None] * n[None]
    cos = np.clip(d @ m.T, -1.0, 1.0)  # (N, N): view i against the mirror of view j
    pairs = set()
    for i in range(len(d)):
        j = int(np.argmax(cos[i]))
        if math.degrees(math.acos(cos[i, j])) <= max_angle:
            pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


def reference_mirror_agreement(planes, references) -> list[float | None]:
    """How well view-tagged references agree with each plane: per plane, the smallest silhouette
    IoU between a reference and the horizontal flip of the reference taken from the mirrored
    camera (:func:`mirrored_view_pairs`); None where no mirrored pair of views exists.

    The references show the target normalized (bounding-box centre at the origin), and a shape
    that is mirror-symmetric has its box centre on its plane, so each plane is taken through the
    origin with its own normal. A shape whose target breaks the plane (one part grows on one side)
    gives an IoU well below 1 (about 0.7-0.85 on the benchmark's ``blobs_taller``), while a
    symmetric target gives 0.97 or more (pixel quantization and soft edges).

    ``planes``: :class:`SymmetryPlane` s or ``(3,)`` normals; ``references``: a
    :class:`geostyle_lab.guidance.references_io.References` with views.
    """
    views = getattr(references, "views", None)
    if views is None:
        return [None for _ in planes]
    alpha = references.images[:, 3].detach().cpu().double().numpy() > 0.5  # (N, S, S)
    out: list[float | None] = []
    for plane in planes:
        normal = plane.normal if isinstance(plane, SymmetryPlane) else plane
        pairs = mirrored_view_pairs(np.asarray(views.azimuth), np.asarray(views.elevation), normal)
        ious = []
        for i, j in pairs:
            a, b = alpha[i], alpha[j][:, ::-1]
            union = np.logical_or(a, b).sum()
            ious.append(float(np.logical_and(a, b).sum() / union) if union else 1.0)
        out.append(min(ious) if ious else None)
    return out


# ----------------------------------------------------------------------------------------------
# losses
# ----------------------------------------------------------------------------------------------


class _SmallestEigenvector(torch.autograd.Function):
    """Unit eigenvector of the smallest eigenvalue of a symmetric (3, 3) matrix, with a backward that
    only uses the gaps to the smallest eigenvalue: dn = sum_k v_k (v_k^T dC n) / (l_0 - l_k).

    torch's own eigh backward divides by every eigenvalue gap and gives NaN gradients when the two
    larger eigenvalues coincide (midpoints on a circle), although n is well defined. The gaps are
    floored at ``10 eps max|l|`` so a truly ambiguous normal gives large but finite gradients.
    """

    @staticmethod
    def forward(ctx, cov):
        evals, evecs = torch.linalg.eigh(cov)
        ctx.save_for_backward(evals, evecs)
        return evecs[:, 0]

    @staticmethod
    def backward(ctx, grad_n):
        evals, evecs = ctx.saved_tensors
        n = evecs[:, 0]
        others = evecs[:, 1:]  # (3, 2)
        finfo = torch.finfo(evals.dtype)
        floor = torch.clamp(10.0 * finfo.eps * evals.abs().max(), min=math.sqrt(finfo.tiny))
        gaps = torch.maximum(evals[1:] - evals[0], floor)
        coeff = -(others.T @ grad_n) / gaps  # (2,)
        g = torch.outer(others @ coeff, n)  # dL/dC = sum_k coeff_k v_k n^T
        return 0.5 * (g + g.T)


def _plane_normal_of_midpoints(mid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    mean = mid.mean(dim=0)
    centred = mid - mean
    cov = centred.T @ centred / mid.shape[0]
    return _SmallestEigenvector.apply(cov), centred


def _as_pairs(pairs, num_vertices: int, device) -> torch.Tensor:
    p = torch.as_tensor(np.asarray(pairs) if not isinstance(pairs, torch.Tensor) else pairs, device=device)
    if p.numel() == 0:
        return torch.zeros((0, 2), dtype=torch.long, device=device)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ShapeError(f"pairs must be (P, 2), got {tuple(p.shape)}")
    if p.dtype.is_floating_point or p.dtype == torch.bool:
        raise ConfigError(f"pairs must be integer indices, got {p.dtype}")
    p = p.long()
    if int(p.min()) < 0 or int(p.max()) >= num_vertices:
        raise ConfigError(f"pairs index vertices outside [0, {num_vertices})")
    return p


def _is_pair_sequence(pairs) -> bool:
    """True for a list/tuple of (P_k, 2) arrays (one per plane), False for one (P, 2) array."""
    if not isinstance(pairs, (list, tuple)):
        return False
    if len(pairs) == 0:
        return True
    first = pairs[0]
    return (first.ndim if isinstance(first, (torch.Tensor, np.ndarray)) else np.ndim(first)) == 2


def symmetry_loss(vertices: torch.Tensor, pairs) -> dict[str, torch.Tensor]:
    """Symmetry losses of docs/method.md §7 for ``vertices: (V, 3)`` and mirror ``pairs: (P, 2)``.

    ``pairs`` may also be a sequence of (P_k, 2) arrays, one per plane: the terms are then summed
    over the planes. Returns ``{"mid", "dir", "sym"}`` scalars with ``sym = mid + dir``:

    - ``mid = mean |n^T (m_ij - v_bar)|^2`` over all pairs (self-pairs included), ``m_ij`` the pair
      midpoints, ``v_bar`` their mean, ``n`` the normal of the plane fitted to the midpoints (smallest
      eigenvector of their covariance; differentiable, sign-free);
    - ``dir = mean (1 - |n^T d_ij| / |d_ij|)``, ``d_ij = v_i - v_j``, over the pairs with ``d_ij != 0``.

    Needs at least 3 midpoints for a plane; with fewer pairs (or none) the terms are 0 (still
    connected to the graph). Works for mesh vertices and auxiliary sphere centres alike.
    See notebooks/05_symmetry.ipynb.
    """
    if not isinstance(vertices, torch.Tensor):
        raise ConfigError(f"vertices must be a torch tensor, got {type(vertices).__name__}")
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ShapeError(f"vertices must be (V, 3), got {tuple(vertices.shape)}")
    if _is_pair_sequence(pairs):
        terms = [symmetry_loss(vertices, p) for p in pairs]
        zero = vertices.sum() * 0.0
        out = {k: sum((t[k] for t in terms), zero) for k in ("mid", "dir")}
        out["sym"] = out["mid"] + out["dir"]
        return out
    p = _as_pairs(pairs, vertices.shape[0], vertices.device)
    zero = vertices.sum() * 0.0
    if p.shape[0] < 3:
        return {"mid": zero, "dir": zero, "sym": zero}
    vi, vj = vertices[p[:, 0]], vertices[p[:, 1]]
    normal, centred = _plane_normal_of_midpoints(0.5 * (vi + vj))
    mid = (centred @ normal).square().mean()
    d = vi - vj
    length2 = d.square().sum(dim=1)
    valid = length2 > torch.finfo(vertices.dtype).tiny
    if bool(valid.any()):
        d = d[valid]
        cos = (d @ normal) / d.norm(dim=1)
        direction = (1.0 - cos.abs()).mean()
    else:
        direction = zero
    return {"mid": mid, "dir": direction, "sym": mid + direction}


def symmetry_planes(vertices, symmetry, references=None) -> list[SymmetryPlane]:
    """The planes of ``vertices: (V, 3)`` that the config's ``symmetry`` section
    (:class:`geostyle_lab.config.SymmetryConfig`) asks for: none when ``mode="off"``; those
    :func:`detect_symmetry` finds by ``symmetry_rule``, at most ``max_symmetry_planes``; with
    ``mode="auto"`` and ``symmetry_reference_iou`` set, only those the view-tagged ``references`` do not
    contradict (:func:`reference_mirror_agreement`; a dropped plane is reported with a warning), and
    the planes they cannot check as ``symmetry_unchecked`` says.
    ``mode="on"`` without a plane is an error."""
    if symmetry.mode == "off":
        return []
    planes = detect_symmetry(vertices, mode=symmetry.symmetry_rule, max_planes=symmetry.max_symmetry_planes)
    if symmetry.mode == "auto" and symmetry.symmetry_reference_iou is not None and planes:
        planes = _planes_the_references_keep(
            planes, references, symmetry.symmetry_reference_iou, symmetry.symmetry_unchecked
        )
    if symmetry.mode == "on" and not planes:
        raise GeoStyleError("symmetry=on but no reflective symmetry plane was found in the mesh")
    return planes


def _planes_the_references_keep(planes, references, min_iou: float, unchecked: str = "keep"):
    """The planes that the references do not contradict (silhouette IoU at least ``min_iou``).
    A plane no pair of reference views can check is kept (``unchecked="keep"``), dropped
    (``"drop"``), or dropped only when some checked plane was contradicted (``"follow"``)."""
    if getattr(references, "views", None) is None:
        return planes
    ious = reference_mirror_agreement(planes, references)
    contradicted = any(iou is not None and iou < min_iou for iou in ious)
    drop_unchecked = unchecked == "drop" or (unchecked == "follow" and contradicted)
    keep = []
    for plane, iou in zip(planes, ious):
        normal = np.round(plane.normal, 3).tolist()
        if iou is not None and iou < min_iou:
            warnings.warn(
                f"symmetry plane with normal {normal} dropped: the references are not "
                f"mirror-symmetric about it (silhouette IoU {iou:.2f} < symmetry_reference_iou={min_iou})",
                stacklevel=3,
            )
            continue
        if iou is None and drop_unchecked:
            why = "another plane is contradicted" if unchecked == "follow" else "symmetry_unchecked=drop"
            warnings.warn(
                f"symmetry plane with normal {normal} dropped: no pair of reference views can check it "
                f"and {why}",
                stacklevel=3,
            )
            continue
        keep.append(plane)
    return keep


def symmetry_excess(vertices: torch.Tensor, source: torch.Tensor, pairs) -> dict[str, torch.Tensor]:
    """The part of :func:`symmetry_loss` that exceeds the source's own (kit): per plane and term,
    ``relu(term(vertices) − term(source))``, ``source (V, 3)`` the undeformed vertices.

    A real mesh is rarely exactly symmetric: its mirror pairs are matched within a tolerance, so
    the plain loss is above 0 on the source and pulls every pair into exact alignment, which
    distorts the mesh. This form asks only that the deformed mesh be no less symmetric than the
    source. On an exactly symmetric source (term 0) it is the plain loss. Same returns as
    :func:`symmetry_loss`.
    """
    if _is_pair_sequence(pairs):
        terms = [symmetry_excess(vertices, source, p) for p in pairs]
        zero = vertices.sum() * 0.0
        out = {k: sum((t[k] for t in terms), zero) for k in ("mid", "dir")}
        out["sym"] = out["mid"] + out["dir"]
        return out
    now = symmetry_loss(vertices, pairs)
    with torch.no_grad():
        before = symmetry_loss(source.to(vertices), pairs)
    out = {k: torch.relu(now[k] - before[k]) for k in ("mid", "dir")}
    out["sym"] = out["mid"] + out["dir"]
    return out

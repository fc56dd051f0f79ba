"""Farthest point sampling and the auxiliary sphere mesh of the coarse stage (docs/method.md §6)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from geostyle_lab.errors import ConfigError, MeshError, ShapeError
from geostyle_lab.geometry.cage.inputs import as_labels, as_points

__all__ = ["AuxMesh", "aux_mesh_from_config", "build_aux_mesh", "farthest_point_sampling"]


def _sample_count(n: int, num_samples: int | None, ratio: float | None, default: int) -> int:
    if num_samples is not None and ratio is not None:
        raise ConfigError("give num_samples or ratio, not both")
    if ratio is not None:
        if not 0.0 < ratio <= 1.0:
            raise ConfigError(f"ratio must be in (0, 1], got {ratio}")
        return max(1, int(round(ratio * n)))
    k = min(default, n) if num_samples is None else int(num_samples)
    if not 1 <= k <= n:
        raise ConfigError(f"num_samples must be in [1, {n}], got {num_samples}")
    return k


def farthest_point_sampling(points, num_samples: int | None = None, *, ratio: float | None = None,
                            start: int | None = None, seed: int = 0):
    """Greedy farthest point sampling of ``points: (N, 3)`` (numpy or torch), O(N K) time, O(N) memory.

    The first sample is ``start`` (default: drawn from ``numpy.random.default_rng(seed)``); each next
    sample maximizes the Euclidean distance to the samples chosen so far (ties: lowest index).
    Give ``num_samples`` (K) or ``ratio`` (K = round(ratio N)); neither: K = min(N, 1000).

    Returns ``(K,)`` int64 indices: a numpy array for numpy input, a torch tensor on the input's
    device for torch input. See notebooks/04_parts_and_cages.ipynb.
    """
    is_torch = isinstance(points, torch.Tensor)
    pts = as_points(points, "points").detach()
    n = pts.shape[0]
    if n == 0:
        raise MeshError("points must not be empty")
    k = _sample_count(n, num_samples, ratio, 1000)
    first = int(np.random.default_rng(seed).integers(n)) if start is None else int(start)
    if not 0 <= first < n:
        raise ConfigError(f"start must be in [0, {n}), got {start}")
    index = torch.empty(k, dtype=torch.long, device=pts.device)
    index[0] = first
    nearest = (pts - pts[first]).square().sum(dim=1)  # squared distance to the chosen set
    for s in range(1, k):
        nxt = torch.argmax(nearest)
        index[s] = nxt
        nearest = torch.minimum(nearest, (pts - pts[nxt]).square().sum(dim=1))
    return index if is_torch else index.cpu().numpy()


def _planes_as_arrays(planes) -> list[tuple[np.ndarray, np.ndarray]]:
    """Mirror planes from SymmetryPlane-like objects (``.normal``, ``.point``), ``(normal, point)``
    tuples or bare normals (planes through the origin, the normalized-coordinates convention)."""
    out = []
    for plane in planes or ():
        if hasattr(plane, "normal"):
            normal, point = plane.normal, getattr(plane, "point", None)
        elif isinstance(plane, (tuple, list)) and len(plane) == 2 and np.ndim(plane[0]) == 1:
            normal, point = plane
        else:
            normal, point = plane, None
        normal = np.asarray(torch.as_tensor(normal).detach().cpu(), dtype=np.float64).reshape(-1)
        if normal.shape != (3,) or not np.linalg.norm(normal) > 0:
            raise ConfigError(f"a symmetry plane normal must be a non-zero (3,) vector, got {normal}")
        point = np.zeros(3) if point is None else np.asarray(
            torch.as_tensor(point).detach().cpu(), dtype=np.float64).reshape(3)
        out.append((normal / np.linalg.norm(normal), point))
    return out


def _reflect(points: np.ndarray, normal: np.ndarray, point: np.ndarray) -> np.ndarray:
    return points - 2.0 * ((points - point) @ normal)[:, None] * normal


def _unique_in_order(index: np.ndarray) -> np.ndarray:
    _, first = np.unique(index, return_index=True)
    return index[np.sort(first)]


@dataclass
class AuxMesh:
    """The auxiliary mesh: one small sphere (a shared template) per sampled vertex.

    Attributes:
        centres: (S, 3) source sphere centres (= ``vertices[indices]``).
        indices: (S,) int64 indices of the sampled source vertices.
        labels: (S,) int64 part label of each sample (its vertex's label).
        template_vertices: (Vs, 3) sphere template centred at the origin (already scaled to radius).
        template_faces: (Fs, 3) int64 template faces.
        radius: absolute sphere radius.
        pairs: one (P, 2) int64 tensor of sample-index mirror pairs per plane (``i <= j``, self-pairs
            for samples on the plane), for :func:`geostyle_lab.geometry.symmetry.symmetry_loss` on the
            centres (it sums over a list of planes).
    """

    centres: torch.Tensor
    indices: torch.Tensor
    labels: torch.Tensor
    template_vertices: torch.Tensor
    template_faces: torch.Tensor
    radius: float
    pairs: list[torch.Tensor] = field(default_factory=list)

    @property
    def num_samples(self) -> int:
        return int(self.centres.shape[0])

    def mesh_vertices(self, centres: torch.Tensor | None = None) -> torch.Tensor:
        """Vertices (S * Vs, 3) of the spheres around ``centres: (S, 3)`` (default: the source
        centres), sample-major; differentiable in ``centres``."""
        c = self.centres if centres is None else centres
        if c.ndim != 2 or c.shape != self.centres.shape:
            raise ShapeError(f"centres must be {tuple(self.centres.shape)}, got {tuple(c.shape)}")
        return (c[:, None, :] + self.template_vertices.to(c)[None]).reshape(-1, 3)

    @property
    def faces(self) -> torch.Tensor:
        """Faces (S * Fs, 3) int64 of the sphere union, matching :meth:`mesh_vertices`."""
        nv = self.template_vertices.shape[0]
        offsets = torch.arange(self.num_samples, device=self.template_faces.device) * nv
        return (self.template_faces[None] + offsets[:, None, None]).reshape(-1, 3)

    def centres_tensor(self, device=None, dtype=None) -> torch.Tensor:
        """The source centres (S, 3) on ``device`` / in ``dtype``."""
        return self.centres.to(device=device, dtype=dtype)

    def labels_tensor(self, device=None) -> torch.Tensor:
        """The sample part labels (S,) int64 on ``device``."""
        return self.labels.to(device=device)

    def faces_tensor(self, device=None) -> torch.Tensor:
        """:attr:`faces` on ``device``."""
        return self.faces.to(device=device)

    def symmetric_pairs(self, device=None) -> list[torch.Tensor]:
        """:attr:`pairs` (one (P, 2) tensor per plane) on ``device``."""
        return [p.to(device=device) for p in self.pairs]

    def set_centres(self, centres: torch.Tensor) -> None:
        """Replace the source centres (e.g. commit the cage motion before refitting the cages)."""
        if centres.shape != self.centres.shape:
            raise ShapeError(f"centres must be {tuple(self.centres.shape)}, got {tuple(centres.shape)}")
        self.centres = centres.detach().to(self.centres).clone()

    def to(self, device=None, dtype=None) -> AuxMesh:
        """A copy on ``device`` with float tensors cast to ``dtype``."""
        def move(t: torch.Tensor) -> torch.Tensor:
            return t.to(device=device, dtype=dtype if t.dtype.is_floating_point else None)

        return AuxMesh(move(self.centres), move(self.indices), move(self.labels),
                       move(self.template_vertices), move(self.template_faces), self.radius,
                       [move(p) for p in self.pairs])


def build_aux_mesh(vertices, vertex_labels=None, num_samples: int | None = None, ratio: float | None = None,
                   radius: float = 0.03, subdivisions: int = 0, planes: Sequence | None = None,
                   seed: int = 0, *, device=None, dtype=None) -> AuxMesh:
    """Auxiliary sphere mesh of ``vertices: (V, 3)`` with ``vertex_labels: (V,)`` (None: one part).

    Samples ``num_samples`` vertices (or ``ratio`` V; neither: min(V, 1000), a kit default — the
    paper gives no count) by :func:`farthest_point_sampling` from a start drawn with
    ``seed``. With mirror ``planes`` (SymmetryPlane objects, ``(normal, point)`` tuples, or bare
    normals meaning planes through the origin) every sample's mirror image is snapped to its
    nearest vertex and added (repeated over the planes, so the set is closed under them), duplicates
    dropped, so S >= K. Sphere: icosphere of ``subdivisions`` (official: 0, 12 vertices) with
    ``radius`` in units of the half bounding-box diagonal (official: 0.03 of the normalized mesh,
    whose half-diagonal is 1; so in normalized coordinates the radius is absolute).

    Tensors follow the input (torch in keeps device and dtype; numpy in gives float64 CPU tensors)
    unless ``device`` / ``dtype`` are given. Render it with
    ``renderer(aux.mesh_vertices(centres), aux.faces, views)``.
    See notebooks/04_parts_and_cages.ipynb.
    """
    verts = as_points(vertices)
    verts = verts.to(device=device or verts.device, dtype=dtype or verts.dtype)
    labels = as_labels(vertex_labels, verts.shape[0], verts.device)
    if radius <= 0:
        raise ConfigError(f"radius must be > 0, got {radius}")
    if subdivisions < 0:
        raise ConfigError(f"subdivisions must be >= 0, got {subdivisions}")
    v_np = verts.detach().cpu().double().numpy()
    index = np.asarray(farthest_point_sampling(v_np, num_samples, ratio=ratio, seed=seed))
    plane_list = _planes_as_arrays(planes)
    if plane_list:
        tree = cKDTree(v_np)
        for normal, point in plane_list:
            _, partner = tree.query(_reflect(v_np[index], normal, point))
            index = _unique_in_order(np.concatenate([index, partner]))
    centres_np = v_np[index]
    pairs = []
    if plane_list:
        centre_tree = cKDTree(centres_np)
        for normal, point in plane_list:
            _, j = centre_tree.query(_reflect(centres_np, normal, point))
            i = np.arange(len(index))
            lo, hi = np.minimum(i, j), np.maximum(i, j)
            keys = np.unique(lo * len(index) + hi)
            pairs.append(torch.as_tensor(np.stack([keys // len(index), keys % len(index)], 1),
                                         dtype=torch.long, device=verts.device))
    lo, hi = v_np.min(axis=0), v_np.max(axis=0)
    half_diag = 0.5 * float(np.linalg.norm(hi - lo)) or 1.0
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    idx_t = torch.as_tensor(index, dtype=torch.long, device=verts.device)
    return AuxMesh(
        centres=verts.detach()[idx_t].clone(),
        indices=idx_t,
        labels=labels[idx_t],
        template_vertices=torch.as_tensor(np.asarray(sphere.vertices) * radius * half_diag,
                                          dtype=verts.dtype, device=verts.device),
        template_faces=torch.as_tensor(np.asarray(sphere.faces), dtype=torch.long, device=verts.device),
        radius=radius * half_diag,
        pairs=pairs,
    )


def aux_mesh_from_config(vertices, vertex_labels, cages, *, diagonal: float = 2.0,
                         planes: Sequence | None = None, seed: int = 0, device=None, dtype=None) -> AuxMesh:
    """The auxiliary mesh of ``vertices: (V, 3)`` (normalized, bounding-box diagonal ``diagonal``) that
    the config's ``cages`` section (:class:`geostyle_lab.config.CageConfig`) describes: ``aux_samples``
    spheres (or ``aux_sampling_ratio`` × V) of ``aux_subdivisions``, radius ``aux_radius`` in the
    normalized units of the run (:func:`build_aux_mesh` scales its radius by the half-diagonal)."""
    v = len(vertices)
    ratio = cages.aux_sampling_ratio
    count = min(cages.aux_samples, v) if ratio is None else min(max(int(v * ratio), 1), v)
    return build_aux_mesh(vertices, vertex_labels, num_samples=count,
                          radius=cages.aux_radius / (0.5 * diagonal), subdivisions=cages.aux_subdivisions,
                          planes=planes, seed=seed, device=device, dtype=dtype)

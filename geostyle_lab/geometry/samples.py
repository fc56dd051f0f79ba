"""Procedural sample meshes with ground-truth part labels: a table, a quadruped, a humanoid.

Every sample is ONE closed, oriented 2-manifold triangle mesh (genus 0) built offline and
deterministically as the boolean union (manifold3d) of per-part primitives — capsules,
ellipsoids and boxes, each tessellated with roughly uniform triangles of edge length ``L``
*before* the union. manifold3d tracks which input mesh every output triangle comes from
(``Manifold.original_id`` of each primitive, ``Mesh64.run_original_id`` / ``run_index`` of the
result), which gives the per-face ground-truth part labels.

Symmetry is exact by construction: only the half (the quarter for the table) on the positive
side of each symmetry plane is built, cut at the plane with ``trim_by_plane``, and glued to its
mirror image along the cut (the cap triangles of the cut are dropped and the seam vertices are
shared). A lateral part that is mirrored gets its partner's label (left leg <-> right leg).

Conventions (as everywhere in the kit): Y is up, the figures face +Z, legs point along -Y. "Left"
is the figure's own left, i.e. +X for a figure that faces +Z; "front" is +Z. Samples are returned
in normalized coordinates (bounding-box centre at the origin, bounding-box diagonal 2), so the
symmetry planes pass through the origin and ``symmetry_normals`` fully describes them.

>>> from geostyle_lab.geometry.samples import list_samples, load_sample
>>> sample = load_sample("quadruped_giraffe")      # or load_sample("quadruped", neck_length=1.0)
>>> sample.mesh.faces.shape, sample.part_names[:3]  # doctest: +SKIP
((9020, 3), ['body', 'neck', 'head'])

Proportions are parameters of the builders (:func:`make_table`, :func:`make_quadruped`,
:func:`make_humanoid`); the named variants in :func:`list_samples` are presets of them, and
``load_sample(name, **params)`` overrides a preset. Builds are cached in memory
(``functools.lru_cache`` keyed on the name and the parameters); ``load_sample`` returns fresh
copies, so callers may modify what they get. The named variants with their preset parameters are
read from files shipped in the package (``geostyle_lab/data/samples/<name>.npz``, written by
``tools/make_samples.py``), so they are the same whatever manifold3d release is installed; other
parameters run the generator. Write a sample to disk with
``geostyle_lab.geometry.io.save_mesh``.

See notebooks/00_quickstart.ipynb and notebooks/04_parts_and_cages.ipynb.
"""

from __future__ import annotations

import functools
import inspect
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import manifold3d
import numpy as np

from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.io import load_mesh
from geostyle_lab.geometry.mesh import Mesh, normalize

if TYPE_CHECKING:
    from geostyle_lab.geometry.mesh import Mesh

__all__ = [
    "Sample",
    "list_samples",
    "load_sample",
    "make_humanoid",
    "make_quadruped",
    "make_table",
    "sample_parameters",
    "sample_path",
]

#: Number of triangles the edge length is chosen for (the union removes some; results stay in 2k-20k).
TARGET_FACES = 9000
#: The TARGET_FACES the shipped files were built with (another value builds procedurally).
_SHIPPED_TARGET_FACES = 9000


@dataclass(eq=False)
class Sample:
    """A procedural sample: mesh in normalized coordinates plus its ground-truth parts.

    Attributes:
        name: sample name (one of :func:`list_samples`).
        mesh: :class:`geostyle_lab.geometry.mesh.Mesh` (vertices (V, 3) float64, faces (F, 3) int64).
        face_labels: (F,) int64 ground-truth part of every face, values 0..K-1.
        part_names: K names, ``part_names[face_labels[i]]`` is the part of face i.
        symmetry_normals: unit normals (3,) of the reflection planes through the origin under
            which the mesh (and its labelling, up to swapping left/right parts) is symmetric.
        params: the builder parameters the sample was made with.
    """

    name: str
    mesh: Mesh
    face_labels: np.ndarray
    part_names: list[str]
    symmetry_normals: list[np.ndarray]
    params: dict = field(default_factory=dict)

    @property
    def num_parts(self) -> int:
        return len(self.part_names)


@dataclass(frozen=True)
class _Shape:
    """Raw builder output (world units, before normalization)."""

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    face_labels: np.ndarray  # (F,) int64
    part_names: tuple[str, ...]
    symmetry_normals: tuple[tuple[float, float, float], ...]


# ---------------------------------------------------------------------------------------------
# primitives: surfaces of revolution with uniform rings, and refined boxes
# ---------------------------------------------------------------------------------------------


def _ring_strip(lower: np.ndarray, theta_lower: np.ndarray, upper: np.ndarray, theta_upper: np.ndarray):
    """Triangles zipping a lower ring to an upper ring by angle; outward normals for +z axis.

    ``lower``/``upper``: vertex indices of the rings; ``theta_*``: their increasing angles, each
    spanning less than one turn. Returns (n_lower + n_upper, 3) int64 triangles.
    """
    n_a, n_b = len(lower), len(upper)
    step_b = 2.0 * math.pi / n_b
    # start at the upper vertex j at or before the first lower vertex (angle unwrapped, may be < 0)
    j = int(math.floor((theta_lower[0] - theta_upper[0]) / step_b + 1e-9))
    j0 = j % n_b
    base_b = theta_upper[0] + j * step_b
    ev_a = theta_lower[0] + 2.0 * math.pi * np.arange(1, n_a + 1) / n_a
    ev_b = base_b + step_b * np.arange(1, n_b + 1)
    angles = np.concatenate([ev_a, ev_b])
    is_a = np.concatenate([np.ones(n_a, bool), np.zeros(n_b, bool)])
    order = np.lexsort((~is_a, angles))  # by angle, lower ring first on ties
    is_a = is_a[order]
    i = np.cumsum(is_a) - is_a  # lower-ring advances before this event
    j = np.cumsum(~is_a) - ~is_a
    a0 = lower[i % n_a]
    a1 = lower[(i + 1) % n_a]
    b0 = upper[(j0 + j) % n_b]
    b1 = upper[(j0 + j + 1) % n_b]
    return np.where(is_a[:, None], np.stack([a0, a1, b0], 1), np.stack([a0, b1, b0], 1))


def _revolution(rho: np.ndarray, z: np.ndarray, edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface of revolution about +z from a dense profile, pole to pole.

    ``rho``/``z``: (P,) profile from the bottom pole (rho=0) to the top pole (rho=0). Vertices
    are placed at uniform arc length (spacing ~ edge * sqrt(3)/2) on rings of ~ edge spacing,
    alternate rings rotated half a step, so triangles are close to equilateral.
    """
    seg = np.hypot(np.diff(rho), np.diff(z))
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n_rows = max(2, int(round(s[-1] / (edge * math.sqrt(3.0) / 2.0))))
    t = np.linspace(0.0, s[-1], n_rows + 1)
    r_k = np.interp(t, s, rho)
    z_k = np.interp(t, s, z)
    verts = [np.array([[0.0, 0.0, z_k[0]]])]
    rings, thetas = [], []
    count = 1
    for k in range(1, n_rows):
        n = max(3, int(round(2.0 * math.pi * r_k[k] / edge)))
        theta = (np.arange(n) + 0.5 * (k % 2)) * (2.0 * math.pi / n)
        verts.append(np.stack([r_k[k] * np.cos(theta), r_k[k] * np.sin(theta), np.full(n, z_k[k])], 1))
        rings.append(np.arange(count, count + n))
        thetas.append(theta)
        count += n
    verts.append(np.array([[0.0, 0.0, z_k[-1]]]))
    top = count
    tris = []
    first = rings[0]
    tris.append(np.stack([np.zeros(len(first), np.int64), np.roll(first, -1), first], 1))
    for k in range(len(rings) - 1):
        tris.append(_ring_strip(rings[k], thetas[k], rings[k + 1], thetas[k + 1]))
    last = rings[-1]
    tris.append(np.stack([last, np.roll(last, -1), np.full(len(last), top, np.int64)], 1))
    return np.concatenate(verts), np.concatenate(tris).astype(np.int64)


def _capsule_profile(length: float, radius: float, n: int = 721) -> tuple[np.ndarray, np.ndarray]:
    """Capsule profile: sphere centres at z=0 and z=length."""
    phi = np.linspace(-0.5 * math.pi, 0.0, n)
    rho = np.concatenate([radius * np.cos(phi), radius * np.cos(phi[::-1])])
    z = np.concatenate([radius * np.sin(phi), length + radius * np.sin(-phi[::-1])])
    rho[0] = rho[-1] = 0.0
    return rho, z


def _ellipsoid_profile(half_length: float, radius: float, n: int = 1441) -> tuple[np.ndarray, np.ndarray]:
    """Spheroid profile centred at z=0 with semi-axis half_length along z."""
    phi = np.linspace(-0.5 * math.pi, 0.5 * math.pi, n)
    rho = radius * np.cos(phi)
    rho[0] = rho[-1] = 0.0
    return rho, half_length * np.sin(phi)


def _frame(direction: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) taking +z to the unit vector ``direction`` (Rodrigues, deterministic roll)."""
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    c = d[2]
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.array([-d[1], d[0], 0.0])  # z x d
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


@dataclass(frozen=True)
class _Primitive:
    part: str
    vertices: np.ndarray
    faces: np.ndarray


def _capsule(part: str, a, b, radius: float, edge: float) -> _Primitive:
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    length = float(np.linalg.norm(b - a))
    v, f = _revolution(*_capsule_profile(length, radius), edge)
    return _Primitive(part, v @ _frame(b - a).T + a, f)


def _ellipsoid(part: str, center, axis, half_length: float, radius: float, edge: float) -> _Primitive:
    v, f = _revolution(*_ellipsoid_profile(half_length, radius), edge)
    return _Primitive(part, v @ _frame(np.asarray(axis, np.float64)).T + np.asarray(center, np.float64), f)


def _box(part: str, center, size, edge: float) -> _Primitive:
    """Axis-aligned box (sharp convex edges), refined by manifold3d to edges of about ``edge``."""
    size = np.asarray(size, np.float64)
    cube = manifold3d.Manifold.cube(tuple(size), True).refine_to_length(edge)
    mesh = cube.to_mesh64()
    v = np.asarray(mesh.vert_properties)[:, :3] + np.asarray(center, np.float64)
    return _Primitive(part, v, np.asarray(mesh.tri_verts).astype(np.int64))


def _capsule_area(length: float, radius: float) -> float:
    return 4.0 * math.pi * radius**2 + 2.0 * math.pi * radius * length


def _edge_for(area: float) -> float:
    """Edge length giving ~TARGET_FACES equilateral triangles over ``area``."""
    return math.sqrt(area / (TARGET_FACES * math.sqrt(3.0) / 4.0))


# ---------------------------------------------------------------------------------------------
# union, cut at the symmetry planes, mirror and glue
# ---------------------------------------------------------------------------------------------


def _union_half(primitives: list[_Primitive], planes: tuple[int, ...], edge: float):
    """Union the primitives and keep the part on the positive side of each axis plane in ``planes``.

    Returns vertices (V, 3), faces (F, 3) with the cut caps removed (open along the planes,
    seam coordinates snapped to exactly 0) and the primitive index of every face.
    """
    solids, ids = [], []
    for prim in primitives:
        mesh = manifold3d.Mesh64(
            np.ascontiguousarray(prim.vertices, np.float64), np.ascontiguousarray(prim.faces, np.uint64)
        )
        solid = manifold3d.Manifold(mesh).as_original()  # a fresh originalID to trace its triangles
        if solid.status() != manifold3d.Error.NoError:  # pragma: no cover - construction bug
            raise RuntimeError(f"primitive {prim.part!r} is not a manifold: {solid.status()}")
        solids.append(solid)
        ids.append(solid.original_id())
    union = manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add)
    for axis in planes:
        normal = [0.0, 0.0, 0.0]
        normal[axis] = 1.0
        union = union.trim_by_plane(tuple(normal), 0.0)
    if planes:
        # the cut merges collinear seam vertices of flat faces into long edges; split those again
        union = union.refine_to_length(2.0 * edge)
    out = union.to_mesh64()
    v = np.array(out.vert_properties, dtype=np.float64)[:, :3]
    f = np.asarray(out.tri_verts).astype(np.int64)
    run_index = np.asarray(out.run_index, dtype=np.int64) // 3
    run_id = np.asarray(out.run_original_id, dtype=np.int64)
    lookup = {oid: k for k, oid in enumerate(ids)}
    prim_of_run = np.array([lookup.get(int(i), -1) for i in run_id], np.int64)  # -1: a cut's cap
    prim_of_face = np.repeat(prim_of_run, np.diff(run_index))
    cap = prim_of_face < 0
    if planes:
        extent = float(np.linalg.norm(v.max(0) - v.min(0)))
        on_cap = np.unique(f[cap])
        for axis in planes:
            seam = on_cap[np.abs(v[on_cap, axis]) <= 1e-9 * extent]
            v[seam, axis] = 0.0
    elif cap.any():  # pragma: no cover - manifold3d lost the provenance of some triangles
        raise RuntimeError("boolean union produced triangles of unknown origin")
    return v, f[~cap], prim_of_face[~cap]


def _mirror_glue(v: np.ndarray, f: np.ndarray, labels: np.ndarray, axis: int, swap: np.ndarray):
    """Glue the open half mesh to its mirror image across the plane ``x[axis] = 0``.

    Vertices exactly on the plane are shared; mirrored faces are reversed (orientation) and get
    the labels ``swap[labels]``.
    """
    n = len(v)
    mirrored = v.copy()
    mirrored[:, axis] *= -1.0
    on_plane = v[:, axis] == 0.0
    index = np.arange(n, 2 * n)
    index[on_plane] = np.flatnonzero(on_plane)
    faces = np.concatenate([f, index[f[:, ::-1]]])
    verts = np.concatenate([v, mirrored])
    used = np.zeros(2 * n, bool)
    used[faces] = True
    remap = np.cumsum(used) - 1
    return verts[used], remap[faces], np.concatenate([labels, swap[labels]])


def _assemble(
    primitives: list[_Primitive],
    part_names: tuple[str, ...],
    mirror_pairs: dict[int, tuple[tuple[str, str], ...]],
    planes: tuple[int, ...],
    edge: float,
) -> _Shape:
    """Union + symmetrize; ``mirror_pairs[axis]`` lists (part, mirrored part) name pairs."""
    v, f, prim_of_face = _union_half(primitives, planes, edge)
    label_of_prim = np.array([part_names.index(p.part) for p in primitives], np.int64)
    labels = label_of_prim[prim_of_face]
    for prim in primitives:
        if not (labels == part_names.index(prim.part)).any():
            raise ConfigError(f"these proportions hide the part {prim.part!r} inside the others")
    for axis in reversed(planes):  # glue the last cut first: quarter -> half -> whole
        swap = np.arange(len(part_names))
        for a, b in mirror_pairs.get(axis, ()):
            swap[part_names.index(a)] = part_names.index(b)
            swap[part_names.index(b)] = part_names.index(a)
        v, f, labels = _mirror_glue(v, f, labels, axis, swap)
    normals = []
    for axis in planes:
        n = [0.0, 0.0, 0.0]
        n[axis] = 1.0
        normals.append(tuple(n))
    for arr in (v, f, labels):
        arr.flags.writeable = False
    return _Shape(v, f, labels, part_names, tuple(normals))


def _positive(**values: float) -> None:
    for key, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ConfigError(f"sample parameter {key} must be a positive number, got {value!r}")


# ---------------------------------------------------------------------------------------------
# the three shapes
# ---------------------------------------------------------------------------------------------

TABLE_PARTS = ("top", "leg_front_left", "leg_front_right", "leg_back_left", "leg_back_right")


def _table_shape(
    *,
    leg_length: float = 0.8,
    top_width: float = 1.4,
    top_depth: float = 0.9,
    top_thickness: float = 0.08,
    leg_radius: float = 0.05,
    leg_inset: float = 0.12,
) -> _Shape:
    """Rectangular table: a box top (width along X, depth along Z) on four capsule legs.

    ``leg_length`` is the visible leg length under the top; the legs stand on y=0. Symmetric
    under the planes x=0 and z=0. Parts: ``TABLE_PARTS``.
    """
    _positive(
        leg_length=leg_length, top_width=top_width, top_depth=top_depth, top_thickness=top_thickness,
        leg_radius=leg_radius, leg_inset=leg_inset,
    )
    if leg_radius >= 0.9 * top_thickness:
        raise ConfigError(f"leg_radius ({leg_radius}) must be below 0.9 * top_thickness ({top_thickness})")
    if leg_inset + leg_radius >= 0.5 * min(top_width, top_depth):
        raise ConfigError("leg_inset + leg_radius must be below half of min(top_width, top_depth)")
    area = 2 * (top_width * top_depth + top_thickness * (top_width + top_depth)) + 4 * _capsule_area(
        leg_length, leg_radius
    )
    edge = _edge_for(area)
    x = 0.5 * top_width - leg_inset
    z = 0.5 * top_depth - leg_inset
    prims = [
        # the quarter x >= 0, z >= 0: the top and the front-left leg (+X is the table's left, +Z its front)
        _box("top", (0, leg_length + 0.5 * top_thickness, 0), (top_width, top_thickness, top_depth), edge),
        _capsule("leg_front_left", (x, leg_radius, z), (x, leg_length, z), leg_radius, edge),
    ]
    pairs = {
        0: (("leg_front_left", "leg_front_right"), ("leg_back_left", "leg_back_right")),
        2: (("leg_front_left", "leg_back_left"), ("leg_front_right", "leg_back_right")),
    }
    return _assemble(prims, TABLE_PARTS, pairs, planes=(0, 2), edge=edge)


QUADRUPED_PARTS = (
    "body", "neck", "head", "tail", "leg_front_left", "leg_front_right", "leg_back_left", "leg_back_right",
)


def _quadruped_shape(
    *,
    leg_length: float = 0.6,
    neck_length: float = 0.45,
    body_length: float = 1.1,
    body_radius: float = 0.25,
    leg_radius: float = 0.075,
    neck_radius: float = 0.085,
    neck_angle: float = 45.0,
    head_length: float = 0.3,
    head_radius: float = 0.11,
    tail_length: float = 0.35,
    tail_radius: float = 0.04,
) -> _Shape:
    """Four-legged animal-like figure facing +Z: capsule body, legs, neck and tail, ellipsoid head.

    ``leg_length``: visible length under the body; ``neck_length``: visible neck length;
    ``neck_angle``: degrees between the neck and the vertical (0 = straight up);
    ``body_length``: distance between the centres of the body's end caps. Symmetric under x=0.
    Parts: ``QUADRUPED_PARTS``.
    """
    _positive(
        leg_length=leg_length, neck_length=neck_length, body_length=body_length, body_radius=body_radius,
        leg_radius=leg_radius, neck_radius=neck_radius, head_length=head_length, head_radius=head_radius,
        tail_length=tail_length, tail_radius=tail_radius,
    )
    if not 0.0 <= neck_angle <= 80.0:
        raise ConfigError(f"neck_angle must be in [0, 80] degrees, got {neck_angle}")
    if max(leg_radius / 0.4, neck_radius / 0.6, tail_radius / 0.5) >= body_radius:
        raise ConfigError("leg_radius, neck_radius and tail_radius must be well below body_radius")
    if neck_radius >= head_radius:
        raise ConfigError(f"neck_radius ({neck_radius}) must be below head_radius ({head_radius})")
    area = (
        _capsule_area(body_length, body_radius)
        + 4 * _capsule_area(leg_length + body_radius, leg_radius)
        + _capsule_area(neck_length + body_radius, neck_radius)
        + 4 * math.pi * head_radius * max(head_radius, 0.5 * head_length)
        + _capsule_area(tail_length + body_radius, tail_radius)
    )
    edge = _edge_for(area)
    y_body = leg_length + body_radius
    z_leg = 0.5 * body_length - 0.5 * body_radius
    x_leg = 0.5 * body_radius
    a = math.radians(neck_angle)
    neck_dir = np.array([0.0, math.cos(a), math.sin(a)])
    neck_start = np.array([0.0, y_body + 0.3 * body_radius, 0.5 * body_length])
    neck_end = neck_start + (neck_length + 0.7 * body_radius) * neck_dir
    head_dir = np.array([0.0, -0.35, 1.0])
    head_dir /= np.linalg.norm(head_dir)
    head_centre = neck_end + (0.5 * head_length - 0.5 * head_radius) * head_dir
    tail_dir = np.array([0.0, 0.6, -1.0])
    tail_dir /= np.linalg.norm(tail_dir)
    tail_start = np.array([0.0, y_body + 0.2 * body_radius, -0.5 * body_length])
    tail_end = tail_start + (tail_length + 0.8 * body_radius) * tail_dir
    prims = [
        _capsule("body", (0, y_body, -0.5 * body_length), (0, y_body, 0.5 * body_length), body_radius, edge),
        _capsule("neck", neck_start, neck_end, neck_radius, edge),
        _ellipsoid("head", head_centre, head_dir, 0.5 * head_length + 0.5 * head_radius, head_radius, edge),
        _capsule("tail", tail_start, tail_end, tail_radius, edge),
        _capsule("leg_front_left", (x_leg, leg_radius, z_leg), (x_leg, y_body, z_leg), leg_radius, edge),
        _capsule("leg_back_left", (x_leg, leg_radius, -z_leg), (x_leg, y_body, -z_leg), leg_radius, edge),
    ]
    pairs = {0: (("leg_front_left", "leg_front_right"), ("leg_back_left", "leg_back_right"))}
    return _assemble(prims, QUADRUPED_PARTS, pairs, planes=(0,), edge=edge)


HUMANOID_PARTS = ("torso", "head", "arm_left", "arm_right", "leg_left", "leg_right")


def _humanoid_shape(
    *,
    arm_length: float = 0.6,
    leg_length: float = 0.75,
    torso_length: float = 0.5,
    torso_radius: float = 0.19,
    head_radius: float = 0.13,
    arm_radius: float = 0.05,
    leg_radius: float = 0.07,
    arm_angle: float = 25.0,
) -> _Shape:
    """Humanoid-like figure facing +Z (arms reach slightly forward): capsule torso, limbs, round head.

    ``arm_length``/``leg_length``: visible limb lengths; ``torso_length``: distance between the
    torso's cap centres; ``arm_angle``: degrees between the arms and the vertical. Symmetric
    under x=0. Parts: ``HUMANOID_PARTS``.
    """
    _positive(
        arm_length=arm_length, leg_length=leg_length, torso_length=torso_length, torso_radius=torso_radius,
        head_radius=head_radius, arm_radius=arm_radius, leg_radius=leg_radius, arm_angle=arm_angle,
    )
    if arm_angle > 80.0:
        raise ConfigError(f"arm_angle must be in (0, 80] degrees, got {arm_angle}")
    if leg_radius >= 0.45 * torso_radius or arm_radius >= 0.45 * torso_radius:
        raise ConfigError("leg_radius and arm_radius must be below 0.45 * torso_radius")
    area = (
        _capsule_area(torso_length, torso_radius)
        + 2 * _capsule_area(arm_length + torso_radius, arm_radius)
        + 2 * _capsule_area(leg_length + torso_radius, leg_radius)
        + 4 * math.pi * head_radius**2
    )
    edge = _edge_for(area)
    x_hip = 0.5 * torso_radius
    y_hip = leg_length + 0.8 * torso_radius
    y_shoulder = y_hip + torso_length
    a = math.radians(arm_angle)
    arm_dir = np.array([math.sin(a), -math.cos(a), 0.25])
    arm_dir /= np.linalg.norm(arm_dir)
    shoulder = np.array([0.5 * torso_radius, y_shoulder, 0.0])
    hand = shoulder + (arm_length + 0.6 * torso_radius) * arm_dir
    head_centre = (0.0, y_shoulder + torso_radius + 0.6 * head_radius, 0.0)
    prims = [
        _capsule("torso", (0.0, y_hip, 0.0), (0.0, y_shoulder, 0.0), torso_radius, edge),
        _ellipsoid("head", head_centre, (0.0, 1.0, 0.0), head_radius, head_radius, edge),
        _capsule("arm_left", shoulder, hand, arm_radius, edge),
        _capsule("leg_left", (x_hip, leg_radius, 0.0), (x_hip, y_hip, 0.0), leg_radius, edge),
    ]
    pairs = {0: (("arm_left", "arm_right"), ("leg_left", "leg_right"))}
    return _assemble(prims, HUMANOID_PARTS, pairs, planes=(0,), edge=edge)


# ---------------------------------------------------------------------------------------------
# registry
# ---------------------------------------------------------------------------------------------

_VARIANTS: dict[str, tuple[Callable[..., _Shape], dict]] = {
    "table": (_table_shape, {}),
    "table_tall": (_table_shape, {"leg_length": 1.5, "top_width": 1.0, "top_depth": 0.8}),
    "quadruped": (_quadruped_shape, {}),
    "quadruped_giraffe": (
        _quadruped_shape,
        {"leg_length": 1.2, "neck_length": 1.1, "neck_angle": 22.0, "body_length": 0.9, "head_length": 0.34},
    ),
    "humanoid": (_humanoid_shape, {}),
    "humanoid_long_arms": (_humanoid_shape, {"arm_length": 1.0, "arm_angle": 18.0}),
}


def list_samples() -> list[str]:
    """Names accepted by :func:`load_sample`."""
    return list(_VARIANTS)


def sample_parameters(name: str) -> dict:
    """The builder parameters (defaults with the preset of ``name`` applied) of a sample."""
    builder, preset = _lookup(name)
    defaults = {
        k: p.default for k, p in inspect.signature(builder).parameters.items() if p.kind is p.KEYWORD_ONLY
    }
    return {**defaults, **preset}


def _lookup(name: str):
    if name not in _VARIANTS:
        raise ConfigError(f"unknown sample {name!r}; available: {', '.join(_VARIANTS)}")
    return _VARIANTS[name]


#: The prefix that names a bundled sample where a mesh file is expected (``sample:table``).
SAMPLE_PREFIX = "sample:"


def sample_name(spec) -> str | None:
    """The NAME of a mesh argument ``"sample:NAME"``, or None for anything else (a file path).

    Every mesh argument that may name a sample is parsed here (the CLI commands, batch manifests,
    style meshes of the reference renderer). An unknown NAME raises :class:`ConfigError` listing the samples.
    """
    if not isinstance(spec, str) or not spec.startswith(SAMPLE_PREFIX):
        return None
    name = spec[len(SAMPLE_PREFIX):]
    _lookup(name)
    return name


def load_source_mesh(spec) -> tuple[Mesh, np.ndarray | None]:
    """The mesh named by ``spec``: a mesh file (:func:`geostyle_lab.geometry.io.load_mesh`; labels None) or
    ``sample:NAME`` (:func:`load_sample`; with its ground-truth per-face part labels)."""

    name = sample_name(spec)
    if name is not None:
        sample = load_sample(name)
        return sample.mesh, sample.face_labels
    return load_mesh(spec), None


#: Folder of the shipped sample files (``<name>.npz``), written by ``tools/make_samples.py``.
SAMPLES_DIR = Path(__file__).parents[1] / "data" / "samples"


def sample_path(name: str) -> Path:
    """The shipped file of the named sample (its preset parameters), ``<SAMPLES_DIR>/<name>.npz``."""
    _lookup(name)
    return SAMPLES_DIR / f"{name}.npz"


def save_shape_file(path: str | Path, shape: _Shape, params: dict) -> Path:
    """Write a built shape as the shipped ``.npz`` format (vertices float64, faces int32, labels int16)."""
    path = Path(path)
    np.savez_compressed(
        path,
        vertices=np.asarray(shape.vertices, np.float64),
        faces=np.asarray(shape.faces, np.int32),
        face_labels=np.asarray(shape.face_labels, np.int16),
        part_names=np.array(shape.part_names, dtype=str),
        symmetry_normals=np.asarray(shape.symmetry_normals, np.float64).reshape(-1, 3),
        params=np.array(json.dumps(params, sort_keys=True)),
    )
    return path


def _read_shape_file(path: Path) -> _Shape:
    try:
        with np.load(path, allow_pickle=False) as data:
            return _Shape(
                vertices=np.array(data["vertices"], np.float64),
                faces=np.array(data["faces"], np.int64),
                face_labels=np.array(data["face_labels"], np.int64),
                part_names=tuple(str(n) for n in data["part_names"]),
                symmetry_normals=tuple(tuple(float(x) for x in n) for n in data["symmetry_normals"]),
            )
    except (OSError, KeyError, ValueError) as exc:
        raise ConfigError(f"{path}: not a readable sample file ({exc})") from None


def build_shape(name: str, **params: float) -> _Shape:
    """Build a sample with the procedural generator (needs manifold3d), in world units."""
    builder, _ = _lookup(name)
    return builder(**params)


@functools.lru_cache(maxsize=32)
def _build(name: str, params: tuple[tuple[str, float], ...]) -> _Shape:
    """The shipped file when ``params`` are the preset's, else a fresh procedural build.

    The named samples ship as files so that they do not change with manifold3d's release
    (a new release re-triangulates the booleans); other parameters need the generator.
    """
    path = SAMPLES_DIR / f"{name}.npz"
    preset = {k: float(v) for k, v in sample_parameters(name).items()}
    if path.is_file() and TARGET_FACES == _SHIPPED_TARGET_FACES and dict(params) == preset:
        return _read_shape_file(path)
    return build_shape(name, **dict(params))


def load_sample(name: str, **params: float) -> Sample:
    """Build (or fetch from the in-memory cache) the sample ``name``, in normalized coordinates.

    ``params`` override the variant's preset (see :func:`sample_parameters`). Unknown names or
    parameters raise :class:`~geostyle_lab.errors.ConfigError` listing the valid ones.
    Returns a :class:`Sample` whose arrays are fresh copies.
    """

    full = sample_parameters(name)
    unknown = sorted(set(params) - set(full))
    if unknown:
        raise ConfigError(
            f"unknown parameter(s) {', '.join(unknown)} for sample {name!r}; valid: {', '.join(sorted(full))}"
        )
    for key, value in params.items():
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise ConfigError(f"sample parameter {key} must be a number, got {value!r}")
    full.update(params)
    shape = _build(name, tuple(sorted((k, float(v)) for k, v in full.items())))
    vertices, _ = normalize(np.array(shape.vertices, dtype=np.float64))
    mesh = Mesh(vertices=np.asarray(vertices, np.float64), faces=np.array(shape.faces, dtype=np.int64))
    return Sample(
        name=name,
        mesh=mesh,
        face_labels=np.array(shape.face_labels, dtype=np.int64),
        part_names=list(shape.part_names),
        symmetry_normals=[np.array(n, dtype=np.float64) for n in shape.symmetry_normals],
        params=full,
    )


def _maker(name: str, shape_fn: Callable[..., _Shape]) -> Callable[..., Sample]:
    """Public builder ``make_<name>(**params) -> Sample`` with the signature of ``shape_fn``."""

    def make(**params: float) -> Sample:
        return load_sample(name, **params)

    make.__name__ = make.__qualname__ = f"make_{name}"
    make.__signature__ = inspect.signature(shape_fn).replace(return_annotation="Sample")
    make.__doc__ = (
        f"{shape_fn.__doc__.rstrip()}\n\n    Returns a :class:`Sample` in normalized coordinates,"
        f" the same as\n    ``load_sample({name!r}, **params)`` (cached build, fresh copies).\n"
    )
    return make


make_table = _maker("table", _table_shape)
make_quadruped = _maker("quadruped", _quadruped_shape)
make_humanoid = _maker("humanoid", _humanoid_shape)

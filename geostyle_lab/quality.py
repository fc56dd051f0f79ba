"""Pairs with a known target, and the runs and measures of the quality benchmark.

A :class:`Pair` is a source mesh with part labels and a target whose shape is known: a part
lengthened, a part widened, a whole shape stretched; among the sources one with several
connected components and one with an open boundary. The references are rendered from the
target with their views (as ``geostyle references`` does), so a stylization can be scored by
its Chamfer distance to the target, not only by silhouettes.

:func:`run_pair` stylizes a pair with a config and a guidance kind (``"reference"``, the
offline prior; ``"oracle"``, the L2 to the target rendered from the same views, the ceiling) and
returns the measures of :func:`measure`. ``benchmarks/bench_quality.py`` runs them over pairs,
seeds and presets, and draws the gallery. See notebooks/07_ablations.ipynb.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure

from geostyle_lab.config import StylizeConfig
from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.deform.poisson import connected_components
from geostyle_lab.geometry.io import load_mesh
from geostyle_lab.geometry.mesh import Mesh, normalize
from geostyle_lab.geometry.parts import face_to_vertex_labels
from geostyle_lab.geometry.samples import load_sample
from geostyle_lab.guidance.build import build_guidance, guidance_inputs
from geostyle_lab.guidance.oracle import OracleGuidance
from geostyle_lab.guidance.references_io import render_references
from geostyle_lab.metrics import chamfer_to_target, inverted_faces, roughness, silhouette_iou
from geostyle_lab.render.renderer import Renderer
from geostyle_lab.run.stylizer import Stylizer

__all__ = ["PAIRS", "REAL_MESHES", "REAL_PAIRS", "Pair", "affine_ceiling", "affine_fit", "list_pairs",
           "load_pair", "measure", "real_mesh_path", "run_pair"]


@dataclass(eq=False)
class Pair:
    """A source with its part labels, and the known target (both in normalized coordinates).

    ``change`` says in words what maps the source to the target.
    """

    name: str
    source: Mesh
    face_labels: np.ndarray | None  # None: the run chooses (num_parts)
    target: Mesh
    change: str


def _sample_pair(name: str, source: str, target: str, change: str, **target_params) -> Pair:
    src = load_sample(source)
    tgt = load_sample(target, **target_params)
    return Pair(name, src.mesh, src.face_labels, tgt.mesh, change)


def _stretched(name: str, source: str, factors: tuple[float, float, float], change: str) -> Pair:
    src = load_sample(source)
    v, _ = normalize(src.mesh.vertices * np.asarray(factors))
    return Pair(name, src.mesh, src.face_labels, Mesh(vertices=v, faces=src.mesh.faces.copy()), change)


def _uv_sphere(center, radii, n_theta: int = 48, n_phi: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Closed UV-sphere (ellipsoid with ``radii``) with poles, ``2 n_theta (n_phi - 1)`` faces."""
    theta = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    phi = np.linspace(0, np.pi, n_phi + 1)[1:-1]
    ring = np.stack(
        [np.outer(np.sin(phi), np.cos(theta)), np.repeat(np.cos(phi)[:, None], n_theta, 1),
         np.outer(np.sin(phi), np.sin(theta))], axis=-1
    ).reshape(-1, 3)
    verts = np.concatenate([ring, [[0, 1, 0], [0, -1, 0]]]) * np.asarray(radii) + np.asarray(center)
    top, bottom = len(ring), len(ring) + 1
    faces = []
    for i in range(n_phi - 2):
        for j in range(n_theta):
            a, b = i * n_theta + j, i * n_theta + (j + 1) % n_theta
            c, d = a + n_theta, b + n_theta
            faces += [[a, c, b], [b, c, d]]
    last = (n_phi - 2) * n_theta
    for j in range(n_theta):
        faces.append([top, j, (j + 1) % n_theta])
        faces.append([bottom, last + (j + 1) % n_theta, last + j])
    return verts, np.asarray(faces, dtype=np.int64)


def _two_blobs() -> Pair:
    """Two separate spheres (two connected components, one part each); the right one widens."""
    va, fa = _uv_sphere((-0.7, 0.0, 0.0), (0.45, 0.45, 0.45))
    vb, fb = _uv_sphere((0.7, 0.0, 0.0), (0.45, 0.45, 0.45))
    tb, _ = _uv_sphere((0.7, 0.0, 0.0), (0.45, 0.75, 0.45))
    faces = np.concatenate([fa, fb + len(va)])
    labels = np.repeat([0, 1], [len(fa), len(fb)])
    src, _ = normalize(np.concatenate([va, vb]))
    tgt, _ = normalize(np.concatenate([va, tb]))
    return Pair("blobs_taller", Mesh(vertices=src, faces=faces), labels,
                Mesh(vertices=tgt, faces=faces.copy()),
                "two components; the right sphere 1.67x taller")


def _open_tube() -> Pair:
    """An open-ended tube (two boundary loops); the target is 1.6x longer along its axis."""
    n_theta, n_h = 64, 24
    theta = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)

    def tube(height: float) -> np.ndarray:
        y = np.linspace(-height / 2, height / 2, n_h + 1)
        return np.stack(
            [np.tile(0.4 * np.cos(theta), n_h + 1), np.repeat(y, n_theta),
             np.tile(0.4 * np.sin(theta), n_h + 1)], 1
        )

    faces = []
    for i in range(n_h):
        for j in range(n_theta):
            a, b = i * n_theta + j, i * n_theta + (j + 1) % n_theta
            faces += [[a, b, a + n_theta], [b, b + n_theta, a + n_theta]]
    faces = np.asarray(faces, dtype=np.int64)
    src, _ = normalize(tube(0.9))
    tgt, _ = normalize(tube(1.44))
    return Pair("tube_longer", Mesh(vertices=src, faces=faces), np.zeros(len(faces), np.int64),
                Mesh(vertices=tgt, faces=faces.copy()), "open tube (2 boundary loops) 1.6x longer")


#: name -> builder of each benchmark pair.
PAIRS: dict[str, Callable[[], Pair]] = {
    "legs_longer": lambda: _sample_pair("legs_longer", "table", "table_tall", "table legs lengthened"),
    "neck_longer": lambda: _sample_pair("neck_longer", "quadruped", "quadruped_giraffe",
                                        "quadruped neck lengthened"),
    "arms_longer": lambda: _sample_pair("arms_longer", "humanoid", "humanoid_long_arms",
                                        "humanoid arms lengthened"),
    "top_wider": lambda: _sample_pair("top_wider", "table", "table", "table top widened 1.4 -> 2.0",
                                      top_width=2.0),
    "body_stretched": lambda: _stretched("body_stretched", "quadruped", (1.0, 1.0, 1.5),
                                         "whole quadruped stretched 1.5x front to back"),
    "blobs_taller": _two_blobs,
    "tube_longer": _open_tube,
}


# --- meshes the kit did not make ----------------------------------------------------------------
# Public meshes that ship in Debian packages; ``benchmarks/fetch_meshes.py`` downloads the
# packages and extracts the files into ``real_mesh_dir()`` (they are not shipped with the kit).

#: mesh name -> (Debian package, path of the file inside it; "a.tar.gz:b" = file b of tarball a)
REAL_MESHES: dict[str, tuple[str, str]] = {
    "spider": ("assimp-testmodels", "usr/share/assimp/models/OBJ/spider.obj"),
    "cow": ("libcgal-demo", "usr/share/doc/libcgal-dev/data.tar.gz:data/meshes/cow.off"),
    "cactus": ("libcgal-demo", "usr/share/doc/libcgal-dev/data.tar.gz:data/meshes/cactus.off"),
    "pig": ("libcgal-demo", "usr/share/doc/libcgal-dev/data.tar.gz:data/meshes/pig.off"),
    "mushroom": ("libcgal-demo", "usr/share/doc/libcgal-dev/data.tar.gz:data/meshes/mushroom.off"),
    "blobby_3cc": ("libcgal-demo", "usr/share/doc/libcgal-dev/data.tar.gz:data/meshes/blobby_3cc.off"),
    "elephant_holes": ("libcgal-demo",
                       "usr/share/doc/libcgal-dev/data.tar.gz:data/meshes/elephant-with-holes.off"),
    "armadillo": ("libcgal-demo", "usr/share/doc/libcgal-dev/data.tar.gz:data/meshes/armadillo.off"),
}


def real_mesh_dir() -> Path:
    """Where the fetched meshes live: ``$GEOSTYLE_REAL_MESHES`` or ``~/.cache/geostyle_lab/meshes``."""
    return Path(os.environ.get("GEOSTYLE_REAL_MESHES", Path.home() / ".cache" / "geostyle_lab" / "meshes"))


def real_mesh_path(name: str) -> Path:
    """The fetched file of :data:`REAL_MESHES` ``name``; a clear error when it is not there."""
    if name not in REAL_MESHES:
        raise ConfigError(f"unknown real mesh {name!r}; available: {', '.join(REAL_MESHES)}")
    path = real_mesh_dir() / Path(REAL_MESHES[name][1].split(":")[-1]).name
    if not path.is_file():
        raise ConfigError(f"{path}: not fetched; run python benchmarks/fetch_meshes.py first")
    return path


def radial_stretch(v: np.ndarray, *, r0: float, factor: float, up: int = 1) -> np.ndarray:
    """Points farther than ``r0`` from the ``up`` axis move outward: the distance beyond ``r0``
    grows by ``factor`` (legs spread and lengthened around a body); the rest stays."""
    out = v.copy()
    h = [k for k in range(3) if k != up]
    r = np.linalg.norm(v[:, h], axis=1)
    beyond = np.maximum(r - r0, 0.0)
    scale = np.where(r > 1e-12, (r + (factor - 1.0) * beyond) / np.maximum(r, 1e-12), 1.0)
    out[:, h] = v[:, h] * scale[:, None]
    return out


def radial_arch(v: np.ndarray, *, r0: float, height: float, up: int = 1) -> np.ndarray:
    """Points beyond ``r0`` from the ``up`` axis rise by ``height · sin(π s)``, ``s`` their
    position from ``r0`` to the farthest point: each leg arched at its middle."""
    out = v.copy()
    h = [k for k in range(3) if k != up]
    r = np.linalg.norm(v[:, h], axis=1)
    s = np.clip((r - r0) / max(float(r.max()) - r0, 1e-12), 0.0, 1.0)
    out[:, up] += height * np.sin(np.pi * s)
    return out


def lengthen_below(v: np.ndarray, *, level: float, factor: float, band: float = 0.1,
                   up: int = 1) -> np.ndarray:
    """What lies below ``level`` along ``up`` is stretched downward by ``factor``; the stretch
    fades in over ``band`` above it (smoothstep), so the map is smooth (legs lengthened below
    the belly)."""
    out = v.copy()
    y = v[:, up]
    s = np.clip((y - level) / band, 0.0, 1.0)
    above = band * (0.5 - s + s**3 - 0.5 * s**4)  # ∫_s^1 (1 − smoothstep), times band
    below = (level - y) + 0.5 * band
    out[:, up] = y - (factor - 1.0) * np.where(y <= level, below, above)
    return out


def bend(v: np.ndarray, *, along: int, toward: int, amount: float) -> np.ndarray:
    """A parabolic bend: ``v[toward] += amount · u²`` with ``u`` in [0, 1] from the lowest to the
    highest point along ``along`` (a cactus bent sideways, wings into a gull curve)."""
    out = v.copy()
    lo, hi = v[:, along].min(), v[:, along].max()
    u = (v[:, along] - lo) / max(hi - lo, 1e-12)
    out[:, toward] += amount * u**2
    return out


def taper(v: np.ndarray, *, along: int, amount: float) -> np.ndarray:
    """The cross-section scales by ``1 + amount · u``, ``u`` in [−1, 1] along ``along``."""
    out = v.copy()
    lo, hi = v[:, along].min(), v[:, along].max()
    u = 2.0 * (v[:, along] - lo) / max(hi - lo, 1e-12) - 1.0
    h = [k for k in range(3) if k != along]
    c = v[:, h].mean(0)
    out[:, h] = c + (v[:, h] - c) * (1.0 + amount * u)[:, None]
    return out


def twist(v: np.ndarray, *, along: int, degrees: float) -> np.ndarray:
    """A twist about ``along``: rotation by ``degrees · u``, ``u`` in [−1, 1] along it."""
    out = v.copy()
    lo, hi = v[:, along].min(), v[:, along].max()
    u = 2.0 * (v[:, along] - lo) / max(hi - lo, 1e-12) - 1.0
    a, b = [k for k in range(3) if k != along]
    th = np.deg2rad(degrees) * u
    ca, cb = v[:, a].mean(), v[:, b].mean()
    x, y = v[:, a] - ca, v[:, b] - cb
    out[:, a] = ca + np.cos(th) * x - np.sin(th) * y
    out[:, b] = cb + np.sin(th) * x + np.cos(th) * y
    return out


def bulge(v: np.ndarray, *, center, radius: float, amount: float) -> np.ndarray:
    """Points near ``center`` pushed away from the shape's centroid by ``amount`` times a
    Gaussian of their distance to ``center`` (a belly or chest that swells)."""
    c = np.asarray(center, np.float64)
    g = np.exp(-np.sum((v - c) ** 2, axis=1) / (2 * radius**2))
    d = v - v.mean(0)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return v + amount * g[:, None] * d


def separate_components(v: np.ndarray, faces: np.ndarray, *, distance: float, scale: float) -> np.ndarray:
    """Every connected component moved away from the centroid by ``distance`` and scaled by
    ``scale`` about its own centroid (a per-part affine change)."""
    _, comp = connected_components(len(v), faces)
    out = v.copy()
    centre = v.mean(0)
    for c in np.unique(comp):
        sel = comp == c
        cc = v[sel].mean(0)
        d = cc - centre
        d = d / max(float(np.linalg.norm(d)), 1e-12)
        out[sel] = cc + distance * d + scale * (v[sel] - cc)
    return out


def thin_components(v: np.ndarray, faces: np.ndarray, ratio: float = 0.1) -> np.ndarray:
    """``(V,)`` bool: vertices of the connected components that are thin (their smallest
    principal extent under ``ratio`` times the largest): legs, straight or bent in a plane,
    antennae, wires; not bodies."""
    _, comp = connected_components(len(v), faces)
    thin = np.zeros(len(v), bool)
    for c in np.unique(comp):
        sel = comp == c
        x = v[sel] - v[sel].mean(0)
        s = np.linalg.svd(x, compute_uv=False) if sel.sum() >= 3 else np.ones(3)
        thin[sel] = s[-1] < ratio * max(float(s[0]), 1e-12)
    return thin


def only_thin(v: np.ndarray, faces: np.ndarray, moved: np.ndarray) -> np.ndarray:
    """``moved`` on the thin components (:func:`thin_components`), ``v`` elsewhere."""
    return np.where(thin_components(v, faces)[:, None], moved, v)


def _real_pair(name: str, mesh: str, change: str, make_target) -> Pair:
    source = load_mesh(real_mesh_path(mesh))
    src, _ = normalize(source.vertices)
    tgt, _ = normalize(make_target(src, source.faces))
    return Pair(name, Mesh(vertices=src, faces=source.faces.copy()), None,
                Mesh(vertices=tgt, faces=source.faces.copy()), change)


#: name -> builder of the pairs on meshes the kit did not make (need ``fetch_meshes.py``); no part
#: labels: a run chooses its own (``num_parts="auto"``). ``affine`` in the change: cages can reach it.
REAL_PAIRS: dict[str, Callable[[], Pair]] = {
    "spider_legs_longer": lambda: _real_pair(
        "spider_legs_longer", "spider", "18 components: the legs 1.5x longer beyond the body (radial)",
        lambda v, f: only_thin(v, f, radial_stretch(v, r0=0.2, factor=1.5))),
    "spider_legs_arched": lambda: _real_pair(
        "spider_legs_arched", "spider", "18 components: the legs arched upward at their middle (non-affine)",
        lambda v, f: only_thin(v, f, radial_arch(v, r0=0.2, height=0.25))),
    "cow_legs_longer": lambda: _real_pair(
        "cow_legs_longer", "cow", "legs 1.6x longer below the belly (smooth blend)",
        lambda v, f: lengthen_below(v, level=-0.2, factor=1.6)),
    "cactus_bent": lambda: _real_pair(
        "cactus_bent", "cactus", "bent sideways, parabolic (non-affine)",
        lambda v, f: bend(v, along=1, toward=0, amount=0.5)),
    "pig_tapered": lambda: _real_pair(
        "pig_tapered", "pig", "low poly (891 faces): tapered front to back (non-affine)",
        lambda v, f: taper(v, along=2, amount=0.4)),
    "mushroom_twisted": lambda: _real_pair(
        "mushroom_twisted", "mushroom", "open surface: twisted 30 degrees end to end (non-affine)",
        lambda v, f: twist(v, along=1, degrees=30.0)),
    "blobby_apart": lambda: _real_pair(
        "blobby_apart", "blobby_3cc", "3 open components moved apart and 1.2x larger (affine per part)",
        lambda v, f: separate_components(v, f, distance=0.2, scale=1.2)),
    "elephant_tapered": lambda: _real_pair(
        "elephant_tapered", "elephant_holes", "open surface with holes: tapered bottom to top (non-affine)",
        lambda v, f: taper(v, along=1, amount=-0.35)),
    "armadillo_bulge": lambda: _real_pair(
        "armadillo_bulge", "armadillo", "52k faces: the belly swells (non-affine)",
        lambda v, f: bulge(v, center=(0.0, -0.05, 0.35), radius=0.2, amount=0.2)),
}


def list_pairs(kind: str = "samples") -> list[str]:
    """Names accepted by :func:`load_pair`: the bundled ``samples`` pairs, or the ``real`` ones."""
    if kind == "real":
        return list(REAL_PAIRS)
    return list(PAIRS)


def affine_fit(pair: Pair, face_labels: np.ndarray) -> np.ndarray | None:
    """The source's vertices ``(V, 3)`` moved, part by part, by the affine map that best takes
    them to the target's (least squares over the known correspondence), normalized; None when the
    target's vertices do not correspond to the source's."""
    src, tgt, faces = pair.source.vertices, pair.target.vertices, pair.source.faces
    if tgt.shape != src.shape:  # no vertex correspondence (a target built as a mesh of its own)
        return None
    vlabels = face_to_vertex_labels(faces, np.asarray(face_labels), len(src))
    out = src.copy()
    for part in np.unique(vlabels):
        sel = vlabels == part
        x = np.c_[src[sel], np.ones(sel.sum())]
        a, *_ = np.linalg.lstsq(x, tgt[sel], rcond=None)
        out[sel] = x @ a
    return normalize(out)[0]


def affine_ceiling(pair: Pair, face_labels: np.ndarray) -> dict[str, float]:
    """What cages alone could reach: the Chamfer distance to the target of :func:`affine_fit`
    (per part, the best affine map) and its ratio to the source's (None for both when the
    target's vertices do not correspond to the source's)."""
    src, tgt, faces = pair.source.vertices, pair.target.vertices, pair.source.faces
    out = affine_fit(pair, face_labels)
    if out is None:
        return {"chamfer_affine": None, "affine_ratio": None}
    c_src = chamfer_to_target(src, faces, tgt, faces)
    c_aff = chamfer_to_target(out, faces, tgt, faces)
    return {"chamfer_affine": c_aff, "affine_ratio": c_aff / max(c_src, 1e-12)}


@functools.lru_cache(maxsize=16)
def _load(name: str) -> Pair:
    return PAIRS[name]() if name in PAIRS else REAL_PAIRS[name]()


def load_pair(name: str) -> Pair:
    """The benchmark pair ``name`` (cached; treat the arrays as read-only)."""
    if name not in PAIRS and name not in REAL_PAIRS:
        raise ConfigError(f"unknown pair {name!r}; available: {', '.join([*PAIRS, *REAL_PAIRS])}")
    return _load(name)


@functools.lru_cache(maxsize=16)
def references_for(name: str, n_views: int, distance: float, fov: float):
    """The references of a pair: the target rendered from ``n_views`` turntable views."""
    return render_references(load_pair(name).target, n_views=n_views, distance=distance, fov=fov)


def build_pair_guidance(cfg: StylizeConfig, pair: Pair, kind: str, references):
    """``"reference"``: the offline prior on the pair's references; ``"oracle"``: the L2 to the
    target rendered from the same views with the run's renderer settings."""
    if kind == "oracle":
        renderer = Renderer.from_config(cfg.render)
        return OracleGuidance(pair.target.vertices, pair.target.faces, renderer)
    if kind == "reference":
        reference = cfg.override({"guidance": "reference"})
        return build_guidance(**guidance_inputs(reference), references=references)
    raise ConfigError(f"guidance kind must be 'reference' or 'oracle', got {kind!r}")


def measure(pair: Pair, result_vertices: np.ndarray, references=None) -> dict[str, float]:
    """The benchmark's measures of a result ``(V, 3)`` (in the source's normalized frame)."""
    src, faces = pair.source.vertices, pair.source.faces
    rough_target = roughness(pair.target.vertices, pair.target.faces)
    out = {
        "chamfer_source": chamfer_to_target(src, faces, pair.target.vertices, pair.target.faces),
        "chamfer_result": chamfer_to_target(result_vertices, faces, pair.target.vertices, pair.target.faces),
        "inverted_faces": inverted_faces(src, result_vertices, faces),
        "roughness_target": rough_target,
        "roughness_ratio": roughness(result_vertices, faces) / max(rough_target, 1e-12),
        "finite": bool(np.isfinite(result_vertices).all()),
    }
    out["chamfer_ratio"] = out["chamfer_result"] / max(out["chamfer_source"], 1e-12)
    if references is not None:
        out["iou_source"] = silhouette_iou(src, faces, references)
        out["iou_result"] = silhouette_iou(result_vertices, faces, references)
    return out


def run_pair(
    name: str,
    cfg: StylizeConfig,
    *,
    guidance: str = "reference",
    ref_views: int = 8,
    callback: Callable | None = None,
) -> tuple[np.ndarray, dict]:
    """Stylize pair ``name`` with ``cfg`` (its seed included) and measure the result.

    Returns the result vertices ``(V, 3)`` (normalized frame of the source) and the measures
    (:func:`measure`, plus ``seconds`` and ``faces_identical``).
    """
    pair = load_pair(name)
    refs = references_for(name, ref_views, float(cfg.render.distance), float(cfg.render.fov))
    t0 = time.perf_counter()
    g = build_pair_guidance(cfg, pair, guidance, refs)
    st = Stylizer(cfg, pair.source, g, face_labels=pair.face_labels, references=refs)
    for _ in range(cfg.schedule.iters):
        st.step()
        if callback is not None:
            callback(st)
    verts = st.normalized_result()
    seconds = time.perf_counter() - t0
    out = measure(pair, verts, refs)
    out["seconds"] = seconds
    out["faces_identical"] = bool(np.array_equal(st.mesh.faces, pair.source.faces))
    out["num_parts"] = int(st.cages.num_parts)
    out.update(affine_ceiling(pair, st.face_labels))
    return verts, out


class CoarseTrace:
    """A :func:`run_pair` / ``Stylizer`` callback that records the coarse stage per iteration.

    Per coarse iteration: each part's cage scales ``(L, 3)``, rotation angle (degrees) and
    translation ``(L, 3)``; how far the auxiliary sphere centres moved from the source (mean,
    max); how far the cage loss pulls the vertices (mean and max of ‖A_l(v) − v‖ over the
    source vertices, the positions each vertex is pulled toward). :meth:`plot` draws them.
    """

    def __init__(self) -> None:
        self.rows: list[dict] = []

    @torch.no_grad()
    def __call__(self, st, record: dict | None = None) -> None:
        if st.stage != "coarse" and st.iteration > st.cfg.schedule.cage_end:
            return
        t = st.cages.transform
        rot = t.rotations()
        angle = torch.rad2deg(torch.arccos(((rot.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))
        centres = st.aux_centres()
        moved_c = (centres - st.aux.centres_tensor(st.device)).norm(dim=-1)
        targets = st.cages.transform_points(st.source_vertices, st.vertex_labels_tensor)
        pull = (targets - st.source_vertices).norm(dim=-1)
        self.rows.append({
            "iteration": st.iteration,
            "scales": t.scales().tolist(),
            "angles": angle.tolist(),
            "translations": t.translations().tolist(),
            "aux_moved_mean": float(moved_c.mean()), "aux_moved_max": float(moved_c.max()),
            "pull_mean": float(pull.mean()), "pull_max": float(pull.max()),
        })

    def plot(self, path, title: str = ""):
        """Four panels over the iterations: scales, angles and translations per part, distances.
        Returns the path, or None when no coarse iteration was recorded (``coarse_iters=0``).
        The figure is not pyplot's (see :func:`geostyle_lab.viz.plot_loss_curves`): no backend is
        chosen or changed, no figure is left open."""
        if not self.rows:
            return None
        its = [r["iteration"] for r in self.rows]
        fig = Figure(figsize=(16, 3.2))
        axes = fig.subplots(1, 4)
        s = np.array([r["scales"] for r in self.rows])
        a = np.array([r["angles"] for r in self.rows])
        tr = np.array([r["translations"] for r in self.rows])
        for part in range(s.shape[1]):
            axes[0].plot(its, s[:, part, :])
            axes[1].plot(its, a[:, part])
            axes[2].plot(its, np.linalg.norm(tr[:, part], axis=-1))
        axes[3].plot(its, [r["pull_mean"] for r in self.rows], label="cage pull, mean")
        axes[3].plot(its, [r["pull_max"] for r in self.rows], label="cage pull, max")
        axes[3].plot(its, [r["aux_moved_max"] for r in self.rows], label="aux centres moved, max")
        axes[3].legend(fontsize=7)
        for ax, name in zip(axes, ["scale per box axis", "rotation (deg)", "|translation|", "distances"]):
            ax.set_title(name, fontsize=9)
            ax.set_xlabel("iteration", fontsize=8)
        fig.suptitle(title, fontsize=10)
        fig.tight_layout()
        fig.savefig(path, dpi=80)
        return path

"""Procedural samples: closed manifolds with connected ground-truth parts, exact symmetry, determinism."""

from __future__ import annotations

import importlib.metadata
import math

import manifold3d
import numpy as np
import pytest
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry import samples
from geostyle_lab.geometry.samples import list_samples, load_sample, sample_parameters

NAMES = list_samples()


def _tm(sample) -> trimesh.Trimesh:
    return trimesh.Trimesh(sample.mesh.vertices, sample.mesh.faces, process=False)


def _part_size(sample, part: str, axis: int) -> float:
    """Extent along ``axis`` of the vertices of one ground-truth part."""
    faces = sample.mesh.faces[sample.face_labels == sample.part_names.index(part)]
    v = sample.mesh.vertices[np.unique(faces)]
    return float(v[:, axis].max() - v[:, axis].min())


def _mirror_name(name: str, axis: int) -> str:
    swaps = {0: ("left", "right"), 2: ("front", "back")}.get(axis)
    if swaps is None:
        return name
    a, b = swaps
    parts = name.split("_")
    return "_".join(b if p == a else a if p == b else p for p in parts)


def test_list_samples_has_the_required_variants():
    for name in ("table", "table_tall", "quadruped", "quadruped_giraffe", "humanoid", "humanoid_long_arms"):
        assert name in NAMES


@pytest.mark.parametrize("name", NAMES)
def test_sample_is_a_closed_genus0_manifold(name):
    s = load_sample(name)
    v, f = s.mesh.vertices, s.mesh.faces
    assert v.dtype == np.float64 and f.dtype == np.int64
    assert 2000 <= len(f) <= 20000
    tm = _tm(s)
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.euler_number == 2
    assert tm.volume > 0  # outward orientation
    # manifold3d accepts it as an oriented 2-manifold
    mesh64 = manifold3d.Mesh64(np.ascontiguousarray(v), np.ascontiguousarray(f, np.uint64))
    solid = manifold3d.Manifold(mesh64)
    assert solid.status() == manifold3d.Error.NoError
    assert solid.num_tri() == len(f) and solid.genus() == 0
    # no duplicated vertex positions, no unused vertices
    assert len(np.unique(v, axis=0)) == len(v)
    assert np.array_equal(np.unique(f), np.arange(len(v)))


@pytest.mark.parametrize("name", NAMES)
def test_sample_is_normalized(name):
    v = load_sample(name).mesh.vertices
    lo, hi = v.min(0), v.max(0)
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)
    assert math.isclose(float(np.linalg.norm(hi - lo)), 2.0, rel_tol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_ground_truth_parts_are_nonempty_and_connected(name):
    s = load_sample(name)
    f = s.mesh.faces
    assert s.face_labels.shape == (len(f),) and s.face_labels.dtype == np.int64
    assert len(set(s.part_names)) == len(s.part_names)
    assert np.array_equal(np.unique(s.face_labels), np.arange(len(s.part_names)))
    adj = _tm(s).face_adjacency  # trimesh's own adjacency, independent of geostyle_lab.geometry.parts
    for k, part in enumerate(s.part_names):
        keep = (s.face_labels[adj[:, 0]] == k) & (s.face_labels[adj[:, 1]] == k)
        sel = np.flatnonzero(s.face_labels == k)
        graph = coo_matrix((np.ones(keep.sum()), (adj[keep, 0], adj[keep, 1])), shape=(len(f), len(f)))
        comp = connected_components(graph, directed=False)[1]
        assert len(np.unique(comp[sel])) == 1, f"{name}: part {part} is not connected"


@pytest.mark.parametrize("name", NAMES)
def test_sample_is_symmetric_with_its_labels(name):
    s = load_sample(name)
    v, f = s.mesh.vertices, s.mesh.faces
    expected = 2 if name.startswith("table") else 1
    assert len(s.symmetry_normals) == expected
    np.testing.assert_array_equal(s.symmetry_normals[0], [1.0, 0.0, 0.0])
    centroids = v[f].mean(axis=1)
    tree_v, tree_c = cKDTree(v), cKDTree(centroids)
    for normal in s.symmetry_normals:
        n = np.asarray(normal, np.float64)
        assert n.shape == (3,) and math.isclose(float(np.linalg.norm(n)), 1.0)
        mirror = np.eye(3) - 2.0 * np.outer(n, n)
        dist, _ = tree_v.query(v @ mirror)
        assert dist.max() < 1e-12  # exact symmetry (the mirror half is glued, not re-meshed)
        dist, idx = tree_c.query(centroids @ mirror)
        assert dist.max() < 1e-12  # faces map to faces
        axis = int(np.argmax(np.abs(n)))
        names = np.array([s.part_names.index(_mirror_name(p, axis)) for p in s.part_names])
        np.testing.assert_array_equal(s.face_labels[idx], names[s.face_labels])


@pytest.mark.parametrize("name", NAMES)
def test_triangles_are_fairly_uniform(name):
    tm = _tm(load_sample(name))
    lengths = tm.edges_unique_length
    assert lengths.std() / lengths.mean() < 0.35
    assert lengths.max() < 3.0 * lengths.mean()


def test_builds_are_deterministic_and_returned_as_copies():
    first = load_sample("quadruped")
    samples._build.cache_clear()
    second = load_sample("quadruped")
    assert first.mesh.vertices.tobytes() == second.mesh.vertices.tobytes()
    assert first.mesh.faces.tobytes() == second.mesh.faces.tobytes()
    assert first.face_labels.tobytes() == second.face_labels.tobytes()
    second.mesh.vertices[:] = 0.0
    second.face_labels[:] = 0
    third = load_sample("quadruped")
    assert third.mesh.vertices.tobytes() == first.mesh.vertices.tobytes()
    assert third.face_labels.tobytes() == first.face_labels.tobytes()


def test_orientation_conventions():
    s = load_sample("quadruped")
    v, f, lab = s.mesh.vertices, s.mesh.faces, s.face_labels
    centre = {p: v[np.unique(f[lab == k])].mean(axis=0) for k, p in enumerate(s.part_names)}
    assert centre["head"][2] > centre["body"][2] > centre["tail"][2]  # faces +Z
    assert centre["leg_front_left"][1] < centre["body"][1]  # legs along -Y
    assert centre["leg_front_left"][0] > 0 > centre["leg_front_right"][0]  # its left is +X
    assert centre["leg_front_left"][2] > 0 > centre["leg_back_left"][2]
    lowest = np.argmin(v[:, 1])
    assert "leg" in s.part_names[lab[np.flatnonzero((f == lowest).any(axis=1))[0]]]
    h = load_sample("humanoid")
    hv, hf, hl = h.mesh.vertices, h.mesh.faces, h.face_labels
    head = hv[np.unique(hf[hl == h.part_names.index("head")])]
    assert head[:, 1].max() == hv[:, 1].max()


def test_variants_change_proportions_as_intended():
    q, g = load_sample("quadruped"), load_sample("quadruped_giraffe")
    # relative to the body length, the giraffe has longer legs and a longer neck
    ratio = {}
    for s in (q, g):
        body = _part_size(s, "body", 2)
        ratio[s.name] = (_part_size(s, "leg_front_left", 1) / body, _part_size(s, "neck", 1) / body)
    assert ratio["quadruped_giraffe"][0] > 1.5 * ratio["quadruped"][0]
    assert ratio["quadruped_giraffe"][1] > 2.0 * ratio["quadruped"][1]
    t, tt = load_sample("table"), load_sample("table_tall")
    assert _part_size(tt, "leg_back_left", 1) / _part_size(tt, "top", 0) > 2.0 * (
        _part_size(t, "leg_back_left", 1) / _part_size(t, "top", 0)
    )
    h, ha = load_sample("humanoid"), load_sample("humanoid_long_arms")
    arm = {s.name: _part_size(s, "arm_left", 1) / _part_size(s, "torso", 1) for s in (h, ha)}
    assert arm["humanoid_long_arms"] > 1.4 * arm["humanoid"]
    # same part structure across variants of one shape
    assert q.part_names == g.part_names and t.part_names == tt.part_names and h.part_names == ha.part_names


def test_parameters_override_the_preset():
    params = sample_parameters("quadruped_giraffe")
    assert params["leg_length"] > sample_parameters("quadruped")["leg_length"]
    longer = load_sample("quadruped", leg_length=1.2)
    assert longer.params["leg_length"] == 1.2
    base = load_sample("quadruped")
    assert _part_size(longer, "leg_back_right", 1) / _part_size(longer, "body", 2) > 1.5 * (
        _part_size(base, "leg_back_right", 1) / _part_size(base, "body", 2)
    )


def test_make_functions_build_named_samples():
    s = samples.make_quadruped(neck_length=0.9)
    ref = load_sample("quadruped", neck_length=0.9)
    assert s.name == "quadruped" and s.params == ref.params
    np.testing.assert_array_equal(s.mesh.vertices, ref.mesh.vertices)
    assert samples.make_table().mesh.num_faces == load_sample("table").mesh.num_faces
    assert samples.make_humanoid(arm_length=0.9).params["arm_length"] == 0.9


def test_unknown_names_and_bad_parameters_raise_config_error():
    with pytest.raises(ConfigError) as err:
        load_sample("dragon")
    assert "dragon" in str(err.value) and all(n in str(err.value) for n in NAMES)
    with pytest.raises(ConfigError, match="neck_lenght.*valid"):
        load_sample("quadruped", neck_lenght=1.0)
    with pytest.raises(ConfigError, match="leg_length"):
        load_sample("table", leg_length=-1.0)
    with pytest.raises(ConfigError, match="leg_radius"):
        load_sample("table", leg_radius=0.2)
    with pytest.raises(ConfigError, match="must be a number"):
        load_sample("humanoid", arm_length="long")
    with pytest.raises(ConfigError, match="hide the part 'neck'"):
        load_sample("quadruped", neck_length=1e-3, neck_angle=80.0, head_radius=0.3)


def test_revolution_primitive_is_a_closed_uniform_sphere():
    """The per-part primitive before the union: a tessellated sphere of radius 1."""
    prim = samples._ellipsoid("ball", (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 1.0, 1.0, 0.1)
    tm = trimesh.Trimesh(prim.vertices, prim.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent and tm.euler_number == 2
    np.testing.assert_allclose(np.linalg.norm(prim.vertices, axis=1), 1.0, atol=1e-6)
    assert tm.volume == pytest.approx(4.0 / 3.0 * math.pi, rel=0.02)
    lengths = tm.edges_unique_length
    assert lengths.mean() == pytest.approx(0.1, rel=0.15)
    assert lengths.std() / lengths.mean() < 0.2
    cap = samples._capsule("c", (0.0, 0.0, 0.0), (1.0, 2.0, 2.0), 0.5, 0.05)
    tm = trimesh.Trimesh(cap.vertices, cap.faces, process=False)
    assert tm.is_watertight and tm.euler_number == 2
    assert tm.volume == pytest.approx(math.pi * 0.25 * 3.0 + 4.0 / 3.0 * math.pi * 0.125, rel=0.02)


def _pinned_manifold3d() -> str:
    pins = (samples.Path(__file__).parents[2] / "requirements-pins.in").read_text()
    return next(line.split("==")[1].strip() for line in pins.splitlines() if line.startswith("manifold3d=="))


@pytest.mark.parametrize("name", NAMES)
def test_shipped_sample_file_loads_with_its_labels(name):
    path = samples.sample_path(name)
    assert path.is_file() and path.stat().st_size < 200_000
    with np.load(path, allow_pickle=False) as data:
        assert data["faces"].max() < len(data["vertices"])
        assert len(data["face_labels"]) == len(data["faces"])
        part_names = list(data["part_names"])
    s = load_sample(name)
    assert s.part_names == part_names
    assert s.face_labels.shape == (s.mesh.num_faces,)
    assert set(np.unique(s.face_labels)) == set(range(len(part_names)))


def test_named_samples_do_not_run_the_generator(monkeypatch):
    """A named sample is the shipped file: the (manifold3d-dependent) builders are never called."""
    samples._build.cache_clear()

    def refuse(name, **params):
        raise AssertionError("the generator ran for a shipped sample")

    monkeypatch.setattr(samples, "build_shape", refuse)
    try:
        assert load_sample("table").mesh.num_faces > 1000
        with pytest.raises(AssertionError, match="generator ran"):
            load_sample("table", leg_length=1.7)  # other parameters do build
    finally:
        samples._build.cache_clear()


@pytest.mark.skipif(
    importlib.metadata.version("manifold3d") != _pinned_manifold3d(),
    reason="the shipped samples are reproducible only with the pinned manifold3d release",
)
@pytest.mark.parametrize("name", ["table", "quadruped"])
def test_regenerating_a_sample_gives_the_shipped_file(name, tmp_path):
    params = sample_parameters(name)
    rebuilt = samples.save_shape_file(tmp_path / f"{name}.npz", samples.build_shape(name, **params), params)
    with np.load(rebuilt) as new, np.load(samples.sample_path(name)) as old:
        assert set(new.files) == set(old.files)
        for key in old.files:
            np.testing.assert_array_equal(new[key], old[key], err_msg=key)


# -- sample:NAME, parsed in one place ------------------------------------------------------------


def test_sample_name_parses_the_spec_and_names_unknown_samples():
    from geostyle_lab.geometry.samples import load_source_mesh, sample_name

    assert sample_name("sample:table") == "table"
    assert sample_name("meshes/table.obj") is None and sample_name(None) is None
    with pytest.raises(ConfigError, match=r"unknown sample 'teapot'; available: table, "):
        sample_name("sample:teapot")
    mesh, labels = load_source_mesh("sample:table")
    assert labels is not None and len(labels) == mesh.num_faces


def test_sample_spec_is_parsed_only_by_samples_module():
    """Every front end (CLI commands, batch, style meshes) goes through samples.sample_name."""
    import ast
    from pathlib import Path

    import geostyle_lab
    from geostyle_lab.run import stylize as driver

    root = Path(geostyle_lab.__file__).parent
    parsers = []
    for path in sorted(root.rglob("*.py")):
        if path.name == "samples.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Constant) and node.value == "sample:":
                parsers.append(f"{path.relative_to(root)}:{node.lineno}")
    assert parsers == []
    assert driver.load_source_mesh is samples.load_source_mesh  # stylize_job loads through it

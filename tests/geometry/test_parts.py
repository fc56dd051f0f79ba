"""Part labels: file loading and conversions, crease-weighted spectral segmentation, mIoU, pictures, CLI."""

from __future__ import annotations

import itertools
from collections import Counter

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from geostyle_lab.cli import main
from geostyle_lab.errors import ConfigError, PartsError
from geostyle_lab.geometry import parts
from geostyle_lab.geometry.io import save_mesh
from geostyle_lab.geometry.mesh import Mesh
from geostyle_lab.geometry.parts import (
    face_adjacency,
    face_to_vertex_labels,
    load_part_labels,
    part_colors,
    part_miou,
    save_parts_png,
    segment_parts,
    vertex_to_face_labels,
)
from geostyle_lab.geometry.samples import list_samples, load_sample

# --------------------------------------------------------------------------------------------
# helpers (naive references)
# --------------------------------------------------------------------------------------------


def _connected_parts(faces: np.ndarray, labels: np.ndarray) -> bool:
    """Every label forms one edge-connected set of faces (trimesh adjacency, not the kit's)."""
    adj = trimesh.Trimesh(np.zeros((faces.max() + 1, 3)), faces, process=False).face_adjacency
    same = labels[adj[:, 0]] == labels[adj[:, 1]]
    graph = coo_matrix((np.ones(same.sum()), (adj[same, 0], adj[same, 1])), shape=(len(faces),) * 2)
    comp = connected_components(graph, directed=False)[1]
    return all(len(np.unique(comp[labels == k])) == 1 for k in np.unique(labels))


def _naive_miou(pred, gt):
    """Best mean IoU over all injective matchings of GT parts to predicted parts (brute force)."""
    kp, kg = int(pred.max()) + 1, int(gt.max()) + 1
    iou = np.zeros((kp, kg))
    for i in range(kp):
        for j in range(kg):
            inter = np.sum((pred == i) & (gt == j))
            union = np.sum((pred == i) | (gt == j))
            iou[i, j] = inter / union if union else 0.0
    best = 0.0
    for perm in itertools.permutations(range(max(kp, kg)), kg):
        best = max(best, sum(iou[p, j] for j, p in enumerate(perm) if p < kp))
    return best / kg


def _two_spheres():
    a = trimesh.creation.icosphere(subdivisions=3)
    b = trimesh.creation.icosphere(subdivisions=3)
    v = np.concatenate([a.vertices, b.vertices + [3.0, 0.0, 0.0]])
    f = np.concatenate([a.faces, b.faces + len(a.vertices)])
    return v, f.astype(np.int64)


@pytest.fixture(scope="module")
def humanoid():
    return load_sample("humanoid")


# --------------------------------------------------------------------------------------------
# conversions
# --------------------------------------------------------------------------------------------


def test_vertex_to_face_labels_majority_with_lowest_tie():
    faces = np.array([[0, 1, 2], [0, 1, 3], [2, 3, 4], [4, 4, 4]])
    labels = np.array([5, 5, 1, 7, 2])
    # face 0: 5,5,1 -> 5; face 1: 5,5,7 -> 5; face 2: 1,7,2 -> tie -> 1; face 3: 2
    np.testing.assert_array_equal(vertex_to_face_labels(faces, labels), [5, 5, 1, 2])


def test_face_to_vertex_labels_matches_a_naive_count():
    rng = np.random.default_rng(3)
    faces = rng.integers(0, 40, size=(120, 3))
    labels = rng.integers(0, 4, size=120)
    out = face_to_vertex_labels(faces, labels, 45)
    assert out.shape == (45,) and out.dtype == np.int64
    for v in range(45):
        counts = Counter(int(labels[i]) for i in range(len(faces)) for c in faces[i] if c == v)
        if not counts:
            assert out[v] == -1
        else:
            top = max(counts.values())
            assert out[v] == min(k for k, c in counts.items() if c == top)
    with pytest.raises(ValueError, match=r"\(F, 3\)"):
        face_to_vertex_labels(faces[:, :2], labels, 45)
    with pytest.raises(ValueError, match="face_labels"):
        face_to_vertex_labels(faces, labels[:-1], 45)


def test_face_to_vertex_labels_of_a_sample_agrees_with_its_parts(humanoid):
    s = humanoid
    f, fl, n = s.mesh.faces, s.face_labels, s.mesh.num_vertices
    vl = face_to_vertex_labels(f, fl, n)
    lo = np.full(n, 99)
    hi = np.full(n, -1)
    for c in range(3):
        np.minimum.at(lo, f[:, c], fl)
        np.maximum.at(hi, f[:, c], fl)
    inside = lo == hi  # every face around the vertex is in one part
    assert inside.mean() > 0.9
    np.testing.assert_array_equal(vl[inside], lo[inside])
    assert ((vl >= lo) & (vl <= hi)).all()


# --------------------------------------------------------------------------------------------
# label files
# --------------------------------------------------------------------------------------------

_TET = Mesh(
    vertices=np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]]),
    faces=np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3], [1, 2, 4], [2, 3, 4]]),
)  # 6 faces, 5 vertices


def test_load_per_face_labels_relabels_in_sorted_order(tmp_path):
    path = tmp_path / "labels.npy"
    np.save(path, np.array([12, 12, 7, 30, 7, 12], np.int32))
    out = load_part_labels(path, _TET)
    assert out.dtype == np.int64
    np.testing.assert_array_equal(out, [1, 1, 0, 2, 0, 1])
    np.save(path, np.array([1.0, 1.0, 0.0, 2.0, 0.0, 1.0]))  # whole-number floats are accepted
    np.testing.assert_array_equal(load_part_labels(path, (_TET.vertices, _TET.faces)), [1, 1, 0, 2, 0, 1])


def test_load_per_vertex_labels_converts_to_faces(tmp_path):
    path = tmp_path / "vlabels.npy"
    np.save(path, np.array([3, 3, 8, 8, 8], np.int64))  # 5 values = vertices
    out = load_part_labels(path, _TET)
    expected = vertex_to_face_labels(_TET.faces, np.array([0, 0, 1, 1, 1]))
    np.testing.assert_array_equal(out, expected)
    np.testing.assert_array_equal(out, [0, 0, 1, 1, 1, 1])


@pytest.mark.parametrize(
    "array, message",
    [
        (np.array([0, 1, 2]), "3 labels match neither the mesh's 6 faces nor its 5 vertices"),
        (np.zeros((6, 1), np.int64), "1-D"),
        (np.array([0.0, 1.5, 0, 0, 0, 0]), "non-integer"),
        (np.array([0.0, np.nan, 0, 0, 0, 0]), "NaN"),
        (np.array([0, -1, 0, 0, 0, 0]), "non-negative"),
        (np.array(["a"] * 6), "integers"),
        (np.ones(6, bool), "integers"),
    ],
)
def test_bad_label_files_raise_parts_error_naming_the_file(tmp_path, array, message):
    path = tmp_path / "bad.npy"
    np.save(path, array)
    with pytest.raises(PartsError, match=message) as err:
        load_part_labels(path, _TET)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_missing_or_unreadable_label_files(tmp_path):
    with pytest.raises(PartsError, match="not found"):
        load_part_labels(tmp_path / "nope.npy", _TET)
    garbage = tmp_path / "garbage.npy"
    garbage.write_text("not a numpy file")
    with pytest.raises(PartsError, match="cannot read"):
        load_part_labels(garbage, _TET)
    archive = tmp_path / "two.npy"
    with open(archive, "wb") as fh:
        np.savez(fh, a=np.zeros(6), b=np.zeros(6))
    with pytest.raises(PartsError, match=str(archive)):
        load_part_labels(archive, _TET)


# --------------------------------------------------------------------------------------------
# face graph and crease weights
# --------------------------------------------------------------------------------------------


def test_face_adjacency_of_a_closed_mesh():
    ico = trimesh.creation.icosphere(subdivisions=2)
    pairs, edges = face_adjacency(ico.faces)
    assert len(pairs) == 3 * len(ico.faces) // 2
    ref = {tuple(sorted(p)) for p in ico.face_adjacency.tolist()}
    assert {tuple(sorted(p)) for p in pairs.tolist()} == ref
    for (a, b), e in zip(pairs, edges):
        assert set(e) <= set(ico.faces[a]) & set(ico.faces[b])


def test_face_adjacency_chains_the_faces_of_a_non_manifold_edge():
    """Three faces on the edge (0, 1) stay linked (trimesh's face_adjacency drops such edges), a
    degenerate face is not its own neighbour, and a boundary edge links nothing."""
    f = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4], [2, 1, 5], [5, 5, 6]])
    pairs, edges = face_adjacency(f)
    assert pairs.tolist() == [[0, 1], [1, 2], [0, 3]]
    assert edges.tolist() == [[0, 1], [0, 1], [1, 2]]
    assert face_adjacency(np.zeros((0, 3), np.int64))[0].shape == (0, 2)


def test_crease_weights_cut_concave_folds_only():
    # two triangles sharing the edge (0,0,0)-(1,0,0); the second folded up (concave) or down (convex)
    for lift, concave in ((0.5, True), (-0.5, False), (0.0, False)):
        v = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, -1, 0], [0.5, 1, lift]])
        f = np.array([[0, 2, 1], [0, 1, 3]])  # consistently oriented, normals +z when flat
        pairs, edges = face_adjacency(f)
        normals, _ = parts._face_normals_areas(v, f)
        assert normals[0, 2] > 0
        w = parts._crease_weights(v, f, pairs, edges, normals, sigma=0.1)
        angle = np.arccos(normals[0] @ normals[1])
        expected = np.exp(-angle / 0.1) if concave else 1.0
        np.testing.assert_allclose(w, expected, rtol=1e-9)


# --------------------------------------------------------------------------------------------
# segmentation
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list_samples())
def test_segmentation_recovers_the_ground_truth_parts(name):
    s = load_sample(name)
    k = len(s.part_names)
    labels = segment_parts(s.mesh, k)
    assert labels.shape == (s.mesh.num_faces,) and labels.dtype == np.int64
    assert np.array_equal(np.unique(labels), np.arange(k))
    _, areas = parts._face_normals_areas(s.mesh.vertices, s.mesh.faces)
    assert part_miou(labels, s.face_labels) >= 0.7
    assert part_miou(labels, s.face_labels, areas) >= 0.7
    assert _connected_parts(s.mesh.faces, labels)


def test_segmentation_is_deterministic_and_follows_the_input_layout(humanoid):
    s = humanoid
    a = segment_parts(s.mesh, 6, seed=0)
    b = segment_parts((s.mesh.vertices, s.mesh.faces), 6, seed=0)
    np.testing.assert_array_equal(a, b)
    # first-appearance numbering
    _, first = np.unique(a, return_index=True)
    assert np.all(np.diff(first) > 0)
    # split every vertex into per-face copies (a "soup", as after UV seams): welding restores the graph
    soup_v = s.mesh.vertices[s.mesh.faces].reshape(-1, 3)
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    np.testing.assert_array_equal(segment_parts((soup_v, soup_f), 6), a)


def test_segmentation_of_a_smooth_sphere_gives_k_connected_parts():
    ico = trimesh.creation.icosphere(subdivisions=3)
    for k in (2, 5):
        labels = segment_parts((ico.vertices, ico.faces), k)
        assert np.array_equal(np.unique(labels), np.arange(k))
        assert _connected_parts(ico.faces, labels)
        counts = np.bincount(labels)
        assert counts.min() > 0.3 * counts.mean()  # balanced cuts, no slivers


def test_segmentation_of_separate_components():
    v, f = _two_spheres()
    labels = segment_parts((v, f), 2)
    n = len(f) // 2
    assert len(np.unique(labels[:n])) == 1 and len(np.unique(labels[n:])) == 1 and labels[0] != labels[-1]
    # more components than parts: parts are made of whole components
    labels = segment_parts((v, f), 1)
    assert (labels == 0).all()


def test_segmentation_rejects_bad_part_counts(humanoid):
    for bad in (0, -2, 2.5, True):
        with pytest.raises(ConfigError, match="num_parts"):
            segment_parts(humanoid.mesh, bad)
    with pytest.raises(ConfigError, match="exceeds"):
        segment_parts(_TET, 7)
    with pytest.raises(ValueError, match=r"faces must be \(F, 3\)"):
        segment_parts((_TET.vertices, _TET.faces[:, :2]), 2)


def test_connectivity_cleanup_merges_strays_into_the_longest_border():
    # a chain of 12 faces, face i adjacent to face i+1
    pairs = np.stack([np.arange(11), np.arange(1, 12)], axis=1)
    areas = np.ones(12)
    labels = np.array([1, 1, 1, 0, 2, 2, 2, 2, 0, 0, 0, 0])  # label 0 has a stray face (3)
    for long_side, expected in ((2, 1), (3, 2)):  # the border 2-3 or 3-4 is the longer one
        border = np.ones(11)
        border[long_side] = 5.0
        out = parts._make_connected(labels, pairs, border, areas)
        want = labels.copy()
        want[3] = expected
        np.testing.assert_array_equal(out, want)
    # strays of strays: two adjacent stray pieces end in kept parts, all labels stay connected
    labels = np.array([0, 0, 0, 1, 2, 1, 1, 1, 1, 2, 2, 2])
    out = parts._make_connected(labels, pairs, np.ones(11), areas)
    for k in np.unique(out):
        idx = np.flatnonzero(out == k)
        assert np.all(np.diff(idx) == 1)
    # whole components are kept even when a label has several of them
    pairs2 = np.array([[0, 1], [2, 3]])
    out = parts._make_connected(np.array([0, 0, 0, 0]), pairs2, np.ones(2), np.ones(4))
    np.testing.assert_array_equal(out, [0, 0, 0, 0])


def test_merge_joins_across_strong_borders_first():
    pairs = np.stack([np.arange(5), np.arange(1, 6)], axis=1)  # chain of 6 faces
    pieces = np.array([0, 0, 1, 1, 2, 2])
    weights = np.array([1.0, 1.0, 1.0, 1e-6, 1.0])  # a crease between faces 3 and 4
    out = parts._merge_to(pieces, pairs, weights, np.ones(6), 2)
    np.testing.assert_array_equal(out, [0, 0, 0, 0, 1, 1])
    weights = np.array([1.0, 1e-6, 1.0, 1.0, 1.0])  # the crease between faces 1 and 2
    np.testing.assert_array_equal(parts._merge_to(pieces, pairs, weights, np.ones(6), 2), [0, 0, 1, 1, 1, 1])
    # separate components (no adjacent pieces): the two smallest merge
    pairs = np.array([[0, 1], [2, 3], [4, 5]])
    out = parts._merge_to(np.array([0, 0, 1, 1, 2, 2]), pairs, np.ones(3), np.array([5, 5, 1, 1, 1, 1.0]), 2)
    np.testing.assert_array_equal(out, [0, 0, 1, 1, 1, 1])


def test_segmentation_tolerates_vertex_noise(humanoid):
    s = humanoid
    rng = np.random.default_rng(0)
    noisy = s.mesh.vertices + rng.normal(scale=0.002, size=s.mesh.vertices.shape)  # ~7% of an edge
    labels = segment_parts((noisy, s.mesh.faces), len(s.part_names))
    assert part_miou(labels, s.face_labels) >= 0.8
    assert _connected_parts(s.mesh.faces, labels)


# --------------------------------------------------------------------------------------------
# mIoU, colours, pictures
# --------------------------------------------------------------------------------------------


def test_part_miou_matches_brute_force():
    rng = np.random.default_rng(0)
    gt = rng.integers(0, 4, size=200)
    assert part_miou(gt, gt) == 1.0
    perm = np.array([2, 0, 3, 1])
    assert part_miou(perm[gt], gt) == 1.0
    for kp in (3, 4, 5):
        pred = np.where(rng.random(200) < 0.7, perm[gt] % kp, rng.integers(0, kp, size=200))
        assert part_miou(pred, gt) == pytest.approx(_naive_miou(pred, gt), abs=1e-12)
    # area weights: a face with weight 3 counts as three faces
    pred, gt = np.array([0, 0, 1]), np.array([0, 1, 1])
    rep_p, rep_g = np.array([0, 0, 1, 1, 1]), np.array([0, 1, 1, 1, 1])
    assert part_miou(pred, gt, np.array([1.0, 1.0, 3.0])) == pytest.approx(part_miou(rep_p, rep_g))


def test_part_colors_are_stable_and_distinct():
    c3, c30 = part_colors(3), part_colors(30)
    assert c3.shape == (3, 3) and c30.shape == (30, 3)
    np.testing.assert_array_equal(c30[:3], c3)
    assert ((c30 >= 0) & (c30 <= 1)).all()
    d = np.linalg.norm(c30[:, None] - c30[None], axis=-1) + np.eye(30)
    assert d.min() > 0.05
    assert part_colors(0).shape == (0, 3)


def test_save_parts_png_draws_every_part(tmp_path, humanoid):
    s = humanoid
    path = save_parts_png(tmp_path / "p.png", s.mesh.vertices, s.mesh.faces, s.face_labels, size=200)
    img = np.asarray(Image.open(path).convert("RGB"), np.float64) / 255.0
    assert img.shape == (200, 400, 3)
    assert (img.sum(-1) < 2.9).mean() > 0.02  # something drawn on the white background
    hue = img / np.maximum(img.max(-1, keepdims=True), 1e-6)  # shading scales colours
    for color in part_colors(len(s.part_names)):
        ref = color / color.max()
        assert (np.linalg.norm(hue - ref, axis=-1) < 0.06).sum() > 20


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def test_cli_parts_writes_labels_and_png_and_refuses_overwrite(tmp_path, capsys, humanoid):
    mesh_path = tmp_path / "humanoid.obj"
    save_mesh(mesh_path, humanoid.mesh)
    out = tmp_path / "labels.npy"
    assert main(["parts", str(mesh_path), "--num-parts", "6", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "faces per part" in printed and "labels.png" in printed
    assert (tmp_path / "labels.png").is_file()
    labels = load_part_labels(out, humanoid.mesh)
    assert part_miou(labels, humanoid.face_labels) >= 0.7
    before = out.read_bytes()

    assert main(["parts", str(mesh_path), "--num-parts", "4", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "exists" in err and "--overwrite" in err
    assert out.read_bytes() == before
    (tmp_path / "labels.npy").unlink()  # the PNG alone also blocks
    assert main(["parts", str(mesh_path), "--num-parts", "4", "--out", str(out)]) == 2
    assert "labels.png" in capsys.readouterr().err

    assert main(["parts", "sample:humanoid", "--num-parts", "4", "--out", str(out), "--overwrite"]) == 0
    assert len(np.unique(np.load(out))) == 4


@pytest.mark.parametrize(
    "argv, message",
    [
        (["sample:humanoid", "--num-parts", "3", "--out", "x.txt"], ".npy"),
        (["sample:humanoid", "--num-parts", "0", "--out", "x.npy"], "--num-parts"),
        (["sample:dragon", "--num-parts", "3", "--out", "x.npy"], "unknown sample"),
        (["missing.obj", "--num-parts", "3", "--out", "x.npy"], "missing.obj"),
    ],
)
def test_cli_parts_errors_are_one_line(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    assert main(["parts", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
    assert not (tmp_path / "x.npy").exists()

"""Tests of geostyle_lab.metrics: analytic cases for every metric, naive references, evaluate()."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from geostyle_lab import metrics as M
from geostyle_lab.errors import GeoStyleError
from geostyle_lab.guidance.references_io import References, render_references


# --- shapes ----------------------------------------------------------------------------------
def icosphere(subdivisions: int = 3, scale=(1.0, 1.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(s.vertices, dtype=np.float64) * np.asarray(scale), np.asarray(s.faces, dtype=np.int64)


def grid(n: int = 10, plane: str = "xy") -> tuple[np.ndarray, np.ndarray]:
    """A unit square in ``plane`` split into n×n cells of two triangles each (normal +axis)."""
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    uv = np.stack([i.ravel(), j.ravel()], axis=1) / n
    v = np.zeros((len(uv), 3))
    axes = {"xy": (0, 1), "yz": (1, 2), "zx": (2, 0)}[plane]
    v[:, axes[0]], v[:, axes[1]] = uv[:, 0], uv[:, 1]
    idx = lambda a, b: a * (n + 1) + b  # noqa: E731
    faces = []
    for a in range(n):
        for b in range(n):
            faces.append([idx(a, b), idx(a + 1, b), idx(a + 1, b + 1)])
            faces.append([idx(a, b), idx(a + 1, b + 1), idx(a, b + 1)])
    return v, np.asarray(faces, dtype=np.int64)


def box() -> tuple[np.ndarray, np.ndarray]:
    b = trimesh.creation.box()
    return np.asarray(b.vertices, dtype=np.float64), np.asarray(b.faces, dtype=np.int64)


def naive_distortion(source: np.ndarray, result: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-face σ_max/σ_min of the map from the source triangle (in its own 2D frame) to the result."""
    out = []
    for f in faces:
        p0, p1, p2 = source[f]
        q0, q1, q2 = result[f]
        e1 = (p1 - p0) / np.linalg.norm(p1 - p0)
        n = np.cross(p1 - p0, p2 - p0)
        e2 = np.cross(n / np.linalg.norm(n), e1)
        src2d = np.array([[(p1 - p0) @ e1, (p2 - p0) @ e1], [(p1 - p0) @ e2, (p2 - p0) @ e2]])  # (2, 2)
        dst = np.stack([q1 - q0, q2 - q0], axis=1)  # (3, 2)
        s = np.linalg.svd(dst @ np.linalg.inv(src2d), compute_uv=False)
        out.append(s[0] / s[1])
    return np.asarray(out)


# --- chamfer -----------------------------------------------------------------------------------
def test_chamfer_of_identical_meshes_is_zero():
    v, f = icosphere(3)
    assert M.chamfer_distance(v, f, v, f, samples=4000) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("shift", [0.05, 0.2])
def test_chamfer_of_plane_shifted_along_its_normal_is_the_shift(shift):
    v, f = grid(20)
    d = M.chamfer_distance(v, f, v + [0.0, 0.0, shift], f, samples=20000)
    assert d == pytest.approx(shift, rel=1e-2)


def test_chamfer_to_source_in_evaluate_is_relative_to_the_extent():
    v, f = grid(20)
    out = M.evaluate(v, f, v + [0.0, 0.0, 0.1], f)
    assert out["chamfer_to_source"] == pytest.approx(0.1 / np.sqrt(2.0), rel=1e-2)


def test_chamfer_grows_with_the_deformation():
    v, f = icosphere(3)
    small = M.chamfer_distance(v, f, v * 1.02, f, samples=5000)
    large = M.chamfer_distance(v, f, v * 1.2, f, samples=5000)
    assert large > 3 * small > 0


# --- jacobian distortion ------------------------------------------------------------------------
def test_jacobian_distortion_of_similarity_is_one():
    v, f = icosphere(3)
    rot = Rotation.random(random_state=0).as_matrix()
    d = M.jacobian_distortion(v, 3.0 * v @ rot.T + [1.0, -2.0, 0.5], f)
    assert d["mean"] == pytest.approx(1.0, abs=1e-9)
    assert d["max"] == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("plane, expected", [("xy", 2.0), ("zx", 2.0), ("yz", 1.0)])
def test_jacobian_distortion_of_anisotropic_scale_on_axis_aligned_planes(plane, expected):
    v, f = grid(4, plane)
    d = M.jacobian_distortion(v, v * [2.0, 1.0, 1.0], f)
    assert d["mean"] == pytest.approx(expected, abs=1e-9)
    assert d["max"] == pytest.approx(expected, abs=1e-9)


def test_jacobian_distortion_of_anisotropic_scale_on_a_box():
    v, f = box()  # 4 faces in each axis plane: x-stretch is 2 on the xy and zx faces, 1 on the yz ones
    d = M.jacobian_distortion(v, v * [2.0, 1.0, 1.0], f)
    assert d["mean"] == pytest.approx(5.0 / 3.0, abs=1e-9)
    assert d["max"] == pytest.approx(2.0, abs=1e-9)


def test_jacobian_distortion_matches_naive_per_face_reference():
    v, f = icosphere(2, scale=(1.0, 0.7, 0.4))
    a = np.random.default_rng(0).normal(size=(3, 3)) + 2 * np.eye(3)
    result = v @ a.T + 0.01 * np.random.default_rng(1).normal(size=v.shape)
    naive = naive_distortion(v, result, f)
    d = M.jacobian_distortion(v, result, f)
    assert d["mean"] == pytest.approx(naive.mean(), rel=1e-9)
    assert d["max"] == pytest.approx(naive.max(), rel=1e-9)


# --- inverted faces -------------------------------------------------------------------------------
def test_inverted_faces_zero_for_rotated_scaled_translated_copy():
    v, f = icosphere(3, scale=(1.0, 0.6, 0.8))
    rot = Rotation.random(random_state=3).as_matrix()
    assert M.inverted_faces(v, 2.5 * v @ rot.T + [3.0, 1.0, -2.0], f) == 0


def test_inverted_faces_counts_a_mirrored_region():
    v, f = grid(10)
    fold = 0.8  # mirror the strip x >= 0.8 onto the other side of the line x = 0.8
    result = v.copy()
    region = v[:, 0] >= fold - 1e-12
    result[region, 0] = 2 * fold - v[region, 0]
    expected = int((v[f].mean(axis=1)[:, 0] > fold).sum())
    assert expected == 40
    assert M.inverted_faces(v, result, f) == expected


def test_inverted_faces_counts_nonpositive_jacobian_determinants_once():
    v, f = icosphere(2)
    jac = torch.eye(3).repeat(len(f), 1, 1)
    jac[3] = torch.diag(torch.tensor([-1.0, 1.0, 1.0]))
    jac[7] = torch.zeros(3, 3)
    assert M.inverted_faces(v, v, f, jac) == 2
    # a face flipped both geometrically and by its Jacobian counts once
    vv, ff = grid(10)
    result = vv.copy()
    region = vv[:, 0] >= 0.8 - 1e-12
    result[region, 0] = 1.6 - vv[region, 0]
    flipped = np.flatnonzero(vv[ff].mean(axis=1)[:, 0] > 0.8)
    jac = torch.eye(3).repeat(len(ff), 1, 1)
    jac[flipped[0]] = -torch.eye(3)
    assert M.inverted_faces(vv, result, ff, jac) == len(flipped)


# --- edge lengths, topology, normals -----------------------------------------------------------------
@pytest.mark.parametrize("s", [0.5, 3.0])
def test_edge_length_ratio_of_uniform_scale(s):
    v, f = icosphere(2)
    r = M.edge_length_ratio(v, s * v + 1.0, f)
    assert r["min"] == pytest.approx(s, rel=1e-12)
    assert r["max"] == pytest.approx(s, rel=1e-12)


def test_edge_length_ratio_of_box_stretch():
    v, f = box()  # x-edges double, y/z edges keep their length
    r = M.edge_length_ratio(v, v * [2.0, 1.0, 1.0], f)
    assert r["min"] == pytest.approx(1.0)
    assert r["max"] == pytest.approx(2.0)


def test_euler_characteristic():
    v, f = icosphere(3)
    assert M.euler_characteristic(len(v), f) == 2
    t = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3)
    assert M.euler_characteristic(len(t.vertices), np.asarray(t.faces)) == 0
    gv, gf = grid(5)
    assert M.euler_characteristic(len(gv), gf) == 1  # a disc


def test_normal_consistency():
    v, f = grid(6)
    assert M.normal_consistency(v, f) == pytest.approx(1.0, abs=1e-12)
    bv, bf = box()  # 6 face diagonals (cos 1) and 12 cube edges (cos 0) -> 1/3
    assert M.normal_consistency(bv, bf) == pytest.approx(1.0 / 3.0, abs=1e-12)
    coarse, fine = icosphere(1), icosphere(3)
    assert M.normal_consistency(*coarse) < M.normal_consistency(*fine) < 1.0


# --- silhouettes --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ellipsoid():
    return icosphere(3, scale=(1.0, 0.45, 0.7))


def test_silhouette_iou_is_one_against_own_hard_references(ellipsoid):
    v, f = ellipsoid
    refs = render_references((v, f), n_views=4, resolution=64, supersample=1, normalize=False)
    assert M.silhouette_iou(v, f, refs, resolution=64) == pytest.approx(1.0, abs=1e-6)
    # antialiased references at another resolution: only edge pixels disagree
    refs_aa = render_references((v, f), n_views=4, resolution=128, supersample=2, normalize=False)
    assert M.silhouette_iou(v, f, refs_aa, resolution=128) > 0.97


def test_silhouette_iou_lower_for_a_different_shape(ellipsoid):
    v, f = ellipsoid
    refs = render_references((v, f), n_views=4, resolution=64, supersample=1, normalize=False)
    sv, sf = icosphere(3, scale=(0.6, 0.6, 0.6))
    other = M.silhouette_iou(sv, sf, refs, resolution=64)
    assert 0.0 < other < 0.8


def test_silhouette_iou_without_views_takes_the_best_candidate(ellipsoid):
    v, f = ellipsoid
    refs = render_references((v, f), n_views=4, resolution=64, supersample=1, normalize=False)
    unposed = References(refs.images, None, list(refs.files))
    # the references sit at azimuths 0/90/180/270, elevation 20: all among the candidates
    assert M.silhouette_iou(v, f, unposed, resolution=64) == pytest.approx(1.0, abs=1e-6)
    sv, sf = icosphere(3, scale=(0.6, 0.6, 0.6))
    assert M.silhouette_iou(sv, sf, unposed, resolution=64) < 0.8


def test_silhouette_iou_rejects_rgb_references(ellipsoid):
    v, f = ellipsoid

    class Rgb:
        images = torch.zeros(2, 3, 16, 16)
        views = None

    with pytest.raises(GeoStyleError, match=r"\(N, 4, H, W\)"):
        M.silhouette_iou(v, f, Rgb())


# --- evaluate -------------------------------------------------------------------------------------------
REQUIRED = ("silhouette_iou_source", "silhouette_iou_result", "chamfer_to_source", "inverted_faces",
            "faces_identical")


def test_evaluate_keys_and_values_for_an_unchanged_result(ellipsoid):
    v, f = ellipsoid
    refs = render_references((v, f), n_views=2, resolution=48, supersample=1, normalize=False)
    out = M.evaluate(v, f, v.copy(), f.copy(), refs, resolution=48)
    for key in REQUIRED:
        assert key in out
    assert out["faces_identical"] is True and out["vertex_count_identical"] is True
    assert out["inverted_faces"] == 0
    assert out["euler_source"] == out["euler_result"] == 2
    assert out["jacobian_distortion_mean"] == pytest.approx(1.0)
    assert out["edge_length_ratio_min"] == pytest.approx(1.0)
    assert out["edge_length_ratio_max"] == pytest.approx(1.0)
    assert out["silhouette_iou_source"] == pytest.approx(1.0, abs=1e-6)
    assert out["silhouette_iou_result"] == pytest.approx(1.0, abs=1e-6)
    assert out["fid"] is None and "Inception" in out["fid_note"]


def test_evaluate_without_references_and_with_other_faces():
    v, f = icosphere(2)
    other_v, other_f = icosphere(1)
    out = M.evaluate(v, f, other_v, other_f)
    assert out["faces_identical"] is False
    assert out["inverted_faces"] is None
    assert out["silhouette_iou_source"] is None and out["silhouette_iou_result"] is None
    assert out["chamfer_to_source"] > 0


def test_inverted_faces_ignores_a_part_rotated_by_ninety_degrees():
    """A pose change (one part swung by 90°) is not an inversion; a 180° flip of the same part is."""
    v, f = grid(10)
    region = v[:, 0] >= 0.5 - 1e-12
    swung = v.copy()  # rotate the strip x >= 0.5 by 90° about the line x = 0.5 (a hinge)
    swung[region, 2] = v[region, 0] - 0.5
    swung[region, 0] = 0.5
    assert M.inverted_faces(v, swung, f) == 0
    flipped = v.copy()
    flipped[region, 0] = 1.0 - v[region, 0]
    assert M.inverted_faces(v, flipped, f) == int((v[f].mean(axis=1)[:, 0] > 0.5).sum())

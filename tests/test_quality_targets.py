"""The known maps that make the real-mesh benchmark's targets, and the affine ceiling
(geostyle_lab/quality.py): identities, analytic cases, and the ceiling's exactness on maps it
can express."""

from __future__ import annotations

import numpy as np
import pytest

from geostyle_lab.geometry.mesh import Mesh, normalize
from geostyle_lab.geometry.samples import load_sample
from geostyle_lab.quality import (
    REAL_MESHES,
    REAL_PAIRS,
    Pair,
    affine_ceiling,
    affine_fit,
    bend,
    bulge,
    lengthen_below,
    radial_arch,
    radial_stretch,
    real_mesh_path,
    separate_components,
    taper,
    twist,
)


@pytest.fixture(scope="module")
def points():
    return np.random.default_rng(0).uniform(-1, 1, (500, 3))


def test_zero_amount_maps_are_the_identity(points):
    v = points
    for out in (radial_stretch(v, r0=0.2, factor=1.0), radial_arch(v, r0=0.2, height=0.0),
                lengthen_below(v, level=0.0, factor=1.0), bend(v, along=1, toward=0, amount=0.0),
                taper(v, along=1, amount=0.0), twist(v, along=1, degrees=0.0),
                bulge(v, center=(0, 0, 0), radius=0.3, amount=0.0)):
        assert np.allclose(out, v, atol=1e-12)


def test_radial_stretch_keeps_the_inside_and_stretches_beyond(points):
    out = radial_stretch(points, r0=0.5, factor=2.0)
    r = np.linalg.norm(points[:, [0, 2]], axis=1)
    r_out = np.linalg.norm(out[:, [0, 2]], axis=1)
    inside = r <= 0.5
    assert np.array_equal(out[inside], points[inside])
    assert np.allclose(r_out[~inside] - 0.5, 2.0 * (r[~inside] - 0.5))
    assert np.array_equal(out[:, 1], points[:, 1])  # heights unchanged


def test_lengthen_below_is_continuous_and_stretches_by_the_factor():
    y = np.linspace(-1, 1, 20001)
    v = np.c_[np.zeros_like(y), y, np.zeros_like(y)]
    out = lengthen_below(v, level=-0.2, factor=1.5, band=0.1)[:, 1]
    assert np.all(np.diff(out) > 0)  # monotone, no fold
    slope = np.diff(out) / np.diff(y)
    assert np.abs(np.diff(slope)).max() < 1e-3  # continuous derivative
    assert np.allclose(slope[y[1:] < -0.25], 1.5) and np.allclose(slope[y[:-1] > -0.09], 1.0)
    assert np.array_equal(out[y > -0.1 + 1e-9], y[y > -0.1 + 1e-9])


def test_bend_twist_taper_analytic(points):
    b = bend(points, along=1, toward=0, amount=0.5)
    u = (points[:, 1] - points[:, 1].min()) / np.ptp(points[:, 1])
    assert np.allclose(b[:, 0] - points[:, 0], 0.5 * u**2)
    t = twist(points, along=1, degrees=40.0)
    c = points[:, [0, 2]].mean(0)
    radial = np.linalg.norm(points[:, [0, 2]] - c, axis=1)
    assert np.allclose(np.linalg.norm(t[:, [0, 2]] - c, axis=1), radial)
    tp = taper(points, along=1, amount=0.3)
    top, bottom = points[:, 1].argmax(), points[:, 1].argmin()
    c = points[:, [0, 2]].mean(0)
    assert np.allclose(tp[top, [0, 2]] - c, 1.3 * (points[top, [0, 2]] - c))
    assert np.allclose(tp[bottom, [0, 2]] - c, 0.7 * (points[bottom, [0, 2]] - c))


def _pair(change_map):
    sample = load_sample("table")
    src, _ = normalize(sample.mesh.vertices)
    tgt, _ = normalize(change_map(src, sample.mesh.faces))
    return Pair("t", Mesh(vertices=src, faces=sample.mesh.faces), sample.face_labels,
                Mesh(vertices=tgt, faces=sample.mesh.faces.copy()), "test"), sample.face_labels


def test_affine_ceiling_is_exact_on_affine_maps_and_not_on_a_bend():
    rng = np.random.default_rng(1)
    a = np.eye(3) + 0.2 * rng.standard_normal((3, 3))
    pair, labels = _pair(lambda v, f: v @ a.T + 0.1)
    assert affine_ceiling(pair, labels)["affine_ratio"] < 0.05  # Chamfer of exact maps: sampling noise
    pair, labels = _pair(lambda v, f: bend(v, along=1, toward=0, amount=0.6))
    one = np.zeros_like(labels)
    whole = affine_ceiling(pair, one)["affine_ratio"]
    assert 0.2 < whole < 1.0  # one affine map cannot bend
    assert affine_ceiling(pair, labels)["affine_ratio"] < whole  # a map per part gets closer


def test_affine_fit_reproduces_an_affine_map_exactly():
    rng = np.random.default_rng(2)
    a = np.eye(3) + 0.2 * rng.standard_normal((3, 3))
    pair, labels = _pair(lambda v, f: v @ a.T + 0.1)
    np.testing.assert_allclose(affine_fit(pair, labels), pair.target.vertices, atol=1e-9)
    small = Mesh(vertices=pair.target.vertices[:3], faces=np.array([[0, 1, 2]]))
    other = Pair("u", pair.source, labels, small, "a target with no vertex correspondence")
    assert affine_fit(other, labels) is None


def test_separate_components_moves_each_component_rigidly_outward():
    va = np.random.default_rng(0).uniform(-0.1, 0.1, (30, 3))
    v = np.concatenate([va - [0.5, 0, 0], va + [0.5, 0, 0]])
    f = np.array([[0, i, i + 1] for i in range(1, 29)])  # a fan: one component
    faces = np.concatenate([f, f + 30])
    out = separate_components(v, faces, distance=0.2, scale=1.0)
    assert np.allclose(out[:30] - v[:30], [-0.2, 0, 0]) and np.allclose(out[30:] - v[30:], [0.2, 0, 0])


def test_real_pairs_name_their_meshes_and_ask_for_the_fetch(monkeypatch, tmp_path):
    monkeypatch.setenv("GEOSTYLE_REAL_MESHES", str(tmp_path))
    assert {"spider", "cow", "armadillo"} <= set(REAL_MESHES) and len(REAL_PAIRS) >= 8
    with pytest.raises(Exception, match="fetch_meshes.py"):
        real_mesh_path("cow")

"""The `paper` and `official` presets against the official code's mechanics, on tiny inputs.

Framing, symmetry rule, encoder views and the official coarse step are checked here against
hand-computed values; the SDS scale is in tests/test_sds.py. See docs/fidelity.md.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from geostyle_lab.config import StylizeConfig
from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.mesh import Mesh, normalize
from geostyle_lab.pipeline import Stylizer
from geostyle_lab.render import Renderer
from geostyle_lab.render.cameras import Views


def unit_cube(offset=(3.0, -1.0, 2.0)) -> Mesh:
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return Mesh(vertices=np.asarray(box.vertices) + offset, faces=np.asarray(box.faces, dtype=np.int64))


# --- framing ------------------------------------------------------------------------------------
def test_normalize_frames_of_a_unit_cube():
    cube = unit_cube()
    big, norm = normalize(cube.vertices, frame="largest_side")
    np.testing.assert_allclose(big.min(0), -1.0) and np.testing.assert_allclose(big.max(0), 1.0)
    assert norm.scale == pytest.approx(2.0)
    small, _ = normalize(cube.vertices)  # kit default: diagonal 2
    np.testing.assert_allclose(small.max(0), 1.0 / math.sqrt(3.0))
    np.testing.assert_allclose(norm.invert(big), cube.vertices)
    with pytest.raises(ConfigError, match="frame"):
        normalize(cube.vertices, frame="unit")


@pytest.mark.parametrize(("frame", "half_side"), [("largest_side", 1.0), ("diagonal", 1.0 / math.sqrt(3.0))])
def test_unit_cube_fills_the_official_share_of_the_frame(frame, half_side):
    """Official framing: a cube of side 2 at distance 5, FOV 30°, seen face on: its front face
    (depth 5 - 1 = 4) spans 2 · (1/4) / tan 15° = 93.3 % of the image width."""
    res = 64
    cfg = StylizeConfig().override({"frame": frame, "symmetry": "off"})
    st = Stylizer(cfg, unit_cube(), guidance=None)
    v = torch.as_tensor(st.mesh.vertices, dtype=torch.float64)
    np.testing.assert_allclose(v.abs().max(0).values.numpy(), half_side, rtol=1e-12)
    assert st._cfg_distance == 5.0
    views = Views.from_angles([0.0], [0.0], distance=st._cfg_distance, fov=30.0, dtype=torch.float64)
    uv = views.project(v, res, res)[0]
    front = uv[:, 2].abs() < uv[:, 2].abs().mean()  # the 4 corners nearer the camera
    width = float(uv[front, 0].max() - uv[front, 0].min())
    expected = res * half_side / (5.0 - half_side) / math.tan(math.radians(15.0))
    assert width == pytest.approx(expected, rel=1e-9)
    if frame == "largest_side":
        assert width / res == pytest.approx(0.933, abs=1e-3)
    # the renderer agrees: the silhouette's middle row covers that many pixels (±1 at the edges)
    out = Renderer(resolution=res, sigma=0.0)(v.float(), torch.as_tensor(st.mesh.faces), views.to(dtype=torch.float32))
    alpha = out["alpha"][0].squeeze()
    covered = float((alpha[res // 2] > 0.5).sum())
    assert abs(covered - expected) <= 1.5


def test_distance_relative_multiplies_by_the_normalized_diagonal():
    cube = unit_cube()
    rel = StylizeConfig().override({"distance_relative": True, "symmetry": "off"})
    assert Stylizer(rel, cube, guidance=None)._cfg_distance == 10.0  # diagonal frame: 5 × 2
    big = rel.override({"frame": "largest_side"})
    assert Stylizer(big, cube, guidance=None)._cfg_distance == pytest.approx(5.0 * 2.0 * math.sqrt(3.0))


def test_aux_radius_is_in_normalized_units_in_the_official_frame():
    cube = unit_cube()
    for frame in ("diagonal", "largest_side"):
        cfg = StylizeConfig().override({"frame": frame, "symmetry": "off", "aux_samples": 8})
        st = Stylizer(cfg, cube, guidance=None)
        assert st.aux.radius == pytest.approx(0.03)


# --- symmetry rule ------------------------------------------------------------------------------
def _official_rule_naive(v, pair_tol, plane_tol):
    """The official rule written out with a dense distance matrix (test reference only)."""
    side = float((v.max(0) - v.min(0)).max())
    c = v.mean(0)
    _, vecs = np.linalg.eigh(np.cov((v - c).T))
    out = []
    for n in vecs.T:
        r = v - 2.0 * ((v - c) @ n)[:, None] * n
        d = np.linalg.norm(r[:, None] - v[None], axis=-1)
        j, dmin = d.argmin(1), d.min(1)
        ok = (dmin < pair_tol * side) & (j != np.arange(len(v)))
        pairs = {tuple(sorted(p)) for p in zip(np.nonzero(ok)[0].tolist(), j[ok].tolist())}
        if len(pairs) >= len(v) // 10 and ok.any() and dmin[ok].mean() < plane_tol * side:
            out.append((n if n[np.argmax(np.abs(n))] > 0 else -n, sorted(pairs)))
    return out


@pytest.mark.parametrize("shift", [0.0, 0.004, 0.03])
def test_official_symmetry_rule_matches_its_naive_statement(shift):
    from geostyle_lab.geometry.symmetry import detect_symmetry

    rng = np.random.default_rng(0)
    half = rng.uniform(0.1, 1.0, (40, 3)) * [1.0, 2.0, 3.0]
    v = np.concatenate([half, half * [-1.0, 1.0, 1.0]])
    v[:10, 1] += shift * 6.0  # the first ten pairs off by `shift` of the largest side (about 6)
    for pair_tol, plane_tol in ((0.001, 0.001), (0.01, 0.001), (0.01, 0.01)):
        ours = detect_symmetry(v, mode="official", pair_tol=pair_tol, max_mean_tol=plane_tol)
        ref = _official_rule_naive(v, pair_tol, plane_tol)
        assert len(ours) == len(ref)
        for plane, (normal, pairs) in zip(ours, ref):
            np.testing.assert_allclose(plane.normal, normal, atol=1e-12)
            assert plane.pairs.tolist() == [list(p) for p in pairs]
    found = detect_symmetry(v, mode="official")
    if shift == 0.0:  # exact mirror halves: the x plane with all 40 pairs, the only plane
        assert len(found) == 1 and abs(found[0].normal[0]) == pytest.approx(1.0, abs=1e-9)
        assert found[0].pairs.tolist() == [[i, i + 40] for i in range(40)]
    else:  # the moved pairs tilt the PCA axes and move the centroid: the official rule gives up
        assert found == []


def test_stylize_uses_the_configured_symmetry_rule():
    """A cube with one vertex nudged by 0.5 % of its side: the kit's tolerant rule still finds its
    planes, the official rule (0.001 of the side, planes through the moved centroid) finds fewer."""
    cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    cube = cube.subdivide().subdivide()
    v = np.asarray(cube.vertices).copy()
    v[0] += 0.005
    mesh = Mesh(vertices=v, faces=np.asarray(cube.faces, dtype=np.int64))
    counts = {}
    for rule in ("tolerant", "official"):
        cfg = StylizeConfig().override({"symmetry": "auto", "symmetry_rule": rule, "aux_samples": 8})
        counts[rule] = len(Stylizer(cfg, mesh, guidance=None).planes)
    assert counts["tolerant"] == 3 and counts["official"] < 3
    off = StylizeConfig().override({"symmetry": "off", "symmetry_rule": "official"})
    assert Stylizer(off, mesh, guidance=None).planes == []


# --- encoder fit views --------------------------------------------------------------------------
def test_official_encoder_views_distribution():
    from scipy import stats

    from geostyle_lab.render import encoder_fit_views

    views = encoder_fit_views(4000, torch.Generator().manual_seed(0), distribution="official",
                              dtype=torch.float64)
    el, az = views.elevation.numpy(), views.azimuth.numpy()
    assert el.min() >= 0.0 and el.max() < 30.0 and az.min() >= 0.0 and az.max() < 361.0
    # elevation / 30 is Beta(1, 5): mean 1/6, and a KS test against its CDF 1 - (1 - x)^5
    assert el.mean() / 30.0 == pytest.approx(1.0 / 6.0, abs=0.01)
    assert stats.kstest(el / 30.0, stats.beta(1, 5).cdf).pvalue > 1e-3
    assert stats.kstest(az / 361.0, "uniform").pvalue > 1e-3
    assert torch.all(views.distance == 5.0) and torch.all(views.fov == 30.0)
    again = encoder_fit_views(4000, torch.Generator().manual_seed(0), distribution="official",
                              dtype=torch.float64)
    assert torch.equal(again.elevation, views.elevation)
    kit = encoder_fit_views(500, torch.Generator().manual_seed(0), dtype=torch.float64)
    assert kit.elevation.min() >= 10.0 and kit.elevation.max() <= 30.0
    with pytest.raises(ConfigError, match="distribution"):
        encoder_fit_views(3, distribution="beta")

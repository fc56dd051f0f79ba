"""Reflective symmetry: plane detection (docs/method.md §7) and the symmetry losses L_mid, L_dir."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from geostyle_lab.errors import ConfigError, MeshError, ShapeError
from geostyle_lab.geometry.symmetry import (
    MODES,
    detect_symmetry,
    mirror_pairs,
    reflect_points,
    symmetry_excess,
    symmetry_loss,
)

# ----------------------------------------------------------------------------------------------
# test shapes: unions of box surfaces sampled on a lattice (exactly symmetric vertex sets)
# ----------------------------------------------------------------------------------------------


def lattice_box(center, half, h=0.05) -> np.ndarray:
    """Lattice points on the surface of an axis-aligned box (spacing about ``h``)."""
    half = np.asarray(half, float)
    n = np.maximum(np.round(half / h).astype(int), 1)
    grid = np.stack(np.meshgrid(*[np.arange(-k, k + 1) for k in n], indexing="ij"), -1).reshape(-1, 3)
    return grid[(np.abs(grid) == n).any(1)] * (half / n) + np.asarray(center, float)


def union(parts) -> np.ndarray:
    """The box surfaces' lattice points, coincident points merged (sorted: deterministic)."""
    return np.unique(np.round(np.concatenate([lattice_box(c, h) for c, h in parts]), 12), axis=0)


def quadruped() -> np.ndarray:
    """Mirror plane x = 0 only (the head breaks z, the legs break y)."""
    parts = [((0, 0, 0), (0.3, 0.25, 0.8)), ((0, 0.35, 0.9), (0.2, 0.2, 0.25)),
             ((0, 0.1, -0.95), (0.05, 0.05, 0.2))]
    parts += [((0.2 * sx, -0.5, z), (0.08, 0.3, 0.08)) for sx in (-1, 1) for z in (-0.6, 0.6)]
    return union(parts)


def table(square: bool) -> np.ndarray:
    """Rectangular: planes x = 0, z = 0. Square: also the diagonals x = +-z (equal PCA variances)."""
    a, b = (0.6, 0.6) if square else (0.8, 0.5)
    parts = [((0, 0, 0), (a, 0.05, b))]
    legs = [(sx * (a - 0.1), -0.45, sz * (b - 0.1)) for sx in (-1, 1) for sz in (-1, 1)]
    parts += [(leg, (0.05, 0.4, 0.05)) for leg in legs]
    return union(parts)


SHAPES = {
    "quadruped": (quadruped, [(1, 0, 0)]),
    "table": (lambda: table(False), [(1, 0, 0), (0, 0, 1)]),
    "square_table": (lambda: table(True), [(1, 0, 0), (0, 0, 1), (1, 0, 1), (1, 0, -1)]),
}


def posed(v: np.ndarray, normals, seed: int, noise: float = 0.0):
    """Random rotation + translation (+ Gaussian noise, sigma = noise * bbox diagonal)."""
    rng = np.random.default_rng(seed)
    rot = Rotation.random(random_state=seed).as_matrix()
    shift = rng.normal(size=3) * 3.0
    w = v @ rot.T + shift
    if noise:
        w = w + rng.normal(size=w.shape) * noise * np.linalg.norm(w.max(0) - w.min(0))
    truth = [rot @ (np.asarray(n, float) / np.linalg.norm(n)) for n in normals]
    return w, truth, shift  # every true plane passes through `shift` (the shapes are centred at 0)


def angle_deg(a, b) -> float:
    return math.degrees(math.acos(min(1.0, abs(float(np.dot(a, b))))))


def assert_planes_match(planes, truth, centre, diag, max_deg=1.0):
    assert len(planes) == len(truth), [p.normal for p in planes]
    for n in truth:
        errors = [angle_deg(p.normal, n) for p in planes]
        best = planes[int(np.argmin(errors))]
        assert min(errors) < max_deg
        assert abs(float(n @ (best.point - centre))) < 0.01 * diag  # the plane passes through the centre


# ----------------------------------------------------------------------------------------------
# detection
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(SHAPES))
def test_every_true_plane_found_under_rigid_motion(name):
    make, normals = SHAPES[name]
    v, truth, centre = posed(make(), normals, seed=3)
    planes = detect_symmetry(v)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    assert_planes_match(planes, truth, centre, diag, max_deg=1e-6)  # exact shapes: exact planes
    for p in planes:
        assert p.score == 1.0 and p.mean_distance < 1e-9
        assert abs(np.linalg.norm(p.normal) - 1.0) < 1e-12


@pytest.mark.parametrize("name", ["quadruped", "square_table"])
def test_planes_found_with_noise_of_half_a_percent(name):
    make, normals = SHAPES[name]
    v, truth, centre = posed(make(), normals, seed=7, noise=0.005)
    planes = detect_symmetry(v)
    assert_planes_match(planes, truth, centre, float(np.linalg.norm(v.max(0) - v.min(0))), max_deg=1.0)
    # the official rule (pair threshold 0.001 * extent) is for exact meshes: noise defeats it
    assert detect_symmetry(v, mode="official") == []


def sheared_quadruped() -> np.ndarray:
    v = quadruped()
    v[:, 0] += 0.25 * v[:, 2] * (v[:, 1] + 1.0)
    return v


def irregular_boxes() -> np.ndarray:
    rng = np.random.default_rng(0)
    return union([(rng.uniform(-0.6, 0.6, 3), rng.uniform(0.1, 0.4, 3)) for _ in range(5)])


@pytest.mark.parametrize("make", [sheared_quadruped, irregular_boxes])
def test_asymmetric_shapes_have_no_plane(make):
    v, _, _ = posed(make(), [], seed=1)
    for mode in MODES if make is irregular_boxes else ["tolerant"]:
        assert detect_symmetry(v, mode=mode) == []
    # the rejection is not marginal: even the best candidate pairs few vertices
    best = detect_symmetry(v, min_pair_fraction=0.0, max_mean_tol=math.inf, max_tol=math.inf)
    assert best and best[0].score < 0.8


def test_official_and_paper_rules_on_exact_shapes():
    v, truth, centre = posed(table(False), SHAPES["table"][1], seed=5)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    for mode in ("official", "paper"):
        assert_planes_match(detect_symmetry(v, mode=mode), truth, centre, diag, max_deg=1e-6)
    # the paper's rule demands that EVERY vertex pairs: one stray vertex rejects the plane
    stray = np.concatenate([v, (centre + 0.4 * diag * (truth[0] + truth[1]))[None]])
    assert detect_symmetry(stray, mode="paper") == []
    # the official rule tries the PCA planes through the centroid as they are: the stray vertex
    # moves the centroid off the planes and the pairs' errors past 0.001 of the largest side
    assert detect_symmetry(stray, mode="official") == []


def test_pairs_convention():
    v, truth, centre = posed(quadruped(), [(1, 0, 0)], seed=2)
    (plane,) = detect_symmetry(v)
    pairs = plane.pairs
    assert pairs.dtype == np.int64 and pairs.ndim == 2 and pairs.shape[1] == 2
    assert np.all(pairs[:, 0] <= pairs[:, 1])
    assert len(np.unique(pairs, axis=0)) == len(pairs)
    # every pair is a mirror pair, and every vertex is in one (exact shape)
    mirrored = reflect_points(v[pairs[:, 0]], plane.normal, plane.point)
    assert np.abs(mirrored - v[pairs[:, 1]]).max() < 1e-9
    assert set(np.unique(pairs)) == set(range(len(v)))
    # self-pairs are the vertices on the plane
    on_plane = np.abs((v - centre) @ truth[0]) < 1e-9
    self_pairs = pairs[pairs[:, 0] == pairs[:, 1], 0]
    assert on_plane.any() and set(self_pairs) == set(np.nonzero(on_plane)[0])
    # mirror_pairs gives the same pairs
    again, dist = mirror_pairs(v, plane.normal, plane.point, pair_tol=0.02)
    assert np.array_equal(again, pairs) and dist.shape == (len(v),)


def test_samples_planes_found():
    from geostyle_lab.geometry.samples import load_sample

    for name in ("table", "quadruped", "humanoid"):
        sample = load_sample(name)
        v = sample.mesh.vertices
        planes = detect_symmetry(torch.as_tensor(v))  # torch input works too
        assert_planes_match(planes, sample.symmetry_normals, np.zeros(3), 2.0, max_deg=0.01)


def test_reflect_points_is_an_involution_and_matches_torch():
    rng = np.random.default_rng(0)
    p, n, c = rng.normal(size=(20, 3)), rng.normal(size=3), rng.normal(size=3)
    r = reflect_points(p, n, c)
    assert np.allclose(reflect_points(r, n, c), p)
    assert np.allclose((r + p) / 2 @ (n / np.linalg.norm(n)), c @ (n / np.linalg.norm(n)))
    rt = reflect_points(torch.as_tensor(p), torch.as_tensor(n), torch.as_tensor(c))
    assert torch.allclose(rt, torch.as_tensor(r))


def test_detect_bad_input():
    with pytest.raises(ShapeError, match=r"\(V, 3\)"):
        detect_symmetry(np.zeros((10, 2)))
    with pytest.raises(MeshError, match="NaN"):
        detect_symmetry(np.full((10, 3), np.nan))
    with pytest.raises(ConfigError, match="mode"):
        detect_symmetry(quadruped(), mode="strict")
    with pytest.raises(ConfigError, match="pair_tol"):
        detect_symmetry(quadruped(), pair_tol=0.0)
    assert detect_symmetry(np.ones((5, 3))) == []  # a point has no planes


# ----------------------------------------------------------------------------------------------
# losses
# ----------------------------------------------------------------------------------------------


def reference_loss(v: np.ndarray, pairs: np.ndarray) -> tuple[float, float]:
    """Naive docs/method.md §7: plane of the midpoints by SVD, then the two means."""
    mid = (v[pairs[:, 0]] + v[pairs[:, 1]]) / 2
    centred = mid - mid.mean(0)
    n = np.linalg.svd(centred)[2][-1]
    l_mid = np.mean((centred @ n) ** 2)
    d = v[pairs[:, 0]] - v[pairs[:, 1]]
    keep = np.linalg.norm(d, axis=1) > 0
    l_dir = np.mean(1 - np.abs(d[keep] @ n) / np.linalg.norm(d[keep], axis=1))
    return float(l_mid), float(l_dir)


def random_pairs(seed: int, n: int = 10):
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(2 * n + 2, 3, generator=g, dtype=torch.float64)
    pairs = torch.stack([torch.arange(n), torch.arange(n, 2 * n)], 1)
    pairs = torch.cat([pairs, torch.tensor([[2 * n, 2 * n], [2 * n + 1, 2 * n + 1]])])  # two self-pairs
    return v, pairs


def test_loss_matches_naive_reference():
    v, pairs = random_pairs(0)
    out = symmetry_loss(v, pairs)
    l_mid, l_dir = reference_loss(v.numpy(), pairs.numpy())
    assert out["mid"].item() == pytest.approx(l_mid, rel=1e-10)
    assert out["dir"].item() == pytest.approx(l_dir, rel=1e-10)
    assert out["sym"].item() == pytest.approx(l_mid + l_dir, rel=1e-10)
    # L_mid is the smallest eigenvalue of the midpoint covariance
    mid = (v[pairs[:, 0]] + v[pairs[:, 1]]) / 2
    cov = torch.cov(mid.T, correction=0)
    assert out["mid"].item() == pytest.approx(torch.linalg.eigvalsh(cov)[0].item(), rel=1e-10)


def test_loss_zero_on_symmetric_and_positive_after_perturbation():
    v, truth, _ = posed(quadruped(), [(1, 0, 0)], seed=4)
    (plane,) = detect_symmetry(v)
    verts = torch.as_tensor(v)
    out = symmetry_loss(verts, plane.pairs)
    assert out["mid"].item() < 1e-20 and out["dir"].item() < 1e-12
    # a smooth bump on one side breaks the symmetry
    side = (v - plane.point) @ plane.normal
    c = v[np.argmax(side)]
    weight = 0.2 * np.exp(-np.sum((v - c) ** 2, 1) / 0.3**2) * (side > 0)
    bump = weight[:, None] * np.array([0.3, 1.0, -0.5])
    bumped = torch.tensor(v + bump, requires_grad=True)
    before = symmetry_loss(bumped, plane.pairs)
    assert before["mid"].item() > 1e-6 and before["dir"].item() > 1e-6
    before["sym"].backward()
    assert torch.isfinite(bumped.grad).all()
    with torch.no_grad():
        stepped = bumped - 1e-3 * bumped.grad / bumped.grad.norm()
    after = symmetry_loss(stepped, plane.pairs)
    assert after["sym"].item() < before["sym"].item()
    for key in ("mid", "dir"):  # each term's own gradient step reduces it
        x = torch.tensor(v + bump, requires_grad=True)
        term = symmetry_loss(x, plane.pairs)[key]
        (g,) = torch.autograd.grad(term, x)
        assert symmetry_loss(x.detach() - 1e-3 * g / g.norm(), plane.pairs)[key].item() < term.item()


def _bumped(v, plane, size):
    side = (v - plane.point) @ plane.normal
    c = v[np.argmax(side)]
    weight = size * np.exp(-np.sum((v - c) ** 2, 1) / 0.3**2) * (side > 0)
    return v + weight[:, None] * np.array([0.3, 1.0, -0.5])


def test_excess_is_the_loss_on_a_symmetric_source():
    v, _, _ = posed(quadruped(), [(1, 0, 0)], seed=4)
    (plane,) = detect_symmetry(v)
    x = torch.tensor(_bumped(v, plane, 0.2))
    plain, excess = symmetry_loss(x, plane.pairs), symmetry_excess(x, torch.as_tensor(v), plane.pairs)
    for key in ("mid", "dir", "sym"):
        assert excess[key].item() == pytest.approx(plain[key].item(), rel=1e-6, abs=1e-15)


def test_excess_leaves_an_asymmetric_source_alone_and_holds_its_level():
    v, _, _ = posed(quadruped(), [(1, 0, 0)], seed=4)
    (plane,) = detect_symmetry(v)
    source = torch.tensor(_bumped(v, plane, 0.1))  # a source symmetric only up to a bump
    assert symmetry_loss(source, plane.pairs)["sym"].item() > 1e-6
    x = source.clone().requires_grad_(True)
    out = symmetry_excess(x, source, plane.pairs)
    assert out["sym"].item() == 0.0
    out["sym"].backward()
    assert x.grad.abs().max().item() == 0.0  # nothing pulls the source toward exact symmetry
    less = torch.as_tensor(_bumped(v, plane, 0.05))  # more symmetric than the source: free
    assert symmetry_excess(less, source, plane.pairs)["sym"].item() == 0.0
    more = torch.as_tensor(_bumped(v, plane, 0.2))  # less symmetric: the excess, exactly
    want = symmetry_loss(more, plane.pairs)
    got = symmetry_excess(more, source, plane.pairs)
    before = symmetry_loss(source, plane.pairs)
    for key in ("mid", "dir"):
        assert got[key].item() == pytest.approx(want[key].item() - before[key].item(), rel=1e-9)
    several = symmetry_excess(more, source, [plane.pairs, plane.pairs])
    assert several["sym"].item() == pytest.approx(2 * got["sym"].item(), rel=1e-12)


def test_gradcheck_float64():
    v, pairs = random_pairs(1)
    v.requires_grad_(True)
    for key in ("mid", "dir", "sym"):
        assert torch.autograd.gradcheck(lambda x, k=key: symmetry_loss(x, pairs)[k], (v,))


def test_gradcheck_with_repeated_eigenvalues():
    """Midpoints on a regular hexagon: the two larger covariance eigenvalues are equal. The normal is
    still well defined and the gradient must be finite and correct (torch's eigh backward gives NaN)."""
    angles = torch.arange(6, dtype=torch.float64) * math.pi / 3
    mid = torch.stack([torch.cos(angles), torch.sin(angles), torch.zeros(6, dtype=torch.float64)], 1)
    offset = torch.tensor([0.1, -0.2, 0.5], dtype=torch.float64)  # pair directions, not along the normal
    v = torch.cat([mid + offset, mid - offset]).requires_grad_(True)
    pairs = torch.stack([torch.arange(6), torch.arange(6, 12)], 1)
    out = symmetry_loss(v, pairs)
    out["sym"].backward()
    assert torch.isfinite(v.grad).all() and v.grad.abs().sum() > 0
    assert torch.autograd.gradcheck(lambda x: symmetry_loss(x, pairs)["sym"], (v.detach().requires_grad_(),))


def test_loss_edge_cases():
    v, pairs = random_pairs(2)
    # a list of pair arrays (one per plane) sums the terms
    both = symmetry_loss(v, [pairs, pairs[:5]])
    one, two = symmetry_loss(v, pairs), symmetry_loss(v, pairs[:5])
    assert both["sym"].item() == pytest.approx(one["sym"].item() + two["sym"].item())
    # numpy pairs work; fewer than 3 pairs give zeros connected to the graph
    assert symmetry_loss(v, pairs.numpy())["sym"].item() == pytest.approx(one["sym"].item())
    x = v.clone().requires_grad_(True)
    small = symmetry_loss(x, pairs[:2])
    assert small["sym"].item() == 0.0
    small["sym"].backward()
    assert torch.equal(x.grad, torch.zeros_like(x))
    # only self-pairs: no direction term
    selfs = torch.arange(5)[:, None].repeat(1, 2)
    assert symmetry_loss(v, selfs)["dir"].item() == 0.0
    with pytest.raises(ShapeError, match=r"\(P, 2\)"):
        symmetry_loss(v, torch.zeros(4, 3, dtype=torch.long))
    with pytest.raises(ConfigError, match="outside"):
        symmetry_loss(v, torch.tensor([[0, 100], [1, 2], [3, 4]]))
    with pytest.raises(ShapeError, match=r"\(V, 3\)"):
        symmetry_loss(v[:, :2], pairs)


# ----------------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------------


def test_cli_json_reports_points_in_original_coordinates(tmp_path, capsys):
    from geostyle_lab.cli import main
    from geostyle_lab.geometry.io import save_mesh
    from geostyle_lab.geometry.samples import load_sample

    # the quadruped (mirror plane x = 0 in normalized coordinates), scaled by 3 and moved: x = 2
    mesh = load_sample("quadruped").mesh
    mesh = mesh.with_vertices(mesh.vertices * 3.0 + np.array([2.0, 1.0, -1.0]))
    path = tmp_path / "shape.obj"
    save_mesh(path, mesh)
    assert main(["symmetry", str(path), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert len(result["planes"]) == 1
    plane = result["planes"][0]
    assert angle_deg(np.array(plane["normal"]), np.array([1.0, 0.0, 0.0])) < 1e-6
    assert plane["point"][0] == pytest.approx(2.0, abs=1e-9) and plane["pairs"] > 0
    assert main(["symmetry", str(path)]) == 0
    assert "1 symmetry plane" in capsys.readouterr().out
    assert main(["symmetry", str(tmp_path / "missing.obj")]) == 2
    err = capsys.readouterr().err
    assert "missing.obj" in err and len(err.strip().splitlines()) == 1


# ----------------------------------------------------------------------------------------------
# near-symmetric shapes: small noise keeps a plane, one asymmetric part rejects it (issue #17)
# ----------------------------------------------------------------------------------------------


def body_with_head(noise: float = 0.0, seed: int = 3):
    """A box body symmetric about x = 0, y = 0 and z = 0, plus a head forward (+z) on the x = 0
    plane and above the centre: only x = 0 is a mirror plane."""
    v = union([((0, 0, 0), (0.3, 0.25, 0.8)), ((0, 0.1, 0.95), (0.08, 0.08, 0.12))])
    return posed(v, [(1, 0, 0)], seed=seed, noise=noise)


def table_with_side_part(with_part: bool, noise: float = 0.0, seed: int = 4):
    """A rectangular table (planes x = 0, z = 0), with a small bar sticking out on the +x side
    (breaks x = 0)."""
    parts = [((0, 0, 0), (0.8, 0.05, 0.5))]
    parts += [((sx * 0.7, -0.45, sz * 0.4), (0.05, 0.4, 0.05)) for sx in (-1, 1) for sz in (-1, 1)]
    if with_part:
        parts.append(((0.95, 0.0, 0.0), (0.1, 0.04, 0.04)))
    normals = [(0, 0, 1)] if with_part else [(1, 0, 0), (0, 0, 1)]
    return posed(union(parts), normals, seed=seed, noise=noise)


@pytest.mark.parametrize("noise", [0.0, 0.002])
def test_a_part_off_the_second_plane_rejects_that_plane(noise):
    v, truth, centre = body_with_head(noise)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    planes = detect_symmetry(v)
    assert_planes_match(planes, truth, centre, diag)  # x = 0 only: the head breaks y = 0 and z = 0
    # the rejected planes pair most vertices: the fraction test alone would accept them
    loose = detect_symmetry(v, max_tol=math.inf)
    assert len(loose) > len(planes)


@pytest.mark.parametrize("noise", [0.0, 0.002])
def test_small_extra_part_on_one_side_rejects_its_plane(noise):
    v, truth, centre = table_with_side_part(True, noise)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    assert_planes_match(detect_symmetry(v), truth, centre, diag)
    # without the part both planes are accepted, with the same noise
    v, truth, centre = table_with_side_part(False, noise)
    assert_planes_match(detect_symmetry(v), truth, centre, diag)


def test_every_vertex_must_have_a_partner_within_tau1():
    v, truth, centre = table_with_side_part(False, noise=0.002)
    (first, *_) = detect_symmetry(v)
    assert first.max_distance <= MODES["tolerant"]["max_tol"]
    # a single stray vertex far from its mirror image rejects the planes
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    stray = np.concatenate([v, (centre + 0.3 * diag * (truth[0] + truth[1]))[None]])
    assert detect_symmetry(stray) == []
    with pytest.raises(ConfigError, match="max_tol"):
        detect_symmetry(v, max_tol=0.0)


def test_stylizer_symmetry_loss_kind_excess_starts_at_zero_on_an_asymmetric_source():
    """In a run, ``symmetry_loss_kind=excess`` gives the symmetry term 0 on the source even when
    the source is only nearly symmetric (the paper's loss is not 0 there)."""
    from geostyle_lab.config import preset
    from geostyle_lab.geometry.mesh import Mesh
    from geostyle_lab.guidance.oracle import OracleGuidance
    from geostyle_lab.method.objective import mesh_step_terms, weights
    from geostyle_lab.run.stylizer import Stylizer

    v, _, _ = posed(quadruped(), [(1, 0, 0)], seed=4)
    (plane,) = detect_symmetry(v)
    import trimesh

    hull = trimesh.convex.convex_hull(v)  # a closed mesh with the quadruped's symmetric vertices
    rng = np.random.default_rng(0)
    noisy = hull.vertices + rng.normal(0, 2e-3, hull.vertices.shape)  # symmetric up to its mesh
    mesh = Mesh(vertices=noisy, faces=hull.faces)
    values = {}
    for kind in ("paper", "excess"):
        cfg = preset("cpu").override({"symmetry": "on", "symmetry_reference_iou": None,
                                      "symmetry_loss_kind": kind, "resolution": 16})
        st = Stylizer(cfg, mesh, OracleGuidance(noisy, hull.faces))
        assert st.pairs, "the noisy hull keeps its plane"
        w = {**weights(st.cfg, st.cfg.schedule.iters - 1), "sds": 0.0, "cage": 0.0}
        terms, _ = mesh_step_terms(st.state, None, w)
        values[kind] = float(terms["sym"])
    assert values["paper"] > 1e-7 and values["excess"] == 0.0

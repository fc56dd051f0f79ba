"""The terms and tools added for stable stylization: roughness and target Chamfer, the oracle
guidance, bounded cage transforms, part attachment, the face-graph smoother, UniformAdam, and
the objective's assembly of named terms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from geostyle_lab import metrics as M
from geostyle_lab.config import CageConfig, GuidanceConfig, LossWeights, ScheduleConfig, StylizeConfig
from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.cage import Cages, CageTransform, attachment_loss, part_junctions
from geostyle_lab.geometry.deform.smoothing import FaceSmoother, face_graph_laplacian
from geostyle_lab.geometry.samples import load_sample
from geostyle_lab.guidance.oracle import OracleGuidance
from geostyle_lab.method.objective import TERM_NAMES, TERMS, cage_weight, weighted_sum, weights
from geostyle_lab.method.optim import UniformAdam
from geostyle_lab.method.schedule import fine_rate, sds_blur
from geostyle_lab.render import Renderer, sample_views

# --- metrics ---------------------------------------------------------------------------------


def test_roughness_of_a_cube_and_of_a_plane():
    box = trimesh.creation.box()
    # 12 cube edges (length 1, angle pi/2) and 6 face diagonals (length sqrt 2, angle 0)
    expected = 12 * (math.pi / 2) / (12 + 6 * math.sqrt(2))
    assert M.roughness(box.vertices, box.faces) == pytest.approx(expected, rel=1e-9)
    grid = trimesh.creation.box(extents=(1, 1, 1)).subdivide().subdivide()
    flat = grid.vertices.copy()
    flat[:, 2] = 0.0  # squash: every interior edge of the two z-faces is flat, but sides fold
    plane_v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [2, 1, 0]], float)
    plane_f = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])
    assert M.roughness(plane_v, plane_f) == pytest.approx(0.0, abs=1e-12)


def test_roughness_welds_seams_and_is_scale_invariant():
    sphere = trimesh.creation.icosphere(3)
    v, f = sphere.vertices, sphere.faces
    r = M.roughness(v, f)
    # split every face into its own three vertices (a "seam" everywhere): welding restores it
    split_v = v[f].reshape(-1, 3)
    split_f = np.arange(len(split_v)).reshape(-1, 3)
    assert M.roughness(split_v, split_f) == pytest.approx(r, rel=1e-12)
    assert M.roughness(7.0 * v + 3.0, f) == pytest.approx(r, rel=1e-9)
    noisy = v + np.random.default_rng(0).normal(scale=0.02, size=v.shape)
    assert M.roughness(noisy, f) > 1.5 * r


def test_chamfer_to_target_ignores_placement_and_size():
    a = trimesh.creation.icosphere(3)
    b = trimesh.creation.box(extents=(1.0, 2.0, 0.5))
    base = M.chamfer_to_target(a.vertices, a.faces, b.vertices, b.faces)
    moved = M.chamfer_to_target(3.0 * a.vertices + 5.0, a.faces, 0.1 * b.vertices - 2.0, b.faces)
    assert moved == pytest.approx(base, rel=1e-9)
    assert M.chamfer_to_target(a.vertices, a.faces, 2 * a.vertices, a.faces) == pytest.approx(0.0, abs=1e-12)
    assert base > 0.02


# --- oracle guidance -------------------------------------------------------------------------


def test_oracle_gradient_is_the_image_difference():
    sphere = trimesh.creation.icosphere(2)
    renderer = Renderer(resolution=24, background=(0.0, 0.0, 0.0))
    oracle = OracleGuidance(sphere.vertices, sphere.faces, renderer)
    views = sample_views(2, torch.Generator().manual_seed(0), distance=3.0)
    target = renderer(torch.as_tensor(sphere.vertices, dtype=torch.float32),
                      torch.as_tensor(sphere.faces), views)["rgb"]
    same = target.clone().requires_grad_(True)
    out = oracle(same, views)
    out["sds"].backward()
    assert float(out["sds"].detach()) == pytest.approx(0.0, abs=1e-12)
    assert same.grad.abs().max() == 0.0
    other = torch.rand_like(target, generator=torch.Generator().manual_seed(1)).requires_grad_(True)
    oracle(other, views)["sds"].backward()
    torch.testing.assert_close(other.grad, (other.detach() - target) / target.numel())
    with pytest.raises(Exception, match="views"):
        oracle(other, None)


# --- bounded cages ---------------------------------------------------------------------------


def test_bounded_cage_transform_is_identity_at_start_and_stays_in_bounds():
    sample = load_sample("table")
    labels = np.asarray(sample.face_labels)
    from geostyle_lab.geometry.parts import face_to_vertex_labels

    vlabels = face_to_vertex_labels(sample.mesh.faces, labels, sample.mesh.num_vertices)
    cages = Cages.fit(sample.mesh.vertices, vlabels, per_axis_scale=True, bounds=(2.0, 15.0, 0.3),
                      dtype=torch.float64)
    pts = torch.as_tensor(sample.mesh.vertices)
    lab = torch.as_tensor(vlabels)
    torch.testing.assert_close(cages.transform_points(pts, lab), pts)
    t = cages.transform
    with torch.no_grad():
        for p in t.parameters():
            p.normal_(generator=torch.Generator().manual_seed(0)).mul_(50.0)
    s = t.scales()
    assert float(s.max()) <= 2.0 + 1e-12 and float(s.min()) >= 0.5 - 1e-12
    assert float(t.translations().abs().max()) <= 0.3 + 1e-12
    r = t.rotations()
    angles = torch.arccos(((r.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    assert float(angles.max()) <= math.radians(15.0) * math.sqrt(3) + 1e-9


def test_bounded_cage_transform_gradcheck():
    t = CageTransform(2, per_axis_scale=True, bounds=(1.5, 20.0, 0.2), dtype=torch.float64)
    with torch.no_grad():
        for p in t.parameters():
            p.uniform_(-0.5, 0.5, generator=torch.Generator().manual_seed(3))
    from geostyle_lab.geometry.cage import fit_part_boxes

    pts = torch.randn(12, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    lab = torch.tensor([0] * 6 + [1] * 6)
    boxes = fit_part_boxes(pts, lab, 2)
    params = list(t.parameters())

    def f(scale, rotation, translation):
        state = {"scale": scale, "rotation": rotation, "translation": translation}
        return torch.func.functional_call(t, state, (pts, lab, boxes))

    inputs = tuple(p.detach().clone().requires_grad_(True) for p in params)
    assert torch.autograd.gradcheck(f, inputs)


def test_bounds_are_validated():
    with pytest.raises(ConfigError, match="bounds"):
        CageTransform(1, bounds=(0.9, 10.0, 0.1))
    with pytest.raises(ConfigError, match="cage_bounds"):
        CageConfig(cage_bounds=(2.0, -1.0, 0.1))


# --- attachment ------------------------------------------------------------------------------


def _table_cages(per_axis_scale: bool = True, **kw):
    from geostyle_lab.geometry.parts import face_to_vertex_labels

    s = load_sample("table")
    vl = face_to_vertex_labels(s.mesh.faces, s.face_labels, s.mesh.num_vertices)
    cages = Cages.fit(s.mesh.vertices, vl, per_axis_scale=per_axis_scale, dtype=torch.float64, **kw)
    return s, vl, cages


def test_part_junctions_lie_where_parts_meet():
    s, vl, _ = _table_cages()
    pts, a, b = part_junctions(torch.as_tensor(s.mesh.vertices), s.mesh.faces, vl)
    assert len(pts) > 20 and bool((a < b).all())
    top = s.part_names.index("top")
    assert bool(((a == top) | (b == top)).all())  # legs touch the top, never each other
    assert len(set(torch.cat([a, b]).tolist())) == s.num_parts


def test_attachment_is_zero_for_one_global_affine_map_and_positive_when_parts_split():
    s, vl, cages = _table_cages(per_axis_scale=False)
    pts, a, b = part_junctions(torch.as_tensor(s.mesh.vertices), s.mesh.faces, vl)
    t = cages.transform
    with torch.no_grad():
        assert float(attachment_loss(cages, pts, a, b)) < 1e-25
        # T_l = (A - I)(c_l - c0) makes A (p - c_l) + c_l + T_l = A (p - c0) + c0 for every part
        t.scale.fill_(1.3)  # the same scale for every part, about one common centre c0
        maps = t.linear_maps(cages.boxes)
        c0 = torch.zeros(3, dtype=torch.float64)
        t.translation.copy_(((maps[0] - torch.eye(3, dtype=torch.float64)) @ (cages.center - c0).T).T)
        assert float(attachment_loss(cages, pts, a, b)) < 1e-20
        t.translation[0, 1] += 0.2  # one part moves alone
        assert float(attachment_loss(cages, pts, a, b)) > 1e-3


# --- smoothing and UniformAdam ---------------------------------------------------------------


def test_face_graph_laplacian_and_smoother_against_a_dense_solve():
    sphere = trimesh.creation.icosphere(2)
    lap = face_graph_laplacian(sphere.faces)
    dense = lap.toarray()
    np.testing.assert_allclose(dense, dense.T)
    np.testing.assert_allclose(dense.sum(1), 0.0, atol=1e-12)
    np.testing.assert_array_equal(np.diag(dense), 3.0)  # a closed triangle mesh: 3 neighbours
    smoother = FaceSmoother(sphere.faces, 4.0)
    g = torch.randn(len(sphere.faces), 3, 3, generator=torch.Generator().manual_seed(0))
    out = smoother(g)
    ref = np.linalg.solve(np.eye(len(dense)) + 4.0 * dense, g.reshape(len(dense), -1).numpy())
    np.testing.assert_allclose(out.reshape(len(dense), -1).numpy(), ref, rtol=1e-5, atol=1e-6)
    column = smoother(g[:, 1, 2].double())  # one value per face: (F,) in, (F,) out
    assert column.shape == (len(dense),) and column.dtype == torch.float64
    np.testing.assert_allclose(column.numpy(), ref[:, 5], rtol=1e-5, atol=1e-6)
    ones = torch.ones(len(sphere.faces), 2, dtype=torch.float64)
    torch.testing.assert_close(smoother(ones), ones)  # constants pass unchanged
    assert float((out.reshape(len(dense), -1) ** 2).sum()) < 0.2 * float((g ** 2).sum())  # noise damped
    assert FaceSmoother(sphere.faces, 0.0)(g) is g


def test_uniform_adam_matches_adam_for_one_entry_and_a_naive_reference():
    torch.manual_seed(0)
    a = torch.nn.Parameter(torch.tensor([0.7], dtype=torch.float64))
    b = torch.nn.Parameter(torch.tensor([0.7], dtype=torch.float64))
    oa, ob = torch.optim.Adam([a], lr=0.01), UniformAdam([b], lr=0.01)
    for k in range(20):
        for p, o in ((a, oa), (b, ob)):
            o.zero_grad()
            ((p - 0.1 * k) ** 2).sum().backward()
            o.step()
    torch.testing.assert_close(a, b)
    # several entries: one second moment, the max of g^2
    x = torch.nn.Parameter(torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))
    opt = UniformAdam([x], lr=0.1, betas=(0.8, 0.9))
    ref, m, v = x.detach().clone(), torch.zeros(3, dtype=torch.float64), 0.0
    for t in range(1, 6):
        opt.zero_grad()
        (x ** 2 * torch.tensor([1.0, 3.0, 0.2], dtype=torch.float64)).sum().backward()
        opt.step()
        g = 2 * ref * torch.tensor([1.0, 3.0, 0.2], dtype=torch.float64)
        m = 0.8 * m + 0.2 * g
        v = 0.9 * v + 0.1 * float((g ** 2).max())
        ref = ref - 0.1 * (m / (1 - 0.8**t)) / (math.sqrt(v / (1 - 0.9**t)) + 1e-8)
    torch.testing.assert_close(x.detach(), ref)


# --- assembly --------------------------------------------------------------------------------


def test_weights_name_every_term_and_weighted_sum_skips_zero_weights():
    cfg = StylizeConfig(schedule=ScheduleConfig(iters=10, coarse_iters=5),
                        weights=LossWeights(lambda_sds_coarse=0.0, lambda_attach=0.5))
    names = {"aux_sds", "aux_sym", "attach", "sds", "reg", "sym", "cage"}
    assert set(weights(cfg, 0)) == set(TERM_NAMES) == names
    assert weights(cfg, 0)["sds"] == 0.0 and weights(cfg, 7)["sds"] == cfg.weights.lambda_sds
    assert weights(cfg, 0)["cage"] == cage_weight(cfg, 0) and weights(cfg, 7)["cage"] == 0.0
    assert weights(cfg, 3)["attach"] == 0.5 and weights(cfg, 3)["reg"] == cfg.weights.lambda_reg
    for term in TERMS:  # each term's weight is a field of the weights section, its step a known one
        assert hasattr(LossWeights(), term.weight) and term.step in ("cage", "mesh")
    x = torch.tensor(2.0, requires_grad=True)
    total = weighted_sum({"sds": x, "reg": torch.tensor(float("nan"))}, {"sds": 3.0, "reg": 0.0})
    assert float(total) == 6.0
    with pytest.raises(KeyError):  # a term the list does not know is not silently dropped
        weighted_sum({"sds": x, "novel": x}, {"sds": 1.0, "novel": 1.0})


def test_blur_gradient_is_a_normalized_self_adjoint_gaussian():
    from geostyle_lab.guidance.sds import blur_gradient

    g = torch.zeros(1, 1, 33, 33, dtype=torch.float64)
    g[0, 0, 16, 16] = 1.0
    out = blur_gradient(g, 2.0 / 33)
    assert float(out.sum()) == pytest.approx(1.0, abs=1e-12)  # an interior impulse keeps its mass
    row = out[0, 0, 16]
    torch.testing.assert_close(row, row.flip(0))
    sd = math.sqrt(float((row / row.sum() * (torch.arange(33) - 16.0) ** 2).sum()))
    assert sd == pytest.approx(2.0, rel=0.05)
    a = torch.randn(2, 3, 20, 20, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    b = torch.randn(2, 3, 20, 20, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    pad = (slice(None), slice(None), slice(6, 14), slice(6, 14))  # away from the border: <Ba, b> = <a, Bb>
    am, bm = torch.zeros_like(a), torch.zeros_like(b)
    am[pad], bm[pad] = a[pad], b[pad]
    left = float((blur_gradient(am, 0.05) * bm).sum())
    assert left == pytest.approx(float((am * blur_gradient(bm, 0.05)).sum()))
    assert blur_gradient(a, 0.0) is a


def _naive_blur(g: torch.Tensor, sigma: float) -> torch.Tensor:
    """Reference: each output pixel a loop-free sum over the 3-std taps of the replicate-padded image."""
    std = sigma * g.shape[-1]
    r = max(1, math.ceil(3.0 * std))
    d = torch.arange(-r, r + 1, dtype=torch.float64)
    k = torch.exp(-0.5 * (d / std) ** 2)
    k = k / k.sum()
    h, w = g.shape[-2:]
    out = torch.zeros_like(g)
    for dy in range(-r, r + 1):
        rows = (torch.arange(h) + dy).clamp(0, h - 1)
        for dx in range(-r, r + 1):
            cols = (torch.arange(w) + dx).clamp(0, w - 1)
            out += k[dy + r] * k[dx + r] * g[..., rows, :][..., :, cols]
    return out


@pytest.mark.parametrize(("shape", "sigma"), [((2, 3, 16, 16), 0.05), ((1, 2, 12, 20), 0.08),
                                              ((1, 1, 9, 9), 0.5)])  # 0.5: the taps reach past both edges
def test_blur_gradient_matches_the_naive_sum_in_both_forms(monkeypatch, shape, sigma):
    from geostyle_lab.guidance import sds

    g = torch.randn(*shape, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    want = _naive_blur(g, sigma)
    torch.testing.assert_close(sds.blur_gradient(g, sigma), want, rtol=0, atol=1e-12)  # dense matrices
    monkeypatch.setattr(sds, "BLUR_MATRIX_MAX_SIDE", 0)  # the 1-D convolutions
    torch.testing.assert_close(sds.blur_gradient(g, sigma), want, rtol=0, atol=1e-12)


def test_blur_matrix_rows_sum_to_one_and_fold_the_edges():
    from geostyle_lab.guidance.sds import blur_matrix

    m = blur_matrix(7, 1.0)
    torch.testing.assert_close(m.sum(1), torch.ones(7, dtype=torch.float64))
    torch.testing.assert_close(m[3], m[3].flip(0))  # interior row: symmetric taps
    assert float(m[0, 0]) > float(m[3, 3])  # the taps past the edge land on the edge pixel


def test_blur_schedule_runs_from_start_to_end():
    cfg = StylizeConfig(schedule=ScheduleConfig(iters=11), guidance=GuidanceConfig(sds_blur=(0.1, 0.0)))
    assert sds_blur(cfg, 0) == pytest.approx(0.1) and sds_blur(cfg, 10) == 0.0
    assert sds_blur(cfg, 5) == pytest.approx(0.05)
    with pytest.raises(ConfigError, match="sds_blur"):
        GuidanceConfig(sds_blur=(0.7, 0.0))


def test_fine_rate_is_none_outside_its_stage_constant_or_linear_to_zero():
    base = StylizeConfig().override({"iters": 13, "coarse_iters": 5})
    assert all(fine_rate(base, it) is None for it in range(13))  # lr_jacobians_fine None: untouched
    constant = base.override({"lr_jacobians_fine": 0.02})
    assert [fine_rate(constant, it) for it in range(13)] == [None] * 5 + [0.02] * 8
    linear = constant.override({"lr_jacobians_fine_decay": "linear"})
    assert [fine_rate(linear, it) for it in range(5)] == [None] * 5
    # 8 fine iterations, 5..12: 0.02 (1 - k/8) for k = 0..7, the last one an eighth of the rate
    for k in range(8):
        assert fine_rate(linear, 5 + k) == pytest.approx(0.02 * (1 - k / 8), abs=1e-15)
    official = linear.override({"schedule": "official", "cage_iters": 3})
    assert fine_rate(official, 2) is None and fine_rate(official, 3) == pytest.approx(0.02)
    with pytest.raises(ConfigError, match="lr_jacobians_fine_decay='linear'.*set optim.lr_jacobians_fine"):
        base.override({"lr_jacobians_fine_decay": "linear"})


def test_a_round_part_gets_a_world_axis_box():
    from geostyle_lab.geometry.cage import fit_obb

    sphere = trimesh.creation.icosphere(3)
    angles = np.random.default_rng(0).random(3)
    rot = torch.as_tensor(trimesh.transformations.random_rotation_matrix(angles)[:3, :3])
    for pts in (torch.as_tensor(sphere.vertices), torch.as_tensor(sphere.vertices) * 1.001):
        axes = fit_obb(pts).axes
        torch.testing.assert_close(axes.abs() @ axes.abs().T, torch.eye(3, dtype=axes.dtype))
        assert bool(((axes.abs() - 1).abs() < 1e-12).sum() == 3)  # each row a world axis
    stretch = torch.tensor([3.0, 1.0, 0.5], dtype=torch.float64)
    elongated = (torch.as_tensor(sphere.vertices) * stretch) @ rot.T
    axes = fit_obb(elongated).axes  # a clear PCA frame is kept: the long axis is the rotated X
    assert abs(float(axes[0] @ rot[:, 0])) > 0.999


def test_eval_cli_prints_target_metrics(tmp_path, capsys):
    import json

    from geostyle_lab.cli import main

    code = main(["eval", "--source", "sample:table", "--result", "sample:table",
                 "--target", "sample:table_tall", "--json"])
    assert code == 0
    m = json.loads(capsys.readouterr().out)
    assert m["chamfer_to_target"] == pytest.approx(m["chamfer_to_target_source"])
    assert m["chamfer_to_target"] > 0.05
    assert m["chamfer_to_target_ratio"] == pytest.approx(1.0)
    assert m["roughness_ratio"] == pytest.approx(m["roughness_result"] / m["roughness_target"])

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
from geostyle_lab.render import Renderer
from geostyle_lab.render.cameras import Views
from geostyle_lab.run.stylizer import Stylizer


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
    faces = torch.as_tensor(st.mesh.faces)
    out = Renderer(resolution=res, sigma=0.0)(v.float(), faces, views.to(dtype=torch.float32))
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


# --- the official coarse stage ------------------------------------------------------------------
def _naive_weights(p, c, axes, size):
    """Trilinear weights written out per corner (test reference): k = 4 b_x + 2 b_y + b_z."""
    u = (np.asarray(p) - c) @ axes / size + 0.5
    return np.array([[np.prod([ui[a] if (k >> (2 - a)) & 1 else 1 - ui[a] for a in range(3)])
                      for k in range(8)] for ui in u])


def test_box_weights_identities():
    from geostyle_lab.geometry.obb_refit import box_corners, box_weights, rotation_from_6d

    g = torch.Generator().manual_seed(0)
    axes = rotation_from_6d(torch.randn(6, generator=g, dtype=torch.float64))
    assert torch.allclose(axes @ axes.T, torch.eye(3, dtype=torch.float64)) and torch.det(axes) > 0
    assert torch.allclose(rotation_from_6d(axes[:2].reshape(6)), axes)  # its first two rows give it back
    center = torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64)
    size = torch.tensor([2.0, 1.0, 0.5], dtype=torch.float64)
    p = torch.randn(20, 3, generator=g, dtype=torch.float64)
    w = box_weights(p, center, axes, size)
    torch.testing.assert_close(w.sum(-1), torch.ones(20, dtype=torch.float64))
    torch.testing.assert_close(w @ box_corners(center, axes, size), p)  # reproduces points, in or out
    naive = _naive_weights(p.numpy(), center.numpy(), axes.numpy(), size.numpy())
    np.testing.assert_allclose(w.numpy(), naive)
    x0 = p[:4].clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: box_weights(x, center, axes, size), (x0,))


def test_pca_box_matches_previous_axes():
    from geostyle_lab.geometry.obb_refit import pca_box

    corners = torch.tensor([[x, y, z] for x in (-1.0, 1.0) for y in (-0.5, 0.5) for z in (-0.25, 0.25)],
                           dtype=torch.float64) + torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    c, axes, size = pca_box(corners)  # unmatched: smallest variance first (z, y, x), right-handed
    assert torch.det(axes) > 0 and torch.allclose(axes.abs(), torch.eye(3, dtype=torch.float64).flip(1))
    torch.testing.assert_close(size, torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64))
    c, axes, size = pca_box(corners, previous_axes=torch.eye(3, dtype=torch.float64))
    torch.testing.assert_close(axes, torch.eye(3, dtype=torch.float64))
    torch.testing.assert_close(c, torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    torch.testing.assert_close(size, torch.tensor([2.0, 1.0, 0.5], dtype=torch.float64))
    # a previous frame with flipped, permuted axes is followed
    prev = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    _, axes, size = pca_box(corners, previous_axes=prev)
    torch.testing.assert_close(axes, prev)
    torch.testing.assert_close(size, torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64))


def test_one_official_coarse_iteration_by_hand():
    """One iteration of the official coarse stage on one box-shaped part, computed by hand.

    Part: the 8 corners of a 2 × 1 × 0.5 box centred at c = (1, 2, 3), plus four samples inside it
    placed so that the covariance stays diagonal. The refit (axes matched to the identity) is that
    box; at the fresh parameters the spheres sit at the samples. The auxiliary loss is
    Σ_s α_s x_s (α = 1, 2, 3, 4), so with box coordinates u_s its gradient is (Σ α, 0, 0) on the
    centre, (Σ α_s (u_s,x − ½), 0, 0) on the size and (0, q_y, q_z, 0, 0, 0) on the 6D rotation,
    q = Σ α_s (u_s − ½) ∘ size (the first row r1 = e_x, its derivative projects q off e_x). Adam's
    first step moves every entry with a non-zero gradient by exactly lr against its sign.
    """
    from geostyle_lab.geometry.obb_refit import (
        SIZE_EPS,
        RefitBoxes,
        box_weights,
        refit_boxes,
        refit_cage_loss,
    )

    dt = torch.float64
    c0 = torch.tensor([1.0, 2.0, 3.0], dtype=dt)
    corners = torch.tensor([[x, y, z] for x in (-1.0, 1.0) for y in (-0.5, 0.5) for z in (-0.25, 0.25)],
                           dtype=dt)
    samples = torch.tensor([[0.5, y, z] for y in (-0.25, 0.25) for z in (-0.1, 0.1)], dtype=dt)
    verts = torch.cat([corners, samples]) + c0
    labels = torch.zeros(12, dtype=torch.long)
    center, axes, size, fitted = refit_boxes(verts, labels, 1, previous_axes=torch.eye(3, dtype=dt)[None])
    torch.testing.assert_close(center[0], c0)
    torch.testing.assert_close(axes[0], torch.eye(3, dtype=dt))
    torch.testing.assert_close(size[0], torch.tensor([2.0, 1.0, 0.5], dtype=dt))
    w_base = box_weights(verts, center[labels], axes[labels], size[labels])
    boxes = RefitBoxes(center, axes, size)
    idx = torch.arange(8, 12)
    spheres = torch.einsum("sk,skc->sc", w_base[idx], boxes.corners()[labels[idx]])
    torch.testing.assert_close(spheres, verts[idx])  # fresh parameters: the spheres are the samples
    lr = 1e-4
    opt = torch.optim.Adam(boxes.parameters(), lr=lr)
    alpha = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=dt)
    (alpha * spheres[:, 0]).sum().backward()
    u = samples / size[0] + 0.5  # box coordinates of the samples (centre c0, axes I)
    q = (alpha[:, None] * (u - 0.5) * size[0]).sum(0)  # = Σ α_s (sample offset)
    torch.testing.assert_close(q, torch.tensor([5.0, 1.0, 0.2], dtype=dt))
    torch.testing.assert_close(boxes.center.grad[0], torch.tensor([10.0, 0.0, 0.0], dtype=dt))
    torch.testing.assert_close(boxes.size.grad[0], torch.tensor([2.5, 0.0, 0.0], dtype=dt))  # Σ α · ¼
    torch.testing.assert_close(boxes.rot6d.grad[0], torch.tensor([0.0, 1.0, 0.2, 0.0, 0.0, 0.0], dtype=dt))
    opt.step()
    eps = SIZE_EPS  # the refit raises each box's upper extent by it (official: 1e-8)
    moved_centre = c0 + torch.tensor([eps / 2 - lr, eps / 2, eps / 2], dtype=dt)
    torch.testing.assert_close(boxes.center.detach()[0], moved_centre,
                               rtol=0, atol=1e-10)  # Adam eps 1e-8: lr·eps/|g| short
    torch.testing.assert_close(boxes.size.detach()[0], torch.tensor([2.0 - lr, 1.0, 0.5], dtype=dt) + eps,
                               rtol=0, atol=1e-10)  # Adam eps 1e-8: lr·eps/|g| short
    stepped_6d = torch.tensor([1.0, -lr, -lr, 0.0, 1.0, 0.0], dtype=dt)
    torch.testing.assert_close(boxes.rot6d.detach()[0], stepped_6d,
                               rtol=0, atol=1e-10)  # Adam eps 1e-8: lr·eps/|g| short
    # the cage loss of the (unchanged) mesh in the stepped box, against the weights written out
    c1, a1, s1 = (t.detach() for t in boxes.frames())
    r1 = np.array([1.0, -lr, -lr]) / math.sqrt(1.0 + 2.0 * lr**2)
    r2 = np.array([0.0, 1.0, 0.0]) - r1[1] * r1
    r2 /= np.linalg.norm(r2)
    rows = np.stack([r1, r2, np.cross(r1, r2)])
    np.testing.assert_allclose(a1[0].numpy(), rows, atol=1e-15)
    v = verts.clone().requires_grad_(True)
    loss = refit_cage_loss(box_weights(v, c1[labels], a1[labels], s1[labels]), w_base, labels, fitted)
    naive_new = _naive_weights(verts.numpy(), c0.numpy() + [eps / 2 - lr, eps / 2, eps / 2], rows,
                               np.array([2.0 - lr, 1.0, 0.5]) + eps)
    naive_base = _naive_weights(verts.numpy(), c0.numpy() + eps / 2, np.eye(3),
                                np.array([2.0, 1.0, 0.5]) + eps)
    assert float(loss.detach()) == pytest.approx(((naive_new - naive_base) ** 2).sum() / 12, rel=1e-9)
    assert float(loss.detach()) > 0
    loss.backward()
    assert torch.isfinite(v.grad).all() and float(v.grad.abs().sum()) > 0
    assert boxes.center.grad is not None  # (from the aux step only: the cage loss reads detached boxes)


class _MeanGuidance(torch.nn.Module):
    """A stand-in prior: its "SDS" is the mean of the render (differentiable, no weights)."""

    blur = 0.0

    def forward(self, images, views=None, generator=None):
        return {"sds": images.mean()}


def test_stylizer_runs_the_official_coarse_iteration():
    """Each coarse iteration of ``cage_stage="official"``: boxes refitted on the current mesh with
    axes matched to the last ones, spheres at the current sampled vertices, one step of a fresh
    Adam (lr_cage) on fresh parameters, which moves no entry by more than lr."""
    from geostyle_lab.config import preset
    from geostyle_lab.geometry.obb_refit import RefitBoxes, refit_boxes

    s = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(s.vertices) * [1.0, 0.6, 0.8]
    mesh = Mesh(vertices=v, faces=np.asarray(s.faces, dtype=np.int64))
    labels = (v[s.faces].mean(1)[:, 0] > 0).astype(np.int64)
    cfg = preset("official").override({"iters": 3, "cage_iters": 2, "resolution": 24, "views_per_iter": 1,
                                       "aux_sampling_ratio": 0.1, "checkpoint_every": 0,
                                       "preview_every": 0, "lr_jacobians": 0.05})
    st = Stylizer(cfg, mesh, _MeanGuidance(), face_labels=labels)
    assert st.aux.num_samples == int(0.1 * len(v))
    lr, prev = cfg.optim.lr_cage, None
    for it in range(3):
        verts = st.field.vertices().detach()
        record = st.step()
        if it == 2:  # after the cage window: no refit, no cage term
            assert record["stage"] == "fine" and "cage" not in record
            break
        center, axes, size, _ = refit_boxes(verts, st.vertex_labels_tensor, st.cages.num_parts, prev)
        torch.testing.assert_close(st._refit_axes, axes)
        prev = axes
        fresh = RefitBoxes(center, axes, size)
        idx = st.aux.indices
        corners = fresh.corners()[st.vertex_labels_tensor[idx]]
        spheres = torch.einsum("sk,skc->sc", st.state.refit.weights[idx], corners)
        torch.testing.assert_close(spheres, verts[idx], atol=1e-5, rtol=0)
        moved = torch.cat([(a.detach() - b.detach()).reshape(-1) for a, b in
                           zip(st.refit_boxes.parameters(), fresh.parameters())]).abs()
        assert float(moved.max()) <= lr * (1 + 1e-3) and float(moved.max()) >= lr * 0.99
        assert all(state["step"] == 1 for state in st.opt_cage.state.values())
        assert record["cage"] >= 0.0 and math.isfinite(record["cage"])
    assert not np.allclose(st.field.vertices().detach().numpy(), v * st.normalization.scale)


# --- rendering for the SDXL presets -------------------------------------------------------------
def test_official_resize_is_antialiased_bilinear():
    import torch.nn.functional as F

    from geostyle_lab.guidance.encoder import LinearEncoder, downsample

    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 64, 64, generator=g, dtype=torch.float64)
    aa = downsample(x, 8, "bilinear_aa")
    torch.testing.assert_close(aa, F.interpolate(x, size=(8, 8), mode="bilinear", antialias=True,
                                                 align_corners=False))
    area = downsample(x, 8)
    torch.testing.assert_close(area, x.reshape(2, 3, 8, 8, 8, 8).mean((3, 5)))  # block means
    assert not torch.allclose(aa, area)
    const = torch.full((1, 3, 64, 64), 0.3, dtype=torch.float64)
    for f in ("area", "bilinear_aa"):
        expected = torch.full((1, 3, 16, 16), 0.3, dtype=torch.float64)
        torch.testing.assert_close(downsample(const, 16, f), expected)
    with pytest.raises(ConfigError, match="resize"):
        downsample(x, 8, "nearest")
    # the encoder applies the filter it was fitted with
    enc = LinearEncoder(torch.eye(4)[:, :4], metadata={"resize": "bilinear_aa"})
    torch.testing.assert_close(enc(x.float(), latent_size=8)[:, :3], aa.float())


def _small_mesh():
    s = trimesh.creation.icosphere(subdivisions=1)
    v = np.asarray(s.vertices) * [1.0, 0.6, 0.8]
    labels = (v[s.faces].mean(1)[:, 0] > 0).astype(np.int64)
    return Mesh(vertices=v, faces=np.asarray(s.faces, dtype=np.int64)), labels


@pytest.mark.parametrize("name", ["paper", "official"])
def test_sdxl_path_runs_with_each_preset(name, tiny_sdxl_dir):
    """The whole SDXL path (encoder fitted on the fly, LoRA-free UNet, SDS, cage and mesh steps)
    on the tiny SDXL-shaped model with the preset's every setting except the lengths: 2
    iterations (1 coarse, 1 fine), 2 views, 2 encoder views, and 64² renders instead of 1024²
    (the soft rasterizer at 1024² is minutes per step on this CPU)."""
    from geostyle_lab.config import preset
    from geostyle_lab.run.stylize import stylize

    base = preset(name)
    key = "coarse_iters" if base.schedule.kind == "paper" else "cage_iters"
    cfg = base.override({"iters": 2, key: 1, "views_per_iter": 2, "encoder_views": 2, "resolution": 64,
                         "model": str(tiny_sdxl_dir), "checkpoint_every": 0, "preview_every": 0,
                         "turntable_frames": 1})
    mesh, labels = _small_mesh()
    result = stylize(cfg, mesh, face_labels=labels, progress=False)
    stages = [r["stage"] for r in result.history]
    assert stages == ["coarse", "fine"]
    assert all(math.isfinite(r["sds"]) and math.isfinite(r["aux_sds"]) for r in result.history[:1])
    assert result.metrics["faces_identical"] and result.metrics["skipped_steps"] == 0
    assert not np.allclose(result.mesh.vertices, mesh.vertices)


# --- the official clean-up ----------------------------------------------------------------------
def _messy_mesh():
    """An ellipsoid (642 vertices) whose vertex 5 is split in two coincident copies, plus a small
    tetrahedron inside it (a component well under 80 % of the diagonal; the diagonal is the whole
    mesh's, so a far one would make the ellipsoid itself "small") and an unused vertex."""
    s = trimesh.creation.icosphere(subdivisions=3)
    v = np.asarray(s.vertices) * [1.0, 0.6, 0.8]
    f = np.asarray(s.faces, dtype=np.int64).copy()
    n = len(v)
    v = np.concatenate([v, v[5:6]])  # vertex n: a copy of 5, used by the faces of 5 at odd rows
    odd = np.nonzero((f == 5).any(1))[0][1::2]
    f[odd] = np.where(f[odd] == 5, n, f[odd])
    tet = np.array([[0.2, 0, 0], [0.3, 0, 0], [0.2, 0.1, 0], [0.2, 0, 0.1]])
    tet_faces = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]) + len(v)
    v = np.concatenate([v, tet, [[0.0, 5.0, 0.0]]])  # the last vertex is unused
    f = np.concatenate([f, tet_faces])
    return Mesh(vertices=v, faces=f), n, len(s.faces)


def test_official_cleanup_by_hand():
    from geostyle_lab.geometry.preprocess import official_cleanup

    mesh, n, nf = _messy_mesh()
    c = official_cleanup(mesh)
    assert c.changed and c.mesh.num_vertices == n and c.mesh.num_faces == nf
    np.testing.assert_array_equal(c.face_index, np.arange(nf))  # the tetrahedron's 4 faces go
    np.testing.assert_array_equal(c.vertex_index, np.arange(n))
    assert c.vertex_of[n] == c.vertex_of[5] == 5  # the copy is merged into its first occurrence
    assert (c.vertex_of[n + 1:] == -1).all()  # tetrahedron and unused vertex dropped
    s = trimesh.creation.icosphere(subdivisions=3)
    np.testing.assert_array_equal(c.mesh.faces, np.asarray(s.faces))  # faces as before the split
    # the result in the user's layout: cleaned vertices moved, the others where they were
    moved = c.mesh.vertices * 2.0
    out = c.restore(mesh, moved)
    assert out.num_vertices == mesh.num_vertices and np.array_equal(out.faces, mesh.faces)
    np.testing.assert_allclose(out.vertices[:n], moved)
    np.testing.assert_allclose(out.vertices[n], moved[5])
    np.testing.assert_allclose(out.vertices[n + 1:], mesh.vertices[n + 1:])
    # labels of the user's faces or of the cleaned ones
    labels = np.arange(mesh.num_faces)
    np.testing.assert_array_equal(c.face_labels(labels), np.arange(nf))
    np.testing.assert_array_equal(c.face_labels(np.arange(nf)[::-1]), np.arange(nf)[::-1])
    from geostyle_lab.errors import PartsError

    with pytest.raises(PartsError, match="clean-up"):
        c.face_labels(np.arange(7))


def test_official_cleanup_measures_components_against_the_whole_mesh():
    from geostyle_lab.geometry.preprocess import official_cleanup

    a = trimesh.creation.icosphere(subdivisions=1)
    v = np.concatenate([a.vertices, np.asarray(a.vertices) * 0.9 + [2.5, 0, 0]])
    f = np.concatenate([a.faces, np.asarray(a.faces) + len(a.vertices)])
    # the spheres' diagonals, 2√3 ≈ 3.46 and 3.12, against 80 % of the whole mesh's, 0.8 · 5.25
    # = 4.2: both are "small" and nothing would be left; at 0.5 both stay, at 0.63 only the first
    whole = float(np.linalg.norm(v.max(0) - v.min(0)))
    assert whole == pytest.approx(math.sqrt(4.4**2 + 8.0), rel=1e-6)
    from geostyle_lab.errors import MeshError

    with pytest.raises(MeshError, match="no faces"):
        official_cleanup(Mesh(vertices=v, faces=f))
    assert official_cleanup(Mesh(vertices=v, faces=f), 0.5).mesh.num_faces == 2 * len(a.faces)
    first = official_cleanup(Mesh(vertices=v, faces=f), 0.63)
    np.testing.assert_array_equal(first.face_index, np.arange(len(a.faces)))


def test_stylize_with_the_official_cleanup(tmp_path):
    from geostyle_lab.geometry.preprocess import official_cleanup
    from geostyle_lab.run.stylize import stylize

    mesh, n, nf = _messy_mesh()
    labels_cleaned = (official_cleanup(mesh).mesh.vertices[np.asarray(
        trimesh.creation.icosphere(subdivisions=3).faces)].mean(1)[:, 0] > 0).astype(np.int64)
    path = tmp_path / "parts.npy"
    np.save(path, labels_cleaned)  # counts the cleaned faces, as the official PartField files do
    cfg = StylizeConfig().override({"preprocess": "official", "parts": str(path), "iters": 2,
                                    "coarse_iters": 1, "resolution": 24, "views_per_iter": 1,
                                    "aux_samples": 16, "symmetry": "off", "checkpoint_every": 0,
                                    "preview_every": 0, "turntable_frames": 1, "lr_jacobians": 0.05})
    with pytest.warns(UserWarning, match="clean-up"):
        result = stylize(cfg, mesh, guidance=_MeanGuidance(), progress=False)
    out = result.mesh
    assert out.num_vertices == mesh.num_vertices and np.array_equal(out.faces, mesh.faces)
    np.testing.assert_allclose(out.vertices[n + 1:], mesh.vertices[n + 1:])  # removed: in place
    np.testing.assert_allclose(out.vertices[n], out.vertices[5])  # the merged copy moved with it
    assert not np.allclose(out.vertices[:n], mesh.vertices[:n])


def test_fit_encoder_cli_records_the_presets_fit_and_stylize_checks_it(tiny_sdxl_dir, tmp_path):
    import warnings

    from geostyle_lab.cli import main
    from geostyle_lab.config import preset
    from geostyle_lab.geometry.io import save_mesh
    from geostyle_lab.guidance.build import build_guidance, guidance_inputs
    from geostyle_lab.guidance.encoder import LinearEncoder

    mesh, _ = _small_mesh()
    save_mesh(tmp_path / "m.obj", mesh)
    out = tmp_path / "enc.safetensors"
    rc = main(["fit-encoder", "--model", str(tiny_sdxl_dir), "--mesh", str(tmp_path / "m.obj"),
               "--out", str(out), "--views", "2", "--res", "64", "--device", "cpu", "--frame", "largest_side",
               "--view-distribution", "official", "--resize", "bilinear_aa"])
    assert rc == 0
    enc = LinearEncoder.load(out)
    assert enc.metadata["frame"] == "largest_side" and enc.metadata["view_distribution"] == "official"
    assert enc.resize == "bilinear_aa"
    verts, _ = normalize(mesh.vertices, frame="largest_side")
    cfg = preset("paper").override({"model": str(tiny_sdxl_dir), "encoder": str(out)})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        build_guidance(**guidance_inputs(cfg), mesh=mesh.with_vertices(verts))  # the presets' fit: no warning
    kit = StylizeConfig().override({"model": str(tiny_sdxl_dir), "encoder": str(out)})
    with pytest.warns(UserWarning, match="fitted with"):
        normalized = mesh.with_vertices(normalize(mesh.vertices)[0])
        guidance = build_guidance(**guidance_inputs(kit), mesh=normalized)
    assert guidance.linear_encoder.resize == "area"  # the run's setting is applied

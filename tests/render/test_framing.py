"""``render_normalized`` re-frames what is rendered; ``frame_gradient`` differentiates through it.

With the factors differentiated, the re-framed points do not depend on a global move or scale,
so neither does any loss of them: its gradient along those directions is zero (to rounding).
With detached factors it is not: the loss keeps asking for a global scale that the next
re-framing undoes (the drift of every cage to its scale bound, BENCHMARKS.md, Quality).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from geostyle_lab.config import preset
from geostyle_lab.geometry.mesh import Mesh
from geostyle_lab.guidance.oracle import OracleGuidance
from geostyle_lab.render.framing import bounding_box
from geostyle_lab.run.stylizer import Stylizer


def _stylizer(frame_gradient: bool, render_normalized: bool = True, softness: float = 0.0) -> Stylizer:
    s = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(s.vertices) * [1.0, 0.6, 0.8], np.asarray(s.faces, np.int64)
    cfg = preset("cpu").override({"frame_gradient": frame_gradient, "render_normalized": render_normalized,
                                  "frame_softness": softness,
                                  "symmetry": "off", "aux_samples": 16, "resolution": 32,
                                  "view_sampling": "random"})
    return Stylizer(cfg, Mesh(vertices=v, faces=f), OracleGuidance(v, f))


def _directional_derivatives(st: Stylizer) -> tuple[float, float, float]:
    """d/ds and d/dt (along x) of a loss of the framed points of s * p + t e_x, at s = 1, t = 0,
    and the size of the loss's gradient with respect to the points (for scale)."""
    p = st.source_vertices.double() + 0.05 * torch.randn(st.source_vertices.shape, dtype=torch.float64,
                                                          generator=torch.Generator().manual_seed(0))
    target = torch.randn(p.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    s = torch.ones((), dtype=torch.float64, requires_grad=True)
    t = torch.zeros((), dtype=torch.float64, requires_grad=True)
    moved = s * p + t * torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    loss = (st.framed(moved) * target).sum() + st.framed(moved).square().sum()
    ds, dt = torch.autograd.grad(loss, (s, t))
    q = p.clone().requires_grad_(True)
    (gq,) = torch.autograd.grad((st.framed(q) * target).sum() + st.framed(q).square().sum(), q)
    return float(ds), float(dt), float(gq.norm())


@pytest.mark.parametrize("softness", [0.0, 0.01, 0.2])
def test_differentiated_frame_has_no_gradient_along_a_global_scale_or_move(softness):
    ds, dt, size = _directional_derivatives(_stylizer(frame_gradient=True, softness=softness))
    assert abs(ds) < 1e-9 * size and abs(dt) < 1e-9 * size


def test_detached_frame_has_one():
    ds, dt, size = _directional_derivatives(_stylizer(frame_gradient=False))
    assert abs(ds) > 1e-3 * size


def test_framed_points_are_centred_with_diagonal_two_and_fixed_frame_is_identity():
    st = _stylizer(frame_gradient=True)
    p = st.source_vertices * 3.0 + torch.tensor([1.0, -2.0, 0.5])
    q = st.framed(p)
    lo, hi = q.min(0).values, q.max(0).values
    assert torch.allclose(0.5 * (lo + hi), torch.zeros(3), atol=1e-6)
    assert float((hi - lo).norm()) == pytest.approx(2.0, rel=1e-6)
    fixed = _stylizer(frame_gradient=True, render_normalized=False)
    assert fixed.framed(p) is p


# --- the soft bounding box (frame_softness) ---------------------------------------------------


def _points(n: int = 200, seed: int = 0) -> torch.Tensor:
    return torch.randn(n, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))


def test_hard_box_is_min_and_max():
    p = _points()
    lo, hi = bounding_box(p, 0.0)
    assert torch.equal(lo, p.min(0).values) and torch.equal(hi, p.max(0).values)


@pytest.mark.parametrize("softness", [0.001, 0.01, 0.1])
def test_soft_box_moves_and_scales_with_the_points(softness):
    p = _points()
    a, b = 2.7, torch.tensor([0.3, -1.0, 5.0], dtype=torch.float64)
    lo, hi = bounding_box(p, softness)
    lo2, hi2 = bounding_box(a * p + b, softness)
    assert torch.allclose(lo2, a * lo + b, atol=1e-12) and torch.allclose(hi2, a * hi + b, atol=1e-12)


@pytest.mark.parametrize("softness", [0.001, 0.01, 0.1])
def test_soft_box_has_the_hard_box_values(softness):
    p = _points(2000)
    lo, hi = bounding_box(p, softness)
    assert torch.allclose(lo, p.min(0).values, atol=1e-12) and torch.allclose(hi, p.max(0).values, atol=1e-12)


@pytest.mark.parametrize("softness", [0.001, 0.01, 0.1])
def test_soft_box_gradient_is_an_affine_combination(softness):
    """Each side's gradient sums to 1 over the points (so a move moves it exactly)."""
    q = _points().requires_grad_(True)
    lo, hi = bounding_box(q, softness)
    for side in (lo, hi):
        (g,) = torch.autograd.grad(side[0], q, retain_graph=True)
        assert float(g[:, 0].sum()) == pytest.approx(1.0, abs=1e-12)
        assert float(g[:, 1:].abs().max()) == 0.0


def test_tied_extremes_share_the_gradient_equally():
    """Four 'leg tips' at the same height: the hard box gives the whole gradient of the bottom
    to one of them (rounding decides which); the soft box gives each a quarter."""
    p = _points(100).abs() + 1.0  # the other points are far from the bottom (many tau)
    tips = torch.tensor([3, 17, 42, 77])
    p[tips, 1] = 0.0  # the lowest, tied
    for softness, expected in ((0.0, None), (0.01, 0.25)):
        q = p.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(bounding_box(q, softness)[0][1], q)
        at_tips = g[tips, 1]
        if expected is None:
            assert sorted(at_tips.tolist()) == [0.0, 0.0, 0.0, 1.0]
        else:
            assert torch.allclose(at_tips, torch.full((4,), expected, dtype=torch.float64), atol=1e-9)
            assert float(g[:, 1].sum()) == pytest.approx(1.0, abs=1e-12)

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
from geostyle_lab.pipeline import Stylizer


def _stylizer(frame_gradient: bool, render_normalized: bool = True) -> Stylizer:
    s = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(s.vertices) * [1.0, 0.6, 0.8], np.asarray(s.faces, np.int64)
    cfg = preset("cpu").override({"frame_gradient": frame_gradient, "render_normalized": render_normalized,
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


def test_differentiated_frame_has_no_gradient_along_a_global_scale_or_move():
    ds, dt, size = _directional_derivatives(_stylizer(frame_gradient=True))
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

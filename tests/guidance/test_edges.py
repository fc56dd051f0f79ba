"""References redrawn with the soft renderer's edges (geostyle_lab/guidance/edges.py)."""

from __future__ import annotations

import math

import pytest
import torch

from geostyle_lab.config import preset
from geostyle_lab.errors import ShapeError
from geostyle_lab.geometry.mesh import normalize
from geostyle_lab.geometry.samples import load_sample
from geostyle_lab.guidance import ReferenceGuidance
from geostyle_lab.guidance.build import guidance_inputs
from geostyle_lab.guidance.edges import edge_coverage, renderer_edges
from geostyle_lab.guidance.references_io import References, render_references
from geostyle_lab.render import Renderer


def test_edge_coverage_is_the_renderers_profile():
    d = torch.tensor([0.0, 0.5, 1.0, 2.0, 100.0])
    cov = edge_coverage(d, 0.5)
    expected = 2 * torch.sigmoid(-d / 0.5)
    expected[-1] = 0.0  # past the blur radius, 0.5 ln(199) = 2.6 px
    torch.testing.assert_close(cov, expected)
    # the extra area a soft edge adds outside a silhouette: 2 ln 2 sigma pixels per unit of length
    x = torch.linspace(0.0, 10.0, 200001, dtype=torch.float64)
    area = torch.trapezoid(edge_coverage(x, 0.5, cutoff=1e-12), x)
    assert float(area) == pytest.approx(2 * math.log(2) * 0.5, rel=1e-4)


def _half_plane(size: int, edge: float) -> torch.Tensor:
    """Straight RGBA (1, 4, S, S): opaque grey where x < edge (in pixels), area-antialiased."""
    x = torch.arange(size, dtype=torch.float64)
    alpha = (edge - x).clamp(0.0, 1.0)  # pixel [x, x+1) covered by (edge - x)
    img = torch.zeros(1, 4, size, size)
    img[0, :3] = 0.6
    img[0, 3] = alpha.float()[None, :].expand(size, size)
    return img


@pytest.mark.parametrize("edge_out", [40.0, 40.3, 40.7])
def test_a_straight_edge_gets_the_renderers_coverage_at_each_pixel(edge_out):
    """A half-plane at 4x the output resolution: each output pixel's alpha is the renderer's
    coverage of its centre's distance to the edge (1 inside), the distance to a tenth of a pixel."""
    s, r, sigma = 512, 128, 0.5
    out = renderer_edges(_half_plane(s, edge_out * s / r), r, sigma)
    centres = torch.arange(r, dtype=torch.float64) + 0.5
    dist = (centres - edge_out).float()
    expected = torch.where(dist <= 0, torch.ones_like(dist), edge_coverage(dist, sigma))
    row = out[0, 3, r // 2]
    # the coverage falls by 1 per pixel of distance at the edge
    assert (row - expected).abs().max() < 0.11, (row[38:44], expected[38:44])
    # the colour is the object's, inside and in the soft band
    band = out[0, 3, 0] > 0
    torch.testing.assert_close(out[0, :3, 0][:, band], torch.full_like(out[0, :3, 0][:, band], 0.6))


def _areas(verts, faces, n_views):
    """Alpha sums of the kit's soft render (sigma 0.5, 128²), of a hard 256² antialiased render
    redrawn with the renderer's edges, and of the same hard render resized."""
    refs = render_references((verts, faces), n_views=n_views, distance=3.5, normalize=False)
    soft = Renderer(resolution=128, sigma=0.5, background=(0.0, 0.0, 0.0))
    with torch.no_grad():
        alpha_soft = soft(verts, faces, refs.views)["alpha"][:, 0]
    redrawn = renderer_edges(refs.images, 128, 0.5)[:, 3]
    hard = renderer_edges(refs.images, 128, 0.0)[:, 3]
    return [tuple(float(a[k].sum()) for a in (alpha_soft, redrawn, hard)) for k in range(n_views)]


def test_redrawn_references_cover_what_the_soft_render_covers():
    """A square seen face-on: the soft renderer covers about 5 % more than a hard antialiased
    render (the bias); redrawn with the renderer's edges, the hard render covers the same area."""
    verts = torch.tensor([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    ((soft, redrawn, hard),) = _areas(verts, faces, 1)
    assert hard < 0.96 * soft
    assert redrawn == pytest.approx(soft, rel=0.015)


def test_redrawn_references_of_a_real_shape_are_closer_to_the_soft_render():
    """On a shape with thin legs the redraw is not exact (the renderer's halo depends on which
    faces lie near a pixel, the redraw only on the silhouette) but it is nearer the soft render's
    area than the hard render is, in every view."""
    mesh = load_sample("quadruped").mesh
    verts, _ = normalize(torch.as_tensor(mesh.vertices, dtype=torch.float32))
    for soft, redrawn, hard in _areas(verts, torch.as_tensor(mesh.faces, dtype=torch.long), 3):
        assert hard < soft < redrawn
        assert redrawn - soft < soft - hard, (soft, redrawn, hard)


def test_sigma_zero_is_the_antialiased_resize_and_bad_shapes_are_refused():
    img = _half_plane(64, 20.5)
    out = renderer_edges(img, 32, 0.0)
    assert out.shape == (1, 4, 32, 32)
    assert float(out[0, 3, 0].sum()) == pytest.approx(float(img[0, 3, 0].sum()) / 2, rel=1e-3)  # area kept
    assert float(out[0, 3, 0, 12:].abs().max()) == 0.0  # no halo
    empty = torch.zeros(2, 4, 16, 16)
    assert renderer_edges(empty, 8, 0.5).abs().max() == 0
    with pytest.raises(ShapeError, match="square straight RGBA"):
        renderer_edges(torch.zeros(1, 3, 16, 16), 8, 0.5)


def test_the_reference_prior_uses_them_and_the_cpu_preset_asks_for_them():
    img = _half_plane(256, 100.0)
    refs = References(img)
    plain = ReferenceGuidance(refs, resolution=128, augment=False, background=(0.0, 0.0, 0.0))
    edged = ReferenceGuidance(refs, resolution=128, augment=False, background=(0.0, 0.0, 0.0), edge_sigma=0.5)
    redrawn = renderer_edges(img, 128, 0.5)
    torch.testing.assert_close(edged.bank_rgb, redrawn[:, :3] * redrawn[:, 3:])
    extra = float(edged.bank_rgb[0, 0].sum() - plain.bank_rgb[0, 0].sum()) / (0.6 * 128)  # pixels per row
    assert extra == pytest.approx(2 * math.log(2) * 0.5, abs=0.15)
    cpu_sigma = preset("cpu").render.sigma  # the preset's edge, in the renders' pixels
    assert guidance_inputs(preset("cpu"))["edge_sigma"] == pytest.approx(cpu_sigma)
    assert guidance_inputs(preset("paper"))["edge_sigma"] is None
    half = preset("cpu").override({"reference_resolution": 64})  # the posterior at half the renders' side
    assert guidance_inputs(half)["edge_sigma"] == pytest.approx(cpu_sigma / 2)

"""The offline reference prior: posterior mean, view window, augmentation, I/O, a fit through the renderer."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from geostyle_lab.errors import ConfigError, GuidanceError, ShapeError
from geostyle_lab.guidance import ReferenceGuidance, SDSConfig
from geostyle_lab.guidance.reference import (
    approximate_sdxl_encoder,
    augment_references,
    posterior_mean,
    view_window_mask,
)
from geostyle_lab.guidance.references_io import References, estimate_alpha, load_references, save_references
from geostyle_lab.guidance.sds import add_noise, sample_noise, sample_timesteps, sds_weight


def _views(azimuth, elevation=20.0):
    az = torch.as_tensor(azimuth, dtype=torch.float32)
    return SimpleNamespace(azimuth=az, elevation=torch.full_like(az, elevation))


def _toy_refs(n=4, size=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, size, size, generator=g)


def _opaque(rgb):
    """RGB (N, 3, S, S) -> opaque References (no alpha estimation)."""
    return References(torch.cat([rgb, torch.ones_like(rgb[:, :1])], dim=1))


# --------------------------------------------------------------------------------------------
# the posterior


def _brute_force_posterior_mean(x_t, bank, abar, mask=None):
    """Naive float64 double loop: sum_i softmax_i(-|x_t - a x_i|^2 / 2 s^2) x_i."""
    out = torch.zeros_like(x_t)
    for b in range(x_t.shape[0]):
        a, s2 = math.sqrt(float(abar[b])), 1.0 - float(abar[b])
        logits = []
        for i in range(bank.shape[0]):
            allowed = mask is None or bool(mask[b, i])
            logits.append(-float(((x_t[b] - a * bank[i]) ** 2).sum()) / (2 * s2) if allowed else -math.inf)
        top = max(logits)
        weights = [math.exp(v - top) for v in logits]
        total = sum(weights)
        for i in range(bank.shape[0]):
            out[b] += weights[i] / total * bank[i]
    return out


@pytest.mark.parametrize("space", ["pixel", "latent"])
def test_denoiser_equals_brute_force_posterior_mean(space):
    guidance = ReferenceGuidance(_toy_refs(), space=space, resolution=8, num_augment=2).double()
    assert guidance.bank.shape == (4 * 3, (3 if space == "pixel" else 4) * 64)
    g = torch.Generator().manual_seed(1)
    t = torch.tensor([30, 300, 600, 950])
    z_t = torch.randn((4, *guidance.latent_shape), generator=g, dtype=torch.float64)
    x0, w = guidance.denoise(z_t, t)
    abar = guidance.alphas_cumprod[t]
    expected = _brute_force_posterior_mean(z_t.flatten(1), guidance.bank, abar)
    torch.testing.assert_close(x0.flatten(1), expected, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(w.sum(1), torch.ones(4, dtype=torch.float64))
    eps_hat, _ = guidance.predict_noise(z_t, t)
    a, s = abar.sqrt().reshape(-1, 1, 1, 1), (1 - abar).sqrt().reshape(-1, 1, 1, 1)
    torch.testing.assert_close(eps_hat, (z_t - a * x0) / s)


def test_posterior_mean_with_mask_equals_brute_force():
    g = torch.Generator().manual_seed(2)
    bank = torch.randn(7, 20, generator=g, dtype=torch.float64)
    x_t = torch.randn(3, 20, generator=g, dtype=torch.float64)
    abar = torch.tensor([0.9, 0.5, 0.1], dtype=torch.float64)
    mask = torch.rand(3, 7, generator=g) < 0.5
    mask[:, 0] = True
    x0, w = posterior_mean(x_t, bank, abar.sqrt(), (1 - abar).sqrt(), mask)
    torch.testing.assert_close(x0, _brute_force_posterior_mean(x_t, bank, abar, mask))
    assert bool((w[~mask] == 0).all())


def test_posterior_is_stable_at_tiny_noise():
    g = torch.Generator().manual_seed(3)
    bank = torch.randn(5, 3000, generator=g) * 3  # huge squared distances, float32
    x_t = bank[2:3] + 0.01 * torch.randn(1, 3000, generator=g)
    x0, w = posterior_mean(x_t, bank, torch.tensor([1.0]), torch.tensor([1e-3]))
    assert torch.isfinite(x0).all() and int(w.argmax()) == 2
    torch.testing.assert_close(x0, bank[2:3])


def test_small_t_returns_the_nearest_reference():
    refs = _toy_refs(n=5, size=16)
    guidance = ReferenceGuidance(refs, resolution=16, augment=False)
    g = torch.Generator().manual_seed(4)
    t = torch.tensor([20, 20, 20])
    abar = guidance.alphas_cumprod[t].reshape(-1, 1, 1, 1)
    picks = [3, 0, 4]
    x = guidance.bank[picks].reshape(3, 3, 16, 16) + 0.05 * torch.randn(3, 3, 16, 16, generator=g)
    eps = torch.randn(3, 3, 16, 16, generator=g)
    z_t = abar.sqrt() * x + (1 - abar).sqrt() * eps
    x0, w = guidance.denoise(z_t, t)
    assert w.argmax(1).tolist() == picks
    torch.testing.assert_close(x0, guidance.bank[picks].reshape(3, 3, 16, 16), atol=1e-4, rtol=0)
    # and at the largest noise the posterior is close to uniform over the bank
    _, w_hi = guidance.denoise(torch.randn(1, 3, 16, 16, generator=g), torch.tensor([999]))
    assert float(w_hi.max()) < 0.9


# --------------------------------------------------------------------------------------------
# view conditioning


def test_view_window_mask_and_nearest_fallback():
    bank_az = torch.tensor([0.0, 90.0, 180.0, 270.0])
    bank_el = torch.zeros(4)
    mask = view_window_mask(torch.tensor([10.0, 40.0, 350.0, 135.0]), torch.zeros(4), bank_az, bank_el, 30.0)
    assert mask.tolist() == [
        [True, False, False, False],
        [True, False, False, False],  # none inside 30 deg: nearest only
        [True, False, False, False],  # wraps around 360
        [False, True, True, False],  # tie: both nearest
    ]
    # elevation counts: from (az 0, el 80) the views (0, 0) and (0, 50) are 80 and 30 degrees away
    far_near = view_window_mask(
        torch.tensor([0.0]), torch.tensor([80.0]), torch.zeros(2), torch.tensor([0.0, 50.0]), 35.0
    )
    assert far_near.tolist() == [[False, True]]


def test_out_of_window_reference_changes_nothing():
    refs = _toy_refs(n=4, size=16, seed=5)
    views = _views([0.0, 90.0, 180.0, 270.0])
    kwargs = dict(resolution=16, num_augment=3, view_window=30.0)
    base = ReferenceGuidance(_opaque(refs), views, **kwargs)
    perturbed_refs = refs.clone()
    perturbed_refs[2] = 1 - perturbed_refs[2]  # azimuth 180, outside the window of azimuth 10
    perturbed = ReferenceGuidance(_opaque(perturbed_refs), views, **kwargs)
    inside_refs = refs.clone()
    inside_refs[0] = 1 - inside_refs[0]
    inside = ReferenceGuidance(_opaque(inside_refs), views, **kwargs)
    assert base.view_conditioned and not base.flip

    query = _views([10.0, 10.0])
    images = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(6))

    def run(guidance):
        x = images.clone().requires_grad_(True)
        out = guidance(x, query, generator=torch.Generator().manual_seed(7))
        out["sds"].backward()
        return out, x.grad

    out_a, grad_a = run(base)
    out_b, grad_b = run(perturbed)
    out_c, grad_c = run(inside)
    assert out_a["candidates"].tolist() == [4, 4]  # reference 0 and its 3 augmented copies
    assert out_a["reference"].tolist() == [0, 0]
    torch.testing.assert_close(grad_a, grad_b, rtol=0, atol=0)
    torch.testing.assert_close(out_a["sds"], out_b["sds"], rtol=0, atol=0)
    assert float((grad_a - grad_c).abs().max()) > 1e-6
    # the view-agnostic posterior does see reference 2
    agnostic = dict(kwargs, view_conditioned=False)
    a = ReferenceGuidance(_opaque(refs), views, **agnostic)
    b = ReferenceGuidance(_opaque(perturbed_refs), views, **agnostic)
    assert float((run(a)[1] - run(b)[1]).abs().max()) > 0


def test_flipped_bank_entries_mirror_the_azimuth():
    views = _views([30.0, 100.0])
    guidance = ReferenceGuidance(_opaque(_toy_refs(n=2)), views, resolution=8, num_augment=6, flip=True)
    flipped = guidance.bank_flipped
    assert bool(flipped.any()) and not bool(flipped.all())
    expected = torch.tensor([30.0, 100.0])[guidance.bank_source]
    expected = torch.where(flipped, -expected, expected)
    torch.testing.assert_close(guidance.bank_azimuth, expected)
    no_views = ReferenceGuidance(_opaque(_toy_refs(n=2)), resolution=8)
    assert no_views.flip and not no_views.view_conditioned


# --------------------------------------------------------------------------------------------
# augmentation, background, encoder


def test_identity_augmentation_reproduces_and_flip_mirrors():
    g = torch.Generator().manual_seed(8)
    rgba = torch.cat([torch.rand(2, 3, 12, 12, generator=g), torch.ones(2, 1, 12, 12)], 1)
    images, source, flipped = augment_references(
        rgba,
        4,
        torch.Generator().manual_seed(0),
        max_shift=0.0,
        scale_range=(1.0, 1.0),
        max_rotation=0.0,
        flip=True,
    )
    assert images.shape == (10, 4, 12, 12) and source.tolist() == [0] * 5 + [1] * 5
    for j in range(10):
        expected = rgba[source[j]].flip(-1) if flipped[j] else rgba[source[j]]
        torch.testing.assert_close(images[j], expected, atol=1e-5, rtol=0)
    shifted, _, _ = augment_references(rgba, 8, torch.Generator().manual_seed(1), max_shift=0.3)
    assert float(shifted[:, 3].min()) == 0.0  # uncovered pixels are transparent


def test_bank_is_deterministic_given_the_seed():
    refs = _toy_refs(n=3, size=16)
    a = ReferenceGuidance(refs, resolution=8, seed=3)
    b = ReferenceGuidance(refs, resolution=8, seed=3)
    c = ReferenceGuidance(refs, resolution=8, seed=4)
    assert torch.equal(a.bank, b.bank) and not torch.equal(a.bank, c.bank)


def test_references_are_composited_on_the_background():
    rgb = torch.full((1, 3, 32, 32), 0.5)  # grey backdrop
    rgb[0, 0, 10:22, 10:22], rgb[0, 1:, 10:22, 10:22] = 1.0, 0.0  # a red square
    guidance = ReferenceGuidance(rgb, resolution=16, augment=False, background=(0.0, 0.0, 1.0))
    bank = guidance.bank_rgb[0]
    torch.testing.assert_close(bank[:, 0, 0], torch.tensor([0.0, 0.0, 1.0]))  # backdrop became blue
    torch.testing.assert_close(bank[:, 8, 8], torch.tensor([1.0, 0.0, 0.0]))
    rgba = torch.zeros(1, 4, 32, 32)
    rgba[0, :, 8:24, 8:24] = 1.0  # white opaque square on transparent
    guidance = ReferenceGuidance(References(rgba), resolution=16, augment=False, background=(0.0, 1.0, 0.0))
    torch.testing.assert_close(guidance.bank_rgb[0, :, 0, 0], torch.tensor([0.0, 1.0, 0.0]))
    torch.testing.assert_close(guidance.bank_rgb[0, :, 8, 8], torch.ones(3))


def test_estimate_alpha_keeps_enclosed_background_coloured_pixels():
    rgb = torch.full((3, 40, 40), 0.8)
    rgb[:, 8:32, 8:32] = torch.tensor([0.1, 0.4, 0.2]).reshape(3, 1, 1)
    rgb[:, 16:24, 16:24] = 0.8  # background colour, but enclosed by the object
    alpha = estimate_alpha(rgb)[0]
    assert float(alpha[0, 0]) == 0.0 and float(alpha[10, 10]) == 1.0 and float(alpha[20, 20]) == 1.0
    busy = torch.rand(3, 40, 40, generator=torch.Generator().manual_seed(0))
    assert bool((estimate_alpha(busy) == 1).all())


def test_latent_space_uses_the_linear_encoder():
    refs = _toy_refs(n=2)
    a = approximate_sdxl_encoder(torch.float32)
    guidance = ReferenceGuidance(refs, space="latent", resolution=8, augment=False)
    x = torch.rand(2, 3, 8, 8)
    expected = torch.einsum("cd,bdhw->bchw", a[:, :3], x) + a[:, 3].reshape(1, 4, 1, 1)
    torch.testing.assert_close(guidance.encode(x), expected)
    custom = torch.randn(3, 4, generator=torch.Generator().manual_seed(0))
    g2 = ReferenceGuidance(refs, space="latent", resolution=8, augment=False, encoder=custom)
    assert g2.latent_shape == (3, 8, 8)
    g3 = ReferenceGuidance(
        refs, space="latent", resolution=8, augment=False, encoder=lambda im: im[:, :1] * 2
    )
    assert g3.latent_shape == (1, 8, 8)
    with pytest.raises(ShapeError, match="encoder matrix"):
        ReferenceGuidance(refs, space="latent", encoder=torch.zeros(4, 5))
    from geostyle_lab.guidance import LinearEncoder

    fitted_like = ReferenceGuidance(
        refs, space="latent", resolution=8, augment=False, encoder=LinearEncoder(a)
    )
    torch.testing.assert_close(fitted_like.bank, guidance.bank)
    no_constant = ReferenceGuidance(refs, space="latent", resolution=8, augment=False, encoder=a[:, :3])
    torch.testing.assert_close(no_constant.encode(x), expected - a[:, 3].reshape(1, 4, 1, 1))
    with pytest.raises(ConfigError, match="space"):
        ReferenceGuidance(refs, space="vae")


# --------------------------------------------------------------------------------------------
# the guidance call


@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_gradient_reaching_the_images_is_the_sds_formula(reduction):
    """Pixel space at the render size: d loss / d images = 2 g / numel (mean) or 2 g (sum)."""
    cfg = SDSConfig(reduction=reduction)
    guidance = ReferenceGuidance(_toy_refs(n=3, size=16), resolution=16, num_augment=2, sds=cfg)
    images = torch.rand(3, 3, 16, 16, generator=torch.Generator().manual_seed(9), requires_grad=True)
    out = guidance(images, generator=torch.Generator().manual_seed(10))
    out["sds"].backward()
    # recompute independently from the same random stream
    g = torch.Generator().manual_seed(10)
    t = sample_timesteps(3, cfg, g)
    z = 2 * images.detach() - 1
    eps = sample_noise(z, g)
    eps_hat, _ = guidance.predict_noise(add_noise(z, eps, t, guidance.alphas_cumprod), t)
    w = sds_weight(t, guidance.alphas_cumprod).reshape(-1, 1, 1, 1)
    grad = (w * (eps_hat - eps)).clamp(-2, 2)
    scale = 2.0 / z.numel() if reduction == "mean" else 2.0
    assert torch.equal(out["t"], t)
    torch.testing.assert_close(images.grad, scale * grad, rtol=1e-4, atol=1e-7)
    assert out["grad_norm"] == pytest.approx(float(grad.norm()), rel=1e-4)
    assert out["x0"].shape == (3, 3, 16, 16) and float(out["x0"].min()) >= 0


def test_gradient_reaches_resized_non_square_renders_and_is_deterministic():
    guidance = ReferenceGuidance(_toy_refs(n=3, size=24), resolution=12)
    images = torch.rand(2, 3, 30, 20, generator=torch.Generator().manual_seed(11), requires_grad=True)

    def run(seed):
        images.grad = None
        out = guidance(images, generator=torch.Generator().manual_seed(seed))
        out["sds"].backward()
        return out["sds"].detach(), images.grad.clone()

    loss_a, grad_a = run(0)
    loss_b, grad_b = run(0)
    loss_c, _ = run(1)
    assert torch.isfinite(grad_a).all() and float(grad_a.abs().sum()) > 0
    assert torch.equal(loss_a, loss_b) and torch.equal(grad_a, grad_b)
    assert not torch.equal(loss_a, loss_c)


def test_guidance_bad_input():
    guidance = ReferenceGuidance(_toy_refs(n=2), resolution=8)
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        guidance(torch.rand(2, 4, 8, 8))
    vg = ReferenceGuidance(_opaque(_toy_refs(n=2)), _views([0.0, 90.0]), resolution=8)
    with pytest.raises(ValueError, match="one entry per image"):
        vg(torch.rand(2, 3, 8, 8), _views([0.0]))
    with pytest.raises(GuidanceError, match="reference views"):
        ReferenceGuidance(_opaque(_toy_refs(n=2)), _views([0.0]), resolution=8)
    with pytest.raises(ConfigError, match="view_conditioned"):
        ReferenceGuidance(_toy_refs(n=2), view_conditioned=True)


# --------------------------------------------------------------------------------------------
# loading references


def _write_png(path, array):
    from PIL import Image

    Image.fromarray(array).save(path)


def test_load_folder_with_views_json(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(3):
        img = np.zeros((20, 30, 4), np.uint8)  # transparent, with an opaque random rectangle
        img[5:15, 5:25, :3] = rng.integers(0, 256, (10, 20, 3), dtype=np.uint8)
        img[5:15, 5:25, 3] = 255
        _write_png(tmp_path / f"view_{i:03d}.png", img)
    entries = [{"file": f"view_{i:03d}.png", "azimuth": 120.0 * i, "elevation": 15.0} for i in range(3)]
    (tmp_path / "views.json").write_text(json.dumps({"views": entries}))
    refs = load_references(tmp_path)
    assert refs.images.shape == (3, 4, 30, 30)  # padded to a square
    assert refs.views.azimuth.tolist() == [0.0, 120.0, 240.0]
    assert refs.views.distance.tolist() == [5.0] * 3 and refs.views.fov.tolist() == [30.0] * 3
    assert not bool(refs.alpha_estimated.any())
    assert float(refs.images[0, 3, 0, 0]) == 0.0 and float(refs.images[0, 3, 15, 15]) == 1.0
    # round trip through save_references
    out = tmp_path / "copy"
    save_references(refs, out)
    again = load_references(out)
    torch.testing.assert_close(again.images, refs.images, atol=1 / 255, rtol=0)
    torch.testing.assert_close(again.views.azimuth, refs.views.azimuth)
    with pytest.raises(GuidanceError, match="not empty"):
        save_references(refs, out)


def test_load_rgb_photos_estimates_alpha(tmp_path):
    img = np.full((16, 16, 3), 200, np.uint8)
    img[4:12, 4:12] = (30, 60, 90)
    _write_png(tmp_path / "a.jpg", img)
    refs = load_references(tmp_path)
    assert refs.views is None and bool(refs.alpha_estimated.all())
    assert float(refs.images[0, 3, 0, 0]) == 0.0 and float(refs.images[0, 3, 8, 8]) == 1.0
    from_arrays = load_references([img, torch.from_numpy(img).permute(2, 0, 1)], size=8)
    assert from_arrays.images.shape == (2, 4, 8, 8)


def test_load_references_errors(tmp_path):
    with pytest.raises(GuidanceError, match="no such reference folder"):
        load_references(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("hi")
    with pytest.raises(GuidanceError, match="no reference images"):
        load_references(empty)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "broken.png").write_bytes(b"not a png")
    with pytest.raises(GuidanceError, match=r"broken\.png: cannot read image"):
        load_references(bad)

    good = tmp_path / "good"
    good.mkdir()
    _write_png(good / "a.png", np.zeros((8, 8, 3), np.uint8))
    views = good / "views.json"
    views.write_text("{not json")
    with pytest.raises(GuidanceError, match="views.json: malformed"):
        load_references(good)
    views.write_text(json.dumps({"views": [{"file": "b.png", "azimuth": 0, "elevation": 0}]}))
    with pytest.raises(GuidanceError, match="missing file 'b.png'"):
        load_references(good)
    views.write_text(json.dumps({"views": [{"file": "a.png", "azimuth": "left", "elevation": 0}]}))
    with pytest.raises(GuidanceError, match="bad 'azimuth'"):
        load_references(good)
    views.write_text(json.dumps({"frames": []}))
    with pytest.raises(GuidanceError, match="malformed"):
        load_references(good)
    _write_png(good / "c.png", np.zeros((8, 8, 3), np.uint8))
    views.write_text(json.dumps({"views": [{"file": "a.png", "azimuth": 0, "elevation": 0}]}))
    with pytest.raises(GuidanceError, match="'c.png' has no entry"):
        load_references(good)
    with pytest.raises(GuidanceError, match="values must be finite"):
        load_references([np.full((4, 4, 3), 2.0, np.float32)])


# --------------------------------------------------------------------------------------------
# through the renderer


def _icosphere(radius=0.5, subdivisions=2):
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return torch.tensor(sphere.vertices, dtype=torch.float32), torch.tensor(sphere.faces, dtype=torch.long)


def _silhouette_iou(renderer, vertices, faces, views, target_alpha):
    with torch.no_grad():
        alpha = renderer(vertices, faces, views)["alpha"]
    a, b = alpha > 0.5, target_alpha > 0.5
    return float((a & b).sum() / (a | b).sum())


def test_render_references_writes_views_and_alpha(tmp_path):
    from geostyle_lab.guidance.references_io import render_references

    vertices, faces = _icosphere()
    refs = render_references(
        (vertices * torch.tensor([1.6, 0.6, 0.8]), faces),
        n_views=4,
        out_dir=tmp_path,
        resolution=32,
        normalize=False,
    )
    assert refs.images.shape == (4, 4, 32, 32)
    assert refs.views.azimuth.tolist() == [0.0, 90.0, 180.0, 270.0]
    assert float(refs.images[:, 3, 0, 0].max()) == 0.0 and float(refs.images[:, 3, 16, 16].min()) > 0.99
    # seen from the front (azimuth 0) the x extent 1.6 is wide; from the side (90) the z extent 0.8
    widths = (refs.images[:, 3] > 0.5).any(dim=1).sum(dim=1)
    assert int(widths[0]) > int(widths[1]) * 1.5
    loaded = load_references(tmp_path)
    torch.testing.assert_close(loaded.views.azimuth, refs.views.azimuth)
    torch.testing.assert_close(loaded.images, refs.images, atol=1 / 255, rtol=0)
    with pytest.raises(GuidanceError, match="not empty"):
        render_references((vertices, faces), n_views=2, out_dir=tmp_path, resolution=16)


def test_scale_fit_through_the_renderer_moves_toward_the_stretched_style():
    """Prototype from the issue: a sphere pulled toward 8 views of an ellipsoid stretched 1.6 x 0.6 x 0.8.

    Per-axis scale is the only parameter; view-conditioned posterior at 48^2, 50 iterations
    (measured: scale 1.47 x 0.58 x 0.76, silhouette IoU 0.58 -> 0.94).
    """
    from geostyle_lab.guidance.references_io import render_references
    from geostyle_lab.render import Renderer, sample_views

    vertices, faces = _icosphere(radius=0.7)  # the stretched x extent 1.12 stays inside the 30 deg frame
    stretch = torch.tensor([1.6, 0.6, 0.8])
    refs = render_references((vertices * stretch, faces), n_views=8, resolution=48, normalize=False)
    guidance = ReferenceGuidance(refs, resolution=48, view_window=30.0)
    assert guidance.view_conditioned
    renderer = Renderer(resolution=48)
    log_scale = torch.zeros(3, requires_grad=True)
    opt = torch.optim.Adam([log_scale], lr=0.04)
    g = torch.Generator().manual_seed(0)
    iou_before = _silhouette_iou(renderer, vertices, faces, refs.views, refs.images[:, 3:])
    for _ in range(50):
        views = sample_views(4, g)
        rgb = renderer(vertices * log_scale.exp(), faces, views)["rgb"]
        loss = 10.0 * guidance(rgb, views, generator=g)["sds"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    scale = log_scale.detach().exp()
    iou_after = _silhouette_iou(renderer, vertices * scale, faces, refs.views, refs.images[:, 3:])
    assert float(scale[0]) > 1.25 and float(scale[1]) < 0.75 and float(scale[2]) < 0.95, scale
    assert iou_after > iou_before + 0.2, (iou_before, iou_after)


def test_references_command(tmp_path, capsys):
    from geostyle_lab.cli import main

    out = tmp_path / "style"
    assert main(["references", "sample:table", "--views", "3", "--out", str(out), "--res", "32"]) == 0
    assert "wrote 3 reference views" in capsys.readouterr().out
    refs = load_references(out)
    assert refs.images.shape == (3, 4, 32, 32) and refs.views.azimuth.tolist() == [0.0, 120.0, 240.0]
    assert float(refs.images[:, 3].amax(dim=(1, 2)).min()) == 1.0  # the table is visible in every view
    # non-empty output folder: refused without --overwrite, one line on stderr, exit code 2
    assert main(["references", "sample:table", "--views", "2", "--out", str(out), "--res", "32"]) == 2
    err = capsys.readouterr().err
    assert "not empty" in err and err.count("\n") == 1
    assert (
        main(["references", "sample:table", "--views", "2", "--out", str(out), "--res", "32", "--overwrite"])
        == 0
    )
    assert len(load_references(out)) == 2  # stale view_002.png was replaced, views.json rewritten
    assert main(["references", "sample:nope", "--out", str(tmp_path / "x")]) == 2
    assert "unknown sample" in capsys.readouterr().err
    assert main(["references", str(tmp_path / "missing.obj"), "--out", str(tmp_path / "y")]) == 2
    assert main(["references", "sample:table", "--views", "0", "--out", str(tmp_path / "z")]) == 2


# -- one image reader for the reference prior and LoRA training --------------------------------


def _sideways_photo(tmp_path):
    """A phone-style JPEG-free PNG stored sideways with EXIF orientation 6 (rotate 90° to view),
    and the upright image a viewer shows for it."""
    from PIL import Image

    rng = np.random.default_rng(0)
    stored = Image.fromarray(rng.integers(0, 256, size=(6, 10, 3), dtype=np.uint8))  # H=6, W=10
    exif = Image.Exif()
    exif[0x0112] = 6  # Orientation: the stored image is rotated 90° clockwise to be viewed
    path = tmp_path / "photo.png"
    stored.save(path, exif=exif)
    upright = stored.transpose(Image.Transpose.ROTATE_270)  # H=10, W=6
    up_path = tmp_path / "upright.png"
    upright.save(up_path)
    return path, up_path, np.asarray(upright)


def test_reference_and_lora_readers_apply_exif_orientation(tmp_path):
    from geostyle_lab.guidance.lora import load_style_images
    from geostyle_lab.guidance.references_io import read_image

    path, up_path, upright = _sideways_photo(tmp_path)
    expected = torch.from_numpy(upright.astype(np.float32) / 255.0).permute(2, 0, 1)
    assert torch.equal(read_image(path), expected)
    # LoRA training and the reference prior see the same upright photo
    assert torch.equal(load_style_images([path])[0], expected)
    assert torch.equal(load_references([path]).images, load_references([up_path]).images)


def test_read_image_error_is_one_line_naming_the_file(tmp_path):
    from geostyle_lab.guidance.lora import load_style_images

    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\nnot really a png")
    for read in (lambda p: load_references([p]), lambda p: load_style_images([p])):
        with pytest.raises(GuidanceError) as info:
            read(bad)
        msg = str(info.value)
        assert msg.startswith(f"{bad}: cannot read image") and "\n" not in msg

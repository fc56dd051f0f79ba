"""The renderer: analytic silhouettes, finite differences, golden image, robustness, devices."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from geostyle_lab.errors import ConfigError, ShapeError
from geostyle_lab.render import Renderer, Views, sample_views, turntable_views
from geostyle_lab.render.rasterizer import SearchTuning

GOLDEN = Path(__file__).parents[1] / "data" / "golden" / "render_clay_normal_64.png"


def _sphere(subdivisions=2, dtype=torch.float64):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return torch.tensor(m.vertices, dtype=dtype), torch.tensor(m.faces)


def _front_view(dtype=torch.float64):
    return Views.from_angles([0.0], [0.0], distance=5.0, fov=30.0, dtype=dtype)


def test_output_shapes_ranges_and_encodings():
    v, f = _sphere(dtype=torch.float32)
    views = sample_views(3, generator=torch.Generator().manual_seed(0))
    out = Renderer(48)(v, f, views)
    assert {k: tuple(x.shape) for k, x in out.items()} == {
        "rgb": (3, 3, 48, 48),
        "alpha": (3, 1, 48, 48),
        "normals": (3, 3, 48, 48),
        "depth": (3, 1, 48, 48),
    }
    assert all(x.dtype == torch.float32 for x in out.values())
    assert out["rgb"].min() >= 0 and out["rgb"].max() <= 1
    assert out["alpha"].min() >= 0 and out["alpha"].max() <= 1
    # background: white rgb, zero-vector normals (0.5), zero depth
    assert torch.allclose(out["rgb"][:, :, 0, 0], torch.ones(3, 3))
    assert torch.allclose(out["normals"][:, :, 0, 0], torch.full((3, 3), 0.5))
    assert (out["depth"][:, :, 0, 0] == 0).all()
    # inside: unit normals facing the camera, depth between the sphere's near and far points
    centre = out["alpha"][:, 0] == 1
    n = 2 * out["normals"].permute(0, 2, 3, 1)[centre] - 1
    assert torch.allclose(n.norm(dim=-1), torch.ones(n.shape[0]), atol=1e-4)
    d = out["depth"][:, 0][centre]
    assert (d > 5 - 1.01).all() and (d < 5).all()


def test_sphere_silhouette_area_matches_projected_disc():
    """Hard render at 256^2: area = pi (f r / sqrt(d^2 - r^2))^2 within 1%.

    The icosphere's vertices lie on the unit sphere (its mean vertex radius is 1); the inscribed
    polyhedron's silhouette is smaller by about (edge angle)^2 / 8 ~ 5e-4 in radius at
    subdivision 4, well inside the tolerance.
    """
    v, f = _sphere(4, torch.float32)
    assert torch.allclose(v.norm(dim=-1), torch.ones(v.shape[0]), atol=1e-6)
    views = Views.from_angles([0.0, 70.0], [0.0, 25.0], distance=5.0, fov=30.0)
    out = Renderer(256, sigma=0.0)(v, f, views)
    alpha = out["alpha"][:, 0]
    assert set(alpha.unique().tolist()) <= {0.0, 1.0}
    focal = 128 / math.tan(math.radians(15))
    radius_px = focal * 1.0 / math.sqrt(5.0**2 - 1.0)
    area = math.pi * radius_px**2
    for b in range(2):
        assert abs(float(alpha[b].sum()) - area) / area < 0.01
        ys, xs = torch.nonzero(alpha[b], as_tuple=True)
        assert abs(float(xs.float().mean()) - 127.5) < 0.5 and abs(float(ys.float().mean()) - 127.5) < 0.5


def _fd_check(loss, v, index, direction, h):
    """Autograd directional derivative vs a central finite difference."""
    vv = v.clone().requires_grad_(True)
    loss(vv).backward()
    auto = float(vv.grad[index] @ direction)
    with torch.no_grad():
        plus, minus = v.clone(), v.clone()
        plus[index] += h * direction
        minus[index] -= h * direction
        fd = (float(loss(plus)) - float(loss(minus))) / (2 * h)
    return auto, fd


@pytest.mark.parametrize("mode", ["opaque", "softras"])
def test_silhouette_gradient_matches_finite_difference(mode):
    v, f = _sphere(2)
    views = _front_view()
    # blur radius far out in the tail (coverage ~1e-5 there) so truncation does not make steps
    renderer = Renderer(64, sigma=0.5, blur_radius=5.0, faces_per_pixel=64, mode=mode)
    assert renderer.rasterize(v, f, views).num_slots < 64  # no pixel drops a face
    index = int(torch.argmax(v[:, 0] - 4 * v[:, 2].abs()))  # on the silhouette, at the right
    direction = v[index] / v[index].norm()
    auto, fd = _fd_check(lambda x: renderer(x, f, views)["alpha"].sum(), v, index, direction, 1e-4)
    assert auto > 0 and fd > 0  # moving a silhouette vertex outward grows the silhouette
    assert abs(auto - fd) <= 0.2 * abs(fd)


def test_shading_gradient_matches_finite_difference():
    v, f = _sphere(2)
    views = _front_view()
    renderer = Renderer(64, sigma=0.5, blur_radius=5.0, faces_per_pixel=64)
    index = int(torch.argmax(v[:, 2] - v[:, 1]))  # facing the camera, below centre: lit by the key light
    normal = v[index] / v[index].norm()  # a sphere's vertex normal
    weights = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(0), dtype=torch.float64)

    def loss(x):
        return (renderer(x, f, views)["rgb"] * weights).sum()

    auto, fd = _fd_check(loss, v, index, normal, 1e-4)
    assert abs(fd) > 1e-3
    assert math.copysign(1, auto) == math.copysign(1, fd)
    assert abs(auto - fd) <= 0.2 * abs(fd)


def _golden_scene():
    box = trimesh.creation.box(extents=(1.2, 0.6, 0.8))
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.45)
    ball.apply_translation((0.5, 0.4, 0.2))
    v = np.concatenate([box.vertices, ball.vertices])
    f = np.concatenate([box.faces, ball.faces + len(box.vertices)])
    v = v - (v.min(0) + v.max(0)) / 2
    v = v * (2 / np.linalg.norm(v.max(0) - v.min(0)))
    return torch.tensor(v, dtype=torch.float32), torch.tensor(f)


def test_golden_image():
    """Clay and normal shading of an asymmetric scene vs a stored PNG.

    ``GEOSTYLE_WRITE_GOLDEN=1`` rewrites the PNG (then look at it before committing).
    """
    from PIL import Image

    from geostyle_lab.render.io import image_grid, save_png

    v, f = _golden_scene()
    views = Views.from_angles([35.0], [25.0], distance=4.0)
    clay = Renderer(64)(v, f, views)["rgb"]
    normal = Renderer(64, shading="normal")(v, f, views)["rgb"]
    image = image_grid(torch.cat([clay, normal]))
    if os.environ.get("GEOSTYLE_WRITE_GOLDEN") == "1":
        save_png(GOLDEN, image, overwrite=True)
    assert GOLDEN.exists(), f"{GOLDEN} is missing: run with GEOSTYLE_WRITE_GOLDEN=1 to write it"
    golden = np.asarray(Image.open(GOLDEN).convert("RGB")).astype(np.int16)
    diff = np.abs(golden - image.astype(np.int16)).max(-1)
    assert (diff > 8).mean() <= 0.005, f"{(diff > 8).mean():.2%} of pixels differ by more than 8/255"
    assert diff.mean() < 1.0


def test_two_sided_winding_does_not_matter():
    v, f = _sphere(1, torch.float32)
    views = sample_views(2, generator=torch.Generator().manual_seed(1))
    a = Renderer(40)(v, f, views)
    b = Renderer(40)(v, f[:, [0, 2, 1]], views)
    for k in a:
        diff = (a[k] - b[k]).abs()
        # a pixel centre on an edge shared by two faces is covered by either, as float rounding of
        # the reversed winding decides: its shading may blend other faces (a few 1e-3), nothing more
        assert float(diff.max()) < 1e-2, k
        assert float((diff > 1e-4).float().mean()) < 1e-3, k


def _finite_everywhere(v, f, views, **kwargs):
    vv = v.clone().requires_grad_(True)
    out = Renderer(32, **kwargs)(vv, f, views)
    total = sum((x * (i + 1)).sum() for i, x in enumerate(out.values()))
    total.backward()
    assert all(torch.isfinite(x).all() for x in out.values())
    assert torch.isfinite(vv.grad).all()
    return out, vv.grad


@pytest.mark.parametrize("mode", ["opaque", "softras"])
def test_no_nan_for_hard_cases(mode):
    v, f = _sphere(1, torch.float32)
    # open surface seen from behind: a single back-facing triangle fan (two-sided)
    half = f[(v[f].mean(1)[:, 2] > 0)]
    out, _ = _finite_everywhere(v, half, Views.from_angles([180.0], [0.0]), mode=mode)
    assert out["alpha"].max() > 0.99
    # partly outside the frame
    out, _ = _finite_everywhere(v + torch.tensor([1.8, 0.0, 0.0]), f, _front_view(torch.float32), mode=mode)
    assert out["alpha"][..., :, -1].max() > 0.99 and out["alpha"][..., :, 0].max() == 0
    # degenerate faces: repeated vertex, collinear corners, coincident vertices
    vd = torch.cat([v, v[:1], (v[1:2] + v[2:3]) / 2])
    n = v.shape[0]
    fd = torch.cat([f, torch.tensor([[0, 0, 1], [1, 2, n + 1], [0, n, 5]])])
    _finite_everywhere(vd, fd, sample_views(2, generator=torch.Generator().manual_seed(2)), mode=mode)
    # camera inside the bounding box (and the sphere): faces behind it or crossing its near plane
    out, grad = _finite_everywhere(v, f, Views.from_angles([30.0, 0.0], [10.0, 0.0], distance=0.3), mode=mode)
    assert out["alpha"].mean() > 0.5


def test_hard_render_and_supersampling():
    v, f = _sphere(2, torch.float32)
    views = turntable_views(2)
    hard = Renderer(32, sigma=0.0)(v, f, views)
    assert set(hard["alpha"].unique().tolist()) <= {0.0, 1.0}
    assert Renderer(32, blur_radius=0.0).hard
    big = Renderer(64, sigma=0.0)(v, f, views)
    ss = Renderer(32, sigma=0.0, supersample=2)(v, f, views)
    for k in ss:
        assert torch.allclose(ss[k], torch.nn.functional.avg_pool2d(big[k], 2), atol=1e-6)


@pytest.mark.parametrize("supersample", [1, 2])
def test_no_views_give_empty_images(supersample):
    v, f = _sphere(1, torch.float32)
    out = Renderer(16, supersample=supersample)(v, f, sample_views(0))
    assert {k: tuple(t.shape) for k, t in out.items()} == {
        "rgb": (0, 3, 16, 16), "alpha": (0, 1, 16, 16), "normals": (0, 3, 16, 16), "depth": (0, 1, 16, 16)
    }


def test_batched_vertices_and_colours():
    v, f = _sphere(1, torch.float32)
    views = sample_views(2, generator=torch.Generator().manual_seed(3))
    r = Renderer(32)
    vb = torch.stack([v, v * 0.7])
    both = r(vb, f, views)
    for b in range(2):
        single = r(vb[b], f, views[b])
        for k in both:
            assert torch.allclose(both[k][b : b + 1], single[k], atol=1e-6), k
    red = torch.tensor([1.0, 0.0, 0.0]).expand(v.shape[0], 3)
    rgb = r(v, f, views, vertex_colors=red)["rgb"]
    assert rgb[:, 1:].max() <= 1.0 and (rgb[:, 0] >= rgb[:, 1]).all()
    inside = r(v, f, views)["alpha"][:, 0] == 1
    assert (rgb[:, 1][inside] == 0).all()


def test_random_background_uses_the_generator_and_is_deterministic():
    v, f = _sphere(1, torch.float32)
    views = turntable_views(3)
    r = Renderer(24, background="random")
    a = r(v, f, views, generator=torch.Generator().manual_seed(7))["rgb"]
    b = r(v, f, views, generator=torch.Generator().manual_seed(7))["rgb"]
    c = r(v, f, views, generator=torch.Generator().manual_seed(8))["rgb"]
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert not torch.allclose(a[0, :, 0, 0], a[1, :, 0, 0])  # one colour per view
    d1, d2 = Renderer(24)(v, f, views), Renderer(24)(v, f, views)
    assert all(torch.equal(d1[k], d2[k]) for k in d1)


def test_bad_inputs_raise():
    v, f = _sphere(1, torch.float32)
    views = turntable_views(2)
    with pytest.raises(ShapeError, match=r"vertices must be \(V, 3\)"):
        Renderer(16)(v[:, :2], f, views)
    with pytest.raises(ShapeError, match=r"faces must be \(F, 3\)"):
        Renderer(16)(v, f[:, :2], views)
    with pytest.raises(ShapeError, match="for 2 views"):
        Renderer(16)(torch.stack([v, v, v]), f, views)
    with pytest.raises(ConfigError, match="shading"):
        Renderer(16, shading="phong")
    with pytest.raises(ConfigError, match="mode"):
        Renderer(16, mode="fuzzy")


@pytest.mark.parametrize("mode", ["opaque", "softras"])
def test_device_generic_code_matches_the_cpu_fast_paths(mode):
    """The torch code CUDA runs (nonzero, stable torch.sort, segment_reduce) instead of the CPU fast
    paths (NumPy, index_add, scatter_reduce), run here on CPU: the same fragments bit for bit, the
    same images and vertex gradients to float rounding (sums may accumulate in another order)."""
    v, f = _sphere(3, torch.float32)
    views = sample_views(4, generator=torch.Generator().manual_seed(4))
    results = []
    for fast in (True, False):
        renderer = Renderer(64, mode=mode, sigma=0.5, tuning=SearchTuning(cpu_fast_paths=fast))
        vv = v.clone().requires_grad_(True)
        out = renderer(vv, f, views)
        (out["rgb"].sum() + out["alpha"].sum() + out["depth"].sum() + out["normals"].sum()).backward()
        results.append((renderer.rasterize(v, f, views), out, vv.grad))
    (fa, oa, ga), (fb, ob, gb) = results
    for name in ("pixels", "pixel", "rank", "view", "face", "bary", "depth", "dist", "facing"):
        assert torch.equal(getattr(fa, name), getattr(fb, name)), name
    for k in oa:
        assert torch.allclose(oa[k], ob[k], atol=1e-6), k
    assert torch.allclose(ga, gb, rtol=1e-4, atol=1e-6 * ga.abs().max())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cpu_and_cuda_agree():
    v, f = _sphere(3, torch.float32)
    views = sample_views(4, generator=torch.Generator().manual_seed(4))
    results = []
    for device in ("cpu", "cuda"):
        vv = v.to(device).requires_grad_(True)
        out = Renderer(64)(vv, f.to(device), views.to(device))
        (out["rgb"].sum() + out["alpha"].sum() + out["depth"].sum()).backward()
        results.append(({k: x.cpu() for k, x in out.items()}, vv.grad.cpu()))
    (a, ga), (b, gb) = results
    for k in a:
        assert (a[k] - b[k]).abs().max() < 1e-3, k
    assert torch.allclose(ga, gb, atol=1e-2, rtol=1e-3)


def test_vertex_normals_gradcheck_and_reference():
    import torch.nn.functional as F

    from geostyle_lab.render.shading import face_area_normals, vertex_normals

    v, f = _sphere(1)
    v = v * torch.tensor([1.0, 0.7, 1.2], dtype=torch.float64)
    fn = face_area_normals(v, f)
    ref = torch.zeros_like(v)
    for i in range(3):
        ref.index_add_(0, f[:, i], fn)
    assert torch.allclose(vertex_normals(v, f), F.normalize(ref, dim=-1), atol=1e-12)
    vb = torch.stack([v, 2 * v]).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: vertex_normals(x, f), (vb,))
    lonely = torch.cat([v, torch.ones(1, 3, dtype=torch.float64)])
    assert torch.equal(vertex_normals(lonely, f)[-1], torch.zeros(3, dtype=torch.float64))


def test_clay_shading_matches_a_per_pixel_loop_in_any_view_order():
    from geostyle_lab.render.shading import ClayMaterial, clay_shading

    g = torch.Generator().manual_seed(3)
    normals = torch.nn.functional.normalize(torch.randn(50, 3, generator=g, dtype=torch.float64), dim=-1)
    view = torch.sort(torch.randint(0, 3, (50,), generator=g)).values
    views = Views.from_angles([0.0, 100.0, 230.0], [10.0, 25.0, -5.0], dtype=torch.float64)
    mat = ClayMaterial()
    dirs, power = mat.light_directions(views.rotation())
    albedo = torch.tensor(mat.albedo, dtype=torch.float64)
    naive = torch.stack(
        [
            (albedo * (mat.ambient + sum(p * max(float(n @ d), 0.0) for d, p in zip(dirs[b], power)))).clamp(
                0, 1
            )
            for n, b in zip(normals, view.tolist())
        ]
    )
    assert torch.allclose(clay_shading(normals, view, dirs, power, albedo, mat.ambient), naive, atol=1e-12)
    perm = torch.randperm(50, generator=g)  # views not grouped: the general path
    shuffled = clay_shading(normals[perm], view[perm], dirs, power, albedo, mat.ambient)
    assert torch.allclose(shuffled, naive[perm], atol=1e-12)


def test_render_command_writes_views_and_gif(tmp_path, capsys):
    from PIL import Image

    from geostyle_lab.cli import main

    mesh = tmp_path / "torus.obj"
    trimesh.creation.torus(1.0, 0.4, major_sections=16, minor_sections=8).export(mesh)
    out = tmp_path / "renders"
    args = ["render", str(mesh), "--views", "3", "--res", "32", "--supersample", "1", "--out", str(out)]
    assert main(args) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "turntable.gif",
        "view_000.png",
        "view_001.png",
        "view_002.png",
    ]
    image = np.asarray(Image.open(out / "view_000.png"))
    assert image.shape == (32, 32, 3) and image.min() < 200 and image[0, 0].tolist() == [255, 255, 255]
    assert Image.open(out / "turntable.gif").n_frames == 3
    assert main(args) == 2  # a non-empty folder is refused ...
    assert "not empty" in capsys.readouterr().err
    assert main(args + ["--overwrite", "--shading", "normal"]) == 0  # ... unless --overwrite
    assert main(["render", str(tmp_path / "missing.obj"), "--out", str(tmp_path / "x")]) == 2


@pytest.mark.parametrize("sigma", [0.0, 0.5])
def test_mesh_larger_than_frame_keeps_pixel_ids_in_range(sigma):
    """Regression: faces leaving the frame at the right/bottom edge once produced pixel ids past
    the image (``scatter_reduce_`` index out of bounds) in the hard pass."""
    import trimesh

    m = trimesh.creation.icosphere(3, radius=1.5)
    v = torch.tensor(m.vertices, dtype=torch.float32)
    f = torch.tensor(m.faces)
    views = Views(
        azimuth=torch.tensor([0.0, 33.0]),
        elevation=torch.tensor([10.0, 25.0]),
        distance=torch.tensor([3.0, 3.0]),
        fov=torch.tensor([30.0, 30.0]),
    )
    out = Renderer(resolution=64, sigma=sigma)(v, f, views)
    assert torch.isfinite(out["rgb"]).all()
    assert out["alpha"].min() > 0.99  # the sphere covers the whole frame


def test_face_normal_names_have_one_meaning_each():
    """``face_normals`` is unit length everywhere; the area-weighted ones are ``face_area_normals``."""
    import geostyle_lab.render.shading as shading
    from geostyle_lab.geometry.mesh import face_normals

    v = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 3.0, 0.0]], dtype=torch.float64)
    f = torch.tensor([[0, 1, 2]])
    assert not hasattr(shading, "face_normals")
    expected = torch.tensor([[0.0, 0.0, 6.0]], dtype=torch.float64)  # length = twice the area
    assert torch.allclose(shading.face_area_normals(v, f), expected)
    assert np.allclose(face_normals(v.numpy(), f.numpy()), [[0.0, 0.0, 1.0]])


def test_pixel_normal_floor_bounds_the_derivative_and_keeps_long_normals():
    """``n / max(|n|, floor)``: unchanged where ``|n| >= floor``; where blended normals nearly
    cancel, the unit normal's derivative grows as 1/|n| while the floored one stays <= 1/floor."""
    from geostyle_lab.render.renderer import pixel_normal

    gen = torch.Generator().manual_seed(0)
    long = torch.nn.functional.normalize(torch.randn(64, 3, generator=gen, dtype=torch.float64), dim=-1)
    long = long * (0.2 + torch.rand(64, 1, generator=gen, dtype=torch.float64))  # |n| in [0.2, 1.2]
    torch.testing.assert_close(pixel_normal(long, 0.1), pixel_normal(long, 0.0), rtol=0, atol=0)
    torch.testing.assert_close(pixel_normal(long, 0.0).norm(dim=-1), torch.ones(64, dtype=torch.float64))
    torch.autograd.gradcheck(lambda x: pixel_normal(x, 0.05), (long.clone().requires_grad_(),))

    def jac_norm(n, floor):
        jac = torch.autograd.functional.jacobian(lambda x: pixel_normal(x[None], floor)[0], n)  # (3, 3)
        return torch.linalg.matrix_norm(jac, 2)

    # two unit normals, nearly opposite: their equal-weight blend has length 1e-4
    a = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    b = torch.tensor([1e-4 * 2, 0.0, -1.0], dtype=torch.float64)
    blend = 0.5 * a + 0.5 * b
    assert float(blend.norm()) < 2e-4
    assert float(jac_norm(blend, 0.0)) > 1e3  # the spike
    assert float(jac_norm(blend, 0.05)) <= 1 / 0.05 + 1e-9
    assert float(pixel_normal(blend[None], 0.05).norm()) < 0.01  # shaded toward the ambient, no swing


def test_normal_floor_default_is_the_unit_normal_render_and_floor_changes_few_pixels():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    v = torch.tensor(mesh.vertices, dtype=torch.float32)
    f = torch.tensor(mesh.faces, dtype=torch.int64)
    views = turntable_views(3, elevation=20.0, distance=3.0)
    base = Renderer(48, sigma=0.5)(v, f, views)["rgb"]
    same = Renderer(48, sigma=0.5, normal_floor=0.0)(v, f, views)["rgb"]
    assert torch.equal(base, same)
    floored = Renderer(48, sigma=0.5, normal_floor=0.05)(v, f, views)["rgb"]
    changed = (floored - base).abs().amax(1) > 1e-6
    assert changed.float().mean() < 0.02  # only pixels whose blended normals nearly cancel
    from geostyle_lab.config import RenderConfig

    with pytest.raises(ConfigError, match="normal_floor"):  # the render section's rule
        RenderConfig(normal_floor=1.0)

"""Environment-light shading (geostyle_lab/render/environment.py): the SH irradiance against direct
integration, rotations, sRGB, the .hdr reader, and the renderer's ``shading="environment"``."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from geostyle_lab.config import RenderConfig, preset
from geostyle_lab.errors import ConfigError
from geostyle_lab.render.cameras import turntable_views
from geostyle_lab.render.environment import (
    EnvironmentMaterial,
    equirect_directions,
    linear_to_srgb,
    read_environment,
    rotation_index,
    sh_irradiance,
    sh_project,
    srgb_to_linear,
    studio_environment,
)
from geostyle_lab.render.renderer import Renderer


def direct_irradiance(env: np.ndarray, normals: torch.Tensor) -> torch.Tensor:
    """The naive reference: E(n) = sum over the map's pixels of L · max(0, n·ω) · dΩ."""
    dirs, solid = equirect_directions(env.shape[0], env.shape[1])
    cos = (normals.double() @ dirs.reshape(-1, 3).T).clamp_min(0.0)  # (P, H*W)
    return cos @ (torch.as_tensor(env, dtype=torch.float64).reshape(-1, 3) * solid.reshape(-1, 1))


def env_from(fn, height=96):
    dirs, _ = equirect_directions(height, 2 * height)
    return fn(dirs).numpy()


def random_normals(n=200, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)


def test_constant_environment_gives_pi_times_radiance():
    env = np.full((64, 128, 3), 0.7, dtype=np.float64)  # the sums are a midpoint rule in θ
    e = sh_irradiance(sh_project(env), random_normals())
    assert torch.allclose(e, torch.full_like(e, 0.7 * math.pi), rtol=5e-4)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_order_two_environment_is_exact(seed):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(6, 3, generator=g, dtype=torch.float64)

    def radiance(d):
        x, y, z = d.unbind(-1)
        terms = torch.stack([torch.ones_like(x) * 2, y, x, 3 * y * y - 1, x * z, x * x - z * z], -1)
        return terms @ a

    env = env_from(radiance)
    n = random_normals(seed=seed)
    assert torch.allclose(sh_irradiance(sh_project(env), n), direct_irradiance(env, n), rtol=2e-3, atol=2e-3)


def test_smooth_environment_is_close_to_the_cosine_convolution():
    env = studio_environment(48)
    n = random_normals(400)
    sh, direct = sh_irradiance(sh_project(env), n), direct_irradiance(env, n)
    assert (sh - direct).abs().max() < 0.08 * direct.max()  # order 2 keeps ~all of a cosine lobe


def test_studio_environment_peaks_at_pi():
    e = sh_irradiance(sh_project(studio_environment()), random_normals(4000))
    assert e.max() <= math.pi * 1.001 and e.max() > 0.9 * math.pi and e.min() > 0


def test_turning_the_material_equals_shifting_the_map():
    env = studio_environment(32)
    k = 7  # columns: a turn of 2πk/W about +Y
    angle = 2 * math.pi * k / env.shape[1]
    mat = EnvironmentMaterial(sh_project(env).double(), (angle,))
    shifted = EnvironmentMaterial(sh_project(np.roll(env, k, axis=1)).double(), (0.0,))
    views = turntable_views(3, elevation=20.0, distance=3.0, fov=30.0, dtype=torch.float64)
    n = random_normals(50)
    view = torch.arange(50) % 3
    r = mat.rotations(views)
    assert torch.allclose(r @ r.transpose(1, 2), torch.eye(3, dtype=r.dtype).expand(3, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(r), torch.ones(3, dtype=r.dtype))
    assert torch.allclose(mat.shade(n, view, r), shifted.shade(n, view, shifted.rotations(views)), atol=1e-6)


def test_rotation_index_is_fixed_per_camera_and_spread():
    g = torch.Generator().manual_seed(0)
    az, el = torch.rand(3200, generator=g) * 360, torch.rand(3200, generator=g) * 20 + 10
    idx = rotation_index(az, el, 32)
    assert torch.equal(idx, rotation_index(az.clone(), el.clone(), 32))
    counts = torch.bincount(idx, minlength=32)
    assert counts.numel() == 32 and counts.min() > 50 and counts.max() < 150  # 100 expected each
    assert rotation_index(az, el, 1).eq(0).all()


def test_srgb_round_trip_and_continuity():
    c = torch.linspace(0, 1, 1001, dtype=torch.float64)
    assert torch.allclose(srgb_to_linear(linear_to_srgb(c)), c, atol=1e-9)
    knee = torch.tensor([0.0031308 - 1e-9, 0.0031308 + 1e-9], dtype=torch.float64)
    assert abs(float(linear_to_srgb(knee).diff())) < 1e-6


def test_shading_gradcheck():
    mat = EnvironmentMaterial(sh_project(studio_environment(16)).double(), (0.3, 2.0))
    views = turntable_views(2, elevation=15.0, distance=3.0, fov=30.0, dtype=torch.float64)
    # normals kept where the colour is inside (0, 1), away from the clamps
    n = torch.nn.functional.normalize(torch.tensor([[0.2, 0.9, 0.3], [0.5, 0.5, -0.7], [-0.3, 0.8, 0.5]],
                                                   dtype=torch.float64), dim=-1).requires_grad_(True)
    view = torch.tensor([0, 1, 1])
    rot = mat.rotations(views)
    torch.autograd.gradcheck(lambda x: mat.shade(x, view, rot), (n,))


def _write_hdr(path, image: np.ndarray, rle: bool) -> None:
    """A naive Radiance writer kept in the test: RGBE per pixel, flat or one literal run per chunk."""
    h, w, _ = image.shape
    m = image.max(-1)
    e = np.where(m > 1e-32, np.floor(np.log2(np.maximum(m, 1e-32))) + 1, 0)
    scale = np.where(m > 1e-32, 256.0 / np.exp2(e), 0.0)
    exponent = np.where(m > 1e-32, e + 128, 0)[..., None]
    rgbe = np.concatenate([np.clip(image * scale[..., None], 0, 255), exponent], -1)
    rgbe = rgbe.astype(np.uint8)
    out = bytearray(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n" + f"-Y {h} +X {w}\n".encode())
    for row in rgbe:
        if not rle:
            out += row.tobytes()
            continue
        out += bytes([2, 2, w >> 8, w & 255])
        for ch in range(4):
            values = row[:, ch]
            if (values == values[0]).all() and w <= 127:
                out += bytes([128 + w, values[0]])  # one run
            else:
                for i in range(0, w, 128):
                    chunk = values[i : i + 128]
                    out += bytes([len(chunk)]) + chunk.tobytes()
    path.write_bytes(bytes(out))


@pytest.mark.parametrize("rle", [False, True])
def test_hdr_reader_round_trip(tmp_path, rle):
    g = np.random.default_rng(0)
    image = g.uniform(0.01, 20.0, size=(6, 40, 3)).astype(np.float32)
    image[2] = 3.0  # a constant row: run-length runs
    _write_hdr(tmp_path / "env.hdr", image, rle)
    back = read_environment(tmp_path / "env.hdr")
    assert back.shape == image.shape
    # RGBE keeps 8 bits of mantissa on the pixel's largest channel: an error below max / 128
    assert (np.abs(back - image) <= image.max(-1, keepdims=True) / 128 + 1e-6).all()


def test_environment_files_and_errors(tmp_path):
    np.save(tmp_path / "env.npy", np.ones((4, 8, 3), np.float32))
    assert read_environment(tmp_path / "env.npy").shape == (4, 8, 3)
    (tmp_path / "bad.hdr").write_bytes(b"not a radiance file")
    for path, words in [(tmp_path / "missing.hdr", "not found"), (tmp_path / "bad.hdr", "not a Radiance")]:
        with pytest.raises(ConfigError, match=words) as exc:
            read_environment(path)
        assert str(path) in str(exc.value) and "\n" not in str(exc.value)
    np.save(tmp_path / "neg.npy", -np.ones((4, 8, 3), np.float32))
    with pytest.raises(ConfigError, match="negative"):
        read_environment(tmp_path / "neg.npy")


def _sphere(subdiv=3):
    import trimesh

    s = trimesh.creation.icosphere(subdiv)
    return torch.tensor(s.vertices, dtype=torch.float64), torch.tensor(s.faces, dtype=torch.long)


def test_renderer_under_a_constant_environment_shows_the_albedo():
    v, f = _sphere()
    mat = EnvironmentMaterial(sh_project(np.ones((8, 16, 3))).double(), (0.0,), albedo=(0.8, 0.6, 0.4))
    r = Renderer(32, sigma=0.0, shading="environment", environment=mat)
    out = r(v, f, turntable_views(2, elevation=20.0, distance=4.0, fov=30.0, dtype=torch.float64))
    inside = out["alpha"][:, 0] > 0.999
    rgb = out["rgb"].permute(0, 2, 3, 1)[inside]
    assert inside.sum() > 50
    assert torch.allclose(rgb, torch.tensor([0.8, 0.6, 0.4], dtype=rgb.dtype).expand_as(rgb), atol=3e-3)


def test_renderer_from_config_and_presets(tmp_path):
    assert preset("paper").render.shading == preset("official").render.shading == "environment"
    assert preset("cpu").render.shading == "clay"
    r = Renderer.from_config(RenderConfig(shading="environment", light_rotations=4))
    assert r.shading == "environment" and len(r.environment.angles) == 4
    v, f = _sphere(2)
    out = r(v.float(), f, turntable_views(4, elevation=20.0, distance=4.0, fov=30.0))
    lit = out["rgb"].permute(0, 2, 3, 1)[out["alpha"][:, 0] > 0.999]
    assert lit.min() >= 0 and lit.max() <= 1 and lit.std() > 0.02  # shaded, not flat
    with pytest.raises(ConfigError, match="missing.hdr"):
        Renderer.from_config(RenderConfig(shading="environment", environment=str(tmp_path / "missing.hdr")))


def test_references_command_renders_under_the_environment(tmp_path):
    from geostyle_lab.cli import main
    from geostyle_lab.guidance.references_io import load_references

    clay, env = tmp_path / "clay", tmp_path / "env"
    for out, shading in ((clay, "clay"), (env, "environment")):
        assert main(["references", "sample:table", "--out", str(out), "--views", "2", "--res", "24",
                     "--shading", shading, "--no-progress"]) == 0
    a, b = load_references(clay), load_references(env)
    assert torch.equal(a.images[:, 3], b.images[:, 3])  # same silhouettes
    assert (a.images[:, :3] - b.images[:, :3]).abs().max() > 0.05  # other light


def test_the_encoder_is_fitted_under_the_runs_light():
    from geostyle_lab.guidance.build import _fit_renderer, guidance_inputs

    assert guidance_inputs(preset("cpu"))["shading"] == ("clay", None, 32)
    assert guidance_inputs(preset("paper"))["shading"] == ("environment", None, 32)
    assert _fit_renderer("clay", None, 32) is None  # the fit's own default renderer
    r = _fit_renderer(*guidance_inputs(preset("official"))["shading"])
    assert r.shading == "environment" and r.resolution == 1024 and len(r.environment.angles) == 32

"""The approximate encoder: least squares, fitting on renders with the tiny VAE, persistence checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from geostyle_lab.cli import main
from geostyle_lab.errors import ConfigError, GuidanceError
from geostyle_lab.guidance.encoder import (
    LinearEncoder,
    NormalEquations,
    downsample,
    fit_linear_encoder,
    fit_linear_map,
    mesh_fingerprint,
)
from geostyle_lab.guidance.sdxl import SDXLGuidance
from geostyle_lab.guidance.sdxl_models import load_sdxl_components
from geostyle_lab.render import Renderer, sample_views

RES = 32  # render size fed to the tiny VAE (latents 4x4)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module")
def blob():
    """An ellipsoid (icosphere, 80 faces) in world coordinates, not normalized."""
    sphere = trimesh.creation.icosphere(subdivisions=1)
    return sphere.vertices * np.array([1.5, 0.8, 1.0]) + np.array([0.3, 2.0, -1.0]), np.asarray(sphere.faces)


@pytest.fixture(scope="module")
def components(tiny_sdxl_dir):
    return load_sdxl_components(tiny_sdxl_dir, device="cpu")


@pytest.fixture(scope="module")
def fitted(blob, components):
    return fit_linear_encoder(blob, components, n_views=3, resolution=RES, batch_size=2,
                              renderer=Renderer(RES), generator=gen(0))  # fmt: skip


# -- least squares --------------------------------------------------------------------------------


def test_fit_linear_map_recovers_a_known_map():
    g = gen(0)
    pixels = torch.rand(500, 3, generator=g, dtype=torch.float64)
    a = torch.randn(4, 4, generator=g, dtype=torch.float64)
    latents = pixels @ a[:, :3].T + a[:, 3]
    fit = fit_linear_map(pixels, latents)
    torch.testing.assert_close(fit.matrix, a, rtol=0, atol=1e-10)
    torch.testing.assert_close(fit.r2, torch.ones(4, dtype=torch.float64), rtol=0, atol=1e-10)
    assert fit.rank == 4 and fit.num_samples == 500

    # noisy latents: R² equals 1 - SS_res / SS_tot computed from the residuals; no-constant fit = numpy lstsq
    noisy = latents + 0.3 * torch.randn(latents.shape, generator=g, dtype=torch.float64)
    fit = fit_linear_map(pixels, noisy)
    x = torch.cat([pixels, torch.ones(500, 1, dtype=torch.float64)], 1)
    res = noisy - x @ fit.matrix.T
    r2 = 1 - (res**2).sum(0) / ((noisy - noisy.mean(0)) ** 2).sum(0)
    torch.testing.assert_close(fit.r2, r2, rtol=1e-9, atol=1e-9)
    assert (fit.r2 < 1).all() and (fit.r2 > 0).all()
    lin = fit_linear_map(pixels, noisy, constant=False)
    ref = np.linalg.lstsq(pixels.numpy(), noisy.numpy(), rcond=None)[0].T
    np.testing.assert_allclose(lin.matrix.numpy(), ref, atol=1e-9)
    assert lin.matrix.shape == (4, 3)


def test_streaming_equals_one_shot_and_grey_pixels():
    g = gen(1)
    pixels = torch.rand(300, 3, generator=g, dtype=torch.float64)
    latents = torch.randn(300, 4, generator=g, dtype=torch.float64)
    acc = NormalEquations()
    for chunk in range(0, 300, 70):
        acc.update(pixels[chunk : chunk + 70], latents[chunk : chunk + 70])
    torch.testing.assert_close(acc.solve().matrix, fit_linear_map(pixels, latents).matrix)
    # grey renders (r = g = b): rank 2; the minimum-norm solution still reproduces an affine map of grey
    grey = pixels[:, :1].expand(-1, 3)
    target = 2.0 * grey[:, :1] - 0.5
    fit = fit_linear_map(grey, target.expand(-1, 4))
    assert fit.rank == 2
    torch.testing.assert_close(grey @ fit.matrix[:, :3].T + fit.matrix[:, 3], target.expand(-1, 4))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        fit_linear_map(torch.rand(5, 4), torch.rand(5, 4))


def test_linear_encoder_applies_the_map_on_area_means():
    a = torch.randn(4, 4, generator=gen(2))
    images = torch.rand(2, 3, 16, 16, generator=gen(3))
    z = LinearEncoder(a)(images, latent_size=4)
    means = images.unflatten(2, (4, 4)).unflatten(4, (4, 4)).mean((3, 5))
    torch.testing.assert_close(z, torch.einsum("cj,bjhw->bchw", a[:, :3], means) + a[:, 3].view(1, 4, 1, 1))
    torch.testing.assert_close(downsample(images, 4), means)
    z3 = LinearEncoder(a[:, :3])(images)
    torch.testing.assert_close(z3, torch.einsum("cj,bjhw->bchw", a[:, :3], images))
    with pytest.raises(ValueError, match=r"\(C, 4\)"):
        LinearEncoder(torch.zeros(4, 5))


# -- fitting on renders ------------------------------------------------------------------------------


def test_end_to_end_fit_equals_dense_least_squares(fitted, blob, components):
    """Reference: the same views and VAE samples, all pixels stacked, one dense lstsq."""
    v, f = blob
    vn = (v - (v.min(0) + v.max(0)) / 2) * 2 / np.linalg.norm(v.max(0) - v.min(0))
    g = gen(0)
    views = sample_views(3, generator=g)
    renderer = Renderer(RES)
    xs, ys = [], []
    for start in (0, 2):
        with torch.no_grad():
            rgb = renderer(torch.tensor(vn, dtype=torch.float32), torch.tensor(f), views[start : start + 2])[
                "rgb"
            ]
            z = components.vae.encode(2 * rgb - 1).latent_dist.sample(generator=g) * 0.13025
        pix = torch.nn.functional.avg_pool2d(rgb, 8)  # 32² -> 4²: 8x8 block means
        xs.append(pix.permute(0, 2, 3, 1).reshape(-1, 3))
        ys.append(z.permute(0, 2, 3, 1).reshape(-1, 4))
    x = torch.cat([torch.cat(xs), torch.ones(3 * 16, 1)], 1).double()
    y = torch.cat(ys).double()
    ref = torch.linalg.lstsq(x, y, driver="gelsd").solution.T
    torch.testing.assert_close(fitted.matrix.double(), ref, rtol=1e-4, atol=1e-4)
    meta = fitted.metadata
    assert meta["n_views"] == 3 and meta["resolution"] == RES and meta["latent_size"] == [4, 4]
    assert len(meta["r2"]) == 4 and len(meta["r2_no_constant"]) == 4 and meta["num_pixels"] == 48
    assert fitted.matrix_no_constant.shape == (4, 3)


def test_save_load_round_trip_and_refusals(fitted, blob, components, tiny_sdxl_dir, tmp_path):
    path = fitted.save(tmp_path / "fit.safetensors")
    v, f = blob
    # the same mesh, moved and scaled (the kit normalizes it) and given as a model path: accepted
    loaded = LinearEncoder.load(path, mesh=(v * 3.0 - 7.0, f), model=tiny_sdxl_dir)
    torch.testing.assert_close(loaded.matrix, fitted.matrix)
    assert loaded.metadata["r2"] == fitted.metadata["r2"]
    assert loaded.metadata["vae_fingerprint"] == fitted.metadata["vae_fingerprint"]
    assert loaded.metadata["model"] == str(tiny_sdxl_dir.resolve())
    no_c = LinearEncoder.load(path, constant=False)
    torch.testing.assert_close(no_c.matrix, fitted.matrix_no_constant)
    # another mesh: refused
    other = (v * np.array([1.0, 2.0, 1.0]), f)
    assert mesh_fingerprint(other) != mesh_fingerprint(blob)
    with pytest.raises(GuidanceError, match="another mesh"):
        LinearEncoder.load(path, mesh=other, model=components)
    # another model (VAE weights differ): refused
    from diffusers import AutoencoderKL

    vae = AutoencoderKL.from_pretrained(tiny_sdxl_dir, subfolder="vae", local_files_only=True)
    with torch.no_grad():
        vae.encoder.conv_in.weight[0, 0, 0, 0] += 0.01
    with pytest.raises(GuidanceError, match="another model"):
        LinearEncoder.load(path, mesh=blob, model=vae)
    (tmp_path / "junk.safetensors").write_bytes(b"junk")
    with pytest.raises(GuidanceError, match="not a readable"):
        LinearEncoder.load(tmp_path / "junk.safetensors")
    with pytest.raises(GuidanceError, match="not found"):
        LinearEncoder.load(tmp_path / "absent.safetensors")


def test_guidance_fit_encoder_cache(blob, components, tmp_path):
    guidance = SDXLGuidance(components, latent_size=4)
    cache = tmp_path / "cache.safetensors"
    enc = guidance.fit_encoder(blob, cache=cache, n_views=1, resolution=RES, generator=gen(5))
    assert cache.is_file() and guidance.linear_encoder is enc
    again = SDXLGuidance(components, latent_size=4)
    torch.testing.assert_close(
        again.fit_encoder(blob, cache=cache).matrix, enc.matrix
    )  # loaded, not refitted
    images = torch.rand(1, 3, 16, 16, requires_grad=True)
    again(images, generator=gen(1))["sds"].backward()
    assert images.grad.abs().sum() > 0
    v, f = blob
    with pytest.raises(GuidanceError, match="another mesh"):
        SDXLGuidance(components).fit_encoder((v[:, [1, 0, 2]], f), cache=cache)


def test_cli_fit_encoder(blob, tiny_sdxl_dir, tmp_path, capsys):
    mesh_file = tmp_path / "blob.obj"
    trimesh.Trimesh(*blob, process=False).export(mesh_file)
    out = tmp_path / "fit.safetensors"
    args = ["fit-encoder", "--model", str(tiny_sdxl_dir), "--mesh", str(mesh_file), "--out", str(out),
            "--views", "1", "--res", str(RES), "--device", "cpu"]  # fmt: skip
    assert main(args) == 0 and out.is_file()
    LinearEncoder.load(out, mesh=blob, model=tiny_sdxl_dir)
    capsys.readouterr()
    assert main(args) == 2  # exists, no --overwrite
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "exists" in err
    with pytest.raises(ConfigError):
        fit_linear_encoder(blob, tiny_sdxl_dir, n_views=0)


def test_cli_fit_encoder_under_the_environment_light(blob, tiny_sdxl_dir, tmp_path, capsys):
    """``--shading environment`` fits on renders under the environment light: another map than
    clay's from the same views, recorded in the file; bad combinations are one-line errors."""
    mesh_file = tmp_path / "blob.obj"
    trimesh.Trimesh(*blob, process=False).export(mesh_file)
    common = ["fit-encoder", "--model", str(tiny_sdxl_dir), "--mesh", str(mesh_file), "--views", "2",
              "--res", str(RES), "--device", "cpu"]  # fmt: skip
    maps = {}
    for shading in ("clay", "environment"):
        out = tmp_path / f"{shading}.safetensors"
        assert main([*common, "--out", str(out), "--shading", shading]) == 0
        assert f"{shading} shading, R2 per channel" in capsys.readouterr().out
        enc = LinearEncoder.load(out, mesh=blob, model=tiny_sdxl_dir)
        assert enc.metadata["shading"] == shading
        maps[shading] = enc.matrix
    assert not torch.allclose(maps["clay"], maps["environment"])
    assert main([*common, "--out", str(tmp_path / "x.safetensors"), "--environment", "sky.hdr"]) == 2
    assert "--environment needs --shading environment" in capsys.readouterr().err
    assert main([*common, "--out", str(tmp_path / "x.safetensors"), "--shading", "environment",
                 "--light-rotations", "0"]) == 2  # fmt: skip
    assert "--light-rotations must be >= 1" in capsys.readouterr().err

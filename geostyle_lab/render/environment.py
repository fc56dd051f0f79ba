"""Diffuse shading under an environment light: the official code's look, without its renderer.

The official code renders a diffuse ivory material lit by an HDR environment map, turned about the
vertical axis by one of a fixed set of random rotations per render, and encodes the result to sRGB
(docs/method.md §9). This module gives the kit's renderer the same kind of image:

* an **environment** is an equirectangular radiance map ``(H, W, 3)``, linear RGB, Y up: row ``i``
  looks at polar angle ``θ = π (i + ½) / H`` from +Y, column ``j`` at azimuth
  ``φ = 2π (j + ½) / W``, direction ``(sin θ cos φ, cos θ, sin θ sin φ)``. Read from a Radiance
  ``.hdr`` (RGBE, flat or run-length encoded), a ``.npy`` float array, or an 8-bit image (taken as
  sRGB); :func:`studio_environment` is a built-in stand-in (a sky, a ground and a soft sun) for
  when none is given;
* its **irradiance** ``E(n) = ∫ L(ω) max(0, n·ω) dω`` is evaluated from the map's order-2
  spherical-harmonic projection (Ramamoorthi and Hanrahan, 2001): nine coefficients per colour,
  exact for environments of order ≤ 2; for the built-in one within 3 % of the brightest
  irradiance (its darkest directions are off by more, relatively: the truncation rings there).
  tests/test_environment.py checks both against direct integration;
* a pixel's colour is ``srgb(albedo_linear · E(R n) / π)``: a white albedo under a constant unit
  environment is 1. ``R`` turns the environment about +Y by one of :attr:`EnvironmentMaterial.angles`,
  chosen per view by a hash of the camera's azimuth and elevation (:func:`rotation_index`), so that
  the choice is random-looking over random cameras yet the same camera always gets the same light
  (no generator state: a resumed run, the references and the optimization agree).

What is not the official code: its nvdiffrec split-sum shading and its own HDR file (the kit ships
none; pass yours as ``render.environment``), and how its rotation is drawn (per render, at random).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

from geostyle_lab.errors import ConfigError, ShapeError

__all__ = [
    "EnvironmentMaterial",
    "linear_to_srgb",
    "read_environment",
    "rotation_index",
    "sh_basis",
    "sh_irradiance",
    "sh_project",
    "srgb_to_linear",
    "studio_environment",
]

# the cosine kernel's SH coefficients per band (Ramamoorthi and Hanrahan): A_0, A_1, A_2
_BAND_KERNEL = (math.pi, 2.0 * math.pi / 3.0, math.pi / 4.0)
_BAND = (0, 1, 1, 1, 2, 2, 2, 2, 2)


def sh_basis(directions: torch.Tensor) -> torch.Tensor:
    """The nine real spherical harmonics of order ≤ 2 at unit ``directions (..., 3)``: ``(..., 9)``,
    ordered (0,0), (1,−1), (1,0), (1,1), (2,−2), (2,−1), (2,0), (2,1), (2,2) with z the polar axis
    of the usual formulas replaced by y (the kit's up)."""
    x, y, z = directions.unbind(-1)
    return torch.stack(
        [
            torch.full_like(x, 0.282095),
            0.488603 * z,
            0.488603 * y,
            0.488603 * x,
            1.092548 * x * z,
            1.092548 * z * y,
            0.315392 * (3.0 * y * y - 1.0),
            1.092548 * x * y,
            0.546274 * (x * x - z * z),
        ],
        dim=-1,
    )


def equirect_directions(height: int, width: int, dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit directions ``(H, W, 3)`` of an equirectangular map's pixel centres and their solid
    angles ``(H, W)`` (exact per row: they sum to 4π)."""
    theta = (torch.arange(height, dtype=dtype) + 0.5) * math.pi / height
    phi = (torch.arange(width, dtype=dtype) + 0.5) * 2.0 * math.pi / width
    t, p = torch.meshgrid(theta, phi, indexing="ij")
    dirs = torch.stack([t.sin() * p.cos(), t.cos(), t.sin() * p.sin()], dim=-1)
    edges = torch.arange(height + 1, dtype=dtype) * math.pi / height
    band = edges[:-1].cos() - edges[1:].cos()  # each row's exact share of the sphere
    solid = (band * 2.0 * math.pi / width)[:, None].expand(height, width)
    return dirs, solid


def sh_project(environment: torch.Tensor | np.ndarray) -> torch.Tensor:
    """Order-2 SH coefficients ``(9, 3)`` of an equirectangular radiance map ``(H, W, 3)``."""
    env = torch.as_tensor(np.asarray(environment), dtype=torch.float64)
    if env.dim() != 3 or env.shape[-1] != 3 or env.shape[0] < 2 or env.shape[1] < 2:
        raise ShapeError(f"environment must be (H, W, 3) with H, W >= 2, got {tuple(env.shape)}")
    dirs, solid = equirect_directions(env.shape[0], env.shape[1])
    basis = sh_basis(dirs) * solid[..., None]  # (H, W, 9)
    return torch.einsum("hwk,hwc->kc", basis, env)


def sh_irradiance(coefficients: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """Irradiance ``E(n) = ∫ L(ω) max(0, n·ω) dω`` ``(..., 3)`` at unit ``normals (..., 3)`` of the
    environment with SH ``coefficients (9, 3)`` (:func:`sh_project`)."""
    kernel = coefficients.new_tensor([_BAND_KERNEL[b] for b in _BAND])
    return sh_basis(normals) @ (kernel[:, None] * coefficients.to(normals))


def srgb_to_linear(c: torch.Tensor) -> torch.Tensor:
    """The sRGB decoding of ``c`` in [0, 1]."""
    c = c.clamp(0.0, 1.0)
    return torch.where(c <= 0.04045, c / 12.92, ((c.clamp_min(0.04045) + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: torch.Tensor) -> torch.Tensor:
    """The sRGB encoding of linear ``c`` (clamped to [0, 1] first); differentiable everywhere."""
    c = c.clamp(0.0, 1.0)
    return torch.where(c <= 0.0031308, 12.92 * c, 1.055 * c.clamp_min(0.0031308) ** (1.0 / 2.4) - 0.055)


def studio_environment(height: int = 32) -> np.ndarray:
    """The built-in environment ``(H, 2H, 3)``: a sky brighter towards the zenith, a dim ground and
    a soft warm sun 40° up, scaled so that the brightest irradiance is π (a white surface facing it
    renders at 1)."""
    dirs, _ = equirect_directions(height, 2 * height)
    y = dirs[..., 1]
    sky = torch.where(y > 0, 0.3 + 0.4 * y, torch.full_like(y, 0.08))
    elev, azim = math.radians(40.0), math.radians(60.0)
    sun = torch.tensor([math.cos(elev) * math.cos(azim), math.sin(elev), math.cos(elev) * math.sin(azim)],
                       dtype=dirs.dtype)
    lobe = 12.0 * torch.exp(((dirs @ sun) - 1.0) / 0.03)
    env = sky[..., None] * torch.tensor([0.92, 0.96, 1.0], dtype=dirs.dtype) + lobe[..., None] * torch.tensor(
        [1.0, 0.95, 0.85], dtype=dirs.dtype
    )
    coeffs = sh_project(env)
    probe = torch.nn.functional.normalize(torch.randn(4096, 3, generator=torch.Generator().manual_seed(0),
                                                      dtype=torch.float64), dim=-1)
    peak = sh_irradiance(coeffs, torch.cat([probe, sun[None]])).max()
    return (env * (math.pi / peak)).numpy().astype(np.float32)


def _read_rgbe(path: Path) -> np.ndarray:
    """A Radiance ``.hdr`` file (``32-bit_rle_rgbe``, ``-Y H +X W``), flat or run-length encoded."""
    data = path.read_bytes()
    header_end = data.find(b"\n\n")
    if not data.startswith(b"#?") or header_end < 0:
        raise ConfigError(f"{path}: not a Radiance .hdr file (no '#?' header)")
    header = data[:header_end].decode("ascii", "replace")
    if "FORMAT=" in header and "32-bit_rle_rgbe" not in header:
        raise ConfigError(f"{path}: only the 32-bit_rle_rgbe .hdr format is read")
    line_end = data.find(b"\n", header_end + 2)
    size = data[header_end + 2 : line_end].decode("ascii", "replace").split()
    if len(size) != 4 or size[0] != "-Y" or size[2] != "+X":
        raise ConfigError(f"{path}: unsupported .hdr orientation {' '.join(size)!r} (only '-Y H +X W')")
    h, w = int(size[1]), int(size[3])
    buf = np.frombuffer(data, dtype=np.uint8, offset=line_end + 1)
    rgbe = np.empty((h, w, 4), dtype=np.uint8)
    pos = 0
    try:
        for row in range(h):
            marker = buf[pos] == 2 and buf[pos + 1] == 2 and (int(buf[pos + 2]) << 8 | int(buf[pos + 3])) == w
            rle = 8 <= w < 32768 and marker
            if not rle:  # flat scanline
                rgbe[row] = buf[pos : pos + 4 * w].reshape(w, 4)
                pos += 4 * w
                continue
            pos += 4
            for ch in range(4):
                col = 0
                while col < w:
                    count = int(buf[pos])
                    pos += 1
                    if count > 128:  # a run
                        count -= 128
                        rgbe[row, col : col + count, ch] = buf[pos]
                        pos += 1
                    else:  # literal bytes
                        rgbe[row, col : col + count, ch] = buf[pos : pos + count]
                        pos += count
                    if count == 0:
                        raise ValueError("zero-length run")
                    col += count
    except (IndexError, ValueError) as exc:
        raise ConfigError(f"{path}: truncated or corrupt .hdr pixel data ({exc})") from None
    exponent = rgbe[..., 3].astype(np.float64)
    scale = np.where(rgbe[..., 3] > 0, np.ldexp(1.0, (exponent - 136).astype(np.int64)), 0.0)
    return (rgbe[..., :3].astype(np.float64) * scale[..., None]).astype(np.float32)


def read_environment(path: str | Path) -> np.ndarray:
    """An equirectangular radiance map ``(H, W, 3)`` float32, linear, from ``.hdr``, ``.npy`` or an
    8-bit image (sRGB). One-line :class:`ConfigError` naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: environment map not found")
    suffix = path.suffix.lower()
    if suffix == ".hdr":
        env = _read_rgbe(path)
    elif suffix == ".npy":
        try:
            env = np.load(path, allow_pickle=False).astype(np.float32)
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{path}: not a readable .npy array ({exc})") from None
    else:
        try:
            with Image.open(path) as im:
                srgb = np.asarray(im.convert("RGB"), dtype=np.float64) / 255.0
        except (OSError, UnidentifiedImageError):
            raise ConfigError(f"{path}: not an environment map (.hdr, .npy or an image)") from None
        env = srgb_to_linear(torch.from_numpy(srgb)).numpy().astype(np.float32)
    if env.ndim != 3 or env.shape[-1] != 3 or env.shape[0] < 2 or env.shape[1] < 2:
        raise ConfigError(f"{path}: not an (H, W, 3) environment map (shape {env.shape})")
    if not np.isfinite(env).all() or (env < 0).any():
        raise ConfigError(f"{path}: environment map has negative or non-finite radiance")
    return env


def rotation_index(azimuth: torch.Tensor, elevation: torch.Tensor, count: int) -> torch.Tensor:
    """Which of ``count`` light rotations each camera gets ``(B,)``: a hash of its azimuth and
    elevation (degrees), uniform-looking over random cameras, fixed for a given camera."""
    az = torch.remainder(azimuth.detach().double(), 360.0)
    h = torch.frac(torch.sin(az * 12.9898 + elevation.detach().double() * 78.233) * 43758.5453).abs()
    return (h * count).long().clamp_max(count - 1)


@dataclass(frozen=True)
class EnvironmentMaterial:
    """A diffuse ``albedo`` (sRGB; default the official diffuse ivory) lit by an environment
    (SH ``coefficients (9, 3)``), turned about +Y by one of ``angles`` (radians) per view."""

    coefficients: torch.Tensor
    angles: tuple[float, ...] = (0.0,)
    albedo: tuple[float, float, float] = (1.0, 0.96, 0.86)

    @classmethod
    def from_environment(
        cls, environment: str | Path | np.ndarray | None = None, rotations: int = 32, seed: int = 0
    ) -> EnvironmentMaterial:
        """From a map (a path for :func:`read_environment`, an array, or None for
        :func:`studio_environment`) and ``rotations`` angles drawn uniformly from ``seed``
        (``rotations=1``: the map as it is)."""
        if environment is None:
            env = studio_environment()
        elif isinstance(environment, (str, Path)):
            env = read_environment(environment)
        else:
            env = np.asarray(environment, dtype=np.float32)
        if int(rotations) < 1:
            raise ConfigError(f"light rotations must be >= 1, got {rotations}")
        if rotations == 1:
            angles = (0.0,)
        else:
            g = torch.Generator().manual_seed(int(seed))
            draws = torch.rand(int(rotations), generator=g, dtype=torch.float64)
            angles = tuple(float(a) for a in draws * 2 * math.pi)
        return cls(sh_project(env).float(), angles)

    def rotations(self, views) -> torch.Tensor:
        """World-to-environment rotations ``(B, 3, 3)`` about +Y for ``views``."""
        idx = rotation_index(views.azimuth, views.elevation, len(self.angles))
        a = torch.tensor(self.angles, dtype=views.dtype, device=views.device)[idx.to(views.device)]
        c, s, z, o = a.cos(), a.sin(), torch.zeros_like(a), torch.ones_like(a)
        return torch.stack([c, z, s, z, o, z, -s, z, c], dim=-1).view(-1, 3, 3)

    def shade(self, normals: torch.Tensor, view: torch.Tensor, rotations: torch.Tensor,
              albedo: torch.Tensor | None = None) -> torch.Tensor:
        """sRGB colour ``(P, 3)`` of unit world ``normals (P, 3)`` seen in views ``view (P,)`` with
        per-view ``rotations (B, 3, 3)``; ``albedo (3,)`` or ``(P, 3)`` in sRGB (default the
        material's)."""
        turned = torch.einsum("pij,pj->pi", rotations.to(normals).index_select(0, view), normals)
        irradiance = sh_irradiance(self.coefficients, turned).clamp_min(0.0)
        base = normals.new_tensor(self.albedo) if albedo is None else albedo
        return linear_to_srgb(srgb_to_linear(base) * irradiance / math.pi)

"""Cameras that orbit the origin, in kornia's pinhole conventions.

A :class:`Views` is a batch of ``B`` cameras given by spherical coordinates around the origin
(azimuth, elevation, distance) and a vertical field of view, all in degrees. It turns into the
matrices kornia uses (:class:`kornia.geometry.camera.PinholeCamera`):

* world: right-handed, Y up. Azimuth 0 puts the camera on +Z, 90 on +X (counter-clockwise seen
  from +Y); positive elevation puts it above (y > 0). Every camera looks at the origin.
* camera frame (OpenCV / kornia): x right, y down, z forward (the viewing direction), so the
  camera-frame ``z`` of a point is its depth.
* pixels ``(u, v)`` = (column, row) with integer pixel centres: pixel ``(0, 0)`` is centred at
  ``(0, 0)`` and the image centre is ``((W - 1) / 2, (H - 1) / 2)``. The vertical field of view
  spans the ``H`` pixels exactly: ``fy = (H / 2) / tan(fov / 2)``; pixels are square (``fx = fy``).

The guidance uses ``azimuth`` / ``elevation`` for view conditioning, which is why the angles
travel with the cameras instead of only the matrices.

See notebooks/00_quickstart.ipynb.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.camera.perspective import project_points
from kornia.geometry.linalg import transform_points

from geostyle_lab.errors import ConfigError, ShapeError

__all__ = ["Views", "look_at", "sample_views", "turntable_views"]


def _as_vector(value, n: int | None, name: str, device, dtype) -> torch.Tensor:
    t = torch.as_tensor(value, device=device, dtype=dtype)
    if t.dim() == 0:
        t = t.expand(1 if n is None else n)
    if t.dim() != 1 or (n is not None and t.shape[0] != n):
        want = "B" if n is None else str(n)
        raise ShapeError(f"{name} must be a scalar or ({want},) tensor, got {tuple(t.shape)}")
    return t.clone()


@dataclass(frozen=True, eq=False)
class Views:
    """A batch of ``B`` cameras on spheres around the origin, looking at it.

    Fields are ``(B,)`` tensors in degrees (``distance`` in the units of the vertices rendered):

    * ``azimuth``: 0 = camera on +Z, 90 = on +X (counter-clockwise seen from +Y).
    * ``elevation``: positive = camera above the XZ plane.
    * ``distance``: from the origin to the camera centre.
    * ``fov``: vertical field of view.

    ``views[i]`` / ``views[a:b]`` / ``views[mask]`` give sub-batches, ``len(views)`` is ``B``.
    See notebooks/00_quickstart.ipynb.
    """

    azimuth: torch.Tensor
    elevation: torch.Tensor
    distance: torch.Tensor
    fov: torch.Tensor

    def __post_init__(self) -> None:
        ref = self.azimuth
        if not isinstance(ref, torch.Tensor) or ref.dim() != 1:
            raise ShapeError(f"Views.azimuth must be a (B,) tensor, got {getattr(ref, 'shape', type(ref))}")
        dtype = ref.dtype if ref.is_floating_point() else torch.get_default_dtype()
        n = ref.shape[0]
        for name in ("azimuth", "elevation", "distance", "fov"):
            value = _as_vector(getattr(self, name), n, f"Views.{name}", ref.device, dtype)
            object.__setattr__(self, name, value)
        if n and (self.distance <= 0).any():
            raise ConfigError("Views.distance must be positive")
        if n and ((self.fov <= 0) | (self.fov >= 180)).any():
            raise ConfigError("Views.fov must lie in (0, 180) degrees")

    @classmethod
    def from_angles(
        cls,
        azimuth,
        elevation,
        distance=5.0,
        fov=30.0,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> Views:
        """Build views from numbers, lists or tensors (scalars broadcast to the azimuth's length)."""
        dtype = dtype or torch.get_default_dtype()
        az = torch.as_tensor(azimuth, device=device, dtype=dtype).reshape(-1)
        n = az.shape[0]
        return cls(
            az,
            _as_vector(elevation, n, "elevation", az.device, dtype),
            _as_vector(distance, n, "distance", az.device, dtype),
            _as_vector(fov, n, "fov", az.device, dtype),
        )

    # --- batch behaviour ------------------------------------------------------------------
    def __len__(self) -> int:
        return self.azimuth.shape[0]

    def __getitem__(self, index) -> Views:
        if isinstance(index, int):
            if not -len(self) <= index < len(self):
                raise IndexError(f"view {index} out of range for {len(self)} views")
            index = slice(index % len(self), index % len(self) + 1)
        return Views(self.azimuth[index], self.elevation[index], self.distance[index], self.fov[index])

    @property
    def device(self) -> torch.device:
        return self.azimuth.device

    @property
    def dtype(self) -> torch.dtype:
        return self.azimuth.dtype

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Views:
        """Move (and optionally cast) every field."""
        return Views(*(getattr(self, n).to(device=device, dtype=dtype) for n in self._fields()))

    @staticmethod
    def _fields() -> tuple[str, ...]:
        return ("azimuth", "elevation", "distance", "fov")

    @staticmethod
    def cat(views: Sequence[Views]) -> Views:
        """Concatenate batches of views."""
        return Views(*(torch.cat([getattr(v, n) for v in views]) for n in Views._fields()))

    def scaled(self, factor: float) -> Views:
        """The same views with ``distance`` multiplied by ``factor``.

        The official code places the camera at ``5 * extent`` (bounding-box diagonal); pass the
        extent here (or ``extent=`` to :func:`sample_views`) to follow it.
        """
        return Views(self.azimuth, self.elevation, self.distance * factor, self.fov)

    # --- geometry -------------------------------------------------------------------------
    def eye(self) -> torch.Tensor:
        """Camera centres ``(B, 3)`` in world coordinates."""
        az, el = torch.deg2rad(self.azimuth), torch.deg2rad(self.elevation)
        return self.distance[:, None] * torch.stack(
            [torch.cos(el) * torch.sin(az), torch.sin(el), torch.cos(el) * torch.cos(az)], dim=-1
        )

    def _up(self) -> torch.Tensor:
        """Camera up vectors ``(B, 3)``: the elevation direction, never parallel to the view axis."""
        az, el = torch.deg2rad(self.azimuth), torch.deg2rad(self.elevation)
        return torch.stack(
            [-torch.sin(el) * torch.sin(az), torch.cos(el), -torch.sin(el) * torch.cos(az)], dim=-1
        )

    def extrinsics(self) -> torch.Tensor:
        """World-to-camera transforms ``(B, 4, 4)`` (OpenCV / kornia camera frame)."""
        return look_at(self.eye(), torch.zeros_like(self.eye()), self._up())

    def rotation(self) -> torch.Tensor:
        """World-to-camera rotations ``(B, 3, 3)``; row 2 is the viewing direction."""
        return self.extrinsics()[:, :3, :3]

    def focal(self, height: int) -> torch.Tensor:
        """Focal lengths ``(B,)`` in pixels for images of ``height`` rows."""
        return 0.5 * height / torch.tan(torch.deg2rad(self.fov) / 2)

    def intrinsics(self, height: int, width: int) -> torch.Tensor:
        """Calibration matrices ``(B, 4, 4)`` with integer pixel centres (kornia convention)."""
        f = self.focal(height)
        k = torch.zeros(len(self), 4, 4, device=self.device, dtype=self.dtype)
        k[:, 0, 0] = f
        k[:, 1, 1] = f
        k[:, 0, 2] = (width - 1) / 2
        k[:, 1, 2] = (height - 1) / 2
        k[:, 2, 2] = 1.0
        k[:, 3, 3] = 1.0
        return k

    def cameras(self, height: int, width: int) -> PinholeCamera:
        """The views as a batched :class:`kornia.geometry.camera.PinholeCamera`."""
        size = torch.full((len(self),), 1.0, device=self.device, dtype=self.dtype)
        return PinholeCamera(self.intrinsics(height, width), self.extrinsics(), size * height, size * width)

    def project(self, points: torch.Tensor, height: int, width: int) -> torch.Tensor:
        """Project world points to ``(B, N, 3)`` = (u, v, camera-frame depth).

        ``points`` is ``(N, 3)`` (shared by every view) or ``(B, N, 3)``. Points at depth
        ``|z| <= 1e-8`` keep finite placeholder pixels (kornia's rule); callers drop points in
        front of their near plane.
        """
        if points.dim() == 2:
            points = points.unsqueeze(0).expand(len(self), -1, -1)
        if points.dim() != 3 or points.shape[-1] != 3 or points.shape[0] != len(self):
            raise ShapeError(f"points must be (N, 3) or ({len(self)}, N, 3), got {tuple(points.shape)}")
        cam = transform_points(self.extrinsics().to(points.dtype), points)
        k = self.intrinsics(height, width)[:, None, :3, :3].to(points.dtype)
        uv = project_points(cam, k)
        return torch.cat([uv, cam[..., 2:]], dim=-1)


def look_at(
    eye: torch.Tensor,
    target: torch.Tensor | Sequence[float] = (0.0, 0.0, 0.0),
    up: torch.Tensor | Sequence[float] = (0.0, 1.0, 0.0),
) -> torch.Tensor:
    """World-to-camera transforms ``(B, 4, 4)`` of cameras at ``eye`` looking at ``target``.

    ``eye``: ``(B, 3)`` or ``(3,)``; ``target`` and ``up``: ``(3,)`` or ``(B, 3)``. The camera frame
    is OpenCV's: rows of the rotation are right (x), down (y) and forward (z). Where ``up`` is
    parallel to the viewing direction, the world axis least aligned with it is used instead.
    """
    eye = torch.as_tensor(eye)
    if not eye.is_floating_point():
        eye = eye.to(torch.get_default_dtype())
    if eye.dim() == 1:
        eye = eye[None]
    if eye.dim() != 2 or eye.shape[-1] != 3:
        raise ShapeError(f"eye must be (B, 3) or (3,), got {tuple(eye.shape)}")
    target = torch.as_tensor(target, device=eye.device, dtype=eye.dtype).expand_as(eye)
    up = torch.as_tensor(up, device=eye.device, dtype=eye.dtype).expand_as(eye)
    forward = torch.nn.functional.normalize(target - eye, dim=-1)
    right = torch.linalg.cross(forward, up, dim=-1)
    degenerate = right.norm(dim=-1) < 1e-6 * up.norm(dim=-1).clamp_min(1e-30)
    if bool(degenerate.any()):
        axes = torch.eye(3, device=eye.device, dtype=eye.dtype)
        alt = axes[forward.abs().argmin(dim=-1)]
        right = torch.where(degenerate[:, None], torch.linalg.cross(forward, alt, dim=-1), right)
    right = torch.nn.functional.normalize(right, dim=-1)
    down = torch.linalg.cross(forward, right, dim=-1)
    rot = torch.stack([right, down, forward], dim=-2)  # (B, 3, 3) world -> camera
    out = torch.zeros(eye.shape[0], 4, 4, device=eye.device, dtype=eye.dtype)
    out[:, :3, :3] = rot
    out[:, :3, 3] = -(rot @ eye[..., None])[..., 0]
    out[:, 3, 3] = 1.0
    return out


def _uniform(n: int, bounds, generator, name: str) -> torch.Tensor:
    """``n`` float64 samples of U[lo, hi) on the generator's device (reproducible), or a constant."""
    gen_device = generator.device if generator is not None else torch.device("cpu")
    if isinstance(bounds, (int, float)):
        return torch.full((n,), float(bounds), dtype=torch.float64)
    try:
        lo, hi = (float(b) for b in bounds)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number or a (low, high) pair, got {bounds!r}") from None
    if hi < lo:
        raise ConfigError(f"{name} range must have low <= high, got ({lo}, {hi})")
    u = torch.rand(n, generator=generator, device=gen_device, dtype=torch.float64).cpu()
    return lo + (hi - lo) * u


def sample_views(
    n: int,
    generator: torch.Generator | None = None,
    fov: float = 30.0,
    distance: float | tuple[float, float] = 5.0,
    elevation: float | tuple[float, float] = (10.0, 30.0),
    azimuth: float | tuple[float, float] = (0.0, 360.0),
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
    *,
    extent: float | None = None,
) -> Views:
    """``n`` random views looking at the origin, as in the paper (FOV 30, distance 5,
    elevation U[10, 30), azimuth U[0, 360)).

    Each of ``distance``, ``elevation``, ``azimuth`` is a constant or a ``(low, high)`` range
    sampled uniformly, in this order, from ``generator`` (the same generator state gives the same
    views on any device). ``distance`` is in the units of the vertices rendered; with ``extent``
    (e.g. the mesh's bounding-box diagonal) it is multiplied by it (a kit option: the official
    code's distance is a fixed 5). See notebooks/00_quickstart.ipynb.
    """
    if n < 0:
        raise ConfigError(f"number of views must be >= 0, got {n}")
    dist = _uniform(n, distance, generator, "distance")
    el = _uniform(n, elevation, generator, "elevation")
    az = _uniform(n, azimuth, generator, "azimuth")
    if extent is not None:
        dist = dist * float(extent)
    dtype = dtype or torch.get_default_dtype()
    return Views.from_angles(az, el, dist, torch.full((n,), float(fov)), device=device, dtype=dtype)


#: View distributions of the approximate encoder's fit (:func:`encoder_fit_views`).
ENCODER_VIEW_DISTRIBUTIONS = ("kit", "official")


def encoder_fit_views(
    n: int,
    generator: torch.Generator | None = None,
    distribution: str = "kit",
    fov: float = 30.0,
    distance: float = 5.0,
    dtype: torch.dtype | None = None,
) -> Views:
    """``n`` views for fitting the approximate encoder, at ``distance`` with ``fov``.

    ``kit``: the optimization's own ranges (:func:`sample_views`: elevation U[10°, 30°], azimuth
    U[0°, 360°)). ``official``: the official code's fitting views, elevation 30° × Beta(1, 5)
    (mostly near the horizon, mean 5°) and azimuth U[0°, 361°). The paper says "random viewpoints".
    Beta(1, 5) is drawn by inversion, ``1 − (1 − u)^(1/5)`` with u ~ U[0, 1) from ``generator``
    (azimuths first, then elevations), so the views are reproducible.
    """
    if distribution not in ENCODER_VIEW_DISTRIBUTIONS:
        raise ConfigError(f"encoder view distribution must be one of {ENCODER_VIEW_DISTRIBUTIONS}, "
                          f"got {distribution!r}")
    if distribution == "kit":
        return sample_views(n, generator=generator, fov=fov, distance=distance, dtype=dtype)
    if n < 0:
        raise ConfigError(f"number of views must be >= 0, got {n}")
    az = _uniform(n, (0.0, 361.0), generator, "azimuth")
    u = _uniform(n, (0.0, 1.0), generator, "elevation")
    el = 30.0 * (1.0 - (1.0 - u) ** 0.2)
    dtype = dtype or torch.get_default_dtype()
    dist, fovs = torch.full((n,), float(distance)), torch.full((n,), float(fov))
    return Views.from_angles(az, el, dist, fovs, dtype=dtype)


def turntable_views(
    n: int,
    elevation: float = 20.0,
    distance: float = 5.0,
    fov: float = 30.0,
    device: torch.device | str | None = None,
    *,
    dtype: torch.dtype | None = None,
    start: float = 0.0,
    extent: float | None = None,
) -> Views:
    """``n`` views evenly spaced in azimuth (``start + 360 i / n``) at a fixed elevation.

    ``extent`` multiplies ``distance`` as in :func:`sample_views`. See notebooks/00_quickstart.ipynb.
    """
    if n < 0:
        raise ConfigError(f"number of views must be >= 0, got {n}")
    az = start + 360.0 * torch.arange(n, dtype=torch.float64) / max(n, 1)
    dist = float(distance) * (1.0 if extent is None else float(extent))
    return Views.from_angles(
        az, elevation, dist, fov, device=device, dtype=dtype or torch.get_default_dtype()
    )

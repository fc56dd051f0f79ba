"""Cameras: kornia conventions, look-at frames, view sampling."""

from __future__ import annotations

import math

import pytest
import torch

from geostyle_lab.errors import ConfigError, ShapeError
from geostyle_lab.render import Views, look_at, sample_views, turntable_views


def test_look_at_is_orthonormal_and_maps_eye_to_origin():
    g = torch.Generator().manual_seed(0)
    eye = torch.randn(16, 3, generator=g, dtype=torch.float64) * 4
    target = torch.randn(16, 3, generator=g, dtype=torch.float64)
    ext = look_at(eye, target)
    rot = ext[:, :3, :3]
    eye3 = torch.eye(3, dtype=torch.float64).expand(16, 3, 3)
    assert torch.allclose(rot @ rot.transpose(1, 2), eye3, atol=1e-12)
    assert torch.allclose(torch.linalg.det(rot), torch.ones(16, dtype=torch.float64), atol=1e-12)
    cam_eye = (ext[:, :3, :3] @ eye[..., None])[..., 0] + ext[:, :3, 3]
    assert torch.allclose(cam_eye, torch.zeros_like(cam_eye), atol=1e-12)
    # the target lies straight ahead (+z, OpenCV frame), at its distance
    cam_target = (ext[:, :3, :3] @ target[..., None])[..., 0] + ext[:, :3, 3]
    assert torch.allclose(cam_target[:, :2], torch.zeros(16, 2, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(cam_target[:, 2], (target - eye).norm(dim=-1))
    # world up maps to image up (camera -y)
    up_cam = rot @ torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    assert (up_cam[:, 1] < 0).all()


def test_look_at_degenerate_up_stays_finite_and_orthonormal():
    ext = look_at(torch.tensor([0.0, 3.0, 0.0]))  # looking straight down, up parallel to the view axis
    rot = ext[0, :3, :3]
    assert torch.isfinite(ext).all()
    assert torch.allclose(rot @ rot.T, torch.eye(3), atol=1e-6)


def test_azimuth_elevation_conventions():
    views = Views.from_angles(
        [0.0, 90.0, 180.0, 0.0], [0.0, 0.0, 0.0, 90.0], distance=5.0, dtype=torch.float64
    )
    eye = views.eye()
    expected = torch.tensor([[0, 0, 5], [5, 0, 0], [0, 0, -5], [0, 5, 0]], dtype=torch.float64)
    assert torch.allclose(eye, expected, atol=1e-12)
    # image right of the azimuth-0 camera is world +X, image up is world +Y
    rot = views.rotation()
    assert torch.allclose(rot[0, 0], torch.tensor([1.0, 0, 0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(rot[0, 1], torch.tensor([0, -1.0, 0], dtype=torch.float64), atol=1e-12)
    # the top camera (elevation 90) is orthonormal and looks down
    assert torch.allclose(rot[3, 2], torch.tensor([0, -1.0, 0], dtype=torch.float64), atol=1e-12)


def test_origin_projects_to_image_centre_and_matches_kornia():
    views = sample_views(6, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    h = w = 64
    uvz = views.project(torch.zeros(1, 3, dtype=torch.float64), h, w)
    assert torch.allclose(uvz[:, 0, :2], torch.full((6, 2), (w - 1) / 2, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(uvz[:, 0, 2], views.distance)
    pts = torch.randn(6, 10, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    cam = views.cameras(h, w)
    assert torch.allclose(cam.project(pts), views.project(pts, h, w)[..., :2], atol=1e-9)
    assert torch.allclose(cam.fx, views.focal(h))


def test_focal_matches_field_of_view():
    views = Views.from_angles([0.0], [0.0], distance=5.0, fov=30.0, dtype=torch.float64)
    f = views.focal(128)
    assert math.isclose(float(f), 64 / math.tan(math.radians(15)), rel_tol=1e-12)
    # a point at the top edge of the field of view lands on the top image border (v = -0.5)
    y = 5.0 * math.tan(math.radians(15))
    v = views.project(torch.tensor([[0.0, y, 0.0]], dtype=torch.float64), 128, 128)[0, 0, 1]
    assert math.isclose(float(v), -0.5, abs_tol=1e-9)


def test_sample_views_reproducible_and_in_range():
    a = sample_views(64, generator=torch.Generator().manual_seed(3))
    b = sample_views(64, generator=torch.Generator().manual_seed(3))
    c = sample_views(64, generator=torch.Generator().manual_seed(4))
    assert torch.equal(a.azimuth, b.azimuth) and torch.equal(a.elevation, b.elevation)
    assert not torch.equal(a.azimuth, c.azimuth)
    assert ((a.elevation >= 10) & (a.elevation <= 30)).all()
    assert ((a.azimuth >= 0) & (a.azimuth < 360)).all()
    assert (a.fov == 30).all() and (a.distance == 5).all()
    d = sample_views(8, generator=torch.Generator().manual_seed(3), distance=(2.0, 3.0), extent=2.0)
    assert ((d.distance >= 4.0) & (d.distance <= 6.0)).all()
    assert len(a) == 64 and len(a[2:5]) == 3 and float(a[3].azimuth) == float(a.azimuth[3])


def test_turntable_views_even_azimuths():
    v = turntable_views(8, elevation=20.0)
    assert torch.allclose(v.azimuth, torch.arange(8.0) * 45)
    assert (v.elevation == 20).all() and (v.distance == 5).all() and (v.fov == 30).all()
    assert torch.allclose(turntable_views(4, extent=2.0).distance, torch.full((4,), 10.0))
    assert torch.allclose(v.scaled(0.5).distance, torch.full((8,), 2.5))


def test_views_validation():
    with pytest.raises(ConfigError, match="distance"):
        Views.from_angles([0.0], [0.0], distance=-1.0)
    with pytest.raises(ConfigError, match="fov"):
        Views.from_angles([0.0], [0.0], fov=180.0)
    with pytest.raises(ShapeError, match="elevation"):
        Views(torch.zeros(3), torch.zeros(2), torch.ones(3), torch.ones(3))
    with pytest.raises(ConfigError, match="range"):
        sample_views(2, elevation=(30.0, 10.0))

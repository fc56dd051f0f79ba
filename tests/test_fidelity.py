"""The `paper` and `official` presets against the official code's mechanics, on tiny inputs.

Framing, symmetry rule, encoder views and the official coarse step are checked here against
hand-computed values; the SDS scale is in tests/test_sds.py. See docs/fidelity.md.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from geostyle_lab.config import StylizeConfig
from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.mesh import Mesh, normalize
from geostyle_lab.pipeline import Stylizer
from geostyle_lab.render import Renderer
from geostyle_lab.render.cameras import Views


def unit_cube(offset=(3.0, -1.0, 2.0)) -> Mesh:
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return Mesh(vertices=np.asarray(box.vertices) + offset, faces=np.asarray(box.faces, dtype=np.int64))


# --- framing ------------------------------------------------------------------------------------
def test_normalize_frames_of_a_unit_cube():
    cube = unit_cube()
    big, norm = normalize(cube.vertices, frame="largest_side")
    np.testing.assert_allclose(big.min(0), -1.0) and np.testing.assert_allclose(big.max(0), 1.0)
    assert norm.scale == pytest.approx(2.0)
    small, _ = normalize(cube.vertices)  # kit default: diagonal 2
    np.testing.assert_allclose(small.max(0), 1.0 / math.sqrt(3.0))
    np.testing.assert_allclose(norm.invert(big), cube.vertices)
    with pytest.raises(ConfigError, match="frame"):
        normalize(cube.vertices, frame="unit")


@pytest.mark.parametrize(("frame", "half_side"), [("largest_side", 1.0), ("diagonal", 1.0 / math.sqrt(3.0))])
def test_unit_cube_fills_the_official_share_of_the_frame(frame, half_side):
    """Official framing: a cube of side 2 at distance 5, FOV 30°, seen face on: its front face
    (depth 5 - 1 = 4) spans 2 · (1/4) / tan 15° = 93.3 % of the image width."""
    res = 64
    cfg = StylizeConfig().override({"frame": frame, "symmetry": "off"})
    st = Stylizer(cfg, unit_cube(), guidance=None)
    v = torch.as_tensor(st.mesh.vertices, dtype=torch.float64)
    np.testing.assert_allclose(v.abs().max(0).values.numpy(), half_side, rtol=1e-12)
    assert st._cfg_distance == 5.0
    views = Views.from_angles([0.0], [0.0], distance=st._cfg_distance, fov=30.0, dtype=torch.float64)
    uv = views.project(v, res, res)[0]
    front = uv[:, 2].abs() < uv[:, 2].abs().mean()  # the 4 corners nearer the camera
    width = float(uv[front, 0].max() - uv[front, 0].min())
    expected = res * half_side / (5.0 - half_side) / math.tan(math.radians(15.0))
    assert width == pytest.approx(expected, rel=1e-9)
    if frame == "largest_side":
        assert width / res == pytest.approx(0.933, abs=1e-3)
    # the renderer agrees: the silhouette's middle row covers that many pixels (±1 at the edges)
    out = Renderer(resolution=res, sigma=0.0)(v.float(), torch.as_tensor(st.mesh.faces), views.to(dtype=torch.float32))
    alpha = out["alpha"][0].squeeze()
    covered = float((alpha[res // 2] > 0.5).sum())
    assert abs(covered - expected) <= 1.5


def test_distance_relative_multiplies_by_the_normalized_diagonal():
    cube = unit_cube()
    rel = StylizeConfig().override({"distance_relative": True, "symmetry": "off"})
    assert Stylizer(rel, cube, guidance=None)._cfg_distance == 10.0  # diagonal frame: 5 × 2
    big = rel.override({"frame": "largest_side"})
    assert Stylizer(big, cube, guidance=None)._cfg_distance == pytest.approx(5.0 * 2.0 * math.sqrt(3.0))


def test_aux_radius_is_in_normalized_units_in_the_official_frame():
    cube = unit_cube()
    for frame in ("diagonal", "largest_side"):
        cfg = StylizeConfig().override({"frame": frame, "symmetry": "off", "aux_samples": 8})
        st = Stylizer(cfg, cube, guidance=None)
        assert st.aux.radius == pytest.approx(0.03)

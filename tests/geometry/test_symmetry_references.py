"""The references' check of the source's symmetry planes (``symmetry_reference_iou``).

A plane of the source is kept only when the references agree: the picture from a camera and the
horizontally flipped picture from the mirrored camera must have the same silhouette. Checked on
exact cases (camera pairing), on symmetric and asymmetric targets, and in the Stylizer.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from geostyle_lab.geometry.symmetry import detect_symmetry, mirrored_view_pairs, reference_mirror_agreement
from geostyle_lab.guidance.references_io import References, render_references
from geostyle_lab.render import turntable_views


def _box(center, half):
    """A closed box (8 vertices, 12 triangles)."""
    c, h = np.asarray(center, float), np.asarray(half, float)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return c + corners * h, faces


def _two_boxes(right_height: float):
    a, fa = _box((-0.6, 0.0, 0.0), (0.3, 0.3, 0.3))
    b, fb = _box((0.6, 0.0, 0.0), (0.3, 0.3 * right_height, 0.3))
    return np.concatenate([a, b]), np.concatenate([fa, fb + 8])


def test_mirrored_view_pairs_of_a_turntable():
    views = turntable_views(8, elevation=20.0)
    az, el = views.azimuth.numpy(), views.elevation.numpy()
    # mirror x -> -x maps azimuth a to -a; z -> -z maps a to 180 - a
    assert mirrored_view_pairs(az, el, [1, 0, 0]) == [(0, 0), (1, 7), (2, 6), (3, 5), (4, 4)]
    assert mirrored_view_pairs(az, el, [0, 0, 1]) == [(0, 4), (1, 3), (2, 2), (5, 7), (6, 6)]
    # a horizontal plane maps upright cameras to upside-down ones: never paired
    assert mirrored_view_pairs(az, el, [0, 1, 0]) == []
    # a plane whose mirrored cameras fall between the views: no pair within 3 degrees
    n = [np.cos(np.radians(10)), 0.0, np.sin(np.radians(10))]
    assert mirrored_view_pairs(az, el, n) == []


@pytest.mark.parametrize("normal", [[1, 0, 0], [0, 0, 1]])
def test_symmetric_target_agrees_with_its_planes(normal):
    v, f = _two_boxes(1.0)
    refs = render_references((v, f), n_views=8, resolution=64, distance=3.5)
    (iou,) = reference_mirror_agreement([np.asarray(normal, float)], refs)
    assert iou is not None and iou >= 0.97


def test_asymmetric_target_contradicts_the_plane_it_breaks():
    v, f = _two_boxes(1.8)  # the right box taller: breaks x -> -x, keeps z -> -z
    refs = render_references((v, f), n_views=8, resolution=64, distance=3.5)
    iou_x, iou_z, iou_y = reference_mirror_agreement(
        [np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, 1.0, 0])], refs)
    assert iou_x < 0.85
    assert iou_z >= 0.97
    assert iou_y is None  # no pair of views can check a horizontal plane


def test_flipped_picture_is_the_mirrored_camera_for_a_symmetric_shape():
    """The identity the check rests on: for a shape symmetric about x = 0, the picture from
    azimuth a has the silhouette of the horizontally flipped picture from azimuth -a (the
    shading differs: the light is not mirrored)."""
    v, f = _two_boxes(1.0)
    refs = render_references((v, f), n_views=8, resolution=64, distance=3.5)
    a = refs.images[1, 3]
    b = torch.flip(refs.images[7, 3], dims=[-1])
    assert (a - b).abs().mean() < 0.005
    assert (a - refs.images[7, 3]).abs().mean() > 0.02  # unflipped, they differ


def test_without_views_nothing_is_checked():
    v, f = _two_boxes(1.8)
    refs = render_references((v, f), n_views=4, resolution=32, distance=3.5)
    bare = References(images=refs.images)
    assert reference_mirror_agreement([np.array([1.0, 0, 0])], bare) == [None]


def test_stylizer_drops_the_plane_the_references_break():
    from geostyle_lab.config import preset
    from geostyle_lab.geometry.mesh import Mesh
    from geostyle_lab.guidance.oracle import OracleGuidance
    from geostyle_lab.run.stylizer import Stylizer

    v, f = _two_boxes(1.0)
    tv, tf = _two_boxes(1.8)
    refs = render_references((tv, tf), n_views=8, resolution=64, distance=3.5)
    mesh = Mesh(vertices=v, faces=f)
    labels = np.repeat([0, 1], 12)
    planes = detect_symmetry(v)
    assert any(abs(p.normal[0]) > 0.99 for p in planes)
    base = preset("cpu").override({"aux_samples": 16})
    g = OracleGuidance(tv, tf)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kept_all = Stylizer(base.override({"symmetry_reference_iou": None}), mesh, g,
                            face_labels=labels, references=refs).planes
    assert any(abs(p.normal[0]) > 0.99 for p in kept_all)
    with pytest.warns(UserWarning, match="dropped: the references are not mirror-symmetric"):
        kept = Stylizer(base.override({"symmetry_reference_iou": 0.9}), mesh, g,
                        face_labels=labels, references=refs).planes
    assert not any(abs(p.normal[0]) > 0.99 for p in kept)
    assert any(abs(p.normal[2]) > 0.99 for p in kept)  # the plane the target keeps stays


@pytest.mark.parametrize(
    ("unchecked", "right_height", "y_kept"),
    [("keep", 1.8, True), ("drop", 1.0, False), ("follow", 1.8, False), ("follow", 1.0, True)],
)
def test_planes_no_view_pair_can_check(unchecked, right_height, y_kept):
    """The horizontal plane of two boxes: a turntable has no camera pair to check it. ``keep`` keeps
    it, ``drop`` drops it, ``follow`` drops it only when the references break another plane."""
    from geostyle_lab.config import SymmetryConfig
    from geostyle_lab.geometry.symmetry import symmetry_planes

    v, f = _two_boxes(1.0)
    refs = render_references(_two_boxes(right_height), n_views=8, resolution=64, distance=3.5)
    cfg = SymmetryConfig(symmetry_reference_iou=0.9, symmetry_unchecked=unchecked)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        planes = symmetry_planes(v, cfg, refs)
    normals = [np.abs(p.normal) for p in planes]
    assert any(n[1] > 0.99 for n in normals) == y_kept
    assert any(n[2] > 0.99 for n in normals)  # the checked plane every target keeps
    assert any(n[0] > 0.99 for n in normals) == (right_height == 1.0)
    unchecked_warnings = [w for w in caught if "no pair of reference views can check it" in str(w.message)]
    assert len(unchecked_warnings) == (0 if y_kept else 1)

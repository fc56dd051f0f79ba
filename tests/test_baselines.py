"""The baselines' deformers (geostyle_lab.geometry.deform: paparazzi, n3mr, text2mesh, meshup) and
their configurations (geostyle_lab.baselines): each parameterization reproduces a known
displacement exactly, its map from parameters to vertices passes a float64 gradcheck, each
regularizer agrees with a naive reference, and every method runs in the pipeline and moves."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from torch.func import functional_call

from geostyle_lab.baselines import METHODS, method_config
from geostyle_lab.config import StylizeConfig
from geostyle_lab.errors import ConfigError, ShapeError
from geostyle_lab.geometry.deform import (
    DEFORMERS,
    JacobianField,
    MeshUpField,
    N3MRField,
    PaparazziField,
    Text2MeshField,
    make_deformer,
)
from geostyle_lab.geometry.deform.vertex_ops import interior_edge_faces, uniform_laplacian, vertex_normals
from geostyle_lab.quality import load_pair, run_pair

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _sphere(subdivisions: int = 1):
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(s.vertices) * [1.0, 0.7, 0.5], np.asarray(s.faces, np.int64)


def _naive_vertex_normals(v, f):
    n = np.zeros_like(v)
    for tri in f:
        a, b, c = v[tri]
        for k in tri:
            n[k] += np.cross(b - a, c - a)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _gradcheck(field, name: str, value: torch.Tensor) -> bool:
    return torch.autograd.gradcheck(
        lambda p: functional_call(field, {name: p}, ()),
        (value.clone().requires_grad_(True),),
        eps=1e-6,
        atol=1e-6,
    )


# --- shared operators ----------------------------------------------------------------------------
def test_uniform_laplacian_and_interior_edges_match_loops():
    v, f = _sphere(0)
    lap = uniform_laplacian(f, len(v)).toarray()
    neighbours = [set() for _ in v]
    for tri in f:
        for a in tri:
            neighbours[a].update(int(b) for b in tri if b != a)
    dense = np.zeros((len(v), len(v)))
    for i, nb in enumerate(neighbours):
        dense[i, i] = len(nb)
        dense[i, list(nb)] = -1
    np.testing.assert_array_equal(lap, dense)
    pairs = interior_edge_faces(f)
    assert len(pairs) == 30  # an icosahedron's edges, each between two faces
    for a, b in pairs:
        assert len(set(f[a]) & set(f[b])) == 2
    assert np.allclose(
        vertex_normals(torch.as_tensor(v), torch.as_tensor(f)).numpy(), _naive_vertex_normals(v, f)
    )
    with pytest.raises(ShapeError):
        uniform_laplacian(np.zeros((2, 4), np.int64), 4)


# --- Paparazzi -----------------------------------------------------------------------------------
def test_paparazzi_reproduces_a_displacement_and_filters_it():
    v, f = _sphere()
    field = PaparazziField((v, f), dtype=torch.float64, filter_strength=2.0)
    d = np.random.default_rng(0).normal(size=v.shape) * 0.1
    with torch.no_grad():
        field.offsets.copy_(torch.as_tensor(d))
    assert torch.equal(field.vertices(), torch.as_tensor(v) + torch.as_tensor(d))
    assert field.regularization().item() == 0.0
    field.after_step()  # the first step from rest: d <- (I + 2 L)^-1 d, against a dense solve
    lap = uniform_laplacian(f, len(v)).toarray()
    expected = np.linalg.solve(np.eye(len(v)) + 2.0 * lap, d)
    np.testing.assert_allclose(field.offsets.detach().numpy(), expected, atol=1e-10)
    assert np.sum((lap @ expected) ** 2) < 0.2 * np.sum((lap @ d) ** 2)  # rougher parts damped most
    shift = torch.tensor([0.3, -0.1, 0.2], dtype=torch.float64)
    with torch.no_grad():  # a later step filters only its own displacement; a translation passes unchanged
        field.offsets.add_(shift)
    field.after_step()
    assert torch.allclose(field.offsets, torch.as_tensor(expected) + shift, atol=1e-10)
    assert torch.equal(field.filtered_offsets, field.offsets)
    field.reset()
    assert field.filtered_offsets.abs().max() == 0 and field.offsets.abs().max() == 0
    assert _gradcheck(field, "offsets", torch.as_tensor(d))
    with pytest.raises(ConfigError):
        PaparazziField((v, f), filter_strength=-1.0)


def test_paparazzi_filter_keeps_pinned_vertices_at_rest():
    v, f = _sphere()
    mask = np.zeros(len(f), bool)
    mask[: len(f) // 2] = True
    field = PaparazziField((v, f), dtype=torch.float64, face_mask=mask, filter_strength=5.0)
    with torch.no_grad():
        field.offsets.fill_(0.1)
    field.after_step()
    pinned = torch.as_tensor(np.unique(f[~mask]))
    assert torch.equal(field.vertices()[pinned], torch.as_tensor(v)[pinned])
    assert (field.vertices() - torch.as_tensor(v)).abs().max() > 0


# --- N3MR ----------------------------------------------------------------------------------------
def test_n3mr_reproduces_a_displacement_and_its_regularizer_matches_loops():
    v, f = _sphere()
    field = N3MRField((v, f), dtype=torch.float64, flatten_ratio=0.5)
    assert field.regularization().item() == 0.0
    d = np.random.default_rng(1).normal(size=v.shape) * 0.05
    with torch.no_grad():
        field.offsets.copy_(torch.as_tensor(d))
    x = v + d
    assert torch.equal(field.vertices(), torch.as_tensor(x))
    lap = uniform_laplacian(f, len(v)).toarray()
    laplacian = np.mean(np.sum((lap @ d) ** 2, axis=1))

    def unit_normal(p, tri):
        n = np.cross(p[tri[1]] - p[tri[0]], p[tri[2]] - p[tri[0]])
        return n / np.linalg.norm(n)

    flatten = np.mean(
        [
            (unit_normal(x, f[a]) @ unit_normal(x, f[b]) - unit_normal(v, f[a]) @ unit_normal(v, f[b])) ** 2
            for a, b in interior_edge_faces(f)
        ]
    )
    assert field.regularization().item() == pytest.approx(laplacian + 0.5 * flatten, rel=1e-10)
    assert field.regularization("entry").item() == pytest.approx((laplacian + 0.5 * flatten) / 3, rel=1e-10)
    assert _gradcheck(field, "offsets", torch.as_tensor(d))
    del field.offsets  # a plain attribute from here on, so the regularizer is a function of it

    def regularizer(p):
        field.offsets = p
        return field.regularization()

    assert torch.autograd.gradcheck(
        regularizer, (torch.as_tensor(d).requires_grad_(True),), eps=1e-6, atol=1e-6
    )


def test_n3mr_regularizer_ignores_a_rigid_motion():
    v, f = _sphere()
    field = N3MRField((v, f), dtype=torch.float64)
    rot = torch.as_tensor(trimesh.transformations.rotation_matrix(0.7, [1, 2, 3])[:3, :3])
    with torch.no_grad():
        field.offsets.copy_(torch.as_tensor(v) @ rot.T - torch.as_tensor(v) + 0.2)
    # a rotation keeps every dihedral angle; its offsets are linear, so L d = (L x) R^T - L x
    assert field.flatten_term().item() == pytest.approx(0.0, abs=1e-20)
    with torch.no_grad():
        field.offsets.fill_(0.3)
    assert field.regularization().item() == pytest.approx(0.0, abs=1e-24)


# --- Text2Mesh -----------------------------------------------------------------------------------
def _t2m(v, f, **kw):
    return Text2MeshField((v, f), dtype=torch.float64, features=4, width=8, depth=2, **kw)


def test_text2mesh_starts_at_the_source_and_reproduces_a_constant_normal_displacement():
    v, f = _sphere()
    field = _t2m(v, f, scale=0.3)
    assert torch.equal(field.vertices(), torch.as_tensor(v))
    assert field.regularization().item() == 0.0
    with torch.no_grad():
        field.head.bias.fill_(0.5)  # head weight 0: s = scale tanh(0.5) at every vertex
    expected = v + 0.3 * np.tanh(0.5) * _naive_vertex_normals(v, f)
    np.testing.assert_allclose(field.vertices().detach().numpy(), expected, atol=1e-12)
    field.reset()
    assert torch.equal(field.vertices(), torch.as_tensor(v))


def test_text2mesh_map_passes_gradcheck_and_is_seeded():
    v, f = _sphere(0)
    field = _t2m(v, f, seed=3)
    with torch.no_grad():
        field.head.weight.normal_(generator=torch.Generator().manual_seed(0))
    assert _gradcheck(field, "head.weight", field.head.weight.detach())
    assert _gradcheck(field, "mlp.0.weight", field.mlp[0].weight.detach())
    again, other = _t2m(v, f, seed=3), _t2m(v, f, seed=4)
    assert torch.equal(again.frequencies, field.frequencies) and torch.equal(
        again.mlp[0].weight, field.mlp[0].weight
    )
    assert not torch.equal(other.frequencies, field.frequencies)
    # the displacement is along the source normal only
    step = field.vertices().detach() - torch.as_tensor(v)
    along = (step * field.rest_normals).sum(1, keepdim=True) * field.rest_normals
    assert torch.allclose(step, along, atol=1e-12) and step.abs().max() > 0


# --- MeshUp --------------------------------------------------------------------------------------
def test_meshup_integrates_a_linear_map_and_weights_its_regularizer_by_the_roi():
    v, f = _sphere()
    roi = np.zeros(len(f), bool)
    roi[::3] = True
    field = MeshUpField((v, f), dtype=torch.float64, roi=roi, outside=4.0)
    a = torch.tensor([[1.2, 0.1, 0.0], [0.0, 0.9, 0.2], [0.1, 0.0, 1.1]], dtype=torch.float64)
    with torch.no_grad():
        field.jacobians.copy_(a.expand(len(f), 3, 3))
    out = field.vertices().detach().numpy()
    expected = v @ a.numpy().T
    np.testing.assert_allclose(out - out.mean(0), expected - expected.mean(0), atol=1e-9)
    per_face = float(((a - torch.eye(3, dtype=torch.float64)) ** 2).sum())
    weights = np.where(roi, 1.0, 4.0)
    assert field.regularization().item() == pytest.approx(per_face * weights.mean(), rel=1e-12)
    plain = JacobianField((v, f), dtype=torch.float64)
    everywhere = MeshUpField((v, f), dtype=torch.float64)  # no ROI: TextDeformer's regularizer
    for fld in (plain, everywhere):
        with torch.no_grad():
            fld.jacobians.copy_(a.expand(len(f), 3, 3))
    assert everywhere.regularization("entry").item() == pytest.approx(
        plain.regularization("entry").item(), rel=1e-12
    )
    assert _gradcheck(field, "jacobians", field.jacobians.detach())
    with pytest.raises(ShapeError):
        MeshUpField((v, f), roi=np.ones(3, bool))


# --- the pipeline --------------------------------------------------------------------------------
def test_make_deformer_builds_every_config_choice():
    v, f = _sphere(0)
    for name in DEFORMERS:
        assert StylizeConfig().override({"deformer": name}).optim.deformer == name
        field = make_deformer(name, (v, f))
        assert torch.equal(field.vertices(), torch.as_tensor(v, dtype=torch.float32))
    with pytest.raises(ConfigError, match="unknown deformer"):
        make_deformer("nope", (v, f))
    with pytest.raises(ConfigError, match="deformer"):
        StylizeConfig().override({"deformer": "nope"})
    assert set(METHODS) - {"geostyle"} <= set(DEFORMERS)
    with pytest.raises(ConfigError, match="unknown method"):
        method_config("nope")


def test_vertex_offset_fields_have_no_component_motion():
    """Free per-vertex offsets translate each component themselves: no null space, no motion,
    and ``vertices()`` on a mesh of several components needs no anchors."""
    a, f = _sphere(0)
    v, faces = np.concatenate([a - [2.0, 0, 0], a + [2.0, 0, 0]]), np.concatenate([f, f + len(a)])
    for name in ("paparazzi", "n3mr", "text2mesh"):
        field = make_deformer(name, (v, faces), contact=0.02)
        assert field.motion is None
        assert torch.equal(field.vertices(), torch.as_tensor(v, dtype=torch.float32))
    assert make_deformer("textdeformer", (v, faces), contact=0.02).motion is not None


@pytest.mark.parametrize("method", [m for m in METHODS if m != "geostyle"])
def test_every_baseline_runs_on_several_components(method):
    cfg = method_config(method, iters=2, resolution=32, reference_resolution=32, views_per_iter=2)
    verts, m = run_pair("blobs_taller", cfg, ref_views=4)  # two separate blobs
    assert m["finite"] and m["faces_identical"]


@pytest.mark.parametrize("method", [m for m in METHODS if m != "geostyle"])
def test_every_baseline_runs_in_the_pipeline_and_moves(method):
    cfg = method_config(method, iters=4, resolution=32, reference_resolution=32, views_per_iter=2)
    assert cfg.schedule.coarse_iters == 0 and cfg.symmetry.mode == "off"
    verts, m = run_pair("legs_longer", cfg, ref_views=4)
    assert m["finite"] and m["faces_identical"]
    assert np.abs(verts - load_pair("legs_longer").source.vertices).max() > 1e-4

"""Tests of geostyle_lab.geometry.deform.JacobianField: layout, seams, components, masks, gradients,
devices."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from geostyle_lab.errors import ConfigError, ShapeError
from geostyle_lab.geometry.deform import JacobianField
from geostyle_lab.geometry.mesh import Mesh, weld


def seamed_cube() -> tuple[np.ndarray, np.ndarray]:
    """A cube with each of its 6 sides on its own 4 vertices (as a UV-unwrapped OBJ): 24 vertices,
    12 faces, every corner position present 3 times."""
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    normals = np.round(box.face_normals).astype(int)
    vertices, faces = [], []
    for n in np.unique(normals, axis=0):
        tris = np.asarray(box.faces)[(normals == n).all(1)]
        ids, local = np.unique(tris, return_inverse=True)
        faces.append(local.reshape(-1, 3) + 4 * len(vertices))
        vertices.append(np.asarray(box.vertices)[ids])
    return np.concatenate(vertices), np.concatenate(faces)


def two_spheres():
    a = trimesh.creation.icosphere(2)
    b = trimesh.creation.icosphere(1)
    v = np.vstack([a.vertices, 0.5 * b.vertices + [3.0, 0.0, 0.0]])
    return v, np.vstack([a.faces, b.faces + len(a.vertices)]), len(a.vertices)


def randomize(field: JacobianField, scale: float = 0.3, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(field.jacobians.shape, generator=g, dtype=torch.float64).to(field.jacobians)
    with torch.no_grad():
        field.jacobians.add_(scale * noise)


def test_identity_reproduces_source_and_api_shapes():
    m = trimesh.creation.icosphere(2)
    for dtype in (torch.float32, torch.float64):
        field = JacobianField((m.vertices, m.faces), dtype=dtype)
        assert isinstance(field.jacobians, torch.nn.Parameter)
        assert field.jacobians.shape == (len(m.faces), 3, 3) and field.jacobians.dtype == dtype
        assert torch.equal(field.jacobians, torch.eye(3, dtype=dtype).expand(len(m.faces), 3, 3))
        v = field.vertices()
        assert v.shape == (len(m.vertices), 3) and v.dtype == dtype
        assert torch.equal(v, torch.as_tensor(m.vertices, dtype=dtype))
        assert torch.equal(field(), v)
        assert field.regularization().item() == 0.0
        assert field.faces.dtype == torch.int64 and torch.equal(field.faces, torch.as_tensor(m.faces))
    assert list(field.state_dict()) == ["jacobians"]


def test_affine_jacobians_give_affine_map_float64():
    m = trimesh.creation.icosphere(2)
    field = JacobianField((m.vertices, m.faces), dtype=torch.float64)
    a = torch.randn(3, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    with torch.no_grad():
        field.jacobians.copy_(a.expand_as(field.jacobians))
    out = field.vertices().detach().numpy()
    mapped = m.vertices @ a.numpy().T
    residual = out - mapped
    assert np.abs(residual - residual.mean(0)).max() <= 1e-9 * np.abs(mapped).max()


def test_seamed_cube_welds_and_seams_stay_closed():
    v, f = seamed_cube()
    assert v.shape == (24, 3)
    w = weld(v, f)
    assert w.num_vertices == 8
    field = JacobianField(Mesh(vertices=v, faces=f), dtype=torch.float64)
    assert field.solver.num_vertices == 8 and field.solver.num_components == 1
    assert torch.equal(field.vertices(), torch.as_tensor(v))  # identity
    randomize(field)
    out = field.vertices()
    assert out.shape == (24, 3) and torch.isfinite(out).all()
    for k in range(8):  # every seam copy of a corner sits at exactly the same position
        copies = out[torch.as_tensor(w.index == k)]
        assert len(copies) == 3 and torch.equal(copies, copies[:1].expand_as(copies))
    # Same as deforming the welded cube itself.
    welded = JacobianField((w.vertices, w.faces), dtype=torch.float64)
    with torch.no_grad():
        welded.jacobians.copy_(field.jacobians)
    torch.testing.assert_close(out, welded.vertices()[torch.as_tensor(w.index)], rtol=0, atol=1e-12)
    out.square().sum().backward()
    assert torch.isfinite(field.jacobians.grad).all()


def test_without_welding_the_seams_open():
    v, f = seamed_cube()
    field = JacobianField((v, f), dtype=torch.float64, weld=False)
    assert field.solver.num_components == 6  # six separate squares
    randomize(field)
    out = field.vertices()
    copies = out[(np.abs(v - v[0]).sum(1) == 0)]
    assert (copies - copies[0]).abs().max() > 1e-3


def test_two_components_deform_without_nan_and_keep_their_centroids():
    v, f, n1 = two_spheres()
    field = JacobianField((v, f))
    assert field.solver.num_components == 2
    randomize(field)
    out = field.vertices()
    assert torch.isfinite(out).all()
    (out[:, 1] ** 3).sum().backward()
    assert torch.isfinite(field.jacobians.grad).all() and field.jacobians.grad.abs().max() > 0
    for sel in (slice(0, n1), slice(n1, None)):
        torch.testing.assert_close(out[sel].mean(0), torch.as_tensor(v[sel].mean(0), dtype=torch.float32))


def test_center_mean_keeps_the_global_mean():
    v, f, _ = two_spheres()
    field = JacobianField((v, f), dtype=torch.float64, center="mean")
    randomize(field)
    out = field.vertices().detach().numpy()
    np.testing.assert_allclose(out.mean(0), v.mean(0), rtol=0, atol=1e-12)


def test_degenerate_faces_give_finite_results():
    m = trimesh.creation.icosphere(2)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    n = len(v)
    # Zero-area face (collinear corners) and a face through a duplicated position of vertex 0.
    v = np.vstack([v, [v[0], v[1], 0.5 * (v[0] + v[1])], [v[0]]])
    f = np.vstack([f, [[n, n + 1, n + 2], [0, n + 3, 1]]])
    for weld_option in (True, False):
        field = JacobianField((v, f), dtype=torch.float64, weld=weld_option)
        assert torch.equal(field.vertices(), torch.as_tensor(v))
        randomize(field)
        out = field.vertices()
        out.square().sum().backward()
        assert torch.isfinite(out).all() and torch.isfinite(field.jacobians.grad).all()
    assert torch.equal(out[n + 3], torch.as_tensor(v[n + 3]))  # unwelded duplicate: its own component


def test_face_mask_localizes_the_deformation():
    m = trimesh.creation.icosphere(2)
    mask = m.triangles_center[:, 1] > 0.3  # a cap
    field = JacobianField((m.vertices, m.faces), face_mask=mask)
    randomize(field)
    out = field.vertices()
    weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(2))
    ((out * weights).sum() + field.regularization()).backward()
    grad = field.jacobians.grad
    assert torch.all(grad[~torch.as_tensor(mask)] == 0)
    assert grad[torch.as_tensor(mask)].abs().max() > 0
    # Masked-out faces act as the identity whatever their parameters: with an empty mask the
    # source comes back unchanged.
    empty = JacobianField((m.vertices, m.faces), face_mask=np.zeros(len(m.faces), dtype=bool))
    randomize(empty)
    assert torch.equal(empty.vertices(), torch.as_tensor(m.vertices, dtype=torch.float32))
    assert empty.regularization().item() == 0.0
    # Optimizer steps leave the masked-out parameters exactly at the identity.
    fresh = JacobianField((m.vertices, m.faces), face_mask=mask)
    opt = torch.optim.Adam(fresh.parameters(), lr=0.01)
    target = 1.1 * torch.as_tensor(m.vertices, dtype=torch.float32)
    for _ in range(3):
        opt.zero_grad()
        (fresh.vertices() - target).square().sum().backward()
        opt.step()
    eye = torch.eye(3)
    assert torch.equal(fresh.jacobians.detach()[~torch.as_tensor(mask)], eye.expand(int((~mask).sum()), 3, 3))
    assert (fresh.jacobians.detach()[torch.as_tensor(mask)] - eye).abs().max() > 1e-3


def test_regularization_matches_naive_mean():
    m = trimesh.creation.icosphere(1)
    mask = np.arange(len(m.faces)) % 3 == 0
    for face_mask, active in ((None, np.ones(len(m.faces), bool)), (mask, mask)):
        field = JacobianField((m.vertices, m.faces), face_mask=face_mask, dtype=torch.float64)
        randomize(field, seed=3)
        reg = field.regularization()
        j = field.jacobians.detach().numpy()
        naive = np.mean([np.sum((j[i] - np.eye(3)) ** 2) for i in np.flatnonzero(active)])
        np.testing.assert_allclose(reg.item(), naive, rtol=1e-12)
        reg.backward()
        expected = 2 * (j - np.eye(3)) * active[:, None, None] / active.sum()
        np.testing.assert_allclose(field.jacobians.grad.numpy(), expected, rtol=0, atol=1e-14)
        # The official code's ((J - I) ** 2).mean() over all entries (no mask there).
        if face_mask is None:
            official = ((field.jacobians - torch.eye(3, dtype=torch.float64)) ** 2).mean()
            torch.testing.assert_close(field.regularization("entry"), official, rtol=1e-14, atol=0)
    with pytest.raises(ConfigError, match="reduction must be"):
        field.regularization("sum")


def test_reset_returns_to_identity():
    m = trimesh.creation.icosphere(1)
    field = JacobianField((m.vertices, m.faces))
    randomize(field)
    field.reset()
    assert torch.equal(field.vertices(), torch.as_tensor(m.vertices, dtype=torch.float32))


@pytest.mark.parametrize("solver", ["cholespy", "scipy"])
def test_vertices_gradcheck(solver):
    v, f = seamed_cube()
    mask = np.arange(len(f)) != 4
    field = JacobianField((v, f), face_mask=mask, dtype=torch.float64, solver=solver)
    randomize(field, scale=0.2)

    def vertices(j):
        return torch.func.functional_call(field, {"jacobians": j}, ())

    assert torch.autograd.gradcheck(vertices, (field.jacobians.detach().clone().requires_grad_(True),))


def test_dtype_conversion_rebuilds_the_solver_lazily():
    m = trimesh.creation.icosphere(2)
    field = JacobianField((m.vertices, m.faces))
    randomize(field)
    out32 = field.vertices().detach()
    field.double()
    assert field.jacobians.dtype == torch.float64 and field.eye.dtype == torch.float64
    out64 = field.vertices()
    assert out64.dtype == torch.float64
    torch.testing.assert_close(out64.float(), out32, rtol=0, atol=1e-5)
    assert {key[1] for key in field.solver._factors} == {torch.float32, torch.float64}


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    m = trimesh.creation.icosphere(3)
    field = JacobianField((m.vertices, m.faces), dtype=torch.float64)
    randomize(field)
    cpu = field.vertices().detach()
    field.to("cuda")
    out = field.vertices()
    assert out.device.type == "cuda"
    out.square().sum().backward()
    torch.testing.assert_close(out.detach().cpu(), cpu, rtol=0, atol=1e-9)
    built = JacobianField((torch.as_tensor(m.vertices).cuda(), torch.as_tensor(m.faces).cuda()))
    assert built.jacobians.device.type == "cuda" and built.vertices().device.type == "cuda"
    b = torch.randn(len(m.vertices), 130, dtype=torch.float64)  # > 128 right-hand sides: chunked
    x_cpu = field.solver.solve(b)
    torch.testing.assert_close(field.solver.solve(b.cuda()).cpu(), x_cpu, rtol=0, atol=1e-9)
    field32 = JacobianField((m.vertices, m.faces), device="cuda")
    assert torch.equal(field32.vertices().cpu(), torch.as_tensor(m.vertices, dtype=torch.float32))


def test_deepcopy_and_state_dict_round_trip():
    import copy

    m = trimesh.creation.icosphere(1)
    field = JacobianField((m.vertices, m.faces))
    randomize(field)
    clone = copy.deepcopy(field)
    torch.testing.assert_close(clone.vertices(), field.vertices(), rtol=0, atol=0)
    fresh = JacobianField((m.vertices, m.faces))
    fresh.load_state_dict(field.state_dict())
    torch.testing.assert_close(fresh.vertices(), field.vertices(), rtol=0, atol=0)


def test_bad_arguments():
    m = trimesh.creation.icosphere(0)
    mesh = (m.vertices, m.faces)
    with pytest.raises(ShapeError, match=r"face_mask must be \(F,\) bool with F = 20"):
        JacobianField(mesh, face_mask=np.ones(3, dtype=bool))
    with pytest.raises(ShapeError, match="face_mask must be"):
        JacobianField(mesh, face_mask=np.ones(20))
    with pytest.raises(ConfigError, match="dtype must be"):
        JacobianField(mesh, dtype=torch.float16)
    with pytest.raises(ConfigError, match="solver must be one of"):
        JacobianField(mesh, solver="cg")
    with pytest.raises(ConfigError, match="center must be one of"):
        JacobianField(mesh, center="bbox")
    with pytest.raises(ConfigError, match="mesh must be a Mesh or a"):
        JacobianField(m.vertices)
    with pytest.raises(ShapeError, match=r"faces must be \(F, 3\) int64, got \(F, 4\)"):
        JacobianField((m.vertices, np.zeros((2, 4), dtype=np.int64)))

"""The vertex-offset baseline (``deformer="offsets"``): x = x0 + d, Laplacian penalty on d.

Math first (rest state, the Jacobians of a linear map, gradchecks, the penalty against a dense
reference), then the Stylizer: it runs, keeps faces, refuses a checkpoint of the other deformer.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from geostyle_lab.geometry.deform import JacobianField, OffsetField
from geostyle_lab.geometry.deform.operators import laplacian


def _sphere():
    s = trimesh.creation.icosphere(subdivisions=2)
    return np.asarray(s.vertices) * [1.0, 0.7, 0.5], np.asarray(s.faces, np.int64)


def test_rest_state_is_the_source_with_identity_jacobians():
    v, f = _sphere()
    field = OffsetField((v, f), dtype=torch.float64)
    assert [n for n, _ in field.named_parameters()] == ["offsets"]
    assert torch.equal(field.vertices(), torch.as_tensor(v))
    eye = torch.eye(3, dtype=torch.float64).expand(len(f), 3, 3)
    assert torch.allclose(field.effective_jacobians(), eye, atol=1e-12)
    assert field.regularization().item() == 0.0


def test_jacobians_of_a_linear_map_act_as_the_map_on_tangents():
    v, f = _sphere()
    a = np.array([[1.3, 0.2, 0.0], [-0.1, 0.8, 0.3], [0.05, 0.0, 1.1]])
    field = OffsetField((v, f), dtype=torch.float64)
    with torch.no_grad():
        field.offsets.copy_(torch.as_tensor(v @ a.T - v))
    j = field.effective_jacobians().detach().numpy()
    e1 = v[f[:, 1]] - v[f[:, 0]]
    e2 = v[f[:, 2]] - v[f[:, 0]]
    n = np.cross(e1, e2)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    for t in (e1, e2):  # tangent vectors map as under A
        assert np.allclose(np.einsum("fda,fa->fd", j, t), t @ a.T, atol=1e-10)
    assert np.allclose(np.einsum("fda,fa->fd", j, n), n, atol=1e-10)  # the normal keeps the source's


def test_penalty_matches_a_dense_cotangent_laplacian_and_vanishes_for_a_translation():
    v, f = _sphere()
    field = OffsetField((v, f), dtype=torch.float64)
    d = np.random.default_rng(0).normal(size=v.shape) * 0.01
    with torch.no_grad():
        field.offsets.copy_(torch.as_tensor(d))
    dense = laplacian(v, f).toarray()
    expected = np.mean(np.sum((dense @ d) ** 2, axis=1))
    assert field.regularization().item() == pytest.approx(expected, rel=1e-10)
    assert field.regularization("entry").item() == pytest.approx(expected / 3, rel=1e-10)
    with torch.no_grad():
        field.offsets.copy_(torch.as_tensor(np.tile([0.3, -0.2, 0.1], (len(v), 1))))
    assert field.regularization().item() < 1e-20


def test_gradcheck_float64():
    v, f = _sphere()
    field = OffsetField((v, f), dtype=torch.float64)

    d0 = (torch.randn(len(v), 3, dtype=torch.float64) * 0.01).requires_grad_(True)

    def wrapped(d):
        x = field.rest + d * field.free
        jac = torch.einsum("fcd,fca->fda", x[field.welded_faces], field.hat) + field.normal_part
        reg = torch.sparse.mm(field.lap, d * field.free).square().sum(1).mean()
        return jac.sum(0), reg.reshape(1)

    assert torch.autograd.gradcheck(wrapped, (d0,))
    # the module's own path gives the same values as the wrapped formula
    field.offsets.data = d0.detach().clone()
    jac, reg = wrapped(d0.detach())
    with torch.no_grad():
        assert torch.allclose(field.effective_jacobians().sum(0), jac)
        assert torch.allclose(field.regularization().reshape(1), reg)


def test_face_mask_pins_the_frozen_vertices_exactly():
    v, f = _sphere()
    mask = v[f].mean(1)[:, 0] > 0.2
    field = OffsetField((v, f), face_mask=mask, dtype=torch.float64)
    (field.vertices().square().sum() + field.regularization()).backward()
    frozen = np.unique(f[~mask])
    assert torch.all(field.offsets.grad[frozen] == 0)
    assert field.offsets.grad[np.setdiff1d(np.arange(len(v)), frozen)].abs().sum() > 0
    with torch.no_grad():
        field.offsets.add_(1.0)
    assert torch.equal(field.vertices()[frozen], torch.as_tensor(v[frozen]))


def test_integrate_is_the_jacobian_fields_solve():
    v, f = _sphere()
    a = torch.tensor([[1.2, 0.0, 0.0], [0.0, 0.9, 0.1], [0.0, 0.0, 1.0]], dtype=torch.float64)
    jac = a.expand(len(f), 3, 3)
    assert torch.allclose(OffsetField((v, f), dtype=torch.float64).integrate(jac),
                          JacobianField((v, f), dtype=torch.float64).integrate(jac))


def test_stylizer_runs_the_offsets_baseline_and_refuses_a_jacobian_checkpoint():
    from geostyle_lab.config import preset
    from geostyle_lab.errors import ConfigError
    from geostyle_lab.geometry.mesh import Mesh
    from geostyle_lab.guidance.oracle import OracleGuidance
    from geostyle_lab.run.stylizer import Stylizer

    v, f = _sphere()
    target = v * [1.0, 1.4, 1.0]
    small = {"iters": 4, "coarse_iters": 2, "resolution": 32, "views_per_iter": 1, "aux_samples": 16,
             "view_sampling": "random", "symmetry": "off", "lambda_sds_coarse": None}
    cfg = preset("cpu").override({**small, "deformer": "offsets", "lambda_reg": 1.0})
    from geostyle_lab.render import Renderer

    renderer = Renderer(resolution=32, sigma=cfg.render.sigma, background=cfg.render.background)
    g = OracleGuidance(target, f, renderer)
    st = Stylizer(cfg, Mesh(vertices=v, faces=f), g)
    for _ in range(cfg.schedule.iters):
        st.step()
    assert np.array_equal(st.mesh.faces, f)
    assert np.isfinite(st.normalized_result()).all()
    assert not np.allclose(st.normalized_result(), st.source_vertices.numpy())
    jac_state = Stylizer(cfg.override({"deformer": "jacobians"}), Mesh(vertices=v, faces=f), g).state_dict()
    with pytest.raises(ConfigError):
        st.load_state_dict(jac_state, source="ckpt.pt")

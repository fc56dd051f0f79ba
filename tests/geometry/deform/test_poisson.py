"""Tests of geostyle_lab.geometry.deform.poisson: pinning per component, the solve and its gradient."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch
import trimesh

from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.deform.operators import grad_operator, laplacian, mass_matrix
from geostyle_lab.geometry.deform.poisson import (
    PoissonSolver,
    component_pins,
    component_shift,
    connected_components,
    pinned_system,
    poisson_solve,
    rhs_operator,
)

BACKENDS = ["cholespy", "scipy"]


def bumpy_sphere(subdivisions: int = 1, seed: int = 0, offset=(0.0, 0.0, 0.0)):
    m = trimesh.creation.icosphere(subdivisions)
    rng = np.random.default_rng(seed)
    v = m.vertices * (1 + 0.1 * rng.standard_normal((len(m.vertices), 1))) + np.asarray(offset)
    return v, np.asarray(m.faces)


def two_spheres():
    """Two disjoint icospheres of different sizes: a two-component mesh."""
    v1, f1 = bumpy_sphere(1, seed=0)
    v2, f2 = bumpy_sphere(1, seed=1, offset=(3.0, 0.5, 0.0))
    return np.vstack([v1, 0.5 * v2]), np.vstack([f1, f2 + len(v1)]), len(v1)


def random_jacobians(num_faces, scale=0.3, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return torch.eye(3, dtype=dtype) + scale * torch.randn(num_faces, 3, 3, generator=g, dtype=dtype)


def test_connected_components_and_pins():
    v, f, n1 = two_spheres()
    count, labels = connected_components(len(v) + 1, f)  # one extra vertex used by no face
    assert count == 3
    assert np.all(labels[:n1] == labels[0]) and np.all(labels[n1:-1] == labels[n1])
    assert len({labels[0], labels[n1], labels[-1]}) == 3
    pins = component_pins(labels)
    assert sorted(pins.tolist()) == [0, n1, len(v)]


def test_pinned_system_is_positive_definite_and_pins_are_identity():
    v, f, n1 = two_spheres()
    lap = laplacian(v, f)
    pins = np.array([0, n1])
    a = pinned_system(lap, pins).toarray()
    np.linalg.cholesky(a)  # raises LinAlgError unless positive definite
    assert np.array_equal(a, a.T)
    np.testing.assert_array_equal(a[pins], np.eye(len(v))[pins])
    free = np.setdiff1d(np.arange(len(v)), pins)
    np.testing.assert_array_equal(a[np.ix_(free, free)], lap.toarray()[np.ix_(free, free)])


def test_single_pin_on_two_components_is_not_positive_definite():
    """The official code's failure mode, which one pin per component avoids."""
    from cholespy import CholeskySolverD, MatrixType

    v, f, n1 = two_spheres()
    a = pinned_system(laplacian(v, f), np.array([0]))
    with pytest.raises(ValueError, match="not positive definite"):
        CholeskySolverD(
            a.shape[0], a.indptr.astype(np.int32), a.indices.astype(np.int32), a.data, MatrixType.CSR
        )
    solver = PoissonSolver(v, f)
    assert solver.num_components == 2 and sorted(solver.pins.tolist()) == [0, n1]


def test_rhs_is_gt_m_vec_j_and_identity_gives_l_times_source():
    v, f = bumpy_sphere()
    solver = PoissonSolver(v, f)
    jac = random_jacobians(len(f))
    g, m = grad_operator(v, f), mass_matrix(v, f)
    # vec(J) in G's row layout: row 3 f + a, column d holds J[f, d, a].
    ref = g.T @ m @ jac.transpose(1, 2).reshape(-1, 3).numpy()
    np.testing.assert_allclose(solver.rhs(jac).numpy(), ref, rtol=0, atol=1e-12)
    eye = torch.eye(3, dtype=torch.float64).repeat(len(f), 1, 1)
    np.testing.assert_allclose(solver.rhs(eye).numpy(), laplacian(v, f) @ v, rtol=0, atol=1e-12)
    op = rhs_operator(v, f)
    assert op.shape == (3 * len(v), 9 * len(f)) and op.nnz == 27 * len(f)


def dense_least_squares(v, f, jac, labels):
    """Reference: argmin Σ_f area_f ‖∇_f phi - J_f‖² by dense lstsq of √M G, no pinning, then each
    component's centroid moved to its source centroid."""
    g = grad_operator(v, f).toarray()
    sqrt_m = np.sqrt(mass_matrix(v, f).diagonal())[:, None]
    target = jac.transpose(1, 2).reshape(-1, 3).numpy()
    phi = np.linalg.lstsq(sqrt_m * g, sqrt_m * target, rcond=None)[0]
    for c in np.unique(labels):
        sel = labels == c
        phi[sel] += v[sel].mean(0) - phi[sel].mean(0)
    return phi


@pytest.mark.parametrize("backend", BACKENDS)
def test_vertices_match_dense_least_squares(backend):
    v, f, _ = two_spheres()
    solver = PoissonSolver(v, f, backend=backend)
    jac = random_jacobians(len(f))
    out = solver.vertices(jac).numpy()
    ref = dense_least_squares(v, f, jac, solver.labels)
    assert np.abs(out - ref).max() <= 1e-9 * np.abs(ref).max()


@pytest.mark.parametrize("backend", BACKENDS)
def test_solve_matches_dense_pinned_solve(backend):
    v, f = bumpy_sphere()
    solver = PoissonSolver(v, f, backend=backend)
    b = torch.randn(len(v), 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    free = np.setdiff1d(np.arange(len(v)), solver.pins)
    lap = laplacian(v, f).toarray()
    ref = np.zeros((len(v), 3))
    ref[free] = np.linalg.lstsq(lap[np.ix_(free, free)], b.numpy()[free], rcond=None)[0]
    x = solver.solve(b).numpy()
    assert np.abs(x - ref).max() <= 1e-9 * np.abs(ref).max()
    x1 = solver.solve(b[:, 0]).numpy()  # one right-hand side
    np.testing.assert_allclose(x1, x[:, 0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("center", ["component", "mean"])
def test_affine_jacobians_reproduce_the_affine_map(backend, center):
    v, f, n1 = two_spheres()
    solver = PoissonSolver(v, f, backend=backend)
    a = torch.randn(3, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    out = solver.vertices(a.expand(len(f), 3, 3), center=center).numpy()
    mapped = v @ a.numpy().T
    for sel in (slice(0, n1), slice(n1, None)):
        residual = out[sel] - mapped[sel]
        residual -= residual.mean(0)  # up to one translation per component
        assert np.abs(residual).max() <= 1e-9 * np.abs(mapped).max()
    if center == "component":
        for sel in (slice(0, n1), slice(n1, None)):
            np.testing.assert_allclose(out[sel].mean(0), v[sel].mean(0), rtol=0, atol=1e-12)
    else:
        np.testing.assert_allclose(out.mean(0), v.mean(0), rtol=0, atol=1e-12)


def test_identity_reproduces_source_exactly():
    v, f, _ = two_spheres()
    solver = PoissonSolver(v, f)
    for dtype in (torch.float32, torch.float64):
        eye = torch.eye(3, dtype=dtype).repeat(len(f), 1, 1)
        for center in ("component", "mean"):
            out = solver.vertices(eye, center=center)
            assert out.dtype == dtype
            assert torch.equal(out, torch.as_tensor(v, dtype=dtype))


@pytest.mark.parametrize("backend", BACKENDS)
def test_solve_gradcheck(backend):
    v, f = bumpy_sphere(0)
    solver = PoissonSolver(v, f, backend=backend)
    b = torch.randn(
        len(v), 2, dtype=torch.float64, generator=torch.Generator().manual_seed(5), requires_grad=True
    )
    assert torch.autograd.gradcheck(solver.solve, (b,))
    assert torch.autograd.gradgradcheck(solver.solve, (b,))


def test_vertices_gradcheck_two_components():
    v1, f1 = bumpy_sphere(0, seed=0)
    v2, f2 = bumpy_sphere(0, seed=1, offset=(3.0, 0.0, 0.0))
    v, f = np.vstack([v1, v2]), np.vstack([f1, f2 + len(v1)])
    solver = PoissonSolver(v, f)
    jac = random_jacobians(len(f)).requires_grad_(True)
    for center in ("component", "mean"):
        assert torch.autograd.gradcheck(lambda j, c=center: solver.vertices(j, center=c), (jac,))


def test_backends_agree_and_float32_is_close():
    v, f, _ = two_spheres()
    jac = random_jacobians(len(f))
    outs = [PoissonSolver(v, f, backend=b).vertices(jac) for b in ("cholespy", "scipy", "spsolve")]
    for out in outs[1:]:
        np.testing.assert_allclose(out.numpy(), outs[0].numpy(), rtol=0, atol=1e-11)
    out32 = PoissonSolver(v, f).vertices(jac.float())
    assert out32.dtype == torch.float32
    np.testing.assert_allclose(out32.numpy(), outs[0].numpy(), rtol=0, atol=1e-4)


def test_factor_is_built_once_and_reused():
    v, f = bumpy_sphere()
    solver = PoissonSolver(v, f)
    jac = random_jacobians(len(f), dtype=torch.float32).requires_grad_(True)
    factor = solver.factor(None, torch.float32)
    for _ in range(3):
        solver.vertices(jac).square().sum().backward()
    assert solver.factor("cpu", torch.float32) is factor
    assert list(solver._factors) == [(torch.device("cpu"), torch.float32)]


def test_degenerate_faces_give_finite_results():
    v, f = bumpy_sphere()
    n = len(v)
    # A collinear face on new vertices, a repeated index, and a new vertex duplicating vertex 0's position.
    v = np.vstack([v, [v[0], v[1], 0.5 * (v[0] + v[1]), v[0]]])
    f = np.vstack([f, [[n, n + 1, n + 2], [0, 0, 5], [0, n + 3, 1]]])
    solver = PoissonSolver(v, f)
    assert solver.degenerate[-3:].all() and solver.num_components == 5
    jac = random_jacobians(len(f)).requires_grad_(True)
    out = solver.vertices(jac)
    out.square().sum().backward()
    assert torch.isfinite(out).all() and torch.isfinite(jac.grad).all()
    assert torch.all(jac.grad[-3:] == 0)  # zero weight: no gradient
    np.testing.assert_array_equal(out[n:].detach().numpy(), v[n:])  # isolated vertices stay put


def test_component_shift():
    x = torch.tensor([[1.0, 2.0], [3.0, 4.0], [10.0, 0.0]])
    labels = torch.tensor([0, 0, 1])
    out = component_shift(x, labels, torch.tensor([2, 1]))
    torch.testing.assert_close(out, torch.tensor([[2.0, 3.0], [2.0, 3.0], [10.0, 0.0]]))


def test_bad_arguments():
    v, f = bumpy_sphere(0)
    with pytest.raises(ConfigError, match="solver backend must be one of"):
        PoissonSolver(v, f, backend="cg")
    solver = PoissonSolver(v, f)
    eye = torch.eye(3).repeat(len(f), 1, 1)
    with pytest.raises(ConfigError, match="center must be one of"):
        solver.vertices(eye, center="bbox")
    with pytest.raises(ValueError, match=r"jacobians must be \(F, 3, 3\)"):
        solver.vertices(eye[:-1])
    with pytest.raises(ValueError, match=r"b must be \(W,\) or \(W, k\)"):
        solver.solve(torch.zeros(len(v) + 1, 3))
    with pytest.raises(ConfigError, match="float32 or float64"):
        solver.vertices(eye.half())


def test_scipy_matrix_types():
    v, f = bumpy_sphere(0)
    solver = PoissonSolver(v, f)
    assert sp.isspmatrix_csr(solver.laplacian) and sp.isspmatrix_csr(solver.matrix)


def test_poisson_solve_one_shot_and_deepcopy():
    import copy

    v, f, _ = two_spheres()
    jac = random_jacobians(len(f))
    solver = PoissonSolver(v, f)
    out = solver.vertices(jac)
    torch.testing.assert_close(poisson_solve(v, f, jac), out, rtol=0, atol=0)
    clone = copy.deepcopy(solver)  # the cholespy factor is dropped and rebuilt
    assert clone._factors == {}
    torch.testing.assert_close(clone.vertices(jac), out, rtol=0, atol=0)


def test_solve_many_right_hand_sides():
    v, f = bumpy_sphere(0)
    solver = PoissonSolver(v, f)
    b = torch.randn(len(v), 130, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    x = solver.solve(b)
    lap = torch.as_tensor(solver.matrix.toarray())
    b_pinned = b.clone()
    b_pinned[torch.as_tensor(solver.pins)] = 0
    torch.testing.assert_close(lap @ x, b_pinned, rtol=0, atol=1e-10)


def test_sparse_product_torch_csr_path_matches_scipy_path():
    """The CUDA code path (torch CSR) of the right-hand side, run on CPU tensors: the product and
    its backward (the transpose) against scipy."""
    from geostyle_lab.geometry.deform.poisson import _SparseLinear, _torch_csr

    v, f = bumpy_sphere(0)
    op = rhs_operator(v, f)
    cpu = torch.device("cpu")
    a, a_t = _torch_csr(op, torch.float64, cpu), _torch_csr(op.T.tocsr(), torch.float64, cpu)
    y = torch.randn(op.shape[0], dtype=torch.float64, generator=torch.Generator().manual_seed(7))
    for pair in ((a, a_t), (op, op.T.tocsr())):
        x = random_jacobians(len(f)).reshape(-1).requires_grad_(True)
        out = _SparseLinear.apply(x, *pair)
        np.testing.assert_allclose(out.detach().numpy(), op @ x.detach().numpy(), rtol=0, atol=1e-14)
        (out * y).sum().backward()
        np.testing.assert_allclose(x.grad.numpy(), op.T @ y.numpy(), rtol=0, atol=1e-14)

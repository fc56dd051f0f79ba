"""Tests of geostyle_lab.geometry.deform.operators: G, face areas, M, L = GᵀMG against naive references."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

from geostyle_lab.errors import MeshError, ShapeError
from geostyle_lab.geometry.deform.operators import (
    as_mesh_arrays,
    degenerate_faces,
    discrete_operators,
    face_areas,
    grad_operator,
    hat_gradients,
    laplacian,
    mass_matrix,
)


def bumpy_sphere(subdivisions: int = 1, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere with jittered vertices (irregular triangles, so cotangents differ)."""
    m = trimesh.creation.icosphere(subdivisions)
    rng = np.random.default_rng(seed)
    return m.vertices * (1 + 0.1 * rng.standard_normal((len(m.vertices), 1))), np.asarray(m.faces)


def jittered_grid(n: int = 5, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """An open (n x n)-vertex grid in 3D with jitter: a mesh with a boundary."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1) + 0.2 * rng.standard_normal((n * n, 3))
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v, f


def naive_cot_laplacian(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Dense cotangent Laplacian by a loop over face corners: L_ij = -(cot α + cot β)/2."""
    n = len(v)
    lap = np.zeros((n, n))
    for tri in f:
        for k in range(3):
            i, j, o = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
            a, b = v[i] - v[o], v[j] - v[o]
            cot = a.dot(b) / np.linalg.norm(np.cross(a, b))  # cotangent of the angle at o
            lap[i, j] -= cot / 2
            lap[j, i] -= cot / 2
            lap[i, i] += cot / 2
            lap[j, j] += cot / 2
    return lap


MESHES = {"sphere": bumpy_sphere, "grid": jittered_grid}


@pytest.mark.parametrize("name", MESHES)
def test_laplacian_matches_naive_cotangent_loop(name):
    v, f = MESHES[name]()
    lap = laplacian(v, f)
    assert sp.issparse(lap) and lap.shape == (len(v), len(v)) and lap.dtype == np.float64
    ref = naive_cot_laplacian(v, f)
    assert np.abs(lap.toarray() - ref).max() <= 1e-12 * np.abs(ref).max()


@pytest.mark.parametrize("name", MESHES)
def test_laplacian_is_gt_m_g_symmetric_psd_with_constant_null_space(name):
    v, f = MESHES[name]()
    g, m, lap = grad_operator(v, f), mass_matrix(v, f), laplacian(v, f)
    dense = lap.toarray()
    assert np.abs(dense - (g.T @ m @ g).toarray()).max() <= 1e-12 * np.abs(dense).max()
    assert np.array_equal(dense, dense.T)
    eig = np.linalg.eigvalsh(dense)
    assert eig[0] >= -1e-10
    assert eig[1] > 1e-6  # connected mesh: exactly one zero eigenvalue
    assert np.abs(lap @ np.ones(len(v))).max() <= 1e-12
    ops = discrete_operators(v, f)
    assert np.abs((ops.grad_t_mass - g.T @ m).toarray()).max() <= 1e-15
    assert np.array_equal(ops.laplacian.toarray(), dense) and not ops.degenerate.any()


def test_grad_operator_is_exact_on_linear_functions():
    v, f = bumpy_sphere()
    g = grad_operator(v, f)
    assert g.shape == (3 * len(f), len(v)) and g.format == "csr" and g.dtype == np.float64
    rng = np.random.default_rng(2)
    a, c = rng.standard_normal((3, 2)), rng.standard_normal(2)  # two linear fields phi_d = a[:, d] . x + c_d
    phi = v @ a + c  # (V, 2)
    grads = (g @ phi).reshape(len(f), 3, 2)  # [f, axis, d]
    # The field restricted to each face is linear; its in-plane gradient is a projected on the plane.
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    expected = a[None] - n[:, :, None] * np.einsum("fa,ad->fd", n, a)[:, None, :]
    assert np.abs(grads - expected).max() <= 1e-12
    assert np.abs(g @ np.ones(len(v))).max() <= 1e-12


def test_hat_gradients_are_dual_to_the_corners():
    v, f = bumpy_sphere()
    grads = hat_gradients(v, f)  # (F, 3 corners, 3)
    corners = v[f]  # (F, 3, 3)
    # B_c(p_k) = delta_ck  =>  ∇B_c . (p_k - p_0) = delta_ck - delta_c0 for every k.
    dots = np.einsum("fca,fka->fck", grads, corners - corners[:, :1])
    expected = np.eye(3)[None] - np.eye(3)[:, :1][None]
    assert np.abs(dots - expected).max() <= 1e-12
    assert np.abs(grads.sum(1)).max() <= 1e-12  # Σ_c B_c = 1


def test_face_areas_and_mass_matrix():
    v, f = bumpy_sphere()
    areas = face_areas(v, f)
    assert areas.shape == (len(f),) and areas.dtype == np.float64
    np.testing.assert_allclose(areas, trimesh.Trimesh(v, f, process=False).area_faces, rtol=1e-12)
    m = mass_matrix(v, f)
    assert m.shape == (3 * len(f), 3 * len(f))
    np.testing.assert_array_equal(m.diagonal(), np.repeat(areas, 3))
    assert m.nnz == 3 * len(f)  # diagonal


def degenerate_mesh():
    """A bumpy sphere plus: a collinear (zero-area) face on new vertices, a face with a repeated
    vertex index, and a face using a new vertex at the same position as vertex 0."""
    v, f = bumpy_sphere()
    n = len(v)
    extra_v = np.array([v[0], v[1], 0.5 * (v[0] + v[1]), v[0]])  # n..n+3
    extra_f = np.array([[n, n + 1, n + 2], [0, 0, 5], [0, n + 3, 1]])
    return np.vstack([v, extra_v]), np.vstack([f, extra_f]), len(f)


def test_degenerate_faces_get_zero_weight_and_no_nan():
    v, f, num_good = degenerate_mesh()
    bad = degenerate_faces(v, f)
    assert not bad[:num_good].any() and bad[num_good:].all()
    assert np.all(face_areas(v, f)[num_good:] <= 1e-15)
    g, m, lap = grad_operator(v, f), mass_matrix(v, f), laplacian(v, f)
    for mat in (g, m, lap):
        assert np.all(np.isfinite(mat.data))
    assert np.abs(g[3 * num_good :].toarray()).max() == 0.0
    assert np.all(m.diagonal()[3 * num_good :] == 0.0)
    # The degenerate faces add nothing: L equals the Laplacian of the good faces alone.
    np.testing.assert_array_equal(lap.toarray(), laplacian(v, f[:num_good]).toarray())
    # Null space: the sphere plus the four vertices that only degenerate faces use.
    eig = np.linalg.eigvalsh(lap.toarray())
    assert np.sum(np.abs(eig) < 1e-10) == 5 and eig[0] >= -1e-10


def test_degenerate_threshold_is_scale_free():
    tri = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 1e-7, 0.0]])
    faces = np.array([[0, 1, 2]])
    for scale in (1e-6, 1.0, 1e6):
        assert not degenerate_faces(tri * scale, faces)[0]
        assert degenerate_faces(tri * scale, faces, eps=1e-6)[0]


@pytest.mark.parametrize(
    ("vertices", "faces", "message"),
    [
        (np.zeros((4, 3)), np.zeros((2, 4), dtype=np.int64), r"faces must be \(F, 3\) int64, got \(F, 4\)"),
        (
            np.zeros((4, 2)),
            np.zeros((2, 3), dtype=np.int64),
            r"vertices must be \(V, 3\) float, got \(V, 2\)",
        ),
        (np.zeros((4, 3)), np.zeros((2, 3)) + 0.5, r"faces must be \(F, 3\) int64, got dtype float64"),
        (np.zeros((4, 3)), np.array([[0, 1, 4]]), r"out of range"),
        (np.full((4, 3), np.nan), np.array([[0, 1, 2]]), r"NaN"),
    ],
)
def test_bad_input_raises_mesh_error(vertices, faces, message):
    # a wrong shape or dtype is a ShapeError, a bad value (index, NaN) a MeshError
    kind = ShapeError if "must be" in message else MeshError
    with pytest.raises(kind, match=message):
        as_mesh_arrays(vertices, faces)
    with pytest.raises(kind, match=message):
        laplacian(vertices, faces)


def test_accepts_torch_tensors():
    torch = pytest.importorskip("torch")
    v, f = bumpy_sphere()
    lap_t = laplacian(torch.tensor(v, dtype=torch.float64), torch.tensor(f))
    assert np.array_equal(lap_t.toarray(), laplacian(v, f).toarray())

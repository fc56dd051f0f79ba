"""Coarse level (docs/method.md §6, §8): farthest point sampling, the auxiliary sphere mesh, oriented
boxes, trilinear cage coefficients, per-part cage transforms, the cage loss and its schedules."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from geostyle_lab.errors import ConfigError, PartsError, ShapeError
from geostyle_lab.geometry.cage import (
    AuxMesh,
    Cages,
    CageTransform,
    OrientedBox,
    axis_angle_to_matrix,
    build_aux_mesh,
    cage_loss,
    corner_bits,
    farthest_point_sampling,
    fit_obb,
    fit_part_boxes,
    rotation_6d_to_matrix,
    transform_points,
    trilinear_coordinates,
)

F64 = torch.float64


def random_box(g: torch.Generator, batch=()) -> OrientedBox:
    q, _ = torch.linalg.qr(torch.randn(*batch, 3, 3, generator=g, dtype=F64))
    return OrientedBox(torch.randn(*batch, 3, generator=g, dtype=F64), q,
                       0.3 + 2.0 * torch.rand(*batch, 3, generator=g, dtype=F64))


def random_similarity(g: torch.Generator):
    s = 0.5 + 2.0 * torch.rand((), generator=g, dtype=F64)
    seed = int(torch.randint(0, 10**6, (1,), generator=g))
    rot = torch.as_tensor(Rotation.random(random_state=seed).as_matrix())
    return s, rot, torch.randn(3, generator=g, dtype=F64)


def lattice_box_points(extents, h=0.1) -> torch.Tensor:
    """Regular grid filling an axis-aligned box centred at 0 (an exactly symmetric point set)."""
    axes = [torch.linspace(-e / 2, e / 2, max(2, round(e / h) + 1), dtype=F64) for e in extents]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


# ----------------------------------------------------------------------------------------------
# farthest point sampling
# ----------------------------------------------------------------------------------------------


def naive_fps(points: np.ndarray, k: int, start: int) -> list[int]:
    chosen = [start]
    for _ in range(k - 1):
        best, best_d = -1, -1.0
        for i in range(len(points)):
            d = min(float(np.linalg.norm(points[i] - points[c])) for c in chosen)
            if d > best_d:
                best, best_d = i, d
        chosen.append(best)
    return chosen


def test_fps_is_a_valid_farthest_point_sampling():
    pts = np.random.default_rng(0).normal(size=(120, 3))
    idx = farthest_point_sampling(pts, 12, start=5)
    assert idx.dtype == np.int64 and list(idx) == naive_fps(pts, 12, 5)
    # each next sample maximizes the distance to the previous ones
    for s in range(1, len(idx)):
        d = np.min(np.linalg.norm(pts[:, None] - pts[idx[:s]][None], axis=2), axis=1)
        assert d[idx[s]] == pytest.approx(d.max())


def test_fps_deterministic_torch_numpy_ratio():
    pts = np.random.default_rng(1).normal(size=(300, 3))
    a = farthest_point_sampling(pts, 20, seed=3)
    assert np.array_equal(a, farthest_point_sampling(pts, 20, seed=3))
    t = farthest_point_sampling(torch.as_tensor(pts, dtype=torch.float32), 20, seed=3)
    assert isinstance(t, torch.Tensor) and t.dtype == torch.long and t.tolist() == a.tolist()
    assert len(farthest_point_sampling(pts, ratio=0.1)) == 30
    assert len(np.unique(farthest_point_sampling(pts, 300))) == 300  # all points, none twice
    with pytest.raises(ConfigError):
        farthest_point_sampling(pts, 301)
    with pytest.raises(ConfigError):
        farthest_point_sampling(pts, 10, ratio=0.1)
    with pytest.raises(ConfigError):
        farthest_point_sampling(pts, 10, start=300)


# ----------------------------------------------------------------------------------------------
# auxiliary mesh
# ----------------------------------------------------------------------------------------------


def test_aux_mesh_structure_and_gradients():
    g = torch.Generator().manual_seed(0)
    verts = torch.randn(500, 3, generator=g, dtype=F64)
    verts = verts / verts.norm(dim=1).max()  # roughly normalized
    labels = (verts[:, 0] > 0).long() + 2 * (verts[:, 1] > 0).long()
    aux = build_aux_mesh(verts, labels, num_samples=40)
    assert isinstance(aux, AuxMesh) and aux.num_samples == 40
    assert torch.equal(aux.centres, verts[aux.indices]) and torch.equal(aux.labels, labels[aux.indices])
    assert aux.template_vertices.shape == (12, 3) and aux.template_faces.shape == (20, 3)  # subdivision 0
    half_diag = 0.5 * float((verts.max(0).values - verts.min(0).values).norm())
    assert torch.allclose(aux.template_vertices.norm(dim=1), torch.full((12,), 0.03 * half_diag, dtype=F64))
    mv, faces = aux.mesh_vertices(), aux.faces
    assert mv.shape == (40 * 12, 3) and faces.shape == (40 * 20, 3) and faces.dtype == torch.long
    assert int(faces.max()) == 40 * 12 - 1
    # sphere s is the template around centre s
    assert torch.allclose(mv[12 * 7: 12 * 8], aux.centres[7] + aux.template_vertices)
    assert torch.equal(faces[20 * 7: 20 * 8], aux.template_faces + 12 * 7)
    centres = aux.centres.clone().requires_grad_(True)
    aux.mesh_vertices(centres)[:, 1].sum().backward()
    assert torch.equal(centres.grad[:, 1], torch.full((40,), 12.0, dtype=F64))
    # subdivisions, float32, device/dtype options
    aux32 = build_aux_mesh(verts.float(), labels, num_samples=10, subdivisions=1)
    assert aux32.template_vertices.shape == (42, 3) and aux32.centres.dtype == torch.float32
    assert build_aux_mesh(verts.numpy(), None, ratio=0.1, dtype=torch.float32).centres.dtype == torch.float32


def test_aux_mesh_symmetric_partners():
    from geostyle_lab.geometry.parts import face_to_vertex_labels
    from geostyle_lab.geometry.samples import load_sample

    sample = load_sample("quadruped")
    v = sample.mesh.vertices
    labels = face_to_vertex_labels(sample.mesh.faces, sample.face_labels, len(v))
    normal = sample.symmetry_normals[0]
    aux = build_aux_mesh(v, labels, num_samples=50, planes=[normal])
    assert aux.num_samples > 50 and len(np.unique(aux.indices.numpy())) == aux.num_samples
    plain = build_aux_mesh(v, labels, num_samples=50)
    assert torch.equal(aux.indices[:50], plain.indices)  # the FPS samples come first
    # the sample set is closed under the mirror: every mirrored centre is a centre
    c = aux.centres.numpy()
    mirrored = c - 2.0 * (c @ normal)[:, None] * normal
    assert np.max(np.min(np.linalg.norm(mirrored[:, None] - c[None], axis=2), axis=1)) < 1e-9
    (pairs,) = aux.symmetric_pairs()
    assert torch.all(pairs[:, 0] <= pairs[:, 1])
    assert np.abs(mirrored[pairs[:, 0]] - c[pairs[:, 1]]).max() < 1e-9
    assert set(pairs.flatten().tolist()) == set(range(aux.num_samples))
    # a SymmetryPlane-like object or a (normal, point) tuple give the same result
    same = build_aux_mesh(v, labels, num_samples=50, planes=[(normal, np.zeros(3))])
    assert torch.equal(same.indices, aux.indices)


# ----------------------------------------------------------------------------------------------
# oriented boxes
# ----------------------------------------------------------------------------------------------


def test_fit_obb_recovers_a_rotated_box():
    rot = torch.as_tensor(Rotation.random(random_state=3).as_matrix())
    extents = torch.tensor([2.0, 1.2, 0.6], dtype=F64)
    shift = torch.tensor([0.5, -1.0, 2.0], dtype=F64)
    pts = lattice_box_points(extents.tolist()) @ rot.T + shift
    box = fit_obb(pts)
    assert torch.allclose(box.extents, extents, atol=1e-9)
    assert torch.allclose(box.center, shift, atol=1e-9)
    assert torch.allclose((box.axes @ rot).abs(), torch.eye(3, dtype=F64), atol=1e-9)  # axes = R columns
    assert torch.linalg.det(box.axes).item() == pytest.approx(1.0)  # right-handed
    # the corners are the box's corners, in the documented trilinear order
    corners = box.corners()
    bits = corner_bits(dtype=F64)
    expected = box.center + ((bits - 0.5) * box.extents) @ box.axes
    assert torch.allclose(corners, expected)
    for k in range(8):
        manual = box.center + sum((((k >> a) & 1) - 0.5) * box.extents[a] * box.axes[a] for a in range(3))
        assert torch.allclose(corners[k], manual)
    local = (pts - box.center) @ box.axes.T
    assert torch.allclose(local.abs().max(0).values, extents / 2, atol=1e-9)


def test_fit_obb_stable_under_permutation_and_sign_rule():
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(400, 3, generator=g, dtype=F64) * torch.tensor([3.0, 1.5, 0.5], dtype=F64)
    pts = pts @ torch.as_tensor(Rotation.random(random_state=1).as_matrix()).T
    box = fit_obb(pts)
    perm = fit_obb(pts[torch.randperm(400, generator=g)])
    for a, b in zip((box.center, box.axes, box.extents), (perm.center, perm.axes, perm.extents)):
        assert torch.allclose(a, b, atol=1e-10)
    # the first two axes point towards the heavy tails (positive third moments)
    rot = torch.as_tensor(Rotation.random(random_state=2).as_matrix())
    tails = torch.stack([torch.empty(400, dtype=F64).exponential_(generator=g) * 3.0,
                         -torch.empty(400, dtype=F64).exponential_(generator=g) * 1.5,
                         torch.randn(400, generator=g, dtype=F64) * 0.5], 1)
    skewed = fit_obb(tails @ rot.T)
    assert skewed.axes[0] @ rot[:, 0] > 0.99 and skewed.axes[1] @ rot[:, 1] < -0.99
    assert torch.linalg.det(skewed.axes).item() == pytest.approx(1.0)
    mirrored = fit_obb(-tails @ rot.T)
    assert mirrored.axes[0] @ skewed.axes[0] < -0.99 and mirrored.axes[1] @ skewed.axes[1] < -0.99


def test_fit_obb_minimum_extent_and_part_boxes():
    flat = lattice_box_points([1.0, 0.5, 0.0])  # a flat part (zero thickness)
    box = fit_obb(flat, min_extent=0.01)
    diag = math.sqrt(1.0**2 + 0.5**2)
    assert box.extents[2].item() == pytest.approx(0.01 * diag)
    assert fit_obb(flat, min_extent=0.05, scale=2.0).extents[2].item() == pytest.approx(0.1)
    with pytest.raises(PartsError):
        fit_obb(torch.zeros(4, 3, dtype=F64))
    # per part; a single-vertex part and an empty part still get invertible boxes
    g = torch.Generator().manual_seed(1)
    verts = torch.randn(60, 3, generator=g, dtype=F64)
    labels = torch.zeros(60, dtype=torch.long)
    labels[30:] = 1
    labels[59] = 3  # part 2 is empty, part 3 has one vertex
    boxes = fit_part_boxes(verts, labels)
    assert len(boxes) == 4 and boxes.corners().shape == (4, 8, 3)
    diag = float((verts.max(0).values - verts.min(0).values).norm())
    assert torch.allclose(boxes[0].extents, fit_obb(verts[:30], scale=diag).extents)
    assert torch.all(boxes.extents > 0)
    with pytest.raises(PartsError):
        fit_part_boxes(verts, labels, num_parts=3)
    with pytest.raises(PartsError):
        fit_part_boxes(verts, -labels)


# ----------------------------------------------------------------------------------------------
# trilinear coordinates
# ----------------------------------------------------------------------------------------------


def test_trilinear_partition_reconstruction_invariance():
    g = torch.Generator().manual_seed(2)
    for _ in range(5):
        box = random_box(g)
        inside = box.center + ((torch.rand(50, 3, generator=g, dtype=F64) - 0.5) * box.extents) @ box.axes
        outside = box.center + 3.0 * torch.randn(50, 3, generator=g, dtype=F64)
        pts = torch.cat([inside, outside])
        w = trilinear_coordinates(pts, box)
        assert w.shape == (100, 8)
        assert torch.allclose(w.sum(1), torch.ones(100, dtype=F64))
        assert torch.allclose(w @ box.corners(), pts)  # exact, inside and outside
        assert torch.all(w[:50] >= 0)
        s, rot, t = random_similarity(g)
        moved_box = OrientedBox(s * box.center @ rot.T + t, box.axes @ rot.T, s * box.extents)
        assert torch.allclose(trilinear_coordinates(s * pts @ rot.T + t, moved_box), w)
    # a corner has the unit coefficient vector of its index
    assert torch.allclose(trilinear_coordinates(box.corners(), box), torch.eye(8, dtype=F64))


def test_trilinear_batched_boxes_and_labels():
    g = torch.Generator().manual_seed(3)
    boxes = random_box(g, (4,))
    pts = torch.randn(30, 3, generator=g, dtype=F64)
    labels = torch.randint(0, 4, (30,), generator=g)
    w = trilinear_coordinates(pts, boxes, labels)
    loop = torch.stack([trilinear_coordinates(pts[i: i + 1], boxes[int(labels[i])])[0] for i in range(30)])
    assert torch.allclose(w, loop)
    assert torch.allclose(trilinear_coordinates(pts, boxes[labels]), loop)  # one box per point
    with pytest.raises(PartsError):
        trilinear_coordinates(pts, boxes[:2], labels.clamp_min(2))


def test_trilinear_gradcheck():
    g = torch.Generator().manual_seed(4)
    box = random_box(g)
    pts = (2.0 * torch.randn(6, 3, generator=g, dtype=F64)).requires_grad_(True)
    c, a, e = (x.clone().requires_grad_(True) for x in (box.center, box.axes, box.extents))
    assert torch.autograd.gradcheck(lambda p, c, a, e: trilinear_coordinates(p, OrientedBox(c, a, e)),
                                    (pts, c, a, e))


# ----------------------------------------------------------------------------------------------
# cage transforms
# ----------------------------------------------------------------------------------------------


def randomize(transform: CageTransform, g: torch.Generator) -> None:
    with torch.no_grad():
        transform.scale.copy_(0.5 + torch.rand(transform.scale.shape, generator=g, dtype=F64))
        transform.rotation.copy_(torch.randn(transform.rotation.shape, generator=g, dtype=F64))
        transform.translation.copy_(torch.randn(transform.translation.shape, generator=g, dtype=F64))


def test_rotation_parametrizations():
    g = torch.Generator().manual_seed(5)
    eye = torch.eye(3, dtype=F64)
    assert torch.allclose(rotation_6d_to_matrix(torch.tensor([1.0, 0, 0, 0, 1, 0], dtype=F64)), eye)
    r = rotation_6d_to_matrix(torch.randn(10, 6, generator=g, dtype=F64))
    assert torch.allclose(r @ r.transpose(1, 2), eye.expand(10, 3, 3))
    assert torch.allclose(torch.linalg.det(r), torch.ones(10, dtype=F64))
    w = torch.randn(10, 3, generator=g, dtype=F64)
    scipy_r = torch.as_tensor(Rotation.from_rotvec(w.numpy()).as_matrix())
    assert torch.allclose(axis_angle_to_matrix(w), scipy_r)
    assert torch.allclose(axis_angle_to_matrix(torch.full((3,), 1e-6, dtype=F64)),
                          torch.as_tensor(Rotation.from_rotvec([1e-6] * 3).as_matrix()), atol=1e-14)
    zero = torch.zeros(3, dtype=F64, requires_grad=True)
    axis_angle_to_matrix(zero)[0, 1].backward()
    assert torch.allclose(zero.grad, torch.tensor([0.0, 0.0, -1.0], dtype=F64))  # dR/dw_z at 0 = [e_z]x
    assert torch.autograd.gradcheck(axis_angle_to_matrix, (w[:3].clone().requires_grad_(True),))


def _naive_rodrigues(w: np.ndarray) -> np.ndarray:
    """R = I + sin t [k]x + (1 - cos t) [k]x^2 with the unit axis k, one vector at a time (float64)."""
    t = float(np.linalg.norm(w))
    if t == 0.0:
        return np.eye(3)
    k = w / t
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(t) * kx + (1.0 - math.cos(t)) * (kx @ kx)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-5, 9e-5, 1.1e-4, 1e-3, 0.1, 1.0, 3.0, math.pi, 10.0])
def test_axis_angle_matches_naive_rodrigues_in_float64(angle):
    g = torch.Generator().manual_seed(11)
    axis = torch.nn.functional.normalize(torch.randn(64, 3, generator=g, dtype=F64), dim=-1)
    w = axis * angle * (0.5 + torch.rand(64, 1, generator=g, dtype=F64))  # around the Taylor switch too
    ref = np.stack([_naive_rodrigues(x) for x in w.numpy()])
    tol = 2e-15 * max(1.0, angle)
    np.testing.assert_allclose(axis_angle_to_matrix(w).numpy(), ref, rtol=0, atol=tol)
    np.testing.assert_allclose(axis_angle_to_matrix(w[0]).numpy(), ref[0], rtol=0, atol=tol)  # no batch


def _naive_rodrigues_generator(e: torch.Tensor) -> np.ndarray:
    x, y, z = e.tolist()
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-5, 9.9e-5, 1e-4, 1.01e-4, 1e-2, 1.0])
def test_axis_angle_gradients_are_finite_and_exact_at_and_near_zero(scale):
    g = torch.Generator().manual_seed(12)
    w = (scale * torch.randn(4, 3, generator=g, dtype=F64)).requires_grad_(True)
    assert torch.autograd.gradcheck(axis_angle_to_matrix, (w,))
    assert torch.autograd.gradgradcheck(axis_angle_to_matrix, (w,))
    jac = torch.autograd.functional.jacobian(axis_angle_to_matrix, w.detach())  # (4, 3, 3, 4, 3)
    assert torch.isfinite(jac).all()
    if scale == 0.0:  # dR/dw_i at 0 is the generator [e_i]x
        for i in range(3):
            e = torch.zeros(3, dtype=F64)
            e[i] = 1.0
            np.testing.assert_array_equal(jac[0, :, :, 0, i].numpy(), _naive_rodrigues_generator(e))


def test_axis_angle_agrees_with_kornia_from_0_9():
    """kornia >= 0.9 computes the same matrices (tests the reason given in the docstring); earlier
    kornia releases are not orthogonal, so the kit keeps its own formula."""
    kornia = pytest.importorskip("kornia")
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    if tuple(int(p) for p in kornia.__version__.split(".")[:2]) < (0, 9):
        pytest.skip(f"kornia {kornia.__version__} < 0.9")
    g = torch.Generator().manual_seed(13)
    w = torch.randn(500, 3, generator=g, dtype=F64) * torch.logspace(-9, 1, 500, dtype=F64)[:, None]
    np.testing.assert_allclose(axis_angle_to_matrix(w).numpy(), axis_angle_to_rotation_matrix(w).numpy(),
                               rtol=0, atol=4e-15)


def test_rotation_6d_columns_convention():
    """The first three numbers give the first column's direction, Gram-Schmidt gives the second."""
    g = torch.Generator().manual_seed(14)
    x = torch.randn(20, 6, generator=g, dtype=F64)
    r = rotation_6d_to_matrix(x).numpy()
    a1, a2 = x[:, :3].numpy(), x[:, 3:].numpy()
    c1 = a1 / np.linalg.norm(a1, axis=1, keepdims=True)
    c2 = a2 - (c1 * a2).sum(1, keepdims=True) * c1
    c2 /= np.linalg.norm(c2, axis=1, keepdims=True)
    np.testing.assert_allclose(r[:, :, 0], c1, atol=1e-15)
    np.testing.assert_allclose(r[:, :, 1], c2, atol=1e-15)
    np.testing.assert_allclose(r[:, :, 2], np.cross(c1, c2), atol=1e-15)


@pytest.mark.parametrize("per_axis_scale", [False, True])
@pytest.mark.parametrize("rotation", ["6d", "axis_angle"])
def test_cage_transform_moves_boxes_with_their_points(per_axis_scale, rotation):
    g = torch.Generator().manual_seed(6)
    boxes = random_box(g, (3,))
    transform = CageTransform(3, per_axis_scale, rotation, dtype=F64)
    pts = torch.randn(20, 3, generator=g, dtype=F64)
    labels = torch.randint(0, 3, (20,), generator=g)
    assert torch.allclose(transform_points(pts, labels, boxes, transform), pts)  # identity at start
    randomize(transform, g)
    moved = transform.transform_boxes(boxes)
    for l in range(3):  # the transformed box's corners are the transformed corners
        corners = boxes[l].corners()
        assert torch.allclose(moved[l].corners(), transform(corners, torch.full((8,), l), boxes))
    # p' = A (p - c) + c + T with A = R s (uniform) or R B diag(s) B^T
    rot, s = transform.rotations(), transform.scales()
    frame = boxes.axes.transpose(1, 2)
    for i in range(20):
        l = int(labels[i])
        a = rot[l] @ frame[l] @ torch.diag(s[l]) @ frame[l].T
        expected = a @ (pts[i] - boxes.center[l]) + boxes.center[l] + transform.translation[l]
        assert torch.allclose(transform(pts[i: i + 1], labels[i: i + 1], boxes)[0], expected)
    transform.reset_parameters()
    assert torch.allclose(transform(pts, labels, boxes), pts)


# ----------------------------------------------------------------------------------------------
# cage loss
# ----------------------------------------------------------------------------------------------


def part_mesh(seed: int, n: int = 200, parts: int = 4):
    g = torch.Generator().manual_seed(seed)
    verts = torch.randn(n, 3, generator=g, dtype=F64)
    labels = torch.cdist(verts, verts[:parts]).argmin(1)
    return verts, labels, g


def naive_cage_loss(vertices, source, labels, cages: Cages) -> torch.Tensor:
    """(1/L) sum_l (1/|C_l|) sum_i ||W_aux - W_tgt||^2, part by part, with explicit coefficients."""
    moved = cages.transformed_boxes()
    terms = []
    for l in labels.unique():
        m = labels == l
        w_aux = trilinear_coordinates(source[m], cages.boxes[int(l)])
        w_tgt = trilinear_coordinates(vertices[m], moved[int(l)])
        terms.append((w_aux - w_tgt).square().sum(1).mean())
    return torch.stack(terms).mean()


@pytest.mark.parametrize("per_axis_scale", [False, True])
def test_cage_loss_zero_when_vertices_follow_their_cages(per_axis_scale):
    verts, labels, g = part_mesh(7)
    cages = Cages.fit(verts, labels, per_axis_scale=per_axis_scale)
    assert cage_loss(verts, labels, cages).item() == pytest.approx(0.0, abs=1e-28)
    randomize(cages.transform, g)
    followed = cages.transform_points(verts, labels)
    assert cage_loss(followed, labels, cages).item() == pytest.approx(0.0, abs=1e-24)
    assert cage_loss(verts, labels, cages).item() > 1e-3  # the source no longer follows
    jitter = followed + 0.01 * torch.randn(followed.shape, generator=g, dtype=F64)
    assert cage_loss(jitter, labels, cages).item() > 1e-8
    # equals the naive per-part formula
    naive = naive_cage_loss(jitter, verts, labels, cages).item()
    assert cage_loss(jitter, None, cages).item() == pytest.approx(naive, rel=1e-10)
    assert torch.allclose(cages.target_coefficients(followed), cages.source_coefficients)


def test_cage_loss_empty_part_and_float32_accuracy():
    verts, labels, g = part_mesh(8)
    labels = labels.clone()
    labels[labels == 2] = 4  # part 2 is empty, part 4 exists: L = 4 non-empty parts
    cages = Cages.fit(verts, labels)
    randomize(cages.transform, g)
    moved = cages.transform_points(verts, labels) + 1e-3 * torch.randn(verts.shape, generator=g, dtype=F64)
    counts = torch.bincount(labels, minlength=5).double()
    assert torch.allclose(cages.vertex_weights, 1.0 / (4 * counts[labels]))
    reference = naive_cage_loss(moved, verts, labels, cages).item()
    assert cage_loss(moved, labels, cages).item() == pytest.approx(reference, rel=1e-10)
    # float32 keeps relative accuracy even though the loss is ~1e-6 (no cancellation)
    c32 = Cages.fit(verts.float(), labels)
    c32.load_state_dict({k: v.float() for k, v in cages.state_dict().items()})
    assert cage_loss(moved.float(), labels, c32).item() == pytest.approx(reference, rel=1e-4)


def test_cage_loss_gradcheck():
    verts, labels, g = part_mesh(9, n=24, parts=3)
    cages = Cages.fit(verts, labels, per_axis_scale=True)
    randomize(cages.transform, g)
    noise = 0.05 * torch.randn(verts.shape, generator=g, dtype=F64)
    x = (cages.transform_points(verts, labels) + noise).detach()
    x.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: cage_loss(v, labels, cages), (x,))

    class LossOfParameters(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.cages = cages

        def forward(self, v):
            return cage_loss(v, labels, self.cages, detach_cage=False)

    names = [f"cages.{n}" for n, _ in cages.named_parameters()]
    inputs = tuple(p.detach().clone().requires_grad_(True) for p in cages.parameters())
    wrapper = LossOfParameters()
    assert torch.autograd.gradcheck(
        lambda *ps: torch.func.functional_call(wrapper, dict(zip(names, ps)), (x.detach(),)), inputs)
    # detached (default): no gradient reaches the cage parameters
    cage_loss(x, labels, cages).backward()
    assert all(p.grad is None for p in cages.parameters())
    cage_loss(x, labels, cages, detach_cage=False).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in cages.parameters())


def test_cages_module_refit_and_errors():
    verts, labels, g = part_mesh(10)
    cages = Cages.fit(verts.float(), labels, rotation="axis_angle")
    names = [n for n, _ in cages.named_parameters()]
    assert names == ["transform.scale", "transform.rotation", "transform.translation"]
    assert cages.source_coefficients.shape == (200, 8) and cages.num_parts == 4
    randomize_f32 = torch.Generator().manual_seed(0)
    with torch.no_grad():
        cages.transform.translation.normal_(generator=randomize_f32)
    moved = cages.transform_points(verts.float(), labels)
    fresh = cages.refit(moved)
    assert fresh.transform.rotation_kind == "axis_angle" and fresh.center.dtype == torch.float32
    assert torch.allclose(fresh.transform.translation, torch.zeros(4, 3))
    assert cage_loss(moved, labels, fresh).item() == pytest.approx(0.0, abs=1e-10)
    assert torch.allclose(fresh.center, cages.transformed_boxes().center, atol=1e-5)
    with pytest.raises(PartsError, match="differ"):
        cage_loss(verts.float(), torch.zeros(200, dtype=torch.long), cages)
    with pytest.raises(ShapeError, match="rows"):
        cage_loss(verts.float()[:10], None, cages)
    with pytest.raises(ConfigError):
        CageTransform(2, rotation="quaternion")
    with pytest.raises(PartsError, match="orthonormal"):
        Cages(OrientedBox(torch.zeros(1, 3), 2 * torch.eye(3)[None], torch.ones(1, 3)), verts[:5].float(),
              torch.zeros(5, dtype=torch.long))

"""ComponentMotion (geometry/deform/components.py): translations of connected components.

The translations are the minimizer of a quadratic energy; the tests check it against a direct
minimization, the identities (no contacts: the anchors' mean offset; the source: zero), float64
gradcheck, and the two behaviours it exists for: separated pieces follow their cages, and a
leg lengthened about its centre stays on the body it touches.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geostyle_lab.geometry.deform import ComponentMotion, JacobianField, contact_pairs
from geostyle_lab.geometry.deform.components import ANCHOR_WEIGHT, closest_on_triangles


def box(center, size):
    """A closed box mesh (8 vertices, 12 faces) at ``center`` with side lengths ``size``."""
    c = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return c * np.asarray(size) + np.asarray(center), faces


def boxes(specs):
    verts, faces, labels = [], [], []
    for k, (center, size) in enumerate(specs):
        v, f = box(center, size)
        faces.append(f + sum(len(x) for x in verts))
        verts.append(v)
        labels.append(np.full(len(v), k))
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(labels)


def energy(t, x, anchors, motion, source):
    """The energy of the module docstring, written out directly (reference)."""
    labels = motion.labels.numpy()
    c = motion.num_components
    share = motion._weight.numpy() / ANCHOR_WEIGHT
    a = np.stack([(anchors - x)[labels == k].mean(0) for k in range(c)])
    e = sum(ANCHOR_WEIGHT * share[k] * np.sum((t[k] - a[k]) ** 2) for k in range(c))
    vertex, corners, w = motion.vertex.numpy(), motion.corners.numpy(), motion.corner_weights.numpy()
    if len(vertex):
        ca, cb = labels[vertex], labels[corners[:, 0]]
        per = {}
        for p, q in zip(ca, cb):
            per[(p, q)] = per.get((p, q), 0) + 1
        for i, js, ws, p, q in zip(vertex, corners, w, ca, cb):
            xj, sj = ws @ x[js], ws @ source[js]
            r = (x[i] + t[p] - xj - t[q]) - (source[i] - sj)
            e += np.sum(r**2) / per[(p, q)]
    return e


@pytest.mark.parametrize("seed", [0, 1])
def test_closest_on_triangles_matches_dense_search(seed):
    rng = np.random.default_rng(seed)
    n = 200
    a, b, c = (rng.standard_normal((n, 3)) for _ in range(3))
    p = 2 * rng.standard_normal((n, 3))
    bary = closest_on_triangles(p, a, b, c)
    assert np.allclose(bary.sum(1), 1) and (bary > -1e-12).all()
    got = np.linalg.norm(p - (bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c), axis=1)
    u, v = np.meshgrid(np.linspace(0, 1, 201), np.linspace(0, 1, 201))
    inside = (u + v) <= 1
    u, v = u[inside], v[inside]
    for k in range(n):
        pts = a[k] + u[:, None] * (b[k] - a[k]) + v[:, None] * (c[k] - a[k])
        best = np.linalg.norm(pts - p[k], axis=1).min()
        assert got[k] <= best + 1e-12 and got[k] > best - 0.02 * np.linalg.norm(b[k] - a[k])


def test_contact_pairs_only_between_components_and_within_tol():
    v, f, labels = boxes([((0, 0, 0), (1, 1, 1)), ((1.05, 0.2, 0), (1, 0.4, 0.4)), ((5, 0, 0), (1, 1, 1))])
    vertex, corners, w = contact_pairs(v, f, labels, tol=0.1)
    assert len(vertex) > 0
    assert (labels[vertex] != labels[corners[:, 0]]).all()
    assert (labels[corners] == labels[corners[:, :1]]).all()  # one triangle, one component
    point = np.einsum("pk,pkd->pd", w, v[corners])
    assert (np.linalg.norm(v[vertex] - point, axis=1) < 0.1).all()
    pairs = {tuple(sorted(x)) for x in zip(labels[vertex], labels[corners[:, 0]])}
    assert pairs == {(0, 1)}  # the far box touches nothing
    # the small box's corners lie 0.05 from the big box's face, far from any of its vertices
    assert np.allclose(np.linalg.norm(v[vertex] - point, axis=1)[labels[vertex] == 1], 0.05)
    assert len(contact_pairs(v, f, labels, tol=0.0)[0]) == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_translations_minimize_the_energy(seed):
    rng = np.random.default_rng(seed)
    v, f, labels = boxes([((0, 0, 0), (1, 1, 1)), ((1.02, 0.1, 0), (1, 0.5, 0.5)),
                          ((0, 1.01, 0), (0.5, 1, 0.5)), ((4, 0, 0), (1, 1, 1))])
    motion = ComponentMotion(v, f, labels, tol=0.1)
    assert motion.num_contacts > 0
    x = torch.as_tensor(v + 0.05 * rng.standard_normal(v.shape))
    anchors = torch.as_tensor(v + rng.standard_normal((1, 3)) + 0.1 * rng.standard_normal(v.shape))
    t = motion.translations(x, anchors).numpy()
    e0 = energy(t, x.numpy(), anchors.numpy(), motion, v)
    for _ in range(20):  # every perturbation raises the energy: t is the minimizer
        dt = 1e-3 * rng.standard_normal(t.shape)
        assert energy(t + dt, x.numpy(), anchors.numpy(), motion, v) > e0
    # the gradient of the energy vanishes at t (central differences)
    h = 1e-6
    for k in range(t.shape[0]):
        for d in range(3):
            tp, tm = t.copy(), t.copy()
            tp[k, d] += h
            tm[k, d] -= h
            grad = (energy(tp, x.numpy(), anchors.numpy(), motion, v) - energy(tm, x.numpy(), anchors.numpy(),
                                                                              motion, v)) / (2 * h)
            assert abs(grad) < 1e-6


def test_identities():
    v, f, labels = boxes([((0, 0, 0), (1, 1, 1)), ((1.02, 0, 0), (1, 1, 1)), ((4, 0, 0), (1, 1, 1))])
    motion = ComponentMotion(v, f, labels, tol=0.1)
    x = torch.as_tensor(v)
    # the source with anchors at the source: no translation at all
    assert torch.equal(motion.translations(x, x), torch.zeros(3, 3, dtype=x.dtype))
    # without contacts: exactly the mean offset to the anchors
    free = ComponentMotion(v, f, labels, tol=0.0)
    shift = torch.tensor([[1.0, 2.0, 3.0]], dtype=x.dtype)
    anchors = x + shift * torch.as_tensor(labels, dtype=x.dtype)[:, None]
    t = free.translations(x, anchors)
    assert torch.allclose(t, shift * torch.arange(3, dtype=x.dtype)[:, None], atol=1e-12)
    # touching boxes moved alike by their anchors move alike (rigidly, together)
    t = motion.translations(x, x + shift)
    assert torch.allclose(t, shift.expand(3, 3), atol=1e-10)


def test_gradcheck_float64():
    v, f, labels = boxes([((0, 0, 0), (1, 1, 1)), ((1.02, 0, 0), (1, 1, 1)), ((3, 0, 0), (1, 1, 1))])
    motion = ComponentMotion(v, f, labels, tol=0.1)
    gen = torch.Generator().manual_seed(0)
    noise = [torch.randn(v.shape, generator=gen, dtype=torch.float64) for _ in range(2)]
    x = (torch.as_tensor(v) + 0.01 * noise[0]).requires_grad_()
    a = (torch.as_tensor(v) + 0.1 * noise[1]).requires_grad_()
    assert torch.autograd.gradcheck(lambda p, q: motion.apply(p, q), (x, a))


def test_bad_shapes_are_refused():
    v, f, labels = boxes([((0, 0, 0), (1, 1, 1)), ((3, 0, 0), (1, 1, 1))])
    motion = ComponentMotion(v, f, labels, tol=0.1)
    with pytest.raises(Exception, match="positions and anchors"):
        motion.translations(torch.as_tensor(v), torch.as_tensor(v[:-1]))
    with pytest.raises(Exception, match=r"\(W, 3\)"):
        ComponentMotion(v[:, :2], f, labels, tol=0.1)


def test_separated_boxes_follow_their_anchors_through_the_field():
    """Boxes far apart whose target moves them apart: pinned they cannot move, with motion
    they reach the target exactly (identity Jacobians, anchors = target positions)."""
    v, f, labels = boxes([((0, 0, 0), (1, 1, 1)), ((3, 0, 0), (1, 1, 1)), ((0, 3, 0), (1, 1, 1))])
    target = v + np.array([[0, 0, 0], [1.5, 0, 0], [0, 1.5, 0]])[labels]
    pinned = JacobianField((v, f), dtype=torch.float64)
    moving = JacobianField((v, f), dtype=torch.float64, contact=0.02)
    anchors = torch.as_tensor(target)
    assert moving.motion is not None and moving.motion.num_contacts == 0
    assert np.allclose(pinned.vertices().detach().numpy(), v)
    assert np.allclose(moving.vertices(anchors=anchors).detach().numpy(), target, atol=1e-9)
    assert np.allclose(moving.vertices().detach().numpy(), v)  # no anchors: as pinned


def test_leg_lengthened_about_its_centre_stays_attached():
    """A leg box touching a body box from below, its Jacobians stretched 1.6x vertically: pinned,
    it grows about its own centre into the body; with motion its top stays on the body."""
    body_v, body_f = box((0, 0.5, 0), (2, 1, 1))
    leg_v, leg_f = box((0, -0.51, 0), (0.3, 1.0, 0.3))
    v = np.concatenate([body_v, leg_v])
    f = np.concatenate([body_f, leg_f + len(body_v)])
    stretch = torch.diag(torch.tensor([1.0, 1.6, 1.0], dtype=torch.float64))
    jac = torch.eye(3, dtype=torch.float64).repeat(len(f), 1, 1)
    jac[len(body_f):] = stretch
    anchors = torch.as_tensor(v)  # the cages leave everything in place; the Jacobians stretch the leg
    top = len(body_v) + np.flatnonzero(leg_v[:, 1] > leg_v[:, 1].mean())
    gap0 = v[top, 1].min() - v[: len(body_v), 1].min()
    pinned = JacobianField((v, f), dtype=torch.float64).integrate(jac).detach().numpy()
    moving = JacobianField((v, f), dtype=torch.float64, contact=0.02).integrate(jac, anchors=anchors)
    moving = moving.detach().numpy()
    assert pinned[top, 1].min() - v[: len(body_v), 1].min() > gap0 + 0.25  # grew into the body
    assert abs(moving[top, 1].min() - moving[: len(body_v), 1].min() - gap0) < 2e-3  # touching (μ > 0)
    assert np.abs(moving[: len(body_v)] - v[: len(body_v)]).max() < 0.05  # the body barely moves
    leg_len = moving[len(body_v):, 1].max() - moving[len(body_v):, 1].min()
    assert abs(leg_len - 1.6) < 1e-6  # the leg got longer, downward


def test_components_near_but_not_within_tol_have_no_contacts():
    """Candidate triangles within reach but no point within tol: no contacts, no error."""
    v, f, labels = boxes([((0, 0, 0), (1, 1, 1)), ((1.3, 0, 0), (1, 1, 1))])
    vertex, corners, w = contact_pairs(v, f, labels, tol=0.1)
    assert len(vertex) == 0 and corners.shape == (0, 3) and w.shape == (0, 3)


def test_stylizer_moves_each_component_after_its_cage():
    """In a run (cpu preset, automatic parts: one per box), a cage's translation moves its box's
    vertices by exactly that translation; the other box, touching nothing, stays. Pinned
    components (component_contact=None) cannot follow."""
    from geostyle_lab.config import preset
    from geostyle_lab.geometry.mesh import Mesh
    from geostyle_lab.guidance.oracle import OracleGuidance
    from geostyle_lab.run.stylizer import Stylizer

    v, f, labels = boxes([((0, 0, 0), (1, 1, 1)), ((3, 0, 0), (1, 1, 1))])
    mesh = Mesh(vertices=v, faces=f)
    shift = torch.tensor([0.1, -0.05, 0.02])
    for contact, moves in ((0.02, True), (None, False)):
        cfg = preset("cpu").override({"symmetry": "off", "component_contact": contact})
        st = Stylizer(cfg, mesh, OracleGuidance(v, f))
        assert st.cages.num_parts == 2 and "2 connected components" in st.parts_note
        part = int(st.vertex_labels[labels == 1][0])
        with torch.no_grad():
            bound = cfg.cages.cage_bounds[2]
            st.cages.transform.translation[part] = torch.atanh(shift / bound)
        moved = st.vertices().detach().double() - st.source_vertices.double()
        one, zero = moved[torch.as_tensor(labels == 1)], moved[torch.as_tensor(labels == 0)]
        assert torch.allclose(zero, torch.zeros_like(zero), atol=1e-5)
        expected = shift.double().expand_as(one) if moves else torch.zeros_like(one)
        assert torch.allclose(one, expected, atol=1e-5)


def test_vertex_contacts_when_triangle_candidates_would_be_too_many(monkeypatch):
    """Past MAX_CANDIDATES (meshes of long slivers) contacts join vertices only: each is a
    vertex of another component, closer than tol, given as a one-hot corner of one of its faces."""
    import geostyle_lab.geometry.deform.components as components

    v, f, labels = boxes([((0, 0, 0), (1, 1, 1)), ((1.02, 0, 0), (1, 1, 1)), ((5, 0, 0), (1, 1, 1))])
    monkeypatch.setattr(components, "MAX_CANDIDATES", 0)
    vertex, corners, w = contact_pairs(v, f, labels, tol=0.1)
    assert len(vertex) == 8  # the 4 facing corners of each of the two touching boxes
    assert np.allclose(w.sum(1), 1) and set(np.unique(w)) <= {0.0, 1.0}
    other = np.einsum("pk,pkd->pd", w, v[corners])
    assert np.allclose(np.linalg.norm(v[vertex] - other, axis=1), 0.02)
    assert (labels[vertex] != labels[corners[:, 0]]).all()

"""The rasterizer against a naive dense reference (all pixels x all faces), values and gradients."""

from __future__ import annotations

import math

import pytest
import torch
import trimesh

from geostyle_lab.errors import MeshError, ShapeError
from geostyle_lab.render import Fragments, Renderer, Views, rasterize
from geostyle_lab.render.search import SearchTuning, _merge_groups, _sort_keys
from geostyle_lab.render.shading import blend_weights, coverage, silhouette_alpha

H = W = 32


def _mesh(dtype=torch.float64):
    """A lumpy icosphere (general position: no symmetric ties) that fills the frame."""
    m = trimesh.creation.icosphere(subdivisions=1)
    g = torch.Generator().manual_seed(0)
    v = torch.tensor(m.vertices, dtype=torch.float64)
    v = v * (1 + 0.15 * torch.rand(v.shape[0], 1, generator=g, dtype=torch.float64))
    v = v * torch.tensor([1.0, 0.8, 0.9], dtype=torch.float64)
    return v.to(dtype), torch.tensor(m.faces)


def _views(dtype=torch.float64):
    return Views.from_angles([20.0, 200.0], [15.0, -25.0], distance=3.2, fov=40.0, dtype=dtype)


def dense_reference(screen, faces, height, width, *, blur_radius, faces_per_pixel, opaque, near=1e-2):
    """Naive soft rasterizer: every (pixel, face) pair, written out plainly.

    Returns dense ``(B, H, W, K)`` face ids (-1 empty), perspective-correct barycentrics
    ``(B, H, W, K, 3)``, depth, signed distance and facing, the K nearest by depth first.
    """
    r, k = blur_radius, faces_per_pixel
    nb = screen.shape[0]
    ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    p = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1).to(screen.dtype)  # (HW, 2)
    tri = screen[:, faces]  # (B, F, 3, 3)
    a2, z = tri[..., :2], tri[..., 2]  # (B, F, 3, 2), (B, F, 3)
    e1, e2 = a2[:, :, 1] - a2[:, :, 0], a2[:, :, 2] - a2[:, :, 0]
    area = e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]  # (B, F) twice the signed area
    longest2 = torch.stack([((a2[:, :, i] - a2[:, :, i - 1]) ** 2).sum(-1) for i in range(3)], -1).amax(-1)
    ok_face = (z > near).all(-1) & (area.abs() > 1e-6 + 1e-5 * longest2)  # not degenerate
    safe_area = torch.where(ok_face, area, torch.ones_like(area))
    q = a2[:, None] - p[None, :, None, None, :]  # corners minus pixel: (B, HW, F, 3, 2)
    # barycentric i = signed area of (p, corner i+1, corner i+2) / area
    lam = []
    for i in range(3):
        qa, qb = q[..., (i + 1) % 3, :], q[..., (i + 2) % 3, :]
        lam.append((qa[..., 0] * qb[..., 1] - qa[..., 1] * qb[..., 0]) / safe_area[:, None])
    lam = torch.stack(lam, -1)  # (B, HW, F, 3)
    inside = (lam >= 0).all(-1)
    # textbook point-segment distances
    dists = []
    for i in range(3):
        a, b = a2[:, :, (i + 1) % 3][:, None], a2[:, :, (i + 2) % 3][:, None]  # (B, 1, F, 2)
        ab = b - a
        t = (((p[None, :, None] - a) * ab).sum(-1) / (ab * ab).sum(-1)).clamp(0, 1)
        foot = a + t[..., None] * ab
        dists.append(((p[None, :, None] - foot) ** 2).sum(-1))
    d = torch.sqrt(torch.stack(dists, -1).amin(-1).clamp_min(1e-12))
    dist = torch.where(inside, -d, d)
    # search region: bounding box grown by r, and within r of every edge line
    lo, hi = a2.amin(2)[:, None], a2.amax(2)[:, None]  # (B, 1, F, 2)
    in_box = ((p[None, :, None] >= lo - r) & (p[None, :, None] <= hi + r)).all(-1)
    edge_len = torch.stack(
        [(a2[:, :, (i + 2) % 3] - a2[:, :, (i + 1) % 3]).norm(dim=-1) for i in range(3)], -1
    )
    line_dist = (
        lam * (area.abs()[..., None] / edge_len)[:, None]
    )  # distance to each edge line, positive inside
    cand = ok_face[:, None] & in_box & ((line_dist >= -r).all(-1) if r > 0 else inside)
    lam_c = lam.clamp_min(0)
    lam_c = lam_c / lam_c.sum(-1, keepdim=True)
    inv_z = (lam_c / z[:, None]).sum(-1)
    depth = 1 / inv_z
    if opaque:
        covering = cand & inside
        covered = covering.any(-1, keepdim=True)
        cand = torch.where(covered, covering, cand)
    key = torch.where(cand, depth, torch.full_like(depth, math.inf)).detach()
    order = torch.sort(key, dim=-1, stable=True).indices[..., :k]  # (B, HW, K)
    taken = torch.gather(cand, -1, order)

    def pick(x):
        if x.dim() == 3:
            x = x.expand(nb, p.shape[0], -1) if x.shape[1] == 1 else x
            return torch.gather(x, 2, order)
        return torch.gather(x, 2, order[..., None].expand(*order.shape, x.shape[-1]))

    bary = lam_c / z[:, None]
    bary = bary / bary.sum(-1, keepdim=True)
    face = torch.where(taken, order, torch.full_like(order, -1))
    facing = (-torch.sign(area))[:, None].expand(nb, p.shape[0], -1)
    shape = (nb, height, width, k)
    return {
        "face": face.view(shape),
        "bary": pick(bary).view(*shape, 3),
        "depth": pick(depth).view(shape),
        "dist": pick(dist).view(shape),
        "facing": pick(facing).view(shape),
        "count": cand.sum(-1).view(nb, height, width),
    }


def _to_fragments(ref, k) -> Fragments:
    """Pack a dense reference result into :class:`Fragments` (to shade it with the renderer)."""
    nb, h, w, _ = ref["face"].shape
    b, y, x, rank = (ref["face"] >= 0).nonzero(as_tuple=True)
    pid = b * h * w + y * w + x
    pixels, pixel = torch.unique(pid, return_inverse=True)
    sel = (b, y, x, rank)
    return Fragments(
        pixels=pixels,
        pixel=pixel,
        rank=rank,
        view=b,
        face=ref["face"][sel],
        bary=ref["bary"][sel],
        depth=ref["depth"][sel],
        dist=ref["dist"][sel],
        facing=ref["facing"][sel],
        faces_per_pixel=k,
        batch_size=nb,
        height=h,
        width=w,
    )


def _sorted_by_face(face, *values):
    """Sort each pixel's slots by face id (-1 last) so slot order (ties) does not matter."""
    key = torch.where(face >= 0, face, torch.full_like(face, 1 << 30))
    order = key.argsort(-1)
    out = [torch.gather(face, -1, order)]
    for v in values:
        idx = order if v.dim() == face.dim() else order[..., None].expand_as(v)
        out.append(torch.gather(v, -2 if v.dim() > face.dim() else -1, idx))
    return out


@pytest.mark.parametrize("opaque", [True, False])
@pytest.mark.parametrize("blur", [0.0, 1.5])
def test_fragments_match_dense_reference(opaque, blur):
    v, f = _mesh()
    views = _views()
    screen = views.project(v, H, W)
    k = 16
    ref = dense_reference(screen, f, H, W, blur_radius=blur, faces_per_pixel=k, opaque=opaque)
    assert int(ref["count"].max()) <= k  # every candidate kept: slot sets are comparable
    frags = rasterize(screen, f, H, W, blur_radius=blur, faces_per_pixel=k, opaque=opaque)
    mine = {n: frags.per_pixel(getattr(frags, n), -1 if n == "face" else 0.0) for n in ref if n != "count"}
    assert torch.equal((mine["face"] >= 0).sum(-1), ref["count"].clamp_max(k))
    got = _sorted_by_face(mine["face"], mine["depth"], mine["dist"], mine["facing"], mine["bary"])
    exp = _sorted_by_face(ref["face"], ref["depth"], ref["dist"], ref["facing"], ref["bary"])
    assert torch.equal(got[0], exp[0])
    valid = got[0] >= 0
    for a, b in zip(got[1:], exp[1:]):
        m = valid if a.dim() == valid.dim() else valid[..., None].expand_as(a)
        assert torch.allclose(a[m], b[m], atol=1e-9)
    # slots are sorted nearest first (ranked by float32 depth keys: ties within float32 rounding,
    # as where two faces meet at an edge through the pixel, may come in either order)
    d = torch.where(mine["face"] >= 0, mine["depth"], math.inf)
    assert (d[..., 1:] >= d[..., :-1] * (1 - 1e-6)).all()


def test_k_nearest_selection_matches_reference_depths():
    v, f = _mesh()
    screen = _views().project(v, H, W)
    ref = dense_reference(screen, f, H, W, blur_radius=1.5, faces_per_pixel=3, opaque=False)
    assert int(ref["count"].max()) > 3  # the selection matters
    frags = rasterize(screen, f, H, W, blur_radius=1.5, faces_per_pixel=3, opaque=False)
    assert frags.num_slots == 3
    mine = frags.per_pixel(frags.depth, math.inf)
    exp = torch.where(ref["face"] >= 0, ref["depth"], math.inf)
    assert torch.allclose(mine, exp, atol=1e-9)


def _entry_loss(frags_or_ref, table, nf):
    """A permutation-invariant loss over (pixel, face) entries with fixed random weights."""
    if isinstance(frags_or_ref, Fragments):
        fr = frags_or_ref
        pid, face = fr.pixels[fr.pixel], fr.face
        vals = fr.dist + 2 * fr.depth + fr.bary @ torch.tensor([0.3, -0.7, 1.1], dtype=fr.bary.dtype)
    else:
        ref = frags_or_ref
        b, y, x, k = (ref["face"] >= 0).nonzero(as_tuple=True)
        pid, face = b * H * W + y * W + x, ref["face"][b, y, x, k]
        sel = (b, y, x, k)
        c = torch.tensor([0.3, -0.7, 1.1], dtype=ref["bary"].dtype)
        vals = ref["dist"][sel] + 2 * ref["depth"][sel] + ref["bary"][sel] @ c
    return (table[pid * nf + face] * vals).sum()


@pytest.mark.parametrize("opaque", [True, False])
def test_vertex_gradients_match_dense_reference(opaque):
    v, f = _mesh()
    views = _views()
    table = torch.rand(
        2 * H * W * f.shape[0], generator=torch.Generator().manual_seed(5), dtype=torch.float64
    )
    grads = []
    for use_ref in (False, True):
        vv = v.clone().requires_grad_(True)
        screen = views.project(vv, H, W)
        if use_ref:
            out = dense_reference(screen, f, H, W, blur_radius=1.5, faces_per_pixel=16, opaque=opaque)
        else:
            out = rasterize(screen, f, H, W, blur_radius=1.5, faces_per_pixel=16, opaque=opaque)
        _entry_loss(out, table, f.shape[0]).backward()
        grads.append(vv.grad)
    assert grads[0].abs().sum() > 0
    assert torch.allclose(grads[0], grads[1], atol=1e-7, rtol=1e-6)


@pytest.mark.parametrize("mode", ["opaque", "softras"])
def test_renderer_matches_dense_reference(mode):
    """The whole render (values and vertex gradients) through the dense reference fragments."""
    v, f = _mesh()
    views = _views()
    renderer = Renderer(H, sigma=0.4, blur_radius=1.5, faces_per_pixel=16, mode=mode)
    weights = torch.rand(2, 8, H, W, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    outs, grads = [], []
    for use_ref in (False, True):
        vv = v.clone().requires_grad_(True)
        if use_ref:
            screen = views.project(vv, H, W)
            ref = dense_reference(
                screen, f, H, W, blur_radius=1.5, faces_per_pixel=16, opaque=mode == "opaque"
            )
            out = renderer.shade(_to_fragments(ref, 16), vv, f, views)
        else:
            out = renderer(vv, f, views)
        stacked = torch.cat([out["rgb"], out["alpha"], out["normals"], out["depth"]], 1)
        (weights * stacked).sum().backward()
        outs.append(stacked.detach())
        grads.append(vv.grad)
    assert torch.allclose(outs[0], outs[1], atol=1e-9)
    assert torch.allclose(grads[0], grads[1], atol=1e-7, rtol=1e-6)


def test_softras_alpha_is_the_probabilistic_union():
    """alpha = 1 - prod(1 - sigmoid(-d / sigma)) over every face within the blur radius."""
    v, f = _mesh()
    views = _views()
    screen = views.project(v, H, W)
    ref = dense_reference(screen, f, H, W, blur_radius=1.5, faces_per_pixel=64, opaque=False)
    miss = torch.where(ref["face"] >= 0, 1 - torch.sigmoid(-ref["dist"] / 0.4), 1.0).prod(-1)
    naive = 1 - miss
    out = Renderer(H, sigma=0.4, blur_radius=1.5, faces_per_pixel=64, mode="softras")(v, f, views)
    assert torch.allclose(out["alpha"][:, 0], naive, atol=1e-12)
    # opaque: pixels covered by a face are exactly opaque, the rest follow the one-sided profile
    out = Renderer(H, sigma=0.4, blur_radius=1.5, faces_per_pixel=64)(v, f, views)
    ref = dense_reference(screen, f, H, W, blur_radius=1.5, faces_per_pixel=64, opaque=True)
    one_sided = 2 * torch.sigmoid(-ref["dist"].clamp_min(0) / 0.4)
    naive = 1 - torch.where(ref["face"] >= 0, 1 - one_sided, 1.0).prod(-1)
    assert torch.allclose(out["alpha"][:, 0], naive, atol=1e-12)
    covered = ((ref["face"] >= 0) & (ref["dist"] <= 0)).any(-1)
    assert (out["alpha"][:, 0][covered] == 1).all()


def test_aggregation_formulas_on_hand_made_entries():
    # two pixels: entries (pixel 0: covered by the first), (pixel 1: two faces outside)
    dist = torch.tensor([-0.5, 0.3, 0.2, 1.0], dtype=torch.float64)
    depth = torch.tensor([2.0, 2.01, 3.0, 2.9], dtype=torch.float64)
    lengths, pixel = torch.tensor([2, 2]), torch.tensor([0, 0, 1, 1])
    s = 0.25
    d2 = torch.sigmoid(-dist / s)
    assert torch.allclose(coverage(dist, s, one_sided=False), d2)
    expected = 1 - torch.stack([(1 - d2[:2]).prod(), (1 - d2[2:]).prod()])
    assert torch.allclose(silhouette_alpha(dist, lengths, s, one_sided=False), expected)
    one = coverage(dist, s)
    assert torch.allclose(one, torch.where(dist > 0, 2 * torch.sigmoid(-dist / s), 1.0))
    alpha = silhouette_alpha(dist, lengths, s)
    assert float(alpha[0]) == 1.0 and torch.isclose(alpha[1], 1 - (1 - one[2]) * (1 - one[3]))
    w = blend_weights(depth, one, lengths, pixel, gamma=0.01)
    raw = one * torch.exp(-(depth - torch.tensor([2.0, 2.0, 2.9, 2.9], dtype=torch.float64)) / 0.01)
    norm = torch.stack([raw[:2].sum(), raw[:2].sum(), raw[2:].sum(), raw[2:].sum()])
    assert torch.allclose(w, raw / norm)
    hard = blend_weights(depth, coverage(dist, 0.0), lengths, pixel, gamma=0.01, hard=True)
    assert torch.equal(hard, torch.tensor([1.0, 0.0, 1.0, 0.0], dtype=torch.float64))


def test_segment_sum_index_add_path_matches_segment_reduce():
    from geostyle_lab.render.shading import segment_sum

    g = torch.Generator().manual_seed(4)
    lengths = torch.randint(1, 5, (30,), generator=g)
    index = torch.repeat_interleave(torch.arange(30), lengths)
    values = torch.randn(int(lengths.sum()), 3, generator=g, dtype=torch.float64, requires_grad=True)
    a, b = segment_sum(values, lengths), segment_sum(values, lengths, index)
    assert torch.allclose(a, b, atol=1e-12)
    assert torch.autograd.gradcheck(lambda x: segment_sum(x, lengths, index), (values,))


def test_fragment_values_gradcheck():
    """float64 gradcheck of barycentrics, distances and depths w.r.t. the projected vertices
    (the search is piecewise constant; gradcheck's steps do not change it)."""
    v, f = _mesh()
    screen = _views().project(v, 16, 16).detach()
    jitter = 0.01 * torch.rand(screen.shape, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    screen = (screen + jitter).requires_grad_(True)  # no pixel centre exactly on an edge

    def values(s):
        fr = rasterize(s, f, 16, 16, blur_radius=1.5, faces_per_pixel=16, opaque=False)
        return torch.cat([fr.bary.reshape(-1), fr.dist, fr.depth])

    assert torch.autograd.gradcheck(values, (screen,), eps=1e-6, atol=1e-5, fast_mode=True)


def test_memory_chunks_give_the_same_fragments():
    v, f = _mesh(torch.float32)
    screen = _views(torch.float32).project(v, H, W)
    a = rasterize(screen, f, H, W, blur_radius=1.5, faces_per_pixel=4)
    b = rasterize(screen, f, H, W, blur_radius=1.5, faces_per_pixel=4, max_slots=64, max_candidates=100)
    assert torch.equal(a.pixels, b.pixels)
    for name in ("face", "depth", "dist", "bary"):
        assert torch.equal(a.per_pixel(getattr(a, name)), b.per_pixel(getattr(b, name)))


def test_near_plane_and_degenerate_faces_are_dropped():
    v = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [2.0, 2.0, 1.0], [0.0, 0.0, -1.0]])
    screen = torch.cat([v[:, :2] * 8 + 8, v[:, 2:]], 1)[None]  # (1, 5, 3) pixels, depth
    faces = torch.tensor([[0, 1, 2], [0, 1, 1], [0, 3, 4], [1, 3, 2]])  # ok, degenerate, behind, ok
    frags = rasterize(screen, faces, 16, 16, blur_radius=1.0, faces_per_pixel=4)
    assert set(frags.face.tolist()) == {0, 3}
    assert torch.isfinite(frags.dist).all() and torch.isfinite(frags.bary).all()


@pytest.mark.parametrize("opaque", [True, False])
def test_dense_and_gathered_row_searches_agree(opaque):
    """The search runs over every row (invalid faces as empty windows) when most faces are valid,
    else over the gathered valid ones: the same fragments, bit for bit, with NaN, behind-camera
    and degenerate faces among them."""
    v, f = _mesh(torch.float32)
    screen = _views(torch.float32).project(v, H, W).clone()
    screen[0, 3] = float("nan")  # every face of vertex 3 in view 0 is invalid
    screen[1, 5, 2] = -1.0  # vertex 5 behind the camera in view 1
    screen[1, 7, :2] = screen[1, 8, :2]  # a collapsed edge: degenerate faces
    frags = {}
    for name, threshold in (("dense", 0.0), ("gathered", 1.01)):
        tuning = SearchTuning(dense_rows=threshold)
        frags[name] = rasterize(
            screen, f, H, W, blur_radius=1.5, faces_per_pixel=4, opaque=opaque, tuning=tuning
        )
    a, b = frags["dense"], frags["gathered"]
    for name in ("pixels", "pixel", "rank", "view", "face", "bary", "depth", "dist", "facing"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert torch.isfinite(a.bary).all() and a.face.numel() > 0
    bad = torch.isin(a.face[a.view == 0], torch.nonzero((f == 3).any(1)).squeeze(1))
    assert not bad.any()


@pytest.mark.parametrize("opaque", [True, False])
def test_search_split_by_views_gives_the_same_fragments(opaque):
    """Large meshes are searched a few views at a time: the fragments are those of one search."""
    v, f = _mesh(torch.float32)
    views = Views.from_angles([20.0, 200.0, 95.0], [15.0, -25.0, 40.0], distance=3.2, fov=40.0)
    screen = views.project(v, H, W)
    frags = {}
    for rows in (1, 10**9):  # one view per search, all views in one
        tuning = SearchTuning(search_rows=rows)
        frags[rows] = rasterize(
            screen, f, H, W, blur_radius=1.5, faces_per_pixel=4, opaque=opaque, tuning=tuning
        )
    a, b = frags[1], frags[10**9]
    for name in ("pixels", "pixel", "rank", "view", "face", "bary", "depth", "dist", "facing"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert set(a.view.tolist()) == {0, 1, 2}


@pytest.mark.parametrize("n, pixels, depths", [(70_000, 1 << 16, 1 << 31), (20_000, 1 << 16, 7),
                                                (30_000, 1 << 22, 1 << 31), (1, 4, 2), (2, 1, 1)])
def test_depth_key_sort_is_the_stable_sort(n, pixels, depths):
    """The CPU sort of the (pixel, depth) keys (packed with positions when they fit in 64 bits,
    else sorted then ties reordered) is torch's stable sort, ties included."""
    g = torch.Generator().manual_seed(n)
    key = (torch.randint(0, pixels, (n,), generator=g) << 32) | torch.randint(0, depths, (n,), generator=g)
    values, perm = _sort_keys(key)
    expected = torch.sort(key, stable=True)
    assert torch.equal(values, expected.values) and torch.equal(perm, expected.indices)


def test_window_group_merging():
    """Consecutive small window-size groups run as one window (masked where a window is smaller)
    while that adds few slots; the fragments are the same as group by group, bit for bit."""
    sizes = [1, 2, 3, 4]
    counts = [0] * 16
    counts[0 * 4 + 0] = 6000  # 1 x 1
    counts[1 * 4 + 1] = 10  # 2 x 2
    counts[1 * 4 + 2] = 10  # 2 x 3
    counts[2 * 4 + 0] = 9000  # 3 x 1
    counts[3 * 4 + 3] = 30  # 4 x 4
    assert list(_merge_groups(counts, sizes, merge_slots=16384)) == [
        (6000, 1, 1, False, False),  # alone: with the next group it would take 18,000 more slots
        (20, 2, 3, False, True),  # 2 x 2 and 2 x 3 in one 2 x 3 window, heights masked
        (9000, 3, 1, False, False),  # a 4 x 4 window for these would cost 117,000 more slots
        (30, 4, 4, True, True),
    ]
    v, f = _mesh(torch.float32)
    screen = _views(torch.float32).project(v, 48, 48)
    out = {}
    for slots in (0, 10**9):  # group by group (12 groups here); everything in one window
        tuning = SearchTuning(merge_slots=slots)
        out[slots] = rasterize(
            screen, f, 48, 48, blur_radius=2.5, faces_per_pixel=6, opaque=False, tuning=tuning
        )
    a, b = out[0], out[10**9]
    for name in ("pixels", "pixel", "rank", "view", "face", "bary", "depth", "dist", "facing"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_no_views_and_no_faces_give_empty_fragments():
    v, f = _mesh(torch.float32)
    full = _views(torch.float32).project(v, H, W)
    for screen, faces in ((full[:0], f), (full, f[:0])):  # no views; no faces
        frags = rasterize(screen, faces, H, W, blur_radius=1.0, faces_per_pixel=2)
        assert frags.pixels.numel() == 0 and frags.face.numel() == 0 and frags.bary.shape == (0, 3)


def test_bad_faces_raise():
    screen = torch.zeros(1, 3, 3)
    with pytest.raises(ShapeError, match=r"faces must be \(F, 3\) int64"):
        rasterize(screen, torch.zeros(2, 4, dtype=torch.long), 8, 8)
    with pytest.raises(MeshError, match="outside"):
        rasterize(screen, torch.tensor([[0, 1, 3]]), 8, 8)
    with pytest.raises(ShapeError, match="dtype"):
        rasterize(screen, torch.zeros(1, 3), 8, 8)

"""The invariants of the rasterizer's candidate search (geostyle_lab/render/search.py).

What decides which fragments come out: the candidate keys (pixel id and float32 depth packed in
one int64), the stable selection of each pixel's K smallest keys, the order the window tiling
produces the candidates in (which breaks depth ties), and the degenerate-face rule. None of the
tuning (slot and candidate bounds, window merging, view splitting, dense or gathered rows, CPU
fast paths) may change a bit of the result; these tests pin that down at each extreme, not the
tuning's values.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
import trimesh

from geostyle_lab.geometry.mesh import is_degenerate
from geostyle_lab.render import Views, rasterize
from geostyle_lab.render.search import (
    _DEPTH_BITS_MAX,
    _MIN_AREA,
    _MIN_ASPECT,
    SearchTuning,
    _drawable_faces,
    _key_pixel,
    _ladder_index,
    _merge_groups,
    _pack_key,
    _Pool,
    _row_chunks,
    _select,
    _sort_packed,
    _sort_then_order_ties,
    _unpack_key,
    _window_ladder,
    _window_offsets,
)

FIELDS = ("pixels", "pixel", "rank", "view", "face", "bary", "depth", "dist", "facing")


def _mesh(subdivisions=2):
    """A lumpy icosphere (general position) in float32, and three views that it fills."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    g = torch.Generator().manual_seed(1)
    v = torch.tensor(m.vertices, dtype=torch.float64)
    v = v * (1 + 0.15 * torch.rand(v.shape[0], 1, generator=g, dtype=torch.float64))
    views = Views.from_angles([20.0, 200.0, 95.0], [15.0, -25.0, 40.0], distance=3.2, fov=40.0)
    return v.float(), torch.tensor(m.faces), views


def _same(a, b):
    for name in FIELDS:
        assert torch.equal(getattr(a, name), getattr(b, name)), name


# --- keys ------------------------------------------------------------------------------------


def _all_float_bits(stride=4099):
    """Bit patterns of non-negative float32, +0 to +inf: every ``stride``-th and the edges."""
    edges = [0, 1, 2, 0x007FFFFF, 0x00800000, 0x00800001, 0x3F7FFFFF, 0x3F800000, 0x7F7FFFFF, 0x7F800000]
    return torch.cat(
        [torch.arange(0, 0x7F800000, stride, dtype=torch.int32), torch.tensor(edges, dtype=torch.int32)]
    )


def test_key_round_trip_over_the_full_range():
    """Every pixel id in [0, 2^31) with every non-negative float32 inverse depth (subnormals and
    +inf included) packs into a non-negative key and unpacks to the same pixel and the same bits."""
    bits = _all_float_bits()
    inv_z = bits.view(torch.float32)
    for pid_value in (0, 1, 2, 12345, 1 << 20, (1 << 31) - 1):
        pid = torch.full_like(bits, pid_value, dtype=torch.long)
        key = _pack_key(pid, inv_z)
        assert key.dtype == torch.int64 and (key >= 0).all()
        assert torch.equal(_key_pixel(key), pid)
        back_pid, back_z = _unpack_key(key)
        assert back_z.dtype == torch.float32
        assert torch.equal(back_pid, pid) and torch.equal(back_z.view(torch.int32), bits)
        assert torch.equal(_pack_key(back_pid, back_z), key)
    # the depth part fills 31 bits at most: the nearest possible candidate (+inf) keeps it >= 0
    assert int(_pack_key(torch.tensor([0]), torch.tensor([math.inf]))) == _DEPTH_BITS_MAX - 0x7F800000


def test_keys_sort_by_pixel_then_nearest_first():
    """Ascending keys are ascending (pixel id, depth) = (pixel id, -1/z), over the full range."""
    g = torch.Generator().manual_seed(3)
    bits = _all_float_bits(stride=65537)
    n = 20_000
    inv_z = bits[torch.randint(0, bits.shape[0], (n,), generator=g)].view(torch.float32)
    pid = torch.randint(0, 4, (n,), generator=g) * ((1 << 31) // 4)  # a few pixels, far apart
    key = _pack_key(pid, inv_z)
    a, b = torch.randint(0, n, (2, 200_000), generator=g)
    z = inv_z.double()
    before = (pid[a] < pid[b]) | ((pid[a] == pid[b]) & (z[a] > z[b]))
    assert torch.equal(key[a] < key[b], before)
    assert torch.equal(key[a] == key[b], (pid[a] == pid[b]) & (z[a] == z[b]))


def test_keys_rank_depths_in_float32():
    """The depth part is float32's whatever the input dtype: inverse depths within float32
    rounding of each other tie (the tie then goes to the earlier candidate)."""
    pid = torch.tensor([5, 5])
    inv_z = torch.tensor([0.5, 0.5 + 1e-12], dtype=torch.float64)
    key = _pack_key(pid, inv_z)
    assert key[0] == key[1] and torch.equal(key, _pack_key(pid, inv_z.float()))


# --- the CPU sorts ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "n, pixels, depths", [(5000, 1 << 12, 1 << 31), (5000, 1 << 12, 3), (2, 1, 1), (1, 1, 1)]
)
def test_both_cpu_sorts_are_the_stable_sort(n, pixels, depths):
    """The packed sort (keys and positions in one uint64) and the sort-then-order-ties fallback
    each give torch's stable sort, ties included, on any keys where the packing fits."""
    g = torch.Generator().manual_seed(n + depths)
    key = (torch.randint(0, pixels, (n,), generator=g) << 32) | torch.randint(0, depths, (n,), generator=g)
    expected = torch.sort(key, stable=True)
    kn = key.numpy()
    index_bits = (n - 1).bit_length()
    assert int(kn.max() >> 32).bit_length() + 31 + index_bits <= 64
    perm = _sort_packed(kn, index_bits)
    assert np.array_equal(perm, expected.indices.numpy())
    sk, perm = _sort_then_order_ties(kn)
    assert np.array_equal(sk, expected.values.numpy()) and np.array_equal(perm, expected.indices.numpy())


# --- selection -------------------------------------------------------------------------------


def _naive_select(key, row, k):
    """Per pixel, the k smallest keys, ties to the earlier candidate, sorted (pixel, key, input)."""
    order = sorted(range(len(key)), key=lambda i: (key[i], i))
    kept, count = [], {}
    for i in order:
        p = key[i] >> 32
        if count.get(p, 0) < k:
            kept.append((key[i], row[i], count.get(p, 0)))
            count[p] = count.get(p, 0) + 1
    return kept


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize("k", [1, 3, 50])
def test_select_keeps_the_k_smallest_keys_ties_to_the_first(k, fast):
    g = torch.Generator().manual_seed(k)
    n = 3000
    key = (torch.randint(0, 40, (n,), generator=g) << 32) | torch.randint(
        0, 6, (n,), generator=g
    )  # many ties
    row = torch.randperm(n, generator=g)
    got_key, got_row, rank, first = _select(key, row, k, fast)
    expected = _naive_select(key.tolist(), row.tolist(), k)
    assert list(zip(got_key.tolist(), got_row.tolist(), rank.tolist())) == expected
    assert torch.equal(first, rank == 0)


@pytest.mark.parametrize("limit", [0, 1, 7, 500, 10**9])
def test_pool_reductions_do_not_change_the_selection(limit):
    """Candidates added in batches and reduced to the K nearest whenever the pool outgrows
    ``limit``: the same selection as one over all of them (the selection is stable)."""
    g = torch.Generator().manual_seed(11)
    n, k = 4000, 3
    key = (torch.randint(0, 60, (n,), generator=g) << 32) | torch.randint(0, 5, (n,), generator=g)
    row = torch.arange(n)
    cuts = sorted(torch.randint(0, n, (12,), generator=g).tolist())
    pool = _Pool(k, limit, key.device)
    for lo, hi in zip([0, *cuts], [*cuts, n]):
        pool.add(key[lo:hi], row[lo:hi])
    once = _select(key, row, k)
    pooled = _select(*pool.cat(), k)
    assert all(torch.equal(a, b) for a, b in zip(once, pooled))


@pytest.mark.parametrize("opaque, tolerance", [(False, math.inf), (True, math.inf), (True, 0.05)])
def test_kept_fragments_are_a_prefix_of_the_nearest(opaque, tolerance):
    """With K faces per pixel, each pixel keeps the first K of what it keeps with many more: the
    K nearest by the key, in the same order, whatever K."""
    v, f, views = _mesh()
    screen = views.project(v, 40, 40)
    kw = dict(blur_radius=2.0, opaque=opaque, depth_tolerance=tolerance)
    full = rasterize(screen, f, 40, 40, faces_per_pixel=64, **kw)
    assert int(full.lengths.max()) > 4  # the selection matters
    for k in (1, 2, 4):
        part = rasterize(screen, f, 40, 40, faces_per_pixel=k, **kw)
        assert torch.equal(part.pixels, full.pixels)
        expected = torch.nonzero(full.rank < k).squeeze(1)
        for name in ("rank", "view", "face", "depth", "dist", "bary"):
            assert torch.equal(getattr(part, name), getattr(full, name)[expected]), (k, name)
    d = full.slots(full.depth, math.inf)  # (K', P) nearest first, to float32 rounding
    assert (d[1:] >= d[:-1] * (1 - 1e-6)).all()


@pytest.mark.parametrize("opaque", [True, False])
def test_fragments_do_not_depend_on_how_the_search_splits_its_work(opaque):
    """Slots per chunk, candidates held, window merging, views per search and dense or gathered
    rows, each at both extremes and all at once: bit for bit the same fragments."""
    v, f, views = _mesh()
    screen = views.project(v, 37, 45)
    kw = dict(blur_radius=2.5, faces_per_pixel=5, opaque=opaque, depth_tolerance=0.1)
    ref = rasterize(screen, f, 37, 45, **kw)
    variants = [
        dict(max_slots=1),
        dict(max_slots=97),
        dict(max_candidates=1),
        dict(max_candidates=333),
        dict(tuning=SearchTuning(merge_slots=0)),
        dict(tuning=SearchTuning(merge_slots=10**9)),
        dict(tuning=SearchTuning(search_rows=1)),
        dict(tuning=SearchTuning(dense_rows=0.0)),
        dict(tuning=SearchTuning(dense_rows=1.01)),
        dict(tuning=SearchTuning(cpu_fast_paths=False)),
        dict(max_slots=50, max_candidates=200, tuning=SearchTuning(0.0, 1, 10**9, False)),
    ]
    for extra in variants:
        _same(rasterize(screen, f, 37, 45, **kw, **extra), ref)


# --- window tiling ---------------------------------------------------------------------------


def test_window_ladder_covers_every_box_side():
    for limit in itertools.chain(range(1, 300), (511, 512, 513, 1024, 4097)):
        ladder = _window_ladder(limit)
        assert ladder[:3] == [1, 2, 3] and ladder == sorted(set(ladder)) and ladder[-1] >= limit
        assert all(b <= 1.5 * a for a, b in zip(ladder[3:], ladder[4:])) and ladder[3] == 4
        lut = _ladder_index(torch.tensor(ladder), limit)
        sides = torch.tensor(ladder)[lut[1:]]
        w = torch.arange(1, limit + 1)
        assert (sides >= w).all()  # a window holds its box ...
        assert (
            (lut[1:] == 0).logical_or(torch.tensor(ladder)[(lut[1:] - 1).clamp_min(0)] < w).all()
        )  # ... tightly


@pytest.mark.parametrize(
    "w, h, sw, sh", [(1, 1, 1, 1), (3, 2, 3, 2), (2, 3, 4, 6), (5, 1, 8, 3), (7, 7, 12, 8)]
)
def test_window_slots_run_row_major_through_the_box(w, h, sw, sh):
    """The unmasked slots of a w x h box in a larger sw x sh window are the box's pixels in
    row-major order (the candidates' order, which breaks ties, whatever the window size)."""
    width = 13
    dx, dy, fdx, fdy, offset = _window_offsets(sw, sh, width, torch.float32, torch.device("cpu"))
    inside = (dx < w) & (dy < h)
    base = 2 * width + 3
    got = (base + offset[inside]).tolist()
    assert got == [base + y * width + x for y in range(h) for x in range(w)]
    assert torch.equal(fdx, dx.float()) and torch.equal(fdy, dy.float())


def test_row_chunks_cover_the_rows_in_order():
    for start, rows, per_row, max_slots in [
        (0, 10, 4, 12),
        (5, 7, 100, 50),
        (3, 0, 1, 1),
        (0, 9, 1, 1 << 22),
    ]:
        parts = list(_row_chunks(start, rows, per_row, max_slots))
        covered = [i for p in parts for i in range(p.start, p.stop)]
        assert covered == list(range(start, start + rows))
        assert all((p.stop - p.start) * per_row <= max_slots or p.stop - p.start == 1 for p in parts)


@pytest.mark.parametrize("merge_slots", [0, 1000, 16384, 10**9])
def test_merged_windows_keep_the_group_order_and_hold_their_groups(merge_slots):
    sizes = [1, 2, 3, 4, 6]
    g = torch.Generator().manual_seed(merge_slots % 97)
    counts = (torch.randint(0, 400, (25,), generator=g) * (torch.rand(25, generator=g) < 0.6)).tolist()
    runs = list(_merge_groups(counts, sizes, merge_slots))
    assert sum(r[0] for r in runs) == sum(counts)
    groups = iter([(n, sizes[i // 5], sizes[i % 5]) for i, n in enumerate(counts) if n])
    for rows, sw, sh, mask_w, mask_h in runs:  # each run: consecutive groups, in order
        members, total = [], 0
        while total < rows:
            members.append(next(groups))
            total += members[-1][0]
        assert total == rows
        assert sw == max(m[1] for m in members) and sh == max(m[2] for m in members)
        # unmasked only where every window of the run fills it exactly
        assert mask_w == (sw > 3 or any(m[1] != sw for m in members))
        assert mask_h == (sh > 3 or any(m[2] != sh for m in members))
    if merge_slots == 0:
        assert len(runs) == sum(1 for n in counts if n)


# --- the degenerate-face rule ----------------------------------------------------------------


def _tri(*corners, z=(1.0, 1.0, 1.0)):
    x = torch.tensor([[c[0]] for c in corners], dtype=torch.float32)
    y = torch.tensor([[c[1]] for c in corners], dtype=torch.float32)
    return x, y, torch.tensor([[d] for d in z], dtype=torch.float32)


@pytest.mark.parametrize("length", [1.0, 30.0, 1000.0, 20000.0])
def test_slivers_are_dropped_at_any_size(length):
    """A sliver of base L and height t: twice its area L t against _MIN_AREA + _MIN_ASPECT L^2."""
    limit = (_MIN_AREA + _MIN_ASPECT * length**2) / length  # the height at the threshold
    for height, drawn in ((0.5 * limit, False), (2.0 * limit, True)):
        x, y, z = _tri((3.0, 4.0), (3.0 + length, 4.0), (3.0 + 0.4 * length, 4.0 + height))
        assert bool(_drawable_faces(x, y, z, near=1e-2)) is drawn, (length, height)
        twice_area = torch.tensor(length * height)
        assert (
            bool(is_degenerate(twice_area, torch.tensor(length**2), _MIN_ASPECT, floor=_MIN_AREA))
            is not drawn
        )


def test_small_well_shaped_faces_are_kept_down_to_the_floor():
    for side, drawn in ((2e-3, True), (5e-4, False)):  # twice the area: 4e-6 and 2.5e-7 px^2
        x, y, z = _tri((5.0, 5.0), (5.0 + side, 5.0), (5.0, 5.0 + side))
        assert bool(_drawable_faces(x, y, z, near=1e-2)) is drawn, side


def test_non_finite_and_near_faces_are_dropped():
    corners = ((0.0, 0.0), (10.0, 0.0), (0.0, 10.0))
    assert bool(_drawable_faces(*_tri(*corners), near=0.5))
    for bad in (math.nan, math.inf, -math.inf):
        for i in range(9):
            x, y, z = _tri(*corners)
            (x, y, z)[i // 3][i % 3] = bad
            assert not bool(_drawable_faces(x, y, z, near=0.5)), (bad, i)
    assert not bool(_drawable_faces(*_tri(*corners, z=(1.0, 0.5, 1.0)), near=0.5))  # on the near plane
    assert bool(_drawable_faces(*_tri(*corners, z=(1.0, 0.5001, 1.0)), near=0.5))


def test_rasterize_draws_exactly_the_drawable_faces():
    """Through the whole search: a face comes out iff the rule keeps it (blur large enough that
    every drawable face has candidates)."""
    tris = [
        ((2.0, 2.0), (9.0, 2.0), (2.0, 9.0)),  # ordinary
        ((12.0, 3.0), (20.0, 3.0), (16.0, 3.0 + 0.5e-5)),  # sliver: dropped
        ((12.0, 12.0), (20.0, 12.0), (16.0, 12.0 + 2e-4)),  # thin but above the rule: kept
        ((5.0, 15.0), (5.002, 15.0), (5.0, 15.002)),  # tiny, well shaped: kept
        ((14.0, 18.0), (14.0004, 18.0), (14.0, 18.0004)),  # below the floor: dropped
    ]
    screen = torch.tensor([[*c, 1.0 + 0.1 * i] for i, t in enumerate(tris) for c in t], dtype=torch.float32)[
        None
    ]
    faces = torch.arange(3 * len(tris)).view(-1, 3)
    expected = {i for i, t in enumerate(tris) if bool(_drawable_faces(*_tri(*t), near=1e-2))}
    assert expected == {0, 2, 3}
    for opaque in (True, False):
        frags = rasterize(screen, faces, 24, 24, blur_radius=1.5, faces_per_pixel=4, opaque=opaque)
        assert set(frags.face.tolist()) == expected

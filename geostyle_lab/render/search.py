"""The rasterizer's candidate search (pass 1 of :mod:`geostyle_lab.render.rasterizer`, no autograd):
for each pixel the faces whose blur-grown triangle reaches its centre, the ``K`` nearest kept.

How the work is split (:class:`SearchTuning`) changes speed and memory, never the fragments.
The invariants are tested in tests/render/test_search.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from geostyle_lab.geometry.mesh import is_degenerate

__all__ = ["SearchTuning"]


# A face whose float32 screen-space triangle is degenerate by mesh.is_degenerate's test (
# twice its area <= _MIN_AREA + _MIN_ASPECT * (longest edge)^2, in px^2) is dropped. The tolerance
# is float32's, not float64's DEGENERATE_EPS: below it, rounding can flip the area's sign. A face
# degenerate in 3D (mesh.degenerate_faces) projects to a degenerate screen triangle and is dropped.
_MIN_AREA = 1e-6
_MIN_ASPECT = 1e-5
# Candidate keys (see _pack_key): pixel id in the bits from _PIXEL_SHIFT up, the depth key (31 bits,
# _DEPTH_BITS_MAX minus the IEEE bits of the float32 inverse depth) below.
_PIXEL_SHIFT = 32
_DEPTH_BITS_MAX = 0x7FFFFFFF
# The defaults of SearchTuning (how the search splits its work; none of them changes the fragments).
# search every row (invalid ones as empty windows) rather than gather the valid ones when at least
# this fraction is valid: the same candidates either way, without the gathers
_DENSE_ROWS = 0.75
# views searched at once: as many as keep the views x faces rows under this (at least one view).
# Each pixel's candidates come from its own view only, so splitting by view gives the same
# fragments; smaller working sets stay in cache (BENCHMARKS.md, Renderer)
_SEARCH_ROWS = 96 * 1024
# consecutive window-size groups are evaluated as one window while that adds fewer slots than this
_MERGE_SLOTS = 16384


@dataclass(frozen=True)
class SearchTuning:
    """How the candidate search splits its work: speed and memory only, never the fragments.

    Every field can be changed without changing a bit of the output (tests/render/test_rasterizer.py and
    tests/render/test_renderer.py check each one against its other extreme):

    * ``dense_rows``: search every face row (invalid ones as empty windows) when at least this
      fraction is valid, else gather the valid rows first;
    * ``search_rows``: views searched at once, as many as keep views x faces under this (at least
      one view): each pixel's candidates come from its own view only;
    * ``merge_slots``: consecutive window-size groups run as one window while that adds fewer
      slots than this;
    * ``cpu_fast_paths``: on CPU, NumPy / ``index_add`` / ``scatter_reduce`` in place of the
      device-generic torch code that CUDA runs (``False``: the generic code runs on CPU too).
    """

    dense_rows: float = _DENSE_ROWS
    search_rows: int = _SEARCH_ROWS
    merge_slots: int = _MERGE_SLOTS
    cpu_fast_paths: bool = True


_DEFAULT_TUNING = SearchTuning()


def _fast_cpu(t: torch.Tensor, enabled: bool = True) -> bool:
    """Whether ``t`` takes the CPU fast paths (on CPU and ``enabled``: ``SearchTuning.cpu_fast_paths``)."""
    return enabled and t.device.type == "cpu"



def _nonzero(mask: torch.Tensor, fast: bool = True) -> torch.Tensor:
    """Indices ``(N,)`` int64 of the True entries of a 1-D bool ``mask`` (ascending).

    On CPU (``fast``) through NumPy, several times faster than ``torch.nonzero`` single-threaded;
    same result.
    """
    if _fast_cpu(mask, fast):
        return torch.from_numpy(np.flatnonzero(mask.contiguous().numpy()))
    return mask.nonzero().squeeze(1)


def _nonzero_divmod(mask: torch.Tensor, d: int, fast: bool = True):
    """``(flat, flat // d, flat % d)`` for the indices ``flat`` of the True entries of a 1-D bool
    ``mask`` (one NumPy pass on CPU)."""
    if _fast_cpu(mask, fast):
        flat = np.flatnonzero(mask.contiguous().numpy())
        q, m = np.divmod(flat, d)
        return torch.from_numpy(flat), torch.from_numpy(q), torch.from_numpy(m)
    flat = mask.nonzero().squeeze(1)
    q = torch.div(flat, d, rounding_mode="floor")
    return flat, q, flat - q * d


def _floordiv(a: torch.Tensor, d: int, fast: bool = True) -> torch.Tensor:
    """``a // d`` for non-negative int64 ``a`` and a positive int ``d`` (NumPy's fast path on CPU)."""
    if d == 1:
        return a
    if _fast_cpu(a, fast):
        return torch.from_numpy(a.numpy() // d)
    return torch.div(a, d, rounding_mode="floor")


def _argsort_small(keys: torch.Tensor, fast: bool = True) -> torch.Tensor:
    """Stable argsort of small non-negative int64 ``keys`` (NumPy's radix sort on CPU)."""
    if _fast_cpu(keys, fast) and (keys.numel() == 0 or int(keys.max()) < 1 << 15):
        return torch.from_numpy(np.argsort(keys.numpy().astype(np.int16), kind="stable").astype(np.int64))
    return torch.sort(keys, stable=True).indices


def _window_ladder(limit: int) -> list[int]:
    """The window sides a box side is rounded up to: ``1, 2, 3, 4, 6, 8, 12, 16, 24, ...``.

    Invariant: sorted, distinct, and the last is ``>= limit``, so every box side in
    ``[1, limit]`` has a ladder side at least as large (:func:`_ladder_index`); a box is then
    evaluated in a window at most 1.5 times wider and higher than itself (exact up to 4).
    """
    sizes = {1, 2, 3}  # exact small windows: the work is memory-bound, so slots matter more than batches
    s = 4
    while s < limit:
        sizes |= {s, s * 3 // 2}
        s *= 2
    sizes.add(s)
    return sorted(sizes)


def _ladder_index(ladder: torch.Tensor, limit: int) -> torch.Tensor:
    """``(limit + 1,)`` lookup table: box side ``w`` -> index of the smallest ladder side ``>= w``."""
    return torch.searchsorted(ladder, torch.arange(limit + 1, device=ladder.device))


@lru_cache(maxsize=256)
def _window_offsets(sw: int, sh: int, width: int, dtype: torch.dtype, device: torch.device):
    """Slot offsets of a ``sw x sh`` window, row-major: ``dx, dy`` (int64 and ``dtype``) and the
    pixel-id offsets ``dy * width + dx`` (cached: the same few windows come back every render).

    Invariant (the order of the candidates, which breaks depth ties): slot ``s`` is
    ``(dx, dy) = (s % sw, s // sw)``, so the slots of a ``w x h`` box (``dx < w``, ``dy < h``,
    the others masked) come in the box's own row-major order whatever ``sw >= w`` and
    ``sh >= h``; with ``w <= width`` their pixel ids ``base + offset`` are distinct and increasing.
    """
    dx = torch.arange(sw, device=device).repeat(sh)
    dy = torch.arange(sh, device=device).repeat_interleave(sw)
    return dx, dy, dx.to(dtype), dy.to(dtype), dy * width + dx


def _row_chunks(start: int, rows: int, slots_per_row: int, max_slots: int):
    """Slices of ``range(start, start + rows)``, in order, of at most ``max(1, max_slots //
    slots_per_row)`` rows each: consecutive, disjoint and covering, so chunking keeps the order
    of the rows (and of their candidates); a chunk exceeds ``max_slots`` only when one row does."""
    step = max(1, max_slots // slots_per_row)
    for lo in range(start, start + rows, step):
        yield slice(lo, min(lo + step, start + rows))


def _merge_groups(counts: list[int], sizes: list[int], merge_slots: int = _MERGE_SLOTS):
    """Runs of consecutive window-size groups evaluated as one window, as long as that adds fewer
    than ``merge_slots`` slots (a small group costs a few dozen kernels whatever its size).

    ``counts[i * len(sizes) + j]``: the rows of the ``sizes[i] x sizes[j]`` group, in the order the
    rows are sorted. Yields ``(rows, width, height, mask_w, mask_h)``; ``mask_*`` is False where
    every window of the run fills it (one group of an exact ladder size, up to 3). Merging keeps
    the candidates' order (it breaks depth ties): the rows stay in order, and each row's slots run
    row-major through its box whatever the window's size.
    """
    n_l = len(sizes)
    run = None
    for g, n in enumerate(counts):
        if n == 0:
            continue
        sw, sh = sizes[g // n_l], sizes[g % n_l]
        if run is not None and run.extra_slots(n, sw, sh) < merge_slots:
            run.add(n, sw, sh)
            continue
        if run is not None:
            yield run.window()
        run = _Run(n, sw, sh)
    if run is not None:
        yield run.window()


class _Run:
    """Consecutive window-size groups evaluated in one window (the largest width and height)."""

    def __init__(self, rows: int, width: int, height: int):
        self.rows, self.width, self.height = rows, width, height
        self.separate = rows * width * height  # slots if each group had its own window
        self.widths, self.heights = {width}, {height}

    def extra_slots(self, rows: int, width: int, height: int) -> int:
        """Slots that adding a group would cost beyond evaluating every group in its own window."""
        merged = (self.rows + rows) * max(self.width, width) * max(self.height, height)
        return merged - (self.separate + rows * width * height)

    def add(self, rows: int, width: int, height: int) -> None:
        self.rows += rows
        self.separate += rows * width * height
        self.width, self.height = max(self.width, width), max(self.height, height)
        self.widths.add(width)
        self.heights.add(height)

    def window(self):
        """``(rows, width, height, mask_w, mask_h)`` (see :func:`_merge_groups`)."""
        mask_w = self.width > 3 or len(self.widths) > 1
        mask_h = self.height > 3 or len(self.heights) > 1
        return self.rows, self.width, self.height, mask_w, mask_h


def _drawable_faces(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, near: float) -> torch.Tensor:
    """``(N,)`` bool: which screen triangles (corners ``x, y, z (3, N)``: pixels and camera depth)
    the rasterizer draws.

    Invariant (the degenerate-face rule of :func:`geostyle_lab.geometry.mesh.is_degenerate`,
    with float32's tolerance): a face is drawn iff its nine coordinates are finite,
    every corner lies beyond the near plane (``z > near``), and twice its screen area exceeds
    ``_MIN_AREA + _MIN_ASPECT * (longest edge)^2`` (px^2). Scale-free but for the floor: a sliver
    is dropped at any size, a small well-shaped triangle is kept.
    """
    (x0, x1, x2), (y0, y1, y2) = x.unbind(0), y.unbind(0)
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    e0 = (x0 - x2) ** 2 + (y0 - y2) ** 2
    e1 = (x1 - x0) ** 2 + (y1 - y0) ** 2
    e2 = (x2 - x1) ** 2 + (y2 - y1) ** 2
    edge2 = torch.maximum(torch.maximum(e0, e1), e2)
    degenerate = is_degenerate(area.abs(), edge2, _MIN_ASPECT, floor=_MIN_AREA)
    finite = torch.isfinite(x).all(0) & torch.isfinite(y).all(0) & torch.isfinite(z).all(0)
    return finite & (z.amin(0) > near) & ~degenerate


class _Search:
    """The no-grad candidate search over one batch of projected triangles.

    Triangles are stored structure-of-arrays: ``x, y, z`` are ``(3 corners, B*F)``.
    """

    def __init__(self, screen, faces, height, width, near, max_slots, tuning: SearchTuning = _DEFAULT_TUNING):
        self.h, self.w, self.hw = height, width, height * width
        self.nb, self.nf = screen.shape[0], faces.shape[0]
        self.max_slots = max_slots
        self.tuning = tuning
        self.fast = tuning.cpu_fast_paths
        self.device = screen.device
        cols = screen.permute(2, 0, 1).reshape(3, -1)  # (uvz, B*V)
        offset = torch.arange(self.nb, device=self.device)[:, None] * screen.shape[1]
        vidx = (faces.T.contiguous()[:, None, :] + offset).reshape(-1)  # (3*B*F,) corner, view, face
        self.x, self.y, self.z = (cols[i].index_select(0, vidx).view(3, -1) for i in range(3))
        (x0, x1, x2), (y0, y1, y2) = self.x.unbind(0), self.y.unbind(0)
        self.xmin = torch.minimum(torch.minimum(x0, x1), x2)
        self.xmax = torch.maximum(torch.maximum(x0, x1), x2)
        self.ymin = torch.minimum(torch.minimum(y0, y1), y2)
        self.ymax = torch.maximum(torch.maximum(y0, y1), y2)
        self.valid = _drawable_faces(self.x, self.y, self.z, near)
        self.num_valid = int(self.valid.sum())
        self.inv_z = self.z.reciprocal()  # (3, B*F) inverse corner depths (affine in screen space)
        ladder = _window_ladder(max(height, width))
        self.sizes = ladder
        self.ladder = torch.tensor(ladder, device=self.device)
        self.lut = _ladder_index(self.ladder, max(height, width))

    def rows(self) -> torch.Tensor:
        """The rows to search: all of them (in order) when most are valid, so that nothing needs
        gathering (the invalid ones get empty windows in :meth:`boxes`), else the valid ones."""
        n = self.valid.shape[0]
        if self.num_valid >= self.tuning.dense_rows * n:
            return torch.arange(n, device=self.device)
        return _nonzero(self.valid, self.fast)

    def boxes(self, r: float, rows: torch.Tensor):
        """Pixel windows ``(x0, y0, w, h)`` of ``rows``: bounding boxes grown by ``r``, clipped;
        empty (``w = h = 0`` at the origin) for invalid rows."""
        every = rows.shape[0] == self.valid.shape[0]  # all rows, in order: no gathers

        def take(t):
            return t if every else t.index_select(0, rows)

        x0 = torch.ceil(take(self.xmin) - r).clamp_(0, self.w)
        x1 = torch.floor(take(self.xmax) + r).clamp_(-1, self.w - 1)
        y0 = torch.ceil(take(self.ymin) - r).clamp_(0, self.h)
        y1 = torch.floor(take(self.ymax) + r).clamp_(-1, self.h - 1)
        box = x0, y0, (x1 - x0 + 1).clamp_min(0), (y1 - y0 + 1).clamp_min(0)
        if every and self.num_valid < rows.shape[0]:  # invalid rows (maybe NaN): empty windows
            invalid = ~self.valid
            for t in box:
                t.masked_fill_(invalid, 0)
        return box

    def setup(self, rows: torch.Tensor, r: float) -> dict:
        """Windows and edge coefficients of ``rows`` (indices into B*F) for blur radius ``r``.

        Barycentrics relative to the window origin: ``l_i = A_i dx + B_i dy + C_i``, with (j, k)
        the corners after i; ``coef (9, R)`` stacks A, B, C.
        """
        x0, y0, bw, bh = self.boxes(r, rows)
        every = rows.shape[0] == self.valid.shape[0]  # all rows, in order: no gathers
        xr = [(c if every else c.index_select(0, rows)) - x0 for c in self.x.unbind(0)]
        yr = [(c if every else c.index_select(0, rows)) - y0 for c in self.y.unbind(0)]
        coef = xr[0].new_empty(9, rows.shape[0])
        for i in range(3):
            j, k = (i + 1) % 3, (i + 2) % 3
            torch.mul(xr[j], yr[k], out=coef[6 + i]).sub_(xr[k] * yr[j])  # C_i before the scaling
        inv_area = coef[6:9].sum(0).reciprocal_()  # the three sum to twice the signed area
        coef[6:9].mul_(inv_area)
        for i in range(3):
            j, k = (i + 1) % 3, (i + 2) % 3
            torch.sub(yr[j], yr[k], out=coef[i]).mul_(inv_area)
            torch.sub(xr[k], xr[j], out=coef[3 + i]).mul_(inv_area)
        return {"rows": rows, "x0": x0, "y0": y0, "w": bw.long(), "h": bh.long(), "coef": coef}

    def regrow(self, st: dict, sub: torch.Tensor, r: float, boxes=None) -> dict:
        """The setup of the rows ``st["rows"][sub]`` for another blur radius (shifted coefficients);
        ``boxes``: their :meth:`boxes` for ``r`` when already computed."""
        rows = st["rows"].index_select(0, sub)
        x0, y0, bw, bh = self.boxes(r, rows) if boxes is None else boxes
        coef = st["coef"].index_select(1, sub)
        a, b = coef[0:3], coef[3:6]
        shift_x, shift_y = x0 - st["x0"].index_select(0, sub), y0 - st["y0"].index_select(0, sub)
        c = coef[6:9] + a * shift_x + b * shift_y  # same barycentrics, new window origin
        return {
            "rows": rows,
            "x0": x0,
            "y0": y0,
            "w": bw.long(),
            "h": bh.long(),
            "coef": torch.cat([a, b, c]),
        }

    def candidates(self, st: dict, r: float, pixel_ok: torch.Tensor | None = None):
        """Yield chunks ``(pid, lam, row)`` of the candidate (pixel, face) pairs of a setup:
        pixel ids, barycentrics ``(3, n)`` (unclipped) and rows; :meth:`inverse_depth` turns the
        last two into depths (once per batch of chunks, not per chunk).

        A candidate pixel lies in the window and within ``r`` of every edge line (inside the
        face when ``r = 0``); ``pixel_ok (B*H*W,)`` bool restricts the pixels (None: all).
        """
        rows, bw, bh = st["rows"], st["w"], st["h"]
        coef = st["coef"]
        if r > 0:  # distance to edge line i = -l_i * |area| / |edge i| = -l_i / |(A_i, B_i)|
            coef = torch.cat([coef, -(r * torch.sqrt(coef[0:3] ** 2 + coef[3:6] ** 2))])  # minus, see _window
        view = _floordiv(rows, self.nf, self.fast)
        base = view * self.hw + st["y0"].long() * self.w + st["x0"].long()
        n_l = self.ladder.shape[0]
        bucket = self.lut.index_select(0, bw) * n_l + self.lut.index_select(0, bh)
        bucket = torch.where((bw > 0) & (bh > 0), bucket, n_l * n_l)  # empty windows: a bucket of their own
        # group the rows by window size once: each group is a slice of the sorted order
        counts = torch.bincount(bucket, minlength=n_l * n_l + 1)[: n_l * n_l].tolist()
        # the empty windows (sorted last) need nothing
        order = _argsort_small(bucket, self.fast)[: sum(counts)]
        coef, base = coef.index_select(1, order), base.index_select(0, order)
        rows, bw, bh = rows.index_select(0, order), bw.index_select(0, order), bh.index_select(0, order)
        start = 0
        for n, sw, sh, mask_w, mask_h in _merge_groups(counts, self.sizes, self.tuning.merge_slots):
            for part in _row_chunks(start, n, sw * sh, self.max_slots):
                yield self._window(
                    coef[:, part], base[part], bw[part], bh[part], sw, sh, r, pixel_ok, rows[part], mask_w,
                    mask_h,
                )  # fmt: skip
            start += n

    def _window(self, c, base, w, h, sw, sh, r, pixel_ok, rows, mask_w, mask_h):
        """Candidates of the rows of one run of window-size groups: coefficients ``c``, window
        corner pixel ids ``base``, window sizes ``w, h``, all sliced to the run, evaluated in a
        ``sw x sh`` window; ``mask_w`` / ``mask_h``: whether some window of the run is narrower /
        lower than that."""
        dx, dy, fdx, fdy, offset = _window_offsets(sw, sh, self.w, c.dtype, self.device)
        # A, B, C and (r > 0) minus the distance thresholds, each (3, R, 1)
        a, b, cc, *neg_thr = c.view(-1, 3, c.shape[1], 1).unbind(0)
        lam = torch.addcmul(cc, a, fdx)  # (3, R, S)
        lam.addcmul_(b, fdy)
        k = lam >= neg_thr[0] if r > 0 else lam >= 0
        keep = k[0] & k[1] & k[2]  # (R, S); far faster than k.all(0)
        # window slots beyond the (image-clipped) box: a face that leaves the frame can pass the
        # inside test there, and its pixel id would wrap to the next row or past the last pixel
        if mask_w:
            keep &= dx < w[:, None]
        if mask_h:
            keep &= dy < h[:, None]
        if sw * sh == 1:
            flat = r_i = _nonzero(keep.view(-1), self.fast)
            pid = base.index_select(0, r_i)
        else:
            flat, r_i, s_i = _nonzero_divmod(keep.view(-1), sw * sh, self.fast)
            pid = base.index_select(0, r_i) + offset.index_select(0, s_i)
        if pixel_ok is not None:
            ok = _nonzero(pixel_ok.index_select(0, pid), self.fast)
            flat, r_i, pid = flat.index_select(0, ok), r_i.index_select(0, ok), pid.index_select(0, ok)
        return pid, lam.view(3, -1).index_select(1, flat), rows.index_select(0, r_i)

    def inverse_depth(self, lam: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
        """``(n,)`` inverse depths of candidates from their barycentrics ``lam (3, n)``, clipped
        here (in place), and ``row (n,)``: ``1/z`` is affine in screen space."""
        lam = lam.clamp_min_(0)
        return (lam * self.inv_z.index_select(1, row)).sum(0) / lam.sum(0)


def _pack_key(pid: torch.Tensor, inv_z: torch.Tensor) -> torch.Tensor:
    """Candidate keys ``(N,)`` int64 from pixel ids ``pid`` and inverse depths ``inv_z``.

    Layout: ``pid << _PIXEL_SHIFT | (_DEPTH_BITS_MAX - bits(float32(inv_z)))``. Invariants, for
    ``0 <= pid < 2**31`` and ``inv_z`` a non-negative float32 (``+0`` to ``+inf``, subnormals
    included: every candidate's, since its clipped barycentrics and corner depths are positive):

    * the depth part is in ``[0, 2**31)`` (non-negative float32 bits are at most ``0x7F800000``),
      so keys are non-negative and the pixel id is ``key >> _PIXEL_SHIFT``;
    * ascending keys are ascending ``(pid, depth)``: IEEE bits of non-negative floats are
      monotone, so a larger ``1/z`` (a nearer candidate) gets a smaller depth part;
    * :func:`_unpack_key` gives ``pid`` and the float32 ``inv_z`` back bit for bit.

    The depth keeps float32's rounding whatever the screen's dtype: candidates within float32
    rounding of each other tie, and ties go to the earlier candidate (:func:`_select`).
    """
    bits = inv_z.float().view(torch.int32).long()
    return (pid << _PIXEL_SHIFT) | (_DEPTH_BITS_MAX - bits)


def _key_pixel(key: torch.Tensor) -> torch.Tensor:
    """The pixel ids of keys from :func:`_pack_key`."""
    return key >> _PIXEL_SHIFT


def _unpack_key(key: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(pid, inv_z)``, int64 and float32, of keys from :func:`_pack_key` (its exact inverse)."""
    inv_z = (_DEPTH_BITS_MAX - (key & 0xFFFFFFFF)).int().view(torch.float32)
    return _key_pixel(key), inv_z


def _sort_keys(key: torch.Tensor, fast: bool = True):
    """``torch.sort(key, stable=True)`` of non-negative keys (:func:`_pack_key`): the values and
    the permutation, ties in input order. On CPU (``fast``) through NumPy's vectorized sort,
    several times faster single-threaded: :func:`_sort_packed` when the keys and their positions
    fit in 64 bits, else :func:`_sort_then_order_ties`."""
    n = key.shape[0]
    if not _fast_cpu(key, fast) or n < 2 or n > 1 << 31:
        return torch.sort(key, stable=True)
    kn = key.numpy()
    pid_bits = int(kn.max() >> _PIXEL_SHIFT).bit_length()
    index_bits = (n - 1).bit_length()
    if pid_bits + 31 + index_bits <= 64:
        perm = _sort_packed(kn, index_bits)
        return torch.from_numpy(kn[perm]), torch.from_numpy(perm)
    sk, perm = _sort_then_order_ties(kn)
    return torch.from_numpy(sk), torch.from_numpy(perm)


def _sort_packed(kn: np.ndarray, index_bits: int) -> np.ndarray:
    """The stable sort permutation of keys ``kn`` (:func:`_pack_key`), by one plain value sort.

    Invariant: ``pid << (31 + index_bits) | depth << index_bits | position`` is an order-preserving
    injection of ``(key, position)`` into uint64 when the pixel ids have at most
    ``64 - 31 - index_bits`` bits and ``len(kn) <= 2**index_bits``; sorting it orders the keys
    and breaks ties by input position, which is the stable order.
    """
    shift = np.uint64(index_bits)
    packed = ((kn >> _PIXEL_SHIFT).astype(np.uint64) << np.uint64(31 + index_bits)) | (
        (kn & _DEPTH_BITS_MAX).astype(np.uint64) << shift
    )
    packed |= np.arange(kn.shape[0], dtype=np.uint64)
    packed.sort()  # ties broken by position: the stable order
    return (packed & np.uint64((1 << index_bits) - 1)).astype(np.int64)


def _sort_then_order_ties(kn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(sorted keys, stable permutation)`` of ``kn``: an unstable sort, then each run of equal
    keys' positions put back in ascending order (what a stable sort gives)."""
    n = kn.shape[0]
    perm = np.argsort(kn)
    sk = kn[perm]
    eq = sk[1:] == sk[:-1]
    if eq.any():  # runs of equal keys: order them by input position, as a stable sort does
        tied = np.zeros(n, dtype=bool)
        tied[1:] = eq
        tied[:-1] |= eq
        idx = np.flatnonzero(tied)
        run = np.cumsum(~eq)[idx - 1]  # run id of each sorted position (idx 0 only if tied: run 0)
        run[idx == 0] = 0
        perm[idx] = np.sort(run * n + perm[idx]) % n
    return sk, perm


def _ranks_in_runs(pid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(first, rank)`` of sorted pixel ids ``pid (N,)``: whether each entry starts its pixel's
    run, and its position within the run (0, 1, ... from the run's start)."""
    first = torch.ones_like(pid, dtype=torch.bool)
    first[1:] = pid[1:] != pid[:-1]
    pos = torch.arange(pid.shape[0], device=pid.device)
    rank = pos - torch.where(first, pos, 0).cummax(0).values
    return first, rank


def _select(key: torch.Tensor, row: torch.Tensor, k: int, fast: bool = True):
    """Sort candidates by key and keep the ``k`` nearest of each pixel: ``(key, row, rank, first)``.

    Invariant (which fragments come out): the kept candidates of a pixel are its ``k`` smallest
    keys (:func:`_pack_key`: nearest float32 depth first), ties going to the candidate that came
    first; they come out sorted by (pixel, key, input order), ``rank`` 0 the nearest. Since the
    sort is stable, selecting from a concatenation of earlier selections (:class:`_Pool`) keeps
    the same candidates as one selection over all of them: the result depends on the order of the
    candidates (:meth:`_Search.candidates`), not on how they were batched.
    """
    key, perm = _sort_keys(key, fast)
    row = row.index_select(0, perm)
    first, rank = _ranks_in_runs(_key_pixel(key))
    keep = _nonzero(rank < k, fast)
    return (
        key.index_select(0, keep),
        row.index_select(0, keep),
        rank.index_select(0, keep),
        first.index_select(0, keep),
    )


class _Pool:
    """Accumulates candidate keys, reducing them to the K nearest per pixel when they grow large
    (the same candidates in the end whatever ``limit``: see :func:`_select`)."""

    def __init__(self, k: int, limit: int, device, fast: bool = True):
        self.k, self.limit, self.device, self.fast = k, limit, device, fast
        self.keys: list[torch.Tensor] = []
        self.rows: list[torch.Tensor] = []
        self.count = 0

    def add(self, key: torch.Tensor, row: torch.Tensor) -> None:
        self.keys.append(key)
        self.rows.append(row)
        self.count += key.shape[0]
        if self.count > self.limit and len(self.keys) > 1:
            key, row, _, _ = _select(*self.cat(), self.k, self.fast)
            self.keys, self.rows, self.count = [key], [row], key.shape[0]

    def cat(self):
        if not self.keys:
            empty = torch.zeros(0, dtype=torch.long, device=self.device)
            return empty, empty
        return torch.cat(self.keys), torch.cat(self.rows)


class _Pending:
    """Candidate chunks ``(pid, lam, row)`` of a pass (see :meth:`_Search.candidates`),
    concatenated once ``limit`` of them (or the pass) is done: the per-candidate work then runs
    on a few large tensors, not per chunk. :meth:`take` returns ``(pid, inv_z, row)``."""

    def __init__(self, search: _Search, limit: int):
        self.search, self.limit, self.parts, self.count = search, limit, [], 0

    def add(self, *chunk: torch.Tensor) -> bool:
        """Keep a chunk; True when the pending candidates should be taken now."""
        self.parts.append(chunk)
        self.count += chunk[0].shape[0]
        return self.count > self.limit

    def take(self):
        parts, self.parts, self.count = self.parts, [], 0
        if len(parts) == 1:
            pid, lam, row = parts[0]
        else:
            pid, lam, row = zip(*parts)
            pid, lam, row = torch.cat(pid), torch.cat(lam, 1), torch.cat(row)
        return pid, self.search.inverse_depth(lam, row), row


@torch.no_grad()
def _search(
    screen, faces, height, width, r, k, opaque, depth_tolerance, near, max_slots, max_candidates,
    tuning: SearchTuning = _DEFAULT_TUNING,
):  # fmt: skip
    """Return the kept (pixel id, rank, first-of-pixel flag, view, face) of every (pixel, k) slot."""
    s = _Search(screen, faces, height, width, near, max_slots, tuning)
    fast = s.fast
    rows_all = s.rows()
    pool = _Pool(k, max_candidates, s.device, fast)
    pixel_ok = None
    if opaque or r == 0:
        # pass 1: faces covering pixel centres; covered pixels keep only these
        inv_zbuf = torch.zeros(s.nb * s.hw, dtype=screen.dtype, device=s.device)
        cull = math.isfinite(depth_tolerance) and k > 1
        pending, flushes = _Pending(s, max_candidates), 0

        def flush():
            pid, inv_z, row = pending.take()
            inv_zbuf.scatter_reduce_(0, pid, inv_z, "amax")
            if cull:  # against the buffer so far (an upper bound of the final depth): bounded memory
                pid, inv_z, row = _cull(pid, inv_z, row, inv_zbuf, depth_tolerance, fast)
            pool.add(_pack_key(pid, inv_z), row)

        st = s.setup(rows_all, 0.0)
        for chunk in s.candidates(st, 0.0):
            if pending.add(*chunk):
                flush()
                flushes += 1
        if pending.parts:
            flush()
            flushes += 1
        if cull and flushes > 1:  # earlier flushes culled against a partial buffer: once more
            key, row = pool.cat()
            pid, inv_z = _unpack_key(key)
            pid, inv_z, row = _cull(pid, inv_z, row, inv_zbuf, depth_tolerance, fast)
            pool = _Pool(k, max_candidates, s.device, fast)
            pool.add(_pack_key(pid, inv_z), row)
        if r > 0:
            # pass 2: faces whose grown box reaches an uncovered pixel, at uncovered pixels only
            pixel_ok = inv_zbuf == 0
            boxes = s.boxes(r, rows_all)
            reach = _nonzero(_reaches(s, rows_all, boxes, pixel_ok), fast)
            st = s.regrow(st, reach, r, tuple(t.index_select(0, reach) for t in boxes))
    elif r > 0:
        st = s.setup(rows_all, r)
    if r > 0:
        pending = _Pending(s, max_candidates)
        for chunk in s.candidates(st, r, pixel_ok):
            if pending.add(*chunk):
                pid, inv_z, row = pending.take()
                pool.add(_pack_key(pid, inv_z), row)
        if pending.parts:
            pid, inv_z, row = pending.take()
            pool.add(_pack_key(pid, inv_z), row)
    key, row, rank, first = _select(*pool.cat(), k, fast)
    b = _floordiv(row, s.nf, fast)
    return _key_pixel(key), rank, first, b, row - b * s.nf


def _cull(pid, inv_z, row, inv_zbuf, depth_tolerance, fast: bool = True):
    """Keep the candidates within ``depth_tolerance`` of the nearest covering depth of their pixel."""
    near_z = inv_zbuf.index_select(0, pid).float()  # float32 like the depth keys, so z_0 itself stays
    keep = _nonzero(inv_z.float() >= near_z / (1 + depth_tolerance * near_z), fast)  # z <= z_0 + tol
    return pid.index_select(0, keep), inv_z.index_select(0, keep), row.index_select(0, keep)


def _reaches(s: _Search, rows: torch.Tensor, boxes, pixel_ok: torch.Tensor) -> torch.Tensor:
    """Which ``rows`` have a grown box (``boxes``, from :meth:`_Search.boxes`) containing a pixel
    flagged in ``pixel_ok`` (integral image)."""
    x0, y0, bw, bh = boxes
    stride = s.w + 1
    table = torch.zeros(s.nb, s.h + 1, stride, dtype=torch.int32, device=s.device)
    table[:, 1:, 1:] = pixel_ok.view(s.nb, s.h, s.w).int().cumsum(1).cumsum(2)
    # table ids of the box corners (y0, x0), (y0, x1), (y1, x0), (y1, x1); an empty box counts 0
    corner = torch.empty(4, rows.shape[0], dtype=torch.long, device=s.device)
    view_base = _floordiv(rows, s.nf, s.fast) * ((s.h + 1) * stride)
    torch.add(view_base, y0.long() * stride, out=corner[0]).add_(x0.long())
    torch.add(corner[0], bw.long(), out=corner[1])
    torch.add(corner[0:2], (bh.long() * stride)[None], out=corner[2:4])
    at = table.view(-1).index_select(0, corner.view(-1)).view(4, -1)
    return at[3] - at[1] - at[2] + at[0] > 0



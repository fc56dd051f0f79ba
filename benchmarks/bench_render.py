"""Speed and memory of the differentiable renderer (:class:`geostyle_lab.render.Renderer`).

Cases: 4 views (``sample_views`` seed 0) at 128^2 and 512^2 of icospheres with 5,120, 20,480,
81,920 and 327,680 faces (subdivisions 4-7), default settings (soft, opaque mode, clay shading);
forward and backward (of ``rgb.mean() + alpha.mean()``) times, median of the repeats, and peak
memory on one more, untimed, run (CUDA: ``max_memory_allocated``; CPU: the kernel's peak resident
size above the level before the run). A naive dense soft rasterizer -- every pixel against every face, in
chunks of pixels with activation checkpointing so its backward fits in memory -- renders the 5k
mesh at 128^2 for the speed ratio (timed on 1/16 of the pixels and scaled: every chunk of pixels
costs the same; ``--dense-fraction 1`` times all of them).

Targets (the lead's 2-core CPU): 20k faces, 4 views, 128^2, forward + backward <= 60 ms; time at
most linear in faces and pixels; 320k faces within 4 GB; >= 20x faster than the dense reference.

    python benchmarks/bench_render.py                 # full sizes
    python benchmarks/bench_render.py --quick         # small sizes, one repeat (checks the script)
    python benchmarks/bench_render.py --device cuda

Prints a table and writes benchmarks/results/bench_render.json. Thread count: torch's default
(set ``OMP_NUM_THREADS`` / ``--threads`` to change it; the library never does).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import torch

RESULTS = Path(__file__).resolve().parent / "results" / "bench_render.json"


def _icosphere(subdivisions: int, device):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = torch.tensor(m.vertices, dtype=torch.float32, device=device)
    return v, torch.tensor(m.faces, device=device)


class _PeakRSS:
    """Peak resident memory (MB) above the level at entry (CPU runs).

    On Linux the kernel's high-water mark is reset at entry (``/proc/self/clear_refs``) and read
    at exit (``VmHWM``), so nothing runs beside the measured code; elsewhere a thread samples the
    resident size every millisecond. Either way it is used on an untimed run only: a sampling
    thread takes the GIL from the renderer's Python between kernels and would slow the timings.
    """

    def __init__(self):
        self.peak = 0.0

    @staticmethod
    def _status(field: str) -> float | None:
        try:
            with open("/proc/self/status") as fh:
                for line in fh:
                    if line.startswith(field + ":"):
                        return int(line.split()[1]) / 1024  # kB
        except OSError:
            pass
        return None

    @staticmethod
    def _rss() -> float:
        try:
            with open("/proc/self/statm") as fh:
                return int(fh.read().split()[1]) * 4096 / 2**20
        except OSError:  # not Linux
            return 0.0

    def __enter__(self):
        self.base = self._rss()
        self.peak = 0.0
        try:
            with open("/proc/self/clear_refs", "w") as fh:
                fh.write("5")  # reset VmHWM to the current resident size
            self._hwm = self._status("VmHWM") is not None
        except OSError:
            self._hwm = False
        if not self._hwm:
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self._rss() - self.base)
            time.sleep(0.001)

    def __exit__(self, *exc):
        if self._hwm:
            self.peak = max(0.0, self._status("VmHWM") - self.base)
            return
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._rss() - self.base)


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def _time_case(render, vertices, faces, views, repeats, device):
    """Median forward and backward seconds of ``render`` (memory: :func:`_peak_memory`)."""
    v = vertices.clone().requires_grad_(True)
    out = render(v, faces, views)  # warm-up
    (out["rgb"].mean() + out["alpha"].mean()).backward()
    del out
    fwd, bwd = [], []
    for _ in range(repeats):
        v.grad = None
        _sync(device)
        t0 = time.perf_counter()
        out = render(v, faces, views)
        loss = out["rgb"].mean() + out["alpha"].mean()
        _sync(device)
        t1 = time.perf_counter()
        loss.backward()
        _sync(device)
        t2 = time.perf_counter()
        fwd.append(t1 - t0)
        bwd.append(t2 - t1)
        del out, loss
    return statistics.median(fwd), statistics.median(bwd)


def _peak_memory(render, vertices, faces, views, device) -> float:
    """Peak memory (MB) of one forward + backward of ``render`` in this process.

    CUDA: ``max_memory_allocated`` above the level before. CPU: the kernel's peak resident size
    above the level before (see :class:`_PeakRSS`); call it in a fresh process (``--memory-case``),
    where no freed memory of earlier cases is held for reuse.
    """
    v = vertices.clone().requires_grad_(True)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
    with _PeakRSS() as rss:
        out = render(v, faces, views)
        (out["rgb"].mean() + out["alpha"].mean()).backward()
        del out
    if device.type == "cuda":
        return (torch.cuda.max_memory_allocated(device) - base) / 2**20
    return rss.peak


def _peak_memory_fresh(subdivisions: int, resolution: int, device) -> float:
    """:func:`_peak_memory` of the renderer on an icosphere, in a fresh Python process."""
    cmd = [
        sys.executable,
        __file__,
        "--memory-case",
        str(subdivisions),
        str(resolution),
        "--device",
        str(device),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    return float(out.strip().splitlines()[-1])


def dense_soft_render(vertices, faces, views, size, sigma=0.2, gamma=1e-2, chunk=None, fraction=1.0):
    """Reference soft rasterizer: every pixel against every face (SoftRas aggregation of the
    normal map), in chunks of ``chunk`` pixels (default: about 2M pixel-face pairs), each
    checkpointed so the backward fits. ``fraction < 1`` renders only the first rows of every view
    (every chunk costs the same, so the time scales linearly)."""
    from torch.utils.checkpoint import checkpoint

    chunk = chunk or max(16, (1 << 21) // faces.shape[0])
    from geostyle_lab.render.shading import vertex_normals

    screen = views.project(vertices, size, size)  # (B, V, 3)
    normals = vertex_normals(vertices, faces)[faces]  # (F, 3 corners, 3)
    tri = screen[:, faces]  # (B, F, 3, 3)
    ys, xs = torch.meshgrid(
        torch.arange(size, device=vertices.device), torch.arange(size, device=vertices.device), indexing="ij"
    )
    pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1).to(vertices.dtype)  # (HW, 2)
    pix = pix[: max(1, int(round(fraction * pix.shape[0])))]

    def block(tri_b, p):
        q = tri_b[None, :, :, :2] - p[:, None, None, :]  # (n, F, 3, 2) corners minus pixel
        qa, qb = q.roll(-1, 2), q.roll(-2, 2)
        w = qa[..., 0] * qb[..., 1] - qa[..., 1] * qb[..., 0]  # (n, F, 3)
        area = w.sum(-1, keepdim=True)
        ok = area.abs() > 1e-8
        lam = w / torch.where(ok, area, torch.ones_like(area))
        e = qb - qa
        t = (-(qa * e).sum(-1) / (e * e).sum(-1).clamp_min(1e-12)).clamp(0, 1)
        d = torch.sqrt(((qa + t[..., None] * e) ** 2).sum(-1).amin(-1).clamp_min(1e-12))
        dist = torch.where((lam >= 0).all(-1), -d, d)
        cover = torch.sigmoid(-dist / sigma) * ok[..., 0]
        alpha = 1 - torch.exp(torch.log1p(-cover.clamp_max(1 - 1e-6)).sum(-1))
        lc = lam.clamp_min(0)
        lc = lc / lc.sum(-1, keepdim=True)
        z = 1 / (lc / tri_b[None, :, :, 2]).sum(-1)
        weight = cover * torch.exp(-(z - z.detach().amin(-1, keepdim=True)) / gamma)
        n = (lc[..., None] * normals[None]).sum(-2)  # (n, F, 3)
        fg = (weight[..., None] * n).sum(1) / (weight.sum(1, keepdim=True) + 1e-12)
        return torch.cat([alpha[:, None], fg], -1)

    rows = []
    for b in range(screen.shape[0]):
        for lo in range(0, pix.shape[0], chunk):
            rows.append(checkpoint(block, tri[b], pix[lo : lo + chunk], use_reentrant=False))
    return torch.cat(rows).view(screen.shape[0], 1, -1, 4)


def main(argv=None) -> int:
    from geostyle_lab.render import Renderer, sample_views

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes and one repeat")
    parser.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    parser.add_argument("--repeats", type=int, default=None, help="timed repeats per case (default 5)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads for this run")
    parser.add_argument("--out", type=Path, default=RESULTS, help="JSON output path")
    parser.add_argument(
        "--dense-fraction",
        type=float,
        default=1 / 16,
        help="fraction of the pixels the dense reference renders (its time is scaled up; default 1/16)",
    )
    parser.add_argument(
        "--memory-case", nargs=2, type=int, metavar=("SUBDIVISIONS", "RES"), help=argparse.SUPPRESS
    )
    args = parser.parse_args(argv)
    if args.memory_case:  # internal: one case's peak memory, in this fresh process
        sub, res = args.memory_case
        device = torch.device(args.device)
        vertices, faces = _icosphere(sub, device)
        views = sample_views(4, generator=torch.Generator().manual_seed(0), device=device)
        print(_peak_memory(Renderer(res), vertices, faces, views, device))
        return 0
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if args.quick:
        subdivisions, resolutions, repeats, dense_case = (2, 3), (64,), args.repeats or 1, (2, 32)
    else:
        subdivisions, resolutions, repeats, dense_case = (4, 5, 6, 7), (128, 512), args.repeats or 5, (4, 128)
    views = sample_views(4, generator=torch.Generator().manual_seed(0), device=device)
    print(
        f"renderer benchmark on {device} ({platform.processor() or platform.machine()}), "
        f"torch {torch.__version__}, {torch.get_num_threads()} threads{' (quick)' if args.quick else ''}"
    )
    print(f"{'faces':>8} {'res':>5} {'forward ms':>11} {'backward ms':>12} {'total ms':>9} {'peak MB':>8}")
    cases = []
    for sub in subdivisions:
        vertices, faces = _icosphere(sub, device)
        for res in resolutions:
            renderer = Renderer(res)
            fwd, bwd = _time_case(renderer, vertices, faces, views, repeats, device)
            peak = _peak_memory_fresh(sub, res, device)
            cases.append(
                {
                    "faces": int(faces.shape[0]),
                    "resolution": res,
                    "views": 4,
                    "forward_ms": 1e3 * fwd,
                    "backward_ms": 1e3 * bwd,
                    "total_ms": 1e3 * (fwd + bwd),
                    "peak_mb": peak,
                }
            )
            c = cases[-1]
            print(
                f"{c['faces']:>8} {res:>5} {c['forward_ms']:>11.1f} {c['backward_ms']:>12.1f} "
                f"{c['total_ms']:>9.1f} {peak:>8.0f}"
            )
    sub, res = dense_case
    vertices, faces = _icosphere(sub, device)
    fraction = 1.0 if args.quick else args.dense_fraction
    dense_fwd, dense_bwd = _time_case(
        lambda v, f, vw: _dense_outputs(dense_soft_render(v, f, vw, res, fraction=fraction)),
        vertices,
        faces,
        views,
        1,
        device,
    )
    dense_fwd, dense_bwd = dense_fwd / fraction, dense_bwd / fraction
    dense_peak = _peak_memory(
        lambda v, f, vw: _dense_outputs(dense_soft_render(v, f, vw, res, fraction=fraction)),
        vertices,
        faces,
        views,
        device,
    )
    ours = (
        next(c for c in cases if c["faces"] == faces.shape[0] and c["resolution"] == res)
        if not args.quick
        else None
    )
    if ours is None:  # quick: time ours on the dense case too
        fwd, bwd = _time_case(Renderer(res), vertices, faces, views, repeats, device)
        ours = {"total_ms": 1e3 * (fwd + bwd)}
    dense = {
        "faces": int(faces.shape[0]),
        "resolution": res,
        "forward_ms": 1e3 * dense_fwd,
        "backward_ms": 1e3 * dense_bwd,
        "total_ms": 1e3 * (dense_fwd + dense_bwd),
        "peak_mb": dense_peak,
        "speedup": 1e3 * (dense_fwd + dense_bwd) / ours["total_ms"],
        "measured_fraction_of_pixels": fraction,
    }
    print(
        f"dense reference, {dense['faces']} faces, {res}^2: {dense['total_ms']:.0f} ms forward + backward "
        f"(timed on {fraction:.3g} of the pixels, scaled) -> renderer {dense['speedup']:.0f}x faster"
    )
    targets = _targets(cases, dense, args.quick)
    for name, value in targets.items():
        print(f"  {name}: {value}")
    meta = {
        "quick": args.quick,
        "device": str(device),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "machine": platform.machine(),
        "processor": platform.processor(),
        "repeats": repeats,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps({"meta": meta, "cases": cases, "dense": dense, "targets": targets}, indent=2)
    )
    print(f"wrote {args.out}")
    return 0


def _dense_outputs(image):
    """The dense reference's (B, H, W, 4) alpha + normal image in the renderer's output layout."""
    return {"rgb": image[..., 1:].permute(0, 3, 1, 2), "alpha": image[..., :1].permute(0, 3, 1, 2)}


def _targets(cases, dense, quick) -> dict:
    out = {"speedup_vs_dense >= 20": round(dense["speedup"], 1)}
    if quick:
        return out
    by = {(c["faces"], c["resolution"]): c for c in cases}
    hot = by.get((20480, 128))
    if hot:
        out["20k faces 128^2 total_ms <= 60"] = round(hot["total_ms"], 1)
    big = [c["peak_mb"] for c in cases if c["faces"] >= 300000]
    if big:
        out["320k faces peak_mb <= 4096"] = round(max(big), 0)
    # growth exponents: log(time ratio) / log(size ratio), <= 1 is at most linear
    for res in sorted({c["resolution"] for c in cases}):
        row = sorted((c for c in cases if c["resolution"] == res), key=lambda c: c["faces"])
        if len(row) > 1:
            e = math.log(row[-1]["total_ms"] / row[0]["total_ms"]) / math.log(
                row[-1]["faces"] / row[0]["faces"]
            )
            out[f"faces growth exponent at {res}^2 <= 1"] = round(e, 2)
    for faces in sorted({c["faces"] for c in cases}):
        lo, hi = by.get((faces, 128)), by.get((faces, 512))
        if lo and hi:
            e = math.log(hi["total_ms"] / lo["total_ms"]) / math.log(16)
            out[f"pixels growth exponent at {faces} faces <= 1"] = round(e, 2)
    return out


if __name__ == "__main__":
    raise SystemExit(main())

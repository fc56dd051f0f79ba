"""Time of one stylization iteration (:meth:`geostyle_lab.run.stylizer.Stylizer.step`) and where it goes.

For each mesh and stage the script times the whole ``st.step()`` (the "step" column, median of the
repeats) and, separately, an instrumented copy of the same sequence of calls the pipeline makes,
with ``time.perf_counter`` around each part (CUDA: synchronized):

- coarse stage: [refit the cages (``cage_refit``)], sample views, move the sphere centres by the
  cages, render the auxiliary mesh, reference-prior guidance, symmetry of the centres, backward,
  Adam step on the cage parameters; then the Jacobian step below with the cage loss added;
- fine stage: sample views, Poisson solve (``st.field.vertices()``), render, guidance,
  ``L_reg`` + ``L_sym`` (+ ``L_cage``), backward, Adam step on the Jacobians.

Columns: ``render``, ``guidance`` and ``poisson`` are forward + backward of that part. The backward
pass is split with autograd hooks: from its start until the gradient reaches the rendered images
is guidance; from there until it reaches the vertices (the sphere centres in the aux step) is
render (it includes the small backward of the symmetry/cage terms, which feed the same vertices);
from there until the Jacobians' gradient is accumulated is Poisson. ``losses`` is the forward of
the regularizer, symmetry and cage terms (and the cage transform of the centres); ``optimizer``
the finite checks, Adam step and zero_grad; ``other`` the rest (view sampling, refit, bookkeeping).
``total`` is the sum of the instrumented sequence; it should be close to ``step``.

Meshes: the ``quadruped`` sample (8 parts, one mirror plane) tessellated for about 2k and 20k faces,
and as shipped (8.6k faces) in the full run. Guidance: the offline reference prior with 8
references rendered from the ``quadruped_giraffe`` sample. Config: the ``paper`` preset (128²
renders, 4 views, posterior at 64², 256 auxiliary spheres before their mirror partners) unless
``--preset`` / ``--set``.

Target: 20k faces <= 150 ms per iteration.

    python benchmarks/bench_step.py                  # full run (lead's machine)
    python benchmarks/bench_step.py --quick          # 2 repeats per case (checks the script)
    python benchmarks/bench_step.py --device cuda --threads 1
    python benchmarks/bench_step.py --quick --set sigma=1e-5   # any StylizeConfig override

Prints a table and writes benchmarks/results/bench_step.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

RESULTS = Path(__file__).resolve().parent / "results" / "bench_step.json"
PARTS = ("render", "guidance", "poisson", "losses", "optimizer", "other")
TARGET_MS = 150.0


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class _Clock:
    """Accumulates perf_counter seconds into named parts (synchronizing CUDA before each read)."""

    def __init__(self, device: torch.device):
        self.device = device
        self.parts = dict.fromkeys(PARTS, 0.0)
        self.last = self.now()

    def now(self) -> float:
        _sync(self.device)
        return time.perf_counter()

    def lap(self, part: str) -> None:
        t = self.now()
        self.parts[part] += t - self.last
        self.last = t


def _timed_backward(clock: _Clock, loss, images, points, jacobians=None) -> None:
    """``loss.backward()`` with its time split at the gradients of ``images`` and ``points`` (and the
    accumulation into ``jacobians``): guidance | render | poisson (or losses for the cage transform)."""
    marks: dict[str, float] = {}

    def mark(name):
        def hook(*_):
            marks.setdefault(name, clock.now())

        return hook

    handles = [images.register_hook(mark("images")), points.register_hook(mark("points"))]
    if jacobians is not None:
        handles.append(jacobians.register_post_accumulate_grad_hook(mark("jacobians")))
    start = clock.now()
    loss.backward()
    end = clock.now()
    for h in handles:
        h.remove()
    t_img = marks.get("images", start)
    t_pts = marks.get("points", t_img)
    t_jac = marks.get("jacobians", t_pts) if jacobians is not None else t_pts
    clock.parts["guidance"] += t_img - start
    clock.parts["render"] += t_pts - t_img
    if jacobians is not None:
        clock.parts["poisson"] += t_jac - t_pts
        clock.parts["other"] += end - t_jac
    else:  # the aux step: what follows the centres is the cage transform's backward
        clock.parts["losses"] += end - t_pts
    clock.last = end


def instrumented_step(st) -> dict[str, float]:
    """The body of ``Stylizer.step`` (grad_accum = 1) with each part timed; returns seconds per part."""
    from geostyle_lab.geometry.cage import cage_loss
    from geostyle_lab.geometry.symmetry import symmetry_loss
    from geostyle_lab.method.objective import cage_weight

    cfg = st.cfg
    clock = _Clock(st.device)
    coarse = st.stage == "coarse"
    if coarse:
        if cfg.cages.cage_refit:
            st._refit_cages()
        views = st.sample_views()
        clock.lap("other")
        centres = st.aux_centres()
        clock.lap("losses")
        out = st.renderer(st.aux.mesh_vertices(centres), st.aux.faces_tensor(st.device), views)
        clock.lap("render")
        g = st.guidance(out["rgb"], views, generator=st.generator)
        clock.lap("guidance")
        loss_aux = cfg.weights.lambda_aux_sds * g["sds"]
        if st.aux_pairs is not None and cfg.weights.lambda_aux_sym > 0:
            loss_aux = loss_aux + cfg.weights.lambda_aux_sym * symmetry_loss(centres, st.aux_pairs)["sym"]
        clock.lap("losses")
        _timed_backward(clock, loss_aux, out["rgb"], centres)
        st._finite_step(loss_aux, list(st.cages.parameters()), st.opt_cage, "cage")
        clock.lap("optimizer")

    lam_cage = cage_weight(cfg, st.iteration)
    views = st.sample_views()
    clock.lap("other")
    verts = st.field.vertices()
    clock.lap("poisson")
    out = st.renderer(verts, st.faces, views)
    clock.lap("render")
    g = st.guidance(out["rgb"], views, generator=st.generator)
    clock.lap("guidance")
    w = cfg.weights
    loss = w.lambda_sds * g["sds"] + w.lambda_reg * st.field.regularization(reduction=w.reg_reduction)
    if st.pairs is not None and cfg.weights.lambda_sym > 0:
        loss = loss + cfg.weights.lambda_sym * symmetry_loss(verts, st.pairs)["sym"]
    if lam_cage > 0:
        loss = loss + lam_cage * cage_loss(verts, st.vertex_labels_tensor, st.cages, detach_cage=True)
    clock.lap("losses")
    _timed_backward(clock, loss, out["rgb"], verts, st.field.jacobians)
    st._finite_step(loss, list(st.field.parameters()), st.opt_jacobians, "jacobian")
    clock.lap("optimizer")
    st.iteration += 1
    clock.lap("other")
    return clock.parts


def quadruped(faces: int | None = None):
    """The ``quadruped`` sample (its part labels and one mirror plane, as the demo) with about ``faces``
    triangles: the sample builder tessellates for ``samples.TARGET_FACES`` before the boolean union,
    so the constant is set (and restored) for the build; None = the sample as shipped (8.6k)."""
    from geostyle_lab.geometry import samples

    if faces is None:
        sample = samples.load_sample("quadruped")
        return sample.mesh, sample.face_labels
    default = samples.TARGET_FACES
    target = faces
    try:
        for _ in range(2):  # the union removes a fraction of the faces: correct the target once
            samples.TARGET_FACES = int(target)
            samples._build.cache_clear()
            sample = samples.load_sample("quadruped")
            target *= faces / sample.mesh.num_faces
    finally:
        samples.TARGET_FACES = default
        samples._build.cache_clear()
    return sample.mesh, sample.face_labels


def bench_case(name, mesh, labels, cfg, guidance, references, warmup: int, repeats: int) -> list[dict]:
    from geostyle_lab.run.stylizer import Stylizer

    device = torch.device(cfg.run.device)
    start = time.perf_counter()
    st = Stylizer(cfg, mesh, guidance, face_labels=labels, references=references)
    _sync(device)
    setup = time.perf_counter() - start
    rows = []
    for stage, iteration in (("coarse", 0), ("fine", cfg.schedule.cage_end)):
        steps, parts = [], {k: [] for k in PARTS}
        for i in range(warmup + repeats):
            st.iteration = iteration
            _sync(device)
            t0 = time.perf_counter()
            st.step()
            _sync(device)
            t1 = time.perf_counter()
            st.iteration = iteration
            split = instrumented_step(st)
            if i >= warmup:
                steps.append(t1 - t0)
                for k in PARTS:
                    parts[k].append(split[k])
        st.history.clear()
        row = {"mesh": name, "faces": int(mesh.num_faces), "vertices": int(mesh.num_vertices), "stage": stage,
               "parts": int(st.cages.num_parts), "symmetry_planes": len(st.planes),
               "aux_spheres": int(st.aux.num_samples),
               "setup_s": setup, "step_ms": 1000 * statistics.median(steps)}
        for k in PARTS:
            row[f"{k}_ms"] = 1000 * statistics.median(parts[k])
        row["total_ms"] = sum(row[f"{k}_ms"] for k in PARTS)
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="few repeats (checks the script)")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads(N)")
    parser.add_argument("--preset", default="paper", choices=("paper", "official", "demo"))
    parser.add_argument("--repeats", type=int, default=None, help="timed iterations per case and stage")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="config override (repeatable), e.g. --set sigma=1e-5")
    parser.add_argument("--out", type=Path, default=RESULTS, help="JSON output path")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        print("bench_step: --device cuda but torch sees no CUDA device", file=sys.stderr)
        return 2

    from geostyle_lab.config import preset
    from geostyle_lab.geometry.samples import load_sample
    from geostyle_lab.guidance.build import build_guidance, guidance_inputs
    from geostyle_lab.guidance.references_io import render_references

    warmup, repeats = (1, 2) if args.quick else (2, 10)
    repeats = args.repeats or repeats
    cfg = preset(args.preset).override(args.overrides).override({"device": args.device, "grad_accum": 1})
    references = render_references(load_sample("quadruped_giraffe").mesh, n_views=8, resolution=128)
    guidance = build_guidance(**guidance_inputs(cfg), references=references)
    cases = [("quadruped-2k", *quadruped(2000))]
    if not args.quick:
        cases.append(("quadruped", *quadruped()))
    cases.append(("quadruped-20k", *quadruped(20000)))

    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a skipped (non-finite) step would only warn
        for name, mesh, labels in cases:
            rows += bench_case(name, mesh, labels, cfg, guidance, references, warmup, repeats)

    print(f"stylization step, preset {args.preset} ({cfg.render.resolution}² renders, "
          f"{cfg.schedule.views_per_iter} views, posterior {cfg.guidance.reference_resolution}²), "
          f"{args.device}, torch threads {torch.get_num_threads()}"
          f"{' (quick)' if args.quick else ''}; ms per iteration, median of {repeats}")
    header = ("mesh", "faces", "stage", "step", *PARTS, "total")
    table = [header] + [
        (r["mesh"], str(r["faces"]), r["stage"], f"{r['step_ms']:.1f}",
         *(f"{r[f'{k}_ms']:.1f}" for k in PARTS), f"{r['total_ms']:.1f}")
        for r in rows
    ]
    widths = [max(len(row[i]) for row in table) for i in range(len(header))]
    for row in table:
        print("  ".join(c.rjust(w) if i > 2 else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths))))
    big = [r for r in rows if r["faces"] >= 15000]
    worst = max((r["step_ms"] for r in big), default=None)
    if worst is not None:
        verdict = "meets" if worst <= TARGET_MS else "misses"
        print(f"target: 20k faces <= {TARGET_MS:.0f} ms per iteration; slowest stage {worst:.1f} ms "
              f"({verdict})")

    meta = {"quick": args.quick, "device": args.device, "threads": torch.get_num_threads(),
            "preset": args.preset, "overrides": args.overrides, "sigma": cfg.render.sigma,
            "resolution": cfg.render.resolution, "views_per_iter": cfg.schedule.views_per_iter,
            "reference_resolution": cfg.guidance.reference_resolution, "aux_samples": cfg.cages.aux_samples,
            "warmup": warmup, "repeats": repeats, "target_ms": TARGET_MS, "torch": torch.__version__,
            "python": platform.python_version(), "machine": platform.machine(),
            "gpu": torch.cuda.get_device_name() if args.device == "cuda" else None}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "cases": rows}, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

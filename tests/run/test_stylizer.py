"""Tests of geostyle_lab.run: the Stylizer loop, stylize() and its output folder.

Small settings throughout: a 320-face ellipsoid (an icosphere, scaled ×10 and moved away from the
origin so the user-frame round trip is exercised), 48² renders, the reference prior at 32², 2 views
per iteration and a handful of iterations. The references are rendered from the giraffe sample.
"""

from __future__ import annotations

import importlib.util
import io
import json
import math
import warnings
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from geostyle_lab.config import GuidanceConfig, StylizeConfig
from geostyle_lab.errors import ConfigError, GeoStyleError, PartsError
from geostyle_lab.geometry.io import load_mesh, save_mesh
from geostyle_lab.geometry.mesh import Mesh
from geostyle_lab.geometry.parts import SEGMENTATION_SEED, auto_parts, segment_parts
from geostyle_lab.geometry.samples import load_sample
from geostyle_lab.guidance.base import Guidance
from geostyle_lab.guidance.build import build_guidance, guidance_inputs
from geostyle_lab.guidance.references_io import render_references
from geostyle_lab.method.objective import cage_weight
from geostyle_lab.render.framing import reframe
from geostyle_lab.run.outputs import prepare_output_dir
from geostyle_lab.run.stylize import stylize
from geostyle_lab.run.stylizer import Stylizer, StylizeResult

UV_CUBE = "geostyle_lab/data/meshes/uv_cube.obj"
METRIC_KEYS = ("silhouette_iou_source", "silhouette_iou_result", "chamfer_to_source", "inverted_faces",
               "faces_identical", "iterations", "skipped_steps", "interrupted")
SCALE, OFFSET = 10.0, np.array([3.0, -2.0, 5.0])


@pytest.fixture(scope="module")
def style_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("style") / "giraffe"
    render_references(load_sample("quadruped_giraffe").mesh, n_views=4, out_dir=out, resolution=64)
    return out


@pytest.fixture(scope="module")
def cfg(style_dir):
    return StylizeConfig().override(
        {
            "iters": 6,
            "coarse_iters": 4,
            "cage_iters": 4,
            "resolution": 48,
            "reference_resolution": 32,
            "views_per_iter": 2,
            "aux_samples": 32,
            "style": str(style_dir),
            "checkpoint_every": 0,
            "preview_every": 0,
            "turntable_frames": 2,
        }
    )


@pytest.fixture(scope="module")
def guidance(cfg):
    return build_guidance(**guidance_inputs(cfg))


def ellipsoid_mesh(subdivisions: int = 2) -> Mesh:
    """A 320-face ellipsoid at the user's scale and position (×10, off the origin); symmetric."""
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(s.vertices) * [1.0, 0.6, 0.8] * SCALE + OFFSET
    return Mesh(vertices=v, faces=np.asarray(s.faces, dtype=np.int64))


@pytest.fixture(scope="module")
def mesh():
    return ellipsoid_mesh()


def relative_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


class NaNGuidance(Guidance):
    """Wraps a guidance; its ``sds`` is NaN on the calls listed in ``bad`` (0-based)."""

    def __init__(self, inner, bad):
        super().__init__()
        self.inner, self.bad, self.calls = inner, set(bad), 0

    def forward(self, images, views=None, generator=None):
        out = dict(self.inner(images, views, generator=generator))
        if self.calls in self.bad:
            out["sds"] = out["sds"] * float("nan")
        self.calls += 1
        return out


# --- user frame, shapes ------------------------------------------------------------------------
def test_identity_field_returns_the_input_at_the_users_scale(cfg, guidance):
    sample = load_sample("quadruped")
    user = sample.mesh.with_vertices(sample.mesh.vertices * SCALE + OFFSET)
    st = Stylizer(cfg, user, guidance, face_labels=sample.face_labels)
    assert relative_error(st.result_vertices(), user.vertices) < 1e-5


def test_zero_learning_rates_return_the_input(cfg, mesh, guidance):
    frozen = cfg.override({"lr_jacobians": 0.0, "lr_cage": 0.0, "iters": 2, "coarse_iters": 1})
    result = stylize(frozen, mesh, guidance=guidance, progress=False)
    assert relative_error(result.mesh.vertices, mesh.vertices) < 1e-5
    np.testing.assert_array_equal(result.mesh.faces, mesh.faces)


def test_stylize_returns_same_topology_moved_vertices_in_user_frame(cfg, mesh, guidance):
    result = stylize(cfg, mesh, guidance=guidance, progress=False)
    assert isinstance(result, StylizeResult)
    assert result.out_dir is None and result.interrupted is False
    np.testing.assert_array_equal(result.mesh.faces, mesh.faces)
    assert result.mesh.vertices.shape == mesh.vertices.shape
    moved = np.linalg.norm(result.mesh.vertices - mesh.vertices, axis=1)
    assert 0 < moved.max() < 0.2 * SCALE  # it deformed, a little, at the user's scale
    centre = 0.5 * (result.mesh.vertices.max(0) + result.mesh.vertices.min(0))
    assert np.abs(centre - OFFSET).max() < 0.1 * SCALE  # still where the user put it
    assert len(result.history) == cfg.schedule.iters and result.metrics["iterations"] == cfg.schedule.iters
    assert [h["stage"] for h in result.history] == ["coarse"] * 4 + ["fine"] * 2
    for key in METRIC_KEYS:
        assert key in result.metrics
    assert result.metrics["faces_identical"] is True and result.metrics["skipped_steps"] == 0


def test_result_is_the_field_mapped_back_to_the_user_frame(cfg, mesh, guidance):
    st = Stylizer(cfg, mesh, guidance)
    for _ in range(2):
        st.step()
    with torch.no_grad():
        v = st.vertices().double().numpy()
    np.testing.assert_array_equal(st.result_vertices(), st.normalization.invert(v))
    np.testing.assert_allclose(st.normalization.apply(st.result_vertices()), v, atol=1e-9)
    np.testing.assert_array_equal(st.result_mesh().faces, mesh.faces)


# --- output folder --------------------------------------------------------------------------------
def test_output_folder_contents_for_a_ply_input(cfg, mesh, guidance, tmp_path):
    src = save_mesh(tmp_path / "input.ply", mesh)
    out = tmp_path / "run"
    result = stylize(cfg, src, guidance=guidance, out_dir=out, progress=False)
    assert result.out_dir == out
    for name in ("stylized.obj", "stylized.ply", "config.yaml", "metrics.json", "history.json",
                 "loss_curves.png", "turntable.gif", "comparison.png", "before.png"):
        assert (out / name).is_file(), name
    assert StylizeConfig.from_yaml(out / "config.yaml") == cfg
    metrics = json.loads((out / "metrics.json").read_text())
    for key in METRIC_KEYS:
        assert key in metrics
    assert metrics["iterations"] == cfg.schedule.iters and metrics["faces_identical"] is True
    history = json.loads((out / "history.json").read_text())
    assert [h["iteration"] for h in history] == list(range(cfg.schedule.iters))
    for name in ("stylized.obj", "stylized.ply"):
        saved = load_mesh(out / name)
        np.testing.assert_array_equal(saved.faces, mesh.faces)
        assert relative_error(saved.vertices, result.mesh.vertices) < 1e-6  # PLY stores float32
    with Image.open(out / "turntable.gif") as gif:
        assert gif.n_frames == cfg.run.turntable_frames
    for name in ("loss_curves.png", "comparison.png"):
        with Image.open(out / name) as im:
            assert im.size[0] > 0 and im.size[1] > 0
    assert (out / "checkpoints" / "latest.pt").is_file()


def test_existing_output_folder_is_refused_without_overwrite(cfg, mesh, guidance, tmp_path):
    out = tmp_path / "busy"
    out.mkdir()
    keep = out / "notes.txt"
    keep.write_text("mine")
    with pytest.raises(ConfigError, match="not empty"):
        stylize(cfg, mesh, guidance=guidance, out_dir=out, progress=False)
    assert keep.read_text() == "mine" and sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert prepare_output_dir(out, overwrite=True) == out
    assert prepare_output_dir(tmp_path / "empty") == tmp_path / "empty"  # created
    assert prepare_output_dir(tmp_path / "empty") == tmp_path / "empty"  # empty: fine
    with pytest.raises(ConfigError, match="not a folder"):
        prepare_output_dir(keep)


# --- randomness, checkpoints ------------------------------------------------------------------------
def test_same_seed_is_bitwise_reproducible_and_another_seed_differs(cfg, mesh, guidance):
    a = stylize(cfg, mesh, guidance=guidance, progress=False)
    b = stylize(cfg, mesh, guidance=guidance, progress=False)
    c = stylize(cfg.override({"seed": 1}), mesh, guidance=guidance, progress=False)
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    assert [h["sds"] for h in a.history] == [h["sds"] for h in b.history]
    assert not np.array_equal(a.mesh.vertices, c.mesh.vertices)


@pytest.mark.parametrize("num_parts", ["auto", 5])
def test_the_runs_seed_does_not_change_the_automatic_parts(cfg, guidance, num_parts):
    """The table sample without its labels: the segmentation's own k-means restarts cut it
    differently with seed 1 than with seed 0, yet runs with seeds 0 and 1 get the same parts."""
    table = load_sample("table").mesh
    labels = {"auto": lambda s: auto_parts(table, seed=s).labels,
              5: lambda s: segment_parts(table, 5, seed=s)}[num_parts]
    assert not np.array_equal(labels(0), labels(1))  # the premise: the seed matters to the segmenter
    runs = [Stylizer(cfg.override({"seed": seed, "num_parts": num_parts}), table, guidance)
            for seed in (0, 1)]
    for run in runs:
        np.testing.assert_array_equal(run.face_labels, labels(SEGMENTATION_SEED))
    assert runs[0].parts_note == runs[1].parts_note


@pytest.mark.parametrize("stop", [3, 5], ids=["in-coarse", "in-fine"])
@pytest.mark.parametrize(
    "variant",
    [{}, {"schedule": "official", "cage_refit": True}, {"grad_accum": 2, "per_axis_scale": True},
     {"optimizer": "uniform_adam", "lr_jacobians_fine": 0.02},
     {"lr_jacobians_fine": 0.02, "lr_jacobians_fine_decay": "linear"}],
    ids=["paper", "official-refit", "accum-per-axis", "fine-lr", "fine-lr-linear"],
)
def test_state_dict_round_trip_resumes_exactly(cfg, mesh, guidance, variant, stop):
    run_cfg = cfg.override(variant)
    assert run_cfg.schedule.cage_end == 4  # stop 3 is inside the coarse stage, 5 inside the fine one
    straight = Stylizer(run_cfg, mesh, guidance)
    for _ in range(run_cfg.schedule.iters):
        straight.step()
    first = Stylizer(run_cfg, mesh, guidance)
    for _ in range(stop):
        first.step()
    buffer = io.BytesIO()
    torch.save(first.state_dict(), buffer)
    buffer.seek(0)
    second = Stylizer(run_cfg, mesh, guidance)
    second.load_state_dict(torch.load(buffer, weights_only=False))
    while second.iteration < run_cfg.schedule.iters:
        second.step()
    with torch.no_grad():
        assert torch.equal(straight.vertices(), second.vertices())
        assert torch.equal(straight.aux_centres(), second.aux_centres())
    assert [h["sds"] for h in straight.history] == [h["sds"] for h in second.history]


def test_interrupted_run_resumes_to_the_straight_result(cfg, mesh, guidance, tmp_path):
    straight = stylize(cfg, mesh, guidance=guidance, progress=False)

    def interrupt_at_half(st, record):
        if st.iteration == cfg.schedule.iters // 2:
            raise KeyboardInterrupt

    out = tmp_path / "run"
    part = stylize(cfg, mesh, guidance=guidance, out_dir=out, callbacks=[interrupt_at_half], progress=False)
    assert part.interrupted and part.metrics["interrupted"] is True
    assert part.metrics["iterations"] == cfg.schedule.iters // 2
    assert (out / "stylized.obj").is_file() and (out / "checkpoints" / "latest.pt").is_file()
    resumed = stylize(cfg, mesh, guidance=guidance, out_dir=out, resume=True, progress=False)
    assert not resumed.interrupted and resumed.metrics["iterations"] == cfg.schedule.iters
    assert np.array_equal(straight.mesh.vertices, resumed.mesh.vertices)
    assert [h["sds"] for h in resumed.history] == [h["sds"] for h in straight.history]


# --- non-finite steps --------------------------------------------------------------------------------
def test_nan_guidance_skips_the_step_and_is_counted(cfg, mesh, guidance):
    # iteration 0 is coarse: call 0 is the aux (cage) step, call 1 the Jacobian step
    st = Stylizer(cfg, mesh, NaNGuidance(guidance, bad=[1]))
    with pytest.warns(UserWarning, match="non-finite loss in the jacobian step"):
        record = st.step()
    assert st.skipped == 1 and not np.isfinite(record["sds"])
    assert torch.equal(st.field.jacobians.detach(), torch.eye(3).expand(mesh.num_faces, 3, 3))
    assert all(p.grad is None for p in st.field.parameters())

    st = Stylizer(cfg, mesh, NaNGuidance(guidance, bad=[0]))
    before = [p.detach().clone() for p in st.cages.parameters()]
    with pytest.warns(UserWarning, match="cage step"):
        st.step()
    assert st.skipped == 1
    assert all(torch.equal(a, b.detach()) for a, b in zip(before, st.cages.parameters()))
    assert not torch.equal(st.field.jacobians.detach(), torch.eye(3).expand(mesh.num_faces, 3, 3))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = stylize(cfg, mesh, guidance=NaNGuidance(guidance, bad=[3]), progress=False)
    assert result.metrics["skipped_steps"] == 1
    assert np.isfinite(result.mesh.vertices).all()


# --- localized deformation, schedules, symmetry ----------------------------------------------------------
def test_local_parts_leave_other_jacobians_exactly_identity(cfg, mesh, guidance):
    labels = (mesh.vertices[mesh.faces].mean(axis=1)[:, 0] > OFFSET[0]).astype(np.int64)
    st = Stylizer(cfg.override({"local_parts": [1]}), mesh, guidance, face_labels=labels)
    for _ in range(5):
        st.step()
    jac = st.field.jacobians.detach()
    outside = torch.as_tensor(labels == 0)
    assert torch.equal(jac[outside], torch.eye(3).expand(int(outside.sum()), 3, 3))
    assert torch.equal(st.field.effective_jacobians().detach()[outside], jac[outside])
    assert (jac[~outside] - torch.eye(3)).abs().max() > 0
    with pytest.raises(PartsError, match="local_parts"):
        Stylizer(cfg.override({"local_parts": [7]}), mesh, guidance, face_labels=labels)


@pytest.mark.parametrize(
    "variant", [{"schedule": "paper"}, {"schedule": "official"}, {"schedule": "official", "cage_refit": True}]
)
def test_schedules_run_their_stages(cfg, mesh, guidance, variant):
    run_cfg = cfg.override(variant)
    st = Stylizer(run_cfg, mesh, guidance)
    source_centres = st.aux.centres_tensor().clone()
    records = [st.step() for _ in range(run_cfg.schedule.iters)]
    end = run_cfg.schedule.cage_end
    assert end == 4
    assert [r["stage"] for r in records] == ["coarse"] * end + ["fine"] * (run_cfg.schedule.iters - end)
    for r in records:
        coarse = r["stage"] == "coarse"
        assert ("aux_sds" in r) == coarse and ("cage" in r) == coarse
        assert r["lambda_cage"] == pytest.approx(cage_weight(run_cfg, r["iteration"]))
        assert np.isfinite(r["total"])
    assert records[0]["lambda_cage"] == pytest.approx(run_cfg.weights.lambda_cage)
    assert records[-1]["lambda_cage"] == 0.0
    assert st.skipped == 0
    moved = not torch.equal(st.aux.centres_tensor(), source_centres)
    assert moved == bool(run_cfg.cages.cage_refit)  # the refit commits the cage motion to the spheres


def _jacobian_step(st) -> torch.Tensor:
    """The largest entry of the change that ``st.step()`` makes to the Jacobians' optimizer's
    parameters (one number per step)."""
    before = [p.detach().clone() for g in st.opt_jacobians.param_groups for p in g["params"]]
    opt = st.opt_jacobians
    st.step()
    after = [p.detach() for g in opt.param_groups for p in g["params"]]
    return torch.stack([(a - b).abs().max() for a, b in zip(after, before, strict=True)]).max()


@pytest.mark.parametrize("optimizer", ["adam", "uniform_adam"])
def test_fine_learning_rate_starts_the_fine_stage_with_a_fresh_optimizer(cfg, mesh, guidance, optimizer):
    """``lr_jacobians_fine``: the fine stage's first step is a fresh optimizer's first step at that
    rate. A first step of Adam moves each entry by the rate (m̂ = g, v̂ = g²), one of UniformAdam
    its largest entry; the coarse stage's moments, carried over, give another step."""
    run_cfg = cfg.override({"optimizer": optimizer, "lr_jacobians": 0.004})
    end = run_cfg.schedule.cage_end
    carried, fresh = (Stylizer(run_cfg.override({"lr_jacobians_fine": lr}), mesh, guidance)
                      for lr in (None, 0.03))
    for st in (carried, fresh):
        for _ in range(end):
            st.step()
    coarse_opt = carried.opt_jacobians
    step_carried, step_fresh = _jacobian_step(carried), _jacobian_step(fresh)
    assert carried.opt_jacobians is coarse_opt  # one optimizer over both stages
    assert carried.opt_jacobians.param_groups[0]["lr"] == 0.004
    assert fresh.opt_jacobians.param_groups[0]["lr"] == 0.03
    states = list(fresh.opt_jacobians.state.values())
    assert states and all(float(s["step"]) == 1 for s in states)
    assert float(step_fresh) == pytest.approx(0.03, rel=1e-4)
    assert float(step_carried) < 0.03 * 0.5
    # the coarse stage is the same run in both: the fresh optimizer changes only the fine stage
    assert [h["total"] for h in carried.history[:end]] == [h["total"] for h in fresh.history[:end]]


def test_linear_fine_rate_sets_each_fine_steps_rate_and_a_smaller_last_step(cfg, mesh, guidance):
    """``lr_jacobians_fine_decay="linear"``: every fine step runs at ``schedule.fine_rate`` of its
    iteration; the first step is the constant rate's, the later ones smaller."""
    run_cfg = cfg.override({"optimizer": "uniform_adam", "lr_jacobians_fine": 0.03, "iters": 8})
    linear_cfg = run_cfg.override({"lr_jacobians_fine_decay": "linear"})
    end = run_cfg.schedule.cage_end
    constant, linear = Stylizer(run_cfg, mesh, guidance), Stylizer(linear_cfg, mesh, guidance)
    for st in (constant, linear):
        for _ in range(end):
            st.step()
    steps = {"constant": [], "linear": []}
    for it in range(end, 8):
        for name, st in (("constant", constant), ("linear", linear)):
            steps[name].append(float(_jacobian_step(st)))
            assert st.opt_jacobians.param_groups[0]["lr"] == pytest.approx(
                0.03 if name == "constant" else 0.03 * (1 - (it - end) / (8 - end)))
    assert steps["linear"][0] == pytest.approx(steps["constant"][0], rel=1e-6)  # the same first step
    assert steps["linear"][-1] < 0.5 * 0.03


def _frame_gradient(frame, points: torch.Tensor) -> torch.Tensor:
    p = points.clone().requires_grad_(True)
    weights = torch.linspace(-1.0, 2.0, p.numel(), dtype=p.dtype).reshape(p.shape)
    (frame(p) * weights).sum().backward()
    return p.grad


def test_fine_frame_softness_gives_the_fine_stage_the_boxs_own_gradient(cfg, mesh, guidance):
    """``frame_softness_fine=0``: the re-framing's gradient is the shared one (``frame_softness``)
    in the coarse stage and the hard box's in the fine stage, also in a run resumed there."""
    run_cfg = cfg.override({"render_normalized": True, "frame_gradient": True, "frame_softness": 0.05,
                            "frame_softness_fine": 0.0})
    points = torch.as_tensor(mesh.vertices, dtype=torch.float32)
    points = (points - points.mean(0)) / points.abs().max()
    shared, hard = (_frame_gradient(partial(reframe, softness=s, gradient=True), points) for s in (0.05, 0.0))
    assert not torch.allclose(shared, hard, atol=1e-4)  # the premise: the two gradients differ
    st = Stylizer(run_cfg, mesh, guidance)
    end = run_cfg.schedule.cage_end
    for _ in range(end):
        st.step()
        torch.testing.assert_close(_frame_gradient(st.state.frame, points), shared)
    state = st.state_dict()
    st.step()  # the first fine step
    torch.testing.assert_close(_frame_gradient(st.state.frame, points), hard)
    torch.testing.assert_close(_frame_gradient(st.framed, points), hard)
    resumed = Stylizer(run_cfg, mesh, guidance)
    resumed.load_state_dict(state)
    resumed.step()
    torch.testing.assert_close(_frame_gradient(resumed.state.frame, points), hard)
    # unset, the fine stage keeps frame_softness
    same = Stylizer(run_cfg.override({"frame_softness_fine": None}), mesh, guidance)
    for _ in range(end + 1):
        same.step()
    torch.testing.assert_close(_frame_gradient(same.state.frame, points), shared)


def test_baselines_keep_one_optimizer_over_their_run():
    from geostyle_lab.baselines import METHODS, method_config

    base = StylizeConfig().override({"lr_jacobians_fine": 0.05})
    for method in METHODS:
        if method != "geostyle":
            assert method_config(method, base).optim.lr_jacobians_fine is None, method


def test_symmetry_off_auto_on(cfg, mesh, guidance):
    off = Stylizer(cfg.override({"symmetry": "off"}), mesh, guidance)
    assert off.planes == [] and off.pairs is None
    record = off.step()
    assert "sym" not in record and "aux_sym" not in record
    auto = Stylizer(cfg.override({"symmetry": "auto"}), mesh, guidance)
    assert len(auto.planes) >= 1  # an ellipsoid has three mirror planes
    record = auto.step()
    assert "sym" in record and "aux_sym" in record
    noise = np.random.default_rng(0).normal(scale=0.3, size=mesh.vertices.shape)
    lumpy = mesh.with_vertices(mesh.vertices + noise)
    with pytest.raises(GeoStyleError, match="symmetry"):
        Stylizer(cfg.override({"symmetry": "on"}), lumpy, guidance)


def test_text_condition_changes_the_prompt():
    assert StylizeConfig().guidance.full_prompt == "A TOK style sculpture"
    assert GuidanceConfig(text_condition="giraffe").full_prompt == "A TOK style giraffe"
    assert GuidanceConfig(prompt="A TOK vase", text_condition="tall").full_prompt == "A TOK vase tall"
    cfg = StylizeConfig().override(["text_condition=giraffe"])
    assert cfg.guidance.full_prompt == "A TOK style giraffe"


# --- UVs ---------------------------------------------------------------------------------------------------
def test_uv_mesh_keeps_uvs_and_closed_seams(cfg, guidance, tmp_path):
    source = load_mesh(UV_CUBE)
    assert source.uvs is not None and source.num_vertices == 24  # 8 corners, each 3 times
    out = tmp_path / "cube"
    result = stylize(cfg.override({"iters": 3, "coarse_iters": 2}), source, guidance=guidance, out_dir=out,
                     progress=False)
    saved = load_mesh(out / "stylized.obj")
    for m in (result.mesh, saved):
        np.testing.assert_array_equal(m.faces, source.faces)
        np.testing.assert_array_equal(m.uvs, source.uvs)
        np.testing.assert_array_equal(m.face_uvs, source.face_uvs)
    np.testing.assert_array_equal(saved.vertices, result.mesh.vertices)  # OBJ is lossless
    assert np.abs(result.mesh.vertices - source.vertices).max() > 0
    # the seam copies of a corner stay on top of each other
    _, corner = np.unique(source.vertices, axis=0, return_inverse=True)
    for c in range(corner.max() + 1):
        copies = result.mesh.vertices[corner.ravel() == c]
        assert np.abs(copies - copies[0]).max() == 0.0


# --- the step benchmark replays the real step ---------------------------------------------------------------
@pytest.mark.parametrize(
    "variant", [{}, {"schedule": "official", "cage_refit": True}], ids=["paper", "official-refit"]
)
def test_bench_step_instrumented_copy_matches_stylizer_step(cfg, mesh, guidance, variant):
    """benchmarks/bench_step.py times a copy of Stylizer.step; it must stay the same computation."""
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_step.py"
    spec = importlib.util.spec_from_file_location("bench_step", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    run_cfg = cfg.override(variant)
    real, copy = Stylizer(run_cfg, mesh, guidance), Stylizer(run_cfg, mesh, guidance)
    for _ in range(5):  # 4 coarse, 1 fine
        real.step()
        parts = bench.instrumented_step(copy)
    assert set(parts) == set(bench.PARTS) and all(v >= 0 for v in parts.values())
    assert copy.iteration == real.iteration == 5
    with torch.no_grad():
        assert torch.equal(real.vertices(), copy.vertices())
        assert torch.equal(real.aux_centres(), copy.aux_centres())


def test_grad_accum_total_and_finiteness_use_every_micro_batch(cfg, guidance, mesh):
    """With ``grad_accum=2`` a non-finite first micro-batch makes the logged total non-finite and
    skips the step, though the second micro-batch is finite."""
    fine = cfg.override({"coarse_iters": 0, "cage_iters": 0, "grad_accum": 2, "iters": 2})
    st = Stylizer(fine, mesh, NaNGuidance(guidance, bad={0}))
    before = st.vertices().detach().clone()
    with pytest.warns(UserWarning, match="step skipped"):
        first = st.step()
    assert not math.isfinite(first["total"]) and st.skipped_mesh == 1
    assert torch.equal(st.vertices().detach(), before)
    second = st.step()  # both micro-batches finite: the mean of the two is logged
    assert math.isfinite(second["total"]) and st.skipped_mesh == 1


def test_every_term_is_shown_by_the_displays():
    """The progress bar, the loss curves and the notebook helpers take their terms from TERMS."""
    from geostyle_lab.method.objective import TERM_NAMES, TERMS
    from geostyle_lab.run.stylize import _postfix
    from geostyle_lab.viz import plot_loss_curves

    record = {"stage": "coarse", **{name: 1.0 for name in TERM_NAMES}}
    assert set(_postfix(record)) == {"stage", *TERM_NAMES}
    history = [{"iteration": i, **{name: 1.0 for name in TERM_NAMES}} for i in range(2)]
    titles = [ax.get_title() for ax in plot_loss_curves(history).axes]
    assert titles == list(TERM_NAMES) and "attach" in titles
    assert {t.weight for t in TERMS} >= {"lambda_attach", "lambda_cage"}

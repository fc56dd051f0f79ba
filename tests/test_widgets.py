"""Notebook helpers: sizes, pyvista backend selection, VTK window, panels run headless."""

from __future__ import annotations

import io
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from geostyle_lab import widgets as gw
from geostyle_lab.config import cpu_config, demo_config
from geostyle_lab.errors import ConfigError, ShapeError

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


# --- GEOSTYLE_NB_SIZE -----------------------------------------------------------------------
@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({}, "cpu"),
        ({"GEOSTYLE_NB_SIZE": ""}, "cpu"),
        ({"GEOSTYLE_NB_SIZE": "cpu"}, "cpu"),
        ({"GEOSTYLE_NB_SIZE": "full"}, "full"),
        ({"GEOSTYLE_NB_SIZE": " CI "}, "ci"),
        ({"GEOSTYLE_NB_SIZE": "Full"}, "full"),
    ],
)
def test_notebook_size_parsing(env, expected):
    assert gw.notebook_size(env) == expected


def test_notebook_size_rejects_unknown():
    with pytest.raises(ConfigError, match="GEOSTYLE_NB_SIZE='big'"):
        gw.notebook_size({"GEOSTYLE_NB_SIZE": "big"})


def test_by_size_picks_and_reads_env(monkeypatch):
    assert gw.by_size(1, 2, "ci") == 1
    assert gw.by_size(1, 2, "full") == 2
    assert gw.by_size(1, 2, "cpu") == 1  # the default size takes the CI value unless told
    assert gw.by_size(1, 2, "cpu", cpu=3) == 3
    monkeypatch.delenv("GEOSTYLE_NB_SIZE", raising=False)
    assert gw.by_size(1, 2, cpu=3) == 3
    monkeypatch.setenv("GEOSTYLE_NB_SIZE", "full")
    assert gw.by_size(1, 2) == 2
    with pytest.raises(ConfigError):
        gw.by_size(1, 2, "huge")


def test_notebook_config_sizes(monkeypatch):
    monkeypatch.delenv("GEOSTYLE_SDXL_MODEL", raising=False)
    ci, cpu, full = gw.notebook_config("ci"), gw.notebook_config("cpu"), gw.notebook_config("full")
    assert ci.schedule.iters < cpu.schedule.iters < full.schedule.iters == cpu_config().schedule.iters
    for c in (ci, cpu):
        assert 0 < c.schedule.coarse_iters < c.schedule.iters
    # the default size is the cpu preset itself, cut shorter: every other setting is the preset's
    assert cpu.override({"iters": 900, "coarse_iters": 300}).to_dict() == cpu_config().to_dict()
    monkeypatch.delenv("GEOSTYLE_NB_SIZE", raising=False)
    assert gw.notebook_config().schedule.iters == cpu.schedule.iters
    assert gw.notebook_config("ci", iters=5).schedule.iters == 5
    monkeypatch.setenv("GEOSTYLE_SDXL_MODEL", "/models/sdxl")
    sdxl = gw.notebook_config("full")
    assert (sdxl.guidance.backend, sdxl.guidance.model, sdxl.schedule.iters) == ("sdxl", "/models/sdxl", 3600)


# --- pyvista backend and VTK window -----------------------------------------------------------
def test_backend_default_canvas_and_env():
    assert gw.select_pyvista_backend(environ={}) == "canvas"
    assert gw.select_pyvista_backend(environ={"GEOSTYLE_PYVISTA_BACKEND": "NONE"}) == "none"
    assert gw.select_pyvista_backend("static", environ={"GEOSTYLE_PYVISTA_BACKEND": "trame"}) == "static"


def test_backend_trame_needs_trame():
    env = {"GEOSTYLE_PYVISTA_BACKEND": "trame"}
    assert gw.select_pyvista_backend(environ=env, have_trame=True) == "trame"
    assert gw.select_pyvista_backend("html", environ={}, have_trame=True) == "html"
    with pytest.warns(UserWarning, match="needs trame"):
        assert gw.select_pyvista_backend(environ=env, have_trame=False) == "canvas"


def test_backend_unknown_is_config_error():
    with pytest.raises(ConfigError, match="GEOSTYLE_PYVISTA_BACKEND"):
        gw.select_pyvista_backend(environ={"GEOSTYLE_PYVISTA_BACKEND": "ipyvtk"})


def test_vtk_window_selection():
    env: dict[str, str] = {}
    assert gw.configure_vtk_window(env) == "vtkEGLRenderWindow"
    assert env["VTK_DEFAULT_OPENGL_WINDOW"] == "vtkEGLRenderWindow"
    env = {"VTK_DEFAULT_OPENGL_WINDOW": "vtkXOpenGLRenderWindow"}  # the user's choice is kept
    assert gw.configure_vtk_window(env) == "vtkXOpenGLRenderWindow"
    env = {
        "GEOSTYLE_VTK_WINDOW": "vtkOSOpenGLRenderWindow",
        "VTK_DEFAULT_OPENGL_WINDOW": "vtkEGLRenderWindow",
    }
    assert gw.configure_vtk_window(env) == "vtkOSOpenGLRenderWindow"
    assert env["VTK_DEFAULT_OPENGL_WINDOW"] == "vtkOSOpenGLRenderWindow"
    env = {"GEOSTYLE_PYVISTA_BACKEND": "none"}  # native windows: VTK's own default
    assert gw.configure_vtk_window(env) is None and "VTK_DEFAULT_OPENGL_WINDOW" not in env
    with pytest.raises(ConfigError, match="GEOSTYLE_VTK_WINDOW"):
        gw.configure_vtk_window({"GEOSTYLE_VTK_WINDOW": "vtkNope"})


def test_show_mesh_static_renders_offscreen():
    import trimesh

    box = trimesh.creation.box()
    img = gw.show_mesh(
        (box.vertices, box.faces),
        (box.vertices * 1.5, box.faces),
        window_size=(80, 60),
        backend="static",
        display=False,
    )
    assert img.shape == (60, 160, 3) and img.dtype == np.uint8
    assert (img < 250).any() and (img == 255).any()  # something drawn on a white background
    with pytest.raises(ShapeError, match="faces must be"):
        gw.to_polydata(box.vertices, box.faces[:, :2])


def test_interactive_view_is_self_contained_html():
    import trimesh

    from geostyle_lab.viz import interactive_view_html

    box = trimesh.creation.box()
    labels = np.arange(len(box.faces)) % 2
    items = [
        gw.MeshItem(box.vertices, box.faces, scalars=labels, title="a <b>"),
        gw.MeshItem(box.vertices, box.faces),
    ]
    poster = np.full((30, 80, 3), 200, np.uint8)
    html = interactive_view_html(items, width=40, height=30, poster=poster)
    assert html.count("<figure") == 2 and html.count("data:image/png;base64,") == 2  # fallback pictures
    assert "a &lt;b&gt;" in html and "http" not in html  # escaped titles, nothing fetched
    payload = json.loads(re.search(r'<script type="application/json">(.*?)</script>', html).group(1))
    assert len(payload["items"]) == 2 and len(payload["items"][0]["palette"]) == 2
    assert interactive_view_html(items) != html  # a new element id per view


def test_progress_counts_and_run_panels_report_to_it():
    bar = gw.Progress("run").begin(3)
    bar.advance("coarse stage")
    assert (bar.value, bar.total) == (1, 3) and "1 / 3 · coarse stage" == bar.label.value
    bar.finish()
    assert bar.value == 3 and bar.bar.bar_style == "success"
    panel = gw.Panel("p", lambda v: v, sliders={"a": gw.slider(1.0, 0.0, 2.0)})
    assert panel.button in panel.widget.children and "press Run" in panel.widget.children[0].value
    auto = gw.Panel("q", lambda v: v, sliders={"a": gw.slider(1.0, 0.0, 2.0)}, auto=True)
    assert auto.button not in auto.widget.children and "released" in auto.widget.children[0].value


def test_ablation_table_is_narrow():
    class Run:
        metrics = dict.fromkeys(gw.ABLATION_KEYS, 0.123456)

    text = gw.ablation_table({"full method": Run(), "no cage loss": Run()}, sig=2)
    assert max(len(line) for line in text.splitlines()) < 90 and "0.12" in text


# --- rounding and tables -----------------------------------------------------------------------
def test_rounded():
    assert gw.rounded(0.123456, 3) == 0.123
    assert gw.rounded(123456.0, 3) == 123000.0
    assert gw.rounded(-0.0) == 0.0 and str(gw.rounded(-1e-20, 3)) == "-1e-20"
    assert gw.rounded({"a": torch.tensor([1.23456, 2.0]), "b": (np.float32(0.5), 3, True, None)}, 2) == {
        "a": [1.2, 2.0],
        "b": (0.5, 3, True, None),
    }
    assert gw.rounded(torch.tensor(9.876), 2) == 9.9


def test_metrics_table():
    text = gw.metrics_table({"full": {"iou": 0.81234, "n": 3}, "no cage": {"iou": 0.5}}, ["iou", "n"], sig=2)
    lines = text.splitlines()
    assert lines[0].split() == ["run", "iou", "n"]
    assert lines[2].split() == ["full", "0.81", "3"]
    assert lines[3].split() == ["no", "cage", "0.5", "-"]


# --- panels ---------------------------------------------------------------------------------------
def test_panel_run_set_and_errors():
    calls = []
    panel = gw.Panel(
        "sum",
        lambda v: calls.append(v) or v["a"] + v["b"],
        sliders={"a": gw.slider(1.0, 0.0, 10.0), "b": gw.slider(2.0, 0.0, 10.0)},
        show=lambda r: f"sum = {r}",
    )
    assert panel.sliders["a"].continuous_update is False
    panel.sliders["a"].value = 5.0
    assert panel.run() == 7.0 and panel.result == 7.0 and "sum = 7.0" in panel.status.value
    panel.set(b=4.0)  # not auto: no run
    assert len(calls) == 1
    assert panel.run() == 9.0
    with pytest.raises(ConfigError, match="no control 'c'"):
        panel.set(c=1)


def test_auto_panel_runs_once_per_set():
    runs = []
    panel = gw.Panel("auto", lambda v: runs.append(dict(v)), sliders=gw.matrix_sliders(), auto=True)
    panel.set(J00=2.0, J11=0.5)
    assert len(runs) == 1 and gw.matrix_from_values(runs[0]).tolist() == [[2, 0, 0], [0, 0.5, 0], [0, 0, 1]]
    panel.sliders["J22"].value = 1.5  # a single widget change (a slider release) also runs
    assert len(runs) == 2


def test_log_slider_bounds():
    s = gw.slider(0.001, 1e-5, 1.0, log=True)
    assert s.value == pytest.approx(0.001) and s.continuous_update is False
    with pytest.raises(ConfigError):
        gw.slider(1.0, 0.0, 1.0, log=True)


def test_the_weight_sliders_are_the_terms_weights():
    from geostyle_lab.method.objective import TERMS

    assert list(gw.LAMBDAS) == [t.weight for t in TERMS] and "lambda_attach" in gw.LAMBDAS
    cfg = gw.config_from_values(demo_config(), {"lambda_attach": 2.0})
    assert cfg.weights.lambda_attach == 2.0


def test_config_from_values_maps_widgets():
    base = demo_config()
    cfg = gw.config_from_values(
        base, {"lambda_sym": 5.0, "lambda_cage": 10.0, "iters": 80, "cage": True, "symmetry": True}
    )
    # the preset's coarse share kept
    expected_coarse = round(base.schedule.coarse_iters * 80 / base.schedule.iters)
    assert (
        cfg.weights.lambda_sym,
        cfg.weights.lambda_cage,
        cfg.schedule.iters,
        cfg.schedule.coarse_iters,
    ) == (5.0, 10.0, 80, expected_coarse)
    off = gw.config_from_values(
        base, {"cage": False, "symmetry": False, "local_parts": (1, 2), "text": " giraffe "}
    )
    assert (off.schedule.coarse_iters, off.weights.lambda_cage, off.symmetry.mode, off.schedule.cage_end) == (
        0,
        0.0,
        "off",
        0,
    )
    assert off.cages.local_parts == [1, 2] and off.guidance.full_prompt == "A TOK style giraffe"
    assert gw.config_from_values(base, {"local_parts": (), "text": ""}).cages.local_parts is None


def test_jacobian_panel_updates_vertices():
    import trimesh

    from geostyle_lab.geometry.samples import Sample

    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    box = box.subdivide()
    labels = (box.triangles_center[:, 0] > 0).astype(np.int64)
    sample = Sample("box", None, labels, ["left", "right"], [])
    editor = gw.JacobianEditor(box.vertices, box.faces, sample.face_labels, sample.part_names)
    panel = gw.jacobian_panel(editor, auto=False)
    panel._picture = None  # no rendering in this test
    panel.set(J00=2.0)
    result = panel.run()
    assert np.ptp(result["vertices"][:, 0]) == pytest.approx(2.0, abs=1e-6)  # J = A on all faces: A v
    panel.set(region="right", J00=1.0, J11=2.0)
    right = panel.run()["vertices"]
    assert np.ptp(right[:, 1]) > 1.2 and "det J = 2" in panel.status.value
    with pytest.raises(ConfigError, match="unknown region"):
        editor.region_mask("middle")


def test_asymmetric_bump_breaks_symmetry_one_side():
    v = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.5, 0.2, 0.0]])
    out = gw.asymmetric_bump(v, 0.1, width=10.0)
    assert out[1].tolist() == v[1].tolist()  # the negative side does not move
    assert out[0, 0] == pytest.approx(1.1)  # the farthest vertex on the positive side: full amplitude
    assert 0.5 < out[2, 0] < 0.6 and out[2, 1:].tolist() == [0.2, 0.0]  # along the normal only


# --- the stored notebooks ---------------------------------------------------------------------------
def _notebooks():
    return sorted(NOTEBOOKS.glob("*.ipynb"))


@pytest.mark.skipif(not _notebooks(), reason="notebooks not built")
def test_stored_notebooks_follow_the_rules():
    for path in _notebooks():
        nb = json.loads(path.read_text())
        cells = nb["cells"]
        code = ["".join(c["source"]) for c in cells if c["cell_type"] == "code"]
        md = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "markdown")
        assert any(src.startswith("# NBVAL_CHECK_OUTPUT") for src in code), path.name
        assert all(len(src.splitlines()) <= 20 for src in code), path.name
        assert re.findall(r"^## (\d+)\.", md, flags=re.M)[:2] == ["0", "1"], path.name
        assert "geostyle " in md, path.name  # the command for the full setting
        assert "../docs/method.md" in md, path.name
        for ref in re.findall(r"[\w./-]+\.md", md):  # every document it cites is in the repository
            target = (path.parent / ref) if ref.startswith(".") else (path.parent.parent / ref)
            assert target.is_file() or (path.parent / ref).is_file(), f"{path.name} cites {ref}"
        assert "application/vnd.jupyter.widget-state+json" in nb["metadata"].get("widgets", {}), path.name
        assert path.stat().st_size < 2_000_000, path.name
        for c in cells:
            if c["cell_type"] != "code":
                continue
            if "".join(c["source"]).startswith("# NBVAL_CHECK_OUTPUT"):
                assert c["outputs"], (
                    f"{path.name}: checked cell without outputs (run tools/build_notebooks.py)"
                )
                for out in c["outputs"]:
                    assert out.get("name") != "stderr", f"{path.name}: checked cell writes to stderr"
                    assert out["output_type"] != "error", path.name


def test_notebook_sources_in_sync():
    import subprocess
    import sys

    tool = NOTEBOOKS.parent / "tools" / "build_notebooks.py"
    done = subprocess.run([sys.executable, str(tool), "--check"], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


def test_image_grid_names_have_one_meaning_each():
    """``image_grid`` tiles images into an array (render.io); the notebook Figure is ``image_grid_figure``."""
    from matplotlib.figure import Figure

    from geostyle_lab.render.io import image_grid

    assert not hasattr(gw, "image_grid")
    fig = gw.image_grid_figure({"a": np.zeros((4, 4)), "b": np.ones((3, 4, 4))})
    assert isinstance(fig, Figure) and len([ax for ax in fig.axes if ax.get_title()]) == 2
    assert image_grid(torch.zeros(2, 3, 5, 6)).shape == (5, 12, 3)


# --- the notebook runs go through the pipeline's own loop ---------------------------------------------


@pytest.fixture(scope="module")
def tiny_setup():
    cfg = gw.notebook_config("ci").override(
        {"iters": 2, "coarse_iters": 1, "resolution": 32, "reference_resolution": 16, "aux_samples": 16}
    )
    return gw.demo_setup(cfg, source="table", style="table_tall", ref_views=2, ref_resolution=32)


def test_run_stylizer_drives_pipeline_stylize_without_global_seed(tiny_setup, monkeypatch):
    from geostyle_lab.run import stylize as driver

    calls, previews = [], []
    real = driver.stylize

    def counting(*args, **kwargs):
        calls.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(driver, "stylize", counting)
    torch.manual_seed(1234)
    state = torch.get_rng_state()
    out = gw.run_stylizer(tiny_setup, progress=False, preview=lambda st: previews.append(st.iteration),
                          preview_every=1)  # fmt: skip
    assert len(calls) == 1 and calls[0]["callbacks"]  # the pipeline's loop, with a callback
    assert torch.equal(torch.get_rng_state(), state)  # torch's global generator untouched
    assert previews == [1, 2] and len(out.history) == 2 and out.stylizer.iteration == 2
    # the same run as the pipeline's (seeded by the config alone)
    again = real(
        tiny_setup.cfg,
        tiny_setup.source.mesh,
        guidance=gw.demo_setup(
            tiny_setup.cfg, source="table", style="table_tall", ref_views=2, ref_resolution=32
        ).guidance,
        references=tiny_setup.references,
        face_labels=tiny_setup.source.face_labels,
        progress=False,
    )
    sds = [h.get("sds") for h in out.history]  # the cpu preset's coarse stage has no mesh SDS
    assert any(v is not None for v in sds) and [h.get("sds") for h in again.history] == sds


def test_run_stylizer_lets_the_kits_warnings_through(tiny_setup, monkeypatch):
    from geostyle_lab.errors import GeoStyleError
    from geostyle_lab.guidance.build import build_guidance, guidance_inputs

    s = tiny_setup
    guidance = build_guidance(**guidance_inputs(s.cfg), mesh=s.source.mesh, references=s.references)
    forward = guidance.forward

    def nan_forward(*args, **kwargs):  # every SDS loss non-finite: every step is skipped, with a warning
        out = forward(*args, **kwargs)
        return {**out, "sds": out["sds"] * float("nan")}

    monkeypatch.setattr(guidance, "forward", nan_forward)
    fine_only = s.cfg.override({"coarse_iters": 0})  # every step an SDS step (the coarse one has none)
    bad = gw.DemoSetup(s.source, s.style, s.references, fine_only, guidance)
    with pytest.warns(UserWarning, match="step skipped"), pytest.raises(GeoStyleError, match="non-finite"):
        gw.run_stylizer(bad, progress=False)


@pytest.mark.parametrize(
    "change",
    [{"seed": 5}, {"background": (0.5, 0.4, 0.3)}, {"cfg_scale": 7.5}, {"cfg_form": "standard"},
     {"lora_scale": 0.5}, {"encoder_mode": "vae"}, {"t_max": 0.5}, {"style": "STYLE"}],
    ids=lambda c: next(iter(c)),
)  # fmt: skip
def test_with_config_rebuilds_the_guidance_when_a_guidance_field_changes(tiny_setup, change, tmp_path):
    from geostyle_lab.guidance.references_io import save_references

    if "style" in change:
        save_references(tiny_setup.references, tmp_path / "refs")
        change = {"style": str(tmp_path / "refs")}
    new = tiny_setup.with_config(tiny_setup.cfg.override(change))
    assert new.guidance is not tiny_setup.guidance
    same = tiny_setup.with_config(tiny_setup.cfg.override({"lambda_sym": 3.0}))  # not a guidance field
    assert same.guidance is tiny_setup.guidance


def test_with_config_background_and_seed_reach_the_rebuilt_guidance(tiny_setup):
    from geostyle_lab.guidance.build import build_guidance, guidance_inputs

    cfg = tiny_setup.cfg.override({"background": (0.5, 0.4, 0.3), "seed": 3})
    rebuilt = tiny_setup.with_config(cfg).guidance
    s = tiny_setup
    fresh = build_guidance(**guidance_inputs(cfg), mesh=s.source.mesh, references=s.references)
    for name, value in fresh.state_dict().items():
        assert torch.equal(rebuilt.state_dict()[name], value), name


def test_to_polydata_rejects_faces_past_the_vertices():
    v = np.zeros((3, 3))
    with pytest.raises(ShapeError, match="faces index vertices"):
        gw.to_polydata(v, np.array([[0, 1, 3]]))


# --- the benchmark's stored gallery (07) ---------------------------------------------------------
def _fake_results(folder: Path, pairs, height: int = 4) -> None:
    runs = [{"row": "cpu", "pair": p, "seed": s, "chamfer_ratio": 0.1 * k}
            for k, p in enumerate(pairs) for s in (0, 1)]
    (folder / "quality_x.json").write_text(json.dumps({"runs": runs}))
    image = np.concatenate([np.full((height, 6, 3), 40 * k, np.uint8) for k in range(len(pairs))])
    Image.fromarray(image).save(folder / "quality_gallery_x.png")


def test_gallery_rows_crop_the_blocks_of_the_pairs(tmp_path):
    _fake_results(tmp_path, ["a", "b", "c"])
    every = gw.gallery_rows("_x", folder=tmp_path)
    assert every.shape == (12, 6, 3)
    rows = gw.gallery_rows("_x", pairs=["c", "a"], folder=tmp_path)
    assert rows.shape == (8, 6, 3)  # the benchmark's order, not the order asked
    assert rows[0, 0, 0] == 0 and rows[-1, 0, 0] == 80
    assert [r["pair"] for r in gw.stored_runs("_x", ["b"], folder=tmp_path)] == ["b", "b"]


def test_gallery_missing_is_none(tmp_path):
    assert gw.gallery_rows("_none", folder=tmp_path) is None
    assert gw.stored_runs("_none", folder=tmp_path) is None
    _fake_results(tmp_path, ["a"])
    assert gw.gallery_rows("_x", pairs=["zzz"], folder=tmp_path) is None


def test_stored_gallery_matches_its_json():
    rows = gw.gallery_rows()
    if rows is None:
        pytest.skip("benchmarks/results/ not there")
    blocks = {(r["row"], r["pair"]) for r in gw.stored_runs()}
    assert rows.shape[0] % len(blocks) == 0


# --- targets, cages, your own mesh (00, 06, 09) --------------------------------------------------
@pytest.fixture(scope="module")
def tiny_run(tiny_setup):
    return gw.run_stylizer(tiny_setup, progress=False)


def test_target_measures_ratio_and_bounds(tiny_setup, tiny_run):
    m = gw.target_measures(tiny_setup, tiny_run)
    assert m["chamfer_source"] > 0 and m["chamfer_result"] >= 0
    assert m["chamfer_ratio"] == pytest.approx(m["chamfer_result"] / m["chamfer_source"])
    assert 0 <= m["iou_source"] <= 1 and 0 <= m["iou_result"] <= 1 and m["inverted_faces"] >= 0


def test_cage_picture_shows_two_views_with_the_boxes(tiny_run):
    st = tiny_run.stylizer
    picture = gw.cage_picture(st, window_size=(120, 100))
    assert picture.shape == (100, 240, 3) and picture.dtype == np.uint8
    left, right = picture[:, :120].astype(int), picture[:, 120:].astype(int)
    assert left.std() > 0 and right.std() > 0
    # the boxes are drawn: a picture of the same mesh with its cages differs from one without
    with_boxes = gw.show_mesh(gw.MeshItem(st.source_vertices.numpy(), st.mesh.faces, scalars=st.face_labels),
                              window_size=(120, 100), display=False).astype(int)
    assert np.abs(with_boxes - left).max() > 0


def test_load_own_mesh_parts_choices(tmp_path):
    src, cfg = gw.load_own_mesh("sample:table", "auto")
    assert src.face_labels is None and cfg == {"num_parts": "auto"}
    src, cfg = gw.load_own_mesh("sample:table", 3)
    assert cfg == {"num_parts": 3}
    src, cfg = gw.load_own_mesh("sample:table", "sample")
    assert cfg == {} and len(src.part_names) == int(src.face_labels.max()) + 1
    labels = tmp_path / "parts.npy"
    np.save(labels, np.zeros(src.mesh.num_faces, np.int64))
    assert gw.load_own_mesh("sample:table", str(labels))[1] == {"parts": str(labels)}
    with pytest.raises(ConfigError):
        gw.load_own_mesh("sample:table", str(tmp_path / "missing.npy"))
    with pytest.raises(ConfigError):
        gw.load_own_mesh("sample:table", "everything")


def test_uploaded_mesh_path_writes_the_file(tmp_path):
    assert gw.uploaded_mesh_path((), tmp_path) is None
    content = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    path = gw.uploaded_mesh_path(({"name": "../tri.obj", "content": memoryview(content)},), tmp_path)
    assert path == tmp_path / "tri.obj" and path.read_bytes() == content  # no way out of the folder
    with pytest.raises(ConfigError, match="not a mesh"):
        gw.uploaded_mesh_path(({"name": "notes.txt", "content": b""},), tmp_path)


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".glb"])
def test_save_result_keeps_the_faces(tiny_run, tmp_path, suffix):
    from geostyle_lab.geometry.io import load_mesh

    path = gw.save_result(tiny_run, tmp_path / f"out{suffix}")
    back = load_mesh(path)
    assert back.num_faces == len(tiny_run.faces)
    with pytest.raises(ConfigError):
        gw.save_result(tiny_run, tmp_path / "out.xyz")


# --- 05: stylization with and without the symmetry losses ----------------------------------------
def test_pair_asymmetry_is_zero_on_a_mirror_mesh_and_sees_one_lengthened_part():
    from geostyle_lab.geometry.samples import load_sample
    from geostyle_lab.geometry.symmetry import detect_symmetry

    human = load_sample("humanoid")
    pairs = detect_symmetry(human.mesh.vertices)[0].pairs
    moved = human.mesh.vertices @ gw.rotation_y(40.0).numpy().T + np.array([0.3, -0.1, 0.2])  # rigid
    assert gw.mirror_asymmetry(human.mesh.vertices, pairs)["max"] < 1e-9
    assert gw.mirror_asymmetry(moved, pairs)["max"] < 1e-9
    one_arm = gw.lengthen_part(human, "arm_right", 1.6)
    per_vertex = gw.vertex_asymmetry(one_arm, pairs)
    labels = np.zeros(len(one_arm), bool)
    labels[np.unique(human.mesh.faces[human.face_labels == human.part_names.index("arm_left")])] = True
    assert gw.mirror_asymmetry(one_arm, pairs)["max"] > 0.1  # the hands are far from mirrored
    assert per_vertex[labels].mean() > 10 * np.median(per_vertex[~labels])  # the arms, not the rest


@pytest.mark.parametrize("seed", [0, 1])
def test_symmetry_losses_keep_a_one_sided_stylization_more_symmetric(seed):
    # 16 iterations (8 coarse): measured 1.4-1.7x less asymmetric with the losses over two seeds
    # with the cpu preset's SDS blur of 0.05 -> 0.01 (1.5-1.75x at 48 or 64 iterations; 1.8-2.9x
    # with the earlier 0.1 -> 0.02); so the bar is 1.25x, the losses' effect, not its size
    cfg = gw.notebook_config("ci", symmetry="on").override({"iters": 16, "coarse_iters": 8, "seed": seed})
    setup = gw.one_sided_setup(cfg, ref_views=4)
    runs = gw.symmetry_runs(setup, progress=False)
    pairs = gw.source_pairs(setup)
    asym = {name: gw.mirror_asymmetry(r.vertices, pairs)["mean"] for name, r in runs.items()}
    assert runs["without"].stylizer.cfg.symmetry.mode == "off"
    assert asym["without"] > 1.25 * asym["with symmetry losses"] > 0


# --- 08: displacement outside the picked parts ---------------------------------------------------
def test_localized_run_leaves_the_rest_where_it_was():
    cfg = gw.notebook_config("ci").override({"iters": 8, "coarse_iters": 4})
    setup = gw.demo_setup(cfg, source="quadruped", style="quadruped_giraffe", ref_views=4)
    names = setup.source.part_names
    picked = (names.index("neck"), names.index("head"))
    runs = gw.localized_runs(setup, picked, progress=False)
    local = gw.outside_displacement(setup, runs["localized"], picked)
    free = gw.outside_displacement(setup, runs["not localized"], picked)
    assert local["outside_max"] < 1e-4 < local["inside_mean"]
    assert free["outside_mean"] > 100 * local["outside_mean"] and free["outside_mean"] > 1e-3
    items = gw.displacement_items(setup, runs, picked)
    assert [it.title.split(":")[0] for it in items] == ["picked", "localized", "not localized"]


def test_part_picker_panel_draws_the_displacement(tiny_setup):
    panel = gw.part_picker_panel(tiny_setup, window_size=(80, 60))
    panel.set(local_parts=(0,))
    panel.run()
    assert "displacement outside the picked parts" in panel.status.value
    picture = np.asarray(Image.open(io.BytesIO(panel.image.value)))
    assert picture.shape[:2] == (60, 160)


# --- 07: the comparison with the baselines and a bend --------------------------------------------
def test_comparison_tiles_are_the_gallery_cut_by_method(tmp_path):
    runs = [{"method": m, "pair": "p", "seed": 0, "chamfer_ratio": 0.5} for m in ("geostyle", "n3mr")]
    (tmp_path / "comparison_p.json").write_text(json.dumps({"runs": runs}))
    image = np.zeros((96, 4 * 288, 3), np.uint8)
    for k in range(4):
        image[:, k * 288:(k + 1) * 288] = 10 * k
    Image.fromarray(image).save(tmp_path / "comparison_gallery_p.png")
    tiles = gw.comparison_tiles("p", folder=tmp_path)
    assert list(tiles) == ["source", "geostyle", "n3mr", "target"]
    assert [int(t[0, 0, 0]) for t in tiles.values()] == [0, 10, 20, 30]
    assert gw.comparison_strip("p", per_row=3, folder=tmp_path).shape == (192, 3 * 288, 3)
    assert gw.comparison_tiles("q", folder=tmp_path) is None


def test_stored_comparison_gallery_matches_its_json():
    tiles = gw.comparison_tiles("tube_longer")
    if tiles is None:
        pytest.skip("benchmarks/results/ not there")
    methods = [r["method"] for r in gw.stored_comparison("tube_longer")]
    assert list(tiles)[1:-1] == methods and all(t.shape == (96, 288, 3) for t in tiles.values())


@pytest.mark.parametrize("method", ["geostyle", "n3mr"])
def test_method_run_is_the_benchmarks_run_and_the_panel_draws_it(method):
    cfg = gw.notebook_config("ci").override({"iters": 4, "coarse_iters": 2})
    progress = gw.Progress("test")
    verts, m = gw.method_run("tube_longer", method, cfg, progress=progress)
    assert progress.value == progress.total == 4
    assert m["faces_identical"] and np.isfinite(verts).all() and m["chamfer_ratio"] < 1.0
    picture = gw.comparison_picture("tube_longer", method, verts, m)
    assert picture.shape == (192, 3 * 288, 3)


def test_bent_pair_needs_more_than_an_affine_map():
    from geostyle_lab import quality

    bent = gw.bent_pair("tube_longer", amount=0.5)
    one_part = np.zeros(len(bent.source.faces), np.int64)
    assert 0.2 < quality.affine_ceiling(bent, one_part)["affine_ratio"] < 0.8
    longer = quality.load_pair("tube_longer")  # an affine change: the ceiling reaches it
    assert quality.affine_ceiling(longer, one_part)["affine_ratio"] < 0.05

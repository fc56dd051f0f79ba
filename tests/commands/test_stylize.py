"""Tests of ``geostyle stylize``, ``geostyle eval`` and ``geostyle demo`` (in process, plus one subprocess
check that a user error prints one stderr line and no traceback)."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys

import numpy as np
import pytest

from geostyle_lab.cli import build_parser, main
from geostyle_lab.commands.stylize import build_config
from geostyle_lab.config import StylizeConfig
from geostyle_lab.geometry.io import load_mesh, save_mesh
from geostyle_lab.geometry.samples import load_sample
from geostyle_lab.guidance.references_io import render_references

SMALL = ["--set", "resolution=48", "--set", "reference_resolution=32", "--set", "views_per_iter=2",
         "--set", "aux_samples=64", "--set", "turntable_frames=4", "--no-progress"]
METRIC_KEYS = ("silhouette_iou_source", "silhouette_iou_result", "chamfer_to_source", "inverted_faces",
               "faces_identical")


@pytest.fixture(scope="module")
def style_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli_style") / "giraffe"
    render_references(load_sample("quadruped_giraffe").mesh, n_views=4, out_dir=out, resolution=64)
    return out


@pytest.fixture(scope="module")
def stylized(style_dir, tmp_path_factory):
    """One ``geostyle stylize`` run on the quadruped sample: (exit code, stdout, output folder)."""
    out = tmp_path_factory.mktemp("cli_run") / "out"
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = main(["stylize", "--mesh", "sample:quadruped", "--style", str(style_dir), "--out", str(out),
                     "--iters", "4", *SMALL])
    return code, buffer.getvalue(), out


def one_error_line(err: str, command: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"geostyle {command}: error: ")
    assert "Traceback" not in err
    return lines[0]


def test_stylize_writes_the_outputs(stylized):
    code, stdout, out = stylized
    assert code == 0
    for name in ("stylized.obj", "config.yaml", "metrics.json", "loss_curves.png", "turntable.gif",
                 "comparison.png"):
        assert (out / name).is_file(), name
    assert f"results in {out}" in stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["iterations"] == 4 and metrics["faces_identical"] is True
    cfg = StylizeConfig.from_yaml(out / "config.yaml")
    assert (cfg.schedule.iters, cfg.schedule.coarse_iters) == (4, 2)
    assert (cfg.render.resolution, cfg.guidance.reference_resolution) == (48, 32)
    source = load_sample("quadruped").mesh
    result = load_mesh(out / "stylized.obj")
    np.testing.assert_array_equal(result.faces, source.faces)
    assert result.vertices.shape == source.vertices.shape


def test_bad_mesh_path_is_one_line_exit_2_without_traceback(style_dir, tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "geostyle_lab.cli", "stylize", "--mesh", str(tmp_path / "missing.obj"),
         "--style", str(style_dir), "--out", str(tmp_path / "out"), "--iters", "4", "--no-progress"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    line = one_error_line(proc.stderr, "stylize")
    assert "missing.obj" in line
    assert not (tmp_path / "out").exists()


def test_existing_output_without_overwrite_exits_2(style_dir, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    code = main(["stylize", "--mesh", "sample:quadruped", "--style", str(style_dir), "--out", str(out),
                 "--iters", "4", *SMALL])
    assert code == 2
    assert "--overwrite" in one_error_line(capsys.readouterr().err, "stylize")
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"] and (out / "keep.txt").read_text() == "mine"


def test_unknown_set_key_exits_2(style_dir, tmp_path, capsys):
    code = main(["stylize", "--mesh", "sample:quadruped", "--style", str(style_dir), "--out",
                 str(tmp_path / "out"), "--set", "no_such_key=3", "--no-progress"])
    assert code == 2
    assert "no_such_key" in one_error_line(capsys.readouterr().err, "stylize")
    assert not (tmp_path / "out").exists()


def test_bad_set_value_and_unknown_sample_exit_2(style_dir, tmp_path, capsys):
    base = ["stylize", "--style", str(style_dir), "--out", str(tmp_path / "out"), "--no-progress"]
    assert main([*base, "--mesh", "sample:quadruped", "--set", "iters=many"]) == 2
    assert "iters" in one_error_line(capsys.readouterr().err, "stylize")
    assert main([*base, "--mesh", "sample:unicorn"]) == 2
    assert "unicorn" in one_error_line(capsys.readouterr().err, "stylize")


def test_flags_build_the_config():
    parser = build_parser()
    args = parser.parse_args(["stylize", "--mesh", "m.obj", "--out", "o", "--text", "giraffe",
                              "--iters", "10", "--local-parts", "1,3", "--symmetry", "off", "--seed", "7",
                              "--set", "lambda_sym=5"])
    cfg = build_config(args)
    assert cfg.guidance.full_prompt == "A TOK style giraffe"
    assert (cfg.schedule.iters, cfg.schedule.coarse_iters) == (10, 5)  # a short run keeps both stages
    assert cfg.cages.local_parts == [1, 3] and cfg.symmetry.mode == "off"
    assert cfg.run.seed == 7 and cfg.weights.lambda_sym == 5.0
    demo = build_config(parser.parse_args(["demo", "--iters", "6"]), base=StylizeConfig().override(
        {"coarse_iters": 80, "iters": 160}))
    assert (demo.schedule.iters, demo.schedule.coarse_iters) == (6, 3)


def test_eval_prints_json_metrics(stylized, style_dir, tmp_path, capsys):
    _, _, out = stylized
    source = save_mesh(tmp_path / "source.obj", load_sample("quadruped").mesh)
    code = main(["eval", "--source", str(source), "--result", str(out / "stylized.obj"),
                 "--style", str(style_dir), "--json"])
    assert code == 0
    metrics = json.loads(capsys.readouterr().out)
    for key in METRIC_KEYS:
        assert key in metrics
    assert metrics["faces_identical"] is True and metrics["inverted_faces"] == 0
    assert 0.0 < metrics["silhouette_iou_result"] <= 1.0
    # the CLI's numbers are the ones the run wrote
    written = json.loads((out / "metrics.json").read_text())
    assert metrics["silhouette_iou_source"] == pytest.approx(written["silhouette_iou_source"], abs=1e-6)
    assert metrics["inverted_faces"] == written["inverted_faces"]
    assert main(["eval", "--source", str(tmp_path / "nope.obj"), "--result", str(source)]) == 2
    assert "nope.obj" in one_error_line(capsys.readouterr().err, "eval")


def test_demo_runs_and_says_where_the_results_are(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--iters", "6", "--no-progress"]) == 0
    stdout = capsys.readouterr().out
    assert f"results in {out}" in stdout
    for name in ("stylized.obj", "source.obj", "metrics.json", "comparison.png", "turntable.gif",
                 "style/views.json"):
        assert (out / name).is_file(), name
    assert json.loads((out / "metrics.json").read_text())["iterations"] == 6
    assert main(["demo", "--out", str(out), "--iters", "6", "--no-progress"]) == 2  # not without --overwrite

"""Tests of geostyle_lab.batch and ``geostyle batch``: manifests, stable ids, Ray runs, resume, table.

Manifest, id, dry-run and table tests need no Ray. The Ray tests share ONE local Ray session
(module fixture, 2 CPUs) and run tiny jobs (4 iterations at 48²) of the bundled samples toward
references rendered once from ``table_tall``; they run in order and build on one output folder:
2 jobs, then the 4-job grid (only the 2 new jobs run), then one job's results deleted plus a bad
mesh (only those 2 run; the bad one fails alone).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from geostyle_lab import batch
from geostyle_lab.cli import main
from geostyle_lab.errors import ConfigError

TINY = {
    "iters": 4,
    "resolution": 48,
    "reference_resolution": 32,
    "aux_samples": 32,
    "views_per_iter": 1,
    "turntable_frames": 4,
}
ID = re.compile(r"^[a-z0-9_.=,+-]+-[0-9a-f]{8}$")


def _manifest(**extra):
    data = {"base": {"preset": "demo", "style": "refs", "overrides": dict(TINY)}}
    data.update(extra)
    return data


def _ids(data, root="."):
    return [j.id for j in batch.expand_manifest(data, source="m.yaml", root=root).jobs]


# --------------------------------------------------------------------------------------------
# manifests and ids (no Ray)
# --------------------------------------------------------------------------------------------
def test_grid_expands_to_the_product_with_unique_readable_ids():
    data = _manifest(
        grid={
            "mesh": ["sample:table", "sample:quadruped", "sample:humanoid"],
            "overrides": {"lambda_sym": [0, 1, 10], "symmetry": [True, False]},  # YAML's on/off
        }
    )
    m = batch.expand_manifest(data, source="m.yaml")
    assert len(m.jobs) == 18
    assert len({j.id for j in m.jobs}) == 18
    assert all(ID.match(j.id) for j in m.jobs)
    first = m.jobs[0]
    assert first.id.startswith("table-refs-lambda_sym=0-symmetry=on-")
    assert first.overrides == {"lambda_sym": 0.0, "symmetry": "on"}
    assert first.config.symmetry.mode == "on" and first.config.weights.lambda_sym == 0.0
    assert (
        first.config.schedule.iters == 4 and first.config.schedule.coarse_iters == 2
    )  # short runs: half coarse
    assert Path(first.config.guidance.style).is_absolute()
    assert {j.config.symmetry.mode for j in m.jobs} == {"on", "off"}


def test_ids_are_stable_content_hashes():
    jobs = [
        {"mesh": "sample:table", "overrides": {"lambda_sym": 1}},
        {"mesh": "sample:quadruped", "style": "other", "overrides": {"lambda_reg": 0.5, "seed": 3}},
        {"mesh": "sample:table", "name": "Named Job!", "overrides": ["lambda_sym=5"]},
    ]
    ids = _ids(_manifest(jobs=jobs))
    assert _ids(_manifest(jobs=jobs)) == ids  # same manifest, same ids
    assert _ids(_manifest(jobs=jobs[::-1])) == ids[::-1]  # reordering keeps them
    reordered_keys = dict(jobs[1], overrides={"seed": 3, "lambda_reg": 0.5})
    assert _ids(_manifest(jobs=[reordered_keys]))[0].endswith(ids[1][-8:])
    # equal values spelled differently are the same content
    assert _ids(_manifest(jobs=[{"mesh": "sample:table", "overrides": {"lambda_sym": "1.0"}}])) == ids[:1]
    # different content, different hash: an override, the base, the style
    assert _ids(_manifest(jobs=[{"mesh": "sample:table", "overrides": {"lambda_sym": 2}}]))[0] != ids[0]
    other_base = _manifest(jobs=jobs[:1])
    other_base["base"]["overrides"]["iters"] = 5
    assert _ids(other_base)[0] != ids[0]
    assert ids[2].startswith("named_job-")
    # a grid job equal to a listed job gets the same id, and the duplicate is an error
    grid = {"mesh": "sample:table", "overrides": {"lambda_sym": [1]}}
    assert _ids(_manifest(grid=grid)) == ids[:1]
    with pytest.raises(ConfigError, match=r"m\.yaml: grid #0: the same job as jobs\[0\]"):
        _ids(_manifest(jobs=jobs[:1], grid=grid))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"jobz": []}, r"top level: unknown key 'jobz'"),
        ({"jobs": [{"mesh": "sample:table"}, {"style": "x"}]}, r"jobs\[1\]: missing key 'mesh'"),
        (
            {"jobs": [{"mesh": "sample:table", "overrides": {"lambda_sim": 1}}]},
            r"unknown config key 'lambda_sim'",
        ),
        ({"jobs": [{"mesh": "sample:table", "overrides": {"lambda_sym": "lots"}}]}, r"lambda_sym='lots'"),
        ({"jobs": [{"mesh": "sample:teapot"}]}, r"jobs\[0\]\.mesh: unknown sample 'teapot'"),
        ({"jobs": [{"mesh": "sample:table", "color": 1}]}, r"jobs\[0\]: unknown key 'color'"),
        ({"grid": {"mesh": [], "overrides": {}}}, r"grid\.mesh: empty list"),
        ({"grid": {"mesh": "sample:table", "overrides": {"seed": []}}}, r"grid\.overrides\.seed: empty list"),
        ({"grid": {"mesh": "sample:table", "overrides": [1, 2]}}, r"grid\.overrides: expected a mapping"),
        ({"jobs": "sample:table"}, r"jobs: expected a list"),
        ({"base": {"preset": "fast"}, "jobs": [{"mesh": "sample:table"}]}, r"base\.preset='fast'"),
        ({"base": {"preset": "demo"}, "jobs": [{"mesh": "sample:table"}]}, r"jobs\[0\]: no style"),
        ({"jobs": []}, r"no jobs"),
    ],
)
def test_manifest_errors_name_the_file_and_key(tmp_path, change, message):
    data = _manifest(jobs=[{"mesh": "sample:table"}])
    data.update(change)
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as err:
        batch.load_manifest(path)
    text = str(err.value)
    assert text.startswith(f"{path}: ") and "\n" not in text
    assert re.search(message, text), text


def test_cli_dry_run_lists_jobs_without_ray(tmp_path, monkeypatch, capsys):
    def no_ray():
        raise AssertionError("dry-run must not touch Ray")

    monkeypatch.setattr(batch, "import_ray", no_ray)
    path = tmp_path / "m.yaml"
    path.write_text(
        "base: {preset: demo, style: refs}\n"
        "jobs: [{mesh: meshes/cat.obj, name: cat, overrides: {seed: 2}}]\n"
        "grid: {mesh: sample:table, overrides: {lambda_sym: [0, 10], symmetry: [on, off]}}\n"
    )
    assert main(["batch", str(path), "--out", str(tmp_path / "out"), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].startswith("5 jobs from")
    assert re.search(r"cat-[0-9a-f]{8}\s+mesh=meshes/cat\.obj\s+style=refs\s+seed=2", out)
    assert "lambda_sym=10 symmetry=off" in out
    assert not (tmp_path / "out").exists()


def test_cli_bad_manifest_exits_2_with_one_line(tmp_path, capsys):
    path = tmp_path / "m.yaml"
    path.write_text("jobs:\n  - {mesh: sample:table, style: refs, overrides: {iterz: 3}}\n")
    assert main(["batch", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(path) in err and "'iterz'" in err
    assert main(["batch", str(tmp_path / "none.yaml"), "--out", str(tmp_path / "o"), "--dry-run"]) == 2
    assert "manifest file not found" in capsys.readouterr().err


def test_importable_without_ray_and_clear_error():
    code = (
        "import sys; sys.modules['ray'] = None\n"
        "import geostyle_lab.batch as b, geostyle_lab.commands.batch\n"
        "from geostyle_lab.errors import ConfigError\n"
        "try:\n    b.import_ray()\nexcept ConfigError as e:\n    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "batch runs need Ray" in out and batch.RAY_REQUIREMENT in out


def test_sort_rows_and_summary_files(tmp_path):
    rows = [
        {"id": "a", "status": "done", "chamfer_to_source": 0.3, "seconds": 2.0, "thumbnail": "jobs/a/c.png"},
        {"id": "b", "status": "failed", "chamfer_to_source": None, "error": "MeshError: x", "seconds": 0.1},
        {"id": "c", "status": "done", "chamfer_to_source": 0.1, "seconds": 5.0, "thumbnail": ""},
    ]
    assert [r["id"] for r in batch.sort_rows(rows, "chamfer_to_source")] == ["c", "a", "b"]
    assert [r["id"] for r in batch.sort_rows(rows, "-chamfer_to_source")] == ["a", "c", "b"]
    assert [r["id"] for r in batch.sort_rows(rows, "-seconds")] == ["c", "a", "b"]
    assert [r["id"] for r in batch.sort_rows(rows, "status")] == ["a", "c", "b"]  # stable on ties
    with pytest.raises(ConfigError, match="--sort 'chamfer'"):
        batch.sort_rows(rows, "chamfer")
    paths = batch.write_summary(rows, tmp_path, sort="-seconds")
    table = list(csv.DictReader(paths["csv"].open()))
    assert [r["id"] for r in table] == ["c", "a", "b"]
    assert list(table[0]) == list(batch.SUMMARY_COLUMNS)
    assert table[2]["error"] == "MeshError: x" and table[2]["chamfer_to_source"] == ""
    md = paths["md"].read_text()
    assert "![a](jobs/a/c.png)" in md and md.index("| c |") < md.index("| a |")
    page = paths["html"].read_text()
    assert "<img src='jobs/a/c.png'" in page and "addEventListener('click'" in page
    assert "data-v='0.3'" in page and page.count("<tr>") == 4


# --------------------------------------------------------------------------------------------
# Ray runs (one local session for the module)
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray")
    saved = {k: os.environ.get(k) for k in ("RAY_USAGE_STATS_ENABLED", "RAY_DEDUP_LOGS")}
    os.environ.update(RAY_USAGE_STATS_ENABLED="0", RAY_DEDUP_LOGS="0")
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        object_store_memory=100 * 1024 * 1024,
        logging_level="WARNING",
    )
    try:
        yield ray
    finally:
        ray.shutdown()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    from geostyle_lab.geometry.samples import load_sample
    from geostyle_lab.guidance.references_io import render_references

    root = tmp_path_factory.mktemp("batch")
    render_references(load_sample("table_tall").mesh, n_views=4, out_dir=root / "refs", resolution=64)
    (root / "bad.obj").write_text("this is not a mesh\n")
    return root


def _write(root: Path, data: dict) -> Path:
    path = root / "m.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _grid(lambdas):
    return {"mesh": ["sample:table", "sample:quadruped"], "overrides": {"lambda_sym": lambdas}}


def _job_json(out: Path, job_id: str) -> dict:
    return json.loads((out / "jobs" / job_id / "job.json").read_text())


def test_ray_two_jobs_then_grid_of_four_runs_only_the_new(ray_session, workdir, capsys):
    out = workdir / "out"
    first = batch.run_batch(
        batch.load_manifest(_write(workdir, _manifest(grid=_grid([0])))), out, progress=False
    )
    assert first.ok and len(first.ran) == 2 and not first.skipped
    before = {i: _job_json(out, i) for i in first.ran}

    path = _write(workdir, _manifest(grid=_grid([0, 10])))
    assert main(["batch", str(path), "--out", str(out), "--no-progress", "--sort", "chamfer_to_source"]) == 0
    assert "4 jobs, 2 ran, 2 already done, 0 failed" in capsys.readouterr().out
    ids = [j.id for j in batch.load_manifest(path).jobs]
    assert set(first.ran) <= set(ids)
    for i in ids:
        record = _job_json(out, i)
        assert record["status"] == "done" and record["runs"] == 1
        if i in before:  # untouched by the second run
            assert record["started"] == before[i]["started"]
        assert (out / "jobs" / i / "metrics.json").is_file() and (out / "jobs" / i / "stylized.obj").is_file()
    table = list(csv.DictReader((out / "summary.csv").open()))
    assert sorted(r["id"] for r in table) == sorted(ids)
    chamfers = [float(r["chamfer_to_source"]) for r in table]
    assert chamfers == sorted(chamfers) and all(0 < c < 0.1 for c in chamfers)
    for r in table:
        assert r["status"] == "done" and r["error"] == "" and r["iterations"] == "4"
        assert r["faces_identical"] == "true" and r["inverted_faces"] == "0"
        assert 0 <= float(r["silhouette_iou_result"]) <= 1 and float(r["seconds"]) > 0
        assert (out / r["thumbnail"]).is_file() and r["thumbnail"] == f"jobs/{r['id']}/comparison.png"
    # the sweep changes the result: lambda_sym=0 vs 10 differ on the symmetric table
    table_rows = {r["overrides"]: r for r in table if r["mesh"] == "sample:table"}
    assert table_rows["lambda_sym=0"]["chamfer_to_source"] != table_rows["lambda_sym=10"]["chamfer_to_source"]
    assert (out / "summary.html").read_text().count("<tr>") == 5


def test_ray_bad_job_fails_alone_and_unfinished_jobs_resume(ray_session, workdir):
    out = workdir / "out"
    data = _manifest(grid=_grid([0, 10]), jobs=[{"mesh": "bad.obj", "name": "broken"}])
    manifest = batch.load_manifest(_write(workdir, data))
    ids = [j.id for j in manifest.jobs]
    broken, grid_ids = ids[0], ids[1:]
    assert broken.startswith("broken-")
    # simulate a job whose worker died at iteration 2 of 4: a checkpoint there, job.json "running"
    lost = grid_ids[1]
    job = manifest.jobs[2]
    assert job.id == lost
    straight = json.loads((out / "jobs" / lost / "metrics.json").read_text())
    shutil.rmtree(out / "jobs" / lost)
    threads = torch.get_num_threads()
    try:
        half = batch.run_job(
            dataclasses.replace(job, config=job.config.override({"iters": 2})), out / "jobs" / lost, threads=1
        )
    finally:
        torch.set_num_threads(threads)
    assert half["status"] == "done" and half["iterations"] == 2
    half_history = json.loads((out / "jobs" / lost / "history.json").read_text())
    record = _job_json(out, lost)
    record["status"] = "running"
    (out / "jobs" / lost / "job.json").write_text(json.dumps(record))

    result = batch.run_batch(manifest, out, progress=False, sort="-seconds")
    assert sorted(result.ran) == sorted([broken, lost])
    assert sorted(result.skipped) == sorted(i for i in grid_ids if i != lost)
    assert result.failed == [broken]
    record = _job_json(out, broken)
    assert record["status"] == "failed" and record["error"].startswith("MeshError: ")
    assert "bad.obj" in record["error"] and "\n" not in record["error"]
    resumed = _job_json(out, lost)
    assert resumed["status"] == "done" and resumed["resumed_from"].endswith("latest.pt")
    assert resumed["runs"] == 2 and resumed["metrics"]["iterations"] == 4
    history = json.loads((out / "jobs" / lost / "history.json").read_text())
    assert len(history) == 4 and history[:2] == half_history  # loaded (timings too), not recomputed
    # resuming continued the same run: the result is the uninterrupted one
    for key in ("chamfer_to_source", "silhouette_iou_result"):
        assert resumed["metrics"][key] == pytest.approx(straight[key], rel=1e-4, abs=1e-7)
    assert all(_job_json(out, i)["runs"] == 1 for i in grid_ids if i != lost)
    table = {r["id"]: r for r in csv.DictReader((out / "summary.csv").open())}
    assert len(table) == 5 and table[broken]["status"] == "failed"
    assert table[broken]["error"] == record["error"] and table[broken]["chamfer_to_source"] == ""
    assert all(table[i]["status"] == "done" and table[i]["chamfer_to_source"] for i in grid_ids)
    assert table[lost]["iterations"] == "4"


def test_ray_resources_beyond_the_cluster_are_refused(ray_session, workdir):
    manifest = batch.load_manifest(_write(workdir, _manifest(jobs=[{"mesh": "sample:table"}])))
    with pytest.raises(ConfigError, match=r"--cpus-per-job 3: the largest Ray node has 2 CPUs"):
        batch.run_batch(manifest, workdir / "too_big", cpus_per_job=3, progress=False)
    with pytest.raises(ConfigError, match=r"--gpus-per-job 1: the largest Ray node has 0 GPUs"):
        batch.run_batch(manifest, workdir / "too_big", gpus_per_job=1, progress=False)
    assert not list((workdir / "too_big" / "jobs").iterdir())

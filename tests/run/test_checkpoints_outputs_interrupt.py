"""Fault injection into a run (run/checkpoints.py, run/outputs.py, run/interrupt.py): torn
checkpoints, unwritable outputs, a full disk, Ctrl-C at a random moment followed by resume, a
second Ctrl-C while writing, and resuming another run.

Tiny runs throughout (the 320-face ellipsoid of tests/run/test_stylizer.py, 32² renders, 1 view per
iteration): each run takes well under a second once the modules are imported.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from geostyle_lab.cli import main
from geostyle_lab.config import StylizeConfig
from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.mesh import Mesh
from geostyle_lab.geometry.samples import load_sample
from geostyle_lab.guidance.base import Guidance
from geostyle_lab.guidance.build import build_guidance, guidance_inputs
from geostyle_lab.guidance.references_io import render_references
from geostyle_lab.run.stylize import stylize

pytestmark = pytest.mark.usefixtures("one_torch_thread")
REPO = Path(__import__("geostyle_lab").__file__).resolve().parents[1]  # the package under test


@pytest.fixture(autouse=True)
def quick_loss_curves(monkeypatch):
    """matplotlib's loss-curve figure takes seconds on a busy CPU and is not under test here."""
    from geostyle_lab import viz

    def plot_loss_curves(history, path, **kwargs):
        Path(path).write_bytes(b"loss curves")
        return Path(path)

    monkeypatch.setattr(viz, "plot_loss_curves", plot_loss_curves)


@pytest.fixture(scope="module")
def style_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("faults_style") / "giraffe"
    render_references(load_sample("quadruped_giraffe").mesh, n_views=4, out_dir=out, resolution=32)
    return out


@pytest.fixture(scope="module")
def cfg(style_dir):
    return StylizeConfig().override({
        "iters": 8, "coarse_iters": 4, "resolution": 32, "reference_resolution": 16,
        "views_per_iter": 1, "aux_samples": 16, "style": str(style_dir), "checkpoint_every": 2,
        "preview_every": 0, "turntable_frames": 2,
    })


@pytest.fixture(scope="module")
def guidance(cfg):
    return build_guidance(**guidance_inputs(cfg))


@pytest.fixture(scope="module")
def mesh():
    s = trimesh.creation.icosphere(subdivisions=2)
    return Mesh(vertices=np.asarray(s.vertices) * [1.0, 0.6, 0.8] * 10 + [3.0, -2.0, 5.0],
                faces=np.asarray(s.faces, dtype=np.int64))


@pytest.fixture(scope="module")
def straight(cfg, mesh, guidance):
    """The uninterrupted run's stylized vertices."""
    return stylize(cfg, mesh, guidance=guidance, progress=False).mesh.vertices


def run(cfg, mesh, guidance, out, **kw):
    return stylize(cfg, mesh, guidance=guidance, out_dir=out, progress=False, **kw)


def one_error_line(err: str, command: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"geostyle {command}: error: ") and "Traceback" not in err, err
    return lines[0]


def checkpoint_iteration(path: Path) -> int:
    return int(torch.load(path, weights_only=False)["iteration"])


# --- torn checkpoints ------------------------------------------------------------------------------
def test_torn_latest_falls_back_to_the_newest_intact_checkpoint(cfg, mesh, guidance, straight, tmp_path):
    out = tmp_path / "run"
    run(cfg, mesh, guidance, out)
    ckpts = out / "checkpoints"
    for name in ("latest.pt", f"ckpt_{cfg.schedule.iters:06d}.pt"):  # a kill or full disk during the write
        data = (ckpts / name).read_bytes()
        (ckpts / name).write_bytes(data[: len(data) // 3])
    torn = r"latest\.pt: unreadable checkpoint.*ckpt_000006\.pt \(iteration 6\)"
    with pytest.warns(UserWarning, match=torn):
        resumed = run(cfg, mesh, guidance, out, resume=True)
    assert resumed.metrics["iterations"] == cfg.schedule.iters
    np.testing.assert_array_equal(resumed.mesh.vertices, straight)
    assert checkpoint_iteration(ckpts / "latest.pt") == cfg.schedule.iters  # rewritten intact


def test_every_checkpoint_torn_is_one_line_error(cfg, mesh, guidance, tmp_path, capsys):
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "latest.pt").write_bytes(b"PK\x03\x04 torn")
    with pytest.raises(ConfigError, match="no readable checkpoint.*--overwrite"):
        run(cfg, mesh, guidance, out, resume=True)


def test_checkpoint_write_is_atomic(cfg, mesh, guidance, tmp_path, monkeypatch):
    out = tmp_path / "run"
    run(cfg, mesh, guidance, out)
    latest = out / "checkpoints" / "latest.pt"
    before = latest.read_bytes()

    def full_disk(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)
    from geostyle_lab.errors import OutputError
    from geostyle_lab.run.stylizer import Stylizer

    st = Stylizer(cfg, mesh, guidance)
    with pytest.raises(OutputError, match=r"ckpt_000000\.pt: cannot write \(disk full"):
        st.save_checkpoint(out / "checkpoints")
    assert latest.read_bytes() == before  # untouched
    assert not [p for p in (out / "checkpoints").iterdir() if ".tmp" in p.name]


# --- unwritable outputs ------------------------------------------------------------------------------
def _chmod_blocks_writes(folder: Path) -> bool:
    folder.chmod(0o500)
    try:
        (folder / "probe").write_text("x")
    except PermissionError:
        return True
    (folder / "probe").unlink()
    return False


def test_read_only_output_is_one_line_error(style_dir, tmp_path, capsys):
    parent = tmp_path / "ro"
    parent.mkdir()
    if not _chmod_blocks_writes(parent):
        parent.chmod(0o700)
        pytest.skip("running as root: chmod does not stop writes (see the file-in-the-way tests)")
    try:
        code = main(["render", "sample:table", "--out", str(parent / "r"), "--views", "1", "--res", "16",
                     "--no-progress"])
        line = one_error_line(capsys.readouterr().err, "render")
        assert code == 2 and str(parent / "r") in line and "permission denied" in line
    finally:
        parent.chmod(0o700)


@pytest.fixture
def blocker(tmp_path):
    """A file where the commands expect a folder: FILE/sub cannot be created (NotADirectoryError)."""
    path = tmp_path / "afile"
    path.write_text("not a folder")
    return path


SMALL = ["--set", "resolution=32", "--set", "reference_resolution=16", "--set", "views_per_iter=1",
         "--set", "aux_samples=16", "--set", "turntable_frames=2", "--no-progress"]


def test_out_below_a_file_is_one_line_error_in_every_command(style_dir, blocker, tmp_path, capsys):
    target = blocker / "sub"
    manifest = tmp_path / "m.yaml"
    manifest.write_text(f"base:\n  style: {style_dir}\njobs:\n  - mesh: sample:table\n")
    commands = {
        "stylize": ["stylize", "--mesh", "sample:table", "--style", str(style_dir), "--out", str(target),
                    "--iters", "2", *SMALL],
        "render": ["render", "sample:table", "--out", str(target), "--views", "1", "--res", "16",
                   "--no-progress"],
        "references": ["references", "sample:table", "--out", str(target), "--views", "1", "--res", "16",
                       "--no-progress"],
        "parts": ["parts", "sample:table", "--num-parts", "2", "--out", str(target / "labels.npy")],
        "batch": ["batch", str(manifest), "--out", str(target), "--no-progress"],
    }
    for command, argv in commands.items():
        code = main(argv)
        line = one_error_line(capsys.readouterr().err, command)
        assert code == 2 and str(blocker) in line, (command, line)
    assert blocker.read_text() == "not a folder"


def test_parts_out_is_an_existing_folder(tmp_path, capsys):
    folder = tmp_path / "labels.npy"
    folder.mkdir()
    code = main(["parts", "sample:table", "--num-parts", "2", "--out", str(folder), "--overwrite"])
    line = one_error_line(capsys.readouterr().err, "parts")
    assert code == 2 and "is a folder" in line and folder.is_dir()


FULL_DISK = r"""
import contextlib, io, json, resource, sys
from geostyle_lab.cli import main
hard = resource.getrlimit(resource.RLIMIT_FSIZE)[1]
results = {}
for name, (limit, argv) in json.loads(sys.argv[1]).items():
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(argv)
    results[name] = [code, err.getvalue()]
print(json.dumps(results))
"""


def test_full_disk_is_one_line_error(style_dir, tmp_path):
    """RLIMIT_FSIZE makes every write past the limit fail (EFBIG), like a full disk; Python ignores
    SIGXFSZ, so the writes raise in the process instead of killing it."""
    out = tmp_path / "out"
    commands = {  # name: (largest file in bytes, argv)
        "stylize": (150_000, ["stylize", "--mesh", "sample:table", "--style", str(style_dir), "--out",
                              str(out / "s"), "--iters", "2", "--set", "checkpoint_every=1", *SMALL]),
        "render": (2_000, ["render", "sample:table", "--out", str(out / "r"), "--views", "2", "--res", "128",
                           "--no-progress"]),
        "references": (2_000, ["references", "sample:table", "--out", str(out / "f"), "--views", "2", "--res",
                               "128", "--no-progress"]),
    }
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    proc = subprocess.run([sys.executable, "-c", FULL_DISK, json.dumps(commands)],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    for name, (code, err) in results.items():
        line = one_error_line(err, name)
        assert code == 2 and "cannot write (disk full" in line and str(out) in line, (name, line)
    assert not list(out.rglob("*.tmp*")) and not (out / "s" / ".staging").exists()


def _full_disk(after: int):
    """A writer that succeeds ``after`` times, then writes half its data and fails as a full disk."""
    calls = [0]

    def fail(path, data):
        calls[0] += 1
        if calls[0] > after:
            Path(path).write_bytes(bytes(data)[: len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        Path(path).write_bytes(bytes(data))

    return fail


def test_parts_overwrite_on_a_full_disk_keeps_the_earlier_files(tmp_path, monkeypatch, capsys):
    from geostyle_lab.commands import parts as parts_command

    out = tmp_path / "good.npy"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["parts", "sample:table", "--num-parts", "3", "--out", str(out)]) == 0
    before = snapshot(tmp_path)

    def torn_png(path, *args, **kwargs):  # the disk fills up in the middle of the picture
        Path(path).write_bytes(b"\x89PNG half a picture")
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(parts_command, "save_parts_png", torn_png)
    capsys.readouterr()
    assert main(["parts", "sample:table", "--num-parts", "4", "--out", str(out), "--overwrite"]) == 2
    line = one_error_line(capsys.readouterr().err, "parts")
    assert "good.png: cannot write (disk full" in line and ".tmp" not in line
    assert snapshot(tmp_path) == before  # the 3-part labels and their picture, no temporary file


def test_references_overwrite_on_a_full_disk_keeps_the_earlier_set(tmp_path, monkeypatch, capsys):
    from geostyle_lab.guidance import references_io

    out = tmp_path / "refs"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["references", "sample:table", "--out", str(out), "--views", "4", "--res", "16",
                     "--no-progress"]) == 0
    before = snapshot(out)
    monkeypatch.setattr(references_io, "_write_file", _full_disk(after=2), raising=False)
    capsys.readouterr()
    assert main(["references", "sample:table_tall", "--out", str(out), "--views", "3", "--res", "16",
                 "--overwrite", "--no-progress"]) == 2
    line = one_error_line(capsys.readouterr().err, "references")
    assert "cannot write (disk full" in line and ".tmp" not in line
    assert snapshot(out) == before  # the four earlier views and their views.json, nothing else


# --- Ctrl-C ------------------------------------------------------------------------------------------
@contextlib.contextmanager
def sigint_catcher():
    """SIGINTs outside the run's own handler are caught here instead of stopping pytest."""
    stray: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda *a: stray.append(1))
    try:
        yield stray
    finally:
        signal.signal(signal.SIGINT, previous)


class SigintGuidance(Guidance):
    """Sends SIGINT to this process in the middle of guidance call ``at`` (inside a step)."""

    def __init__(self, inner, at):
        super().__init__()
        self.inner, self.at, self.calls = inner, at, 0

    def forward(self, images, views=None, generator=None):
        if self.calls == self.at:
            os.kill(os.getpid(), signal.SIGINT)
        self.calls += 1
        return self.inner(images, views, generator=generator)


def test_ctrl_c_inside_a_step_saves_the_completed_iteration(cfg, mesh, guidance, straight, tmp_path):
    out = tmp_path / "run"
    cfg_long = cfg.override({"checkpoint_every": 0})
    with sigint_catcher() as stray:
        # call 2 is iteration 1's aux (cage) SDS: the interrupt lands before that iteration's cage step
        part = run(cfg_long, mesh, SigintGuidance(guidance, at=2), out)
    assert not stray
    assert part.interrupted and part.metrics["iterations"] == 2  # iteration 1 finished, then stopped
    assert checkpoint_iteration(out / "checkpoints" / "latest.pt") == 2
    assert json.loads((out / "metrics.json").read_text())["iterations"] == 2
    resumed = run(cfg_long, mesh, guidance, out, resume=True)
    np.testing.assert_array_equal(resumed.mesh.vertices, straight)


def test_sigint_at_a_random_moment_then_resume_equals_the_straight_run(
    cfg, mesh, guidance, straight, tmp_path
):
    rng = random.Random(int.from_bytes(os.urandom(4), "little"))
    start, delay = rng.randrange(0, cfg.schedule.iters - 3), rng.uniform(0.0, 0.3)
    reached = threading.Event()
    in_loop = [False]

    def note(st, record):
        in_loop[0] = True
        if st.iteration > start:
            reached.set()

    def interrupter():
        if reached.wait(60):
            threading.Event().wait(delay)
            os.kill(os.getpid(), signal.SIGINT)

    stray: list[int] = []

    def fallback(signum, frame):  # reached only when the run has no SIGINT handler of its own
        if in_loop[0]:
            raise KeyboardInterrupt
        stray.append(signum)

    out = tmp_path / "run"
    previous = signal.signal(signal.SIGINT, fallback)
    try:
        thread = threading.Thread(target=interrupter, daemon=True)
        thread.start()
        part = run(cfg, mesh, guidance, out, callbacks=[note])
        in_loop[0] = False
        thread.join(60)
    finally:
        signal.signal(signal.SIGINT, previous)
    if stray or not part.interrupted:
        pytest.skip(f"the SIGINT (after iteration {start} + {delay:.2f} s) came after the loop")
    done = part.metrics["iterations"]
    assert json.loads((out / "metrics.json").read_text())["iterations"] == done
    assert checkpoint_iteration(out / "checkpoints" / "latest.pt") == done
    resumed = run(cfg, mesh, guidance, out, resume=True)
    assert np.array_equal(resumed.mesh.vertices, straight), (start, delay)
    assert [h["iteration"] for h in resumed.history] == list(range(cfg.schedule.iters))


def test_second_ctrl_c_while_writing_leaves_the_previous_outputs(cfg, mesh, guidance, tmp_path, monkeypatch):
    out = tmp_path / "run"

    def stop_at(n):
        def cb(st, record):
            if st.iteration == n:
                raise KeyboardInterrupt

        return cb

    run(cfg, mesh, guidance, out, callbacks=[stop_at(2)])
    snapshot = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    from geostyle_lab import viz

    def second_ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(viz, "save_turntable_gif", second_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        run(cfg, mesh, guidance, out, resume=True, callbacks=[stop_at(4)])
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    # the periodic checkpoint of iteration 4 may be new; every output is still iteration 2's
    new = set(after) - set(snapshot)
    assert new <= {Path("checkpoints/ckpt_000004.pt")}, new
    for name in ("stylized.obj", "metrics.json", "history.json", "turntable.gif", "comparison.png"):
        assert after[Path(name)] == snapshot[Path(name)], name
    assert json.loads((out / "metrics.json").read_text())["iterations"] == 2
    assert checkpoint_iteration(out / "checkpoints" / "latest.pt") in (2, 4)
    assert not (out / ".staging").exists()


# --- resuming another run ------------------------------------------------------------------------------
def test_resume_refuses_another_runs_checkpoint(cfg, mesh, guidance, tmp_path):
    out = tmp_path / "run"
    run(cfg, mesh, guidance, out)
    latest = out / "checkpoints" / "latest.pt"
    other_run = rf"{latest}: checkpoint belongs to another run \(lambda_sym 1.0 vs 5.0\)"
    with pytest.raises(ConfigError, match=other_run):
        run(cfg.override({"lambda_sym": 5}), mesh, guidance, out, resume=True)
    with pytest.raises(ConfigError, match=r"another run \(seed 0 vs 3"):
        run(cfg.override({"seed": 3}), mesh, guidance, out, resume=True)
    other = mesh.with_vertices(mesh.vertices * 1.01)
    with pytest.raises(ConfigError, match=r"another run \(another mesh"):
        run(cfg, other, guidance, out, resume=True)
    with pytest.raises(ConfigError, match=r"iteration 8, past iters=4; resume with --iters 8"):
        run(cfg.override({"iters": 4}), mesh, guidance, out, resume=True)
    # a longer run with the same trajectory settings continues the checkpoint
    longer = run(cfg.override({"iters": 10}), mesh, guidance, out, resume=True)
    assert longer.metrics["iterations"] == 10 and len(longer.history) == 10


def snapshot(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_a_failed_overwrite_puts_the_previous_results_back(cfg, mesh, guidance, tmp_path):
    out = tmp_path / "run"
    run(cfg, mesh, guidance, out)
    (out / "notes.txt").write_text("mine")
    before = snapshot(out)
    new = cfg.override({"lambda_sym": 5.0, "checkpoint_every": 1})

    def crash(st, record):
        if st.iteration == 3:  # after the new run's own checkpoints of iterations 1-3
            raise RuntimeError("killed in the middle of the new run")

    with pytest.raises(RuntimeError):
        run(new, mesh, guidance, out, overwrite=True, callbacks=[crash])
    assert snapshot(out) == before  # the old results, whole; nothing of the failed run left
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []


def test_overwrite_replaces_the_previous_run_once_the_new_one_is_complete(cfg, mesh, guidance, tmp_path):
    out = tmp_path / "run"
    run(cfg, mesh, guidance, out)
    (out / "notes.txt").write_text("mine")
    new = cfg.override({"lambda_sym": 5.0, "checkpoint_every": 100})
    seen = []

    def look(st, record):  # during the new run the old results are kept aside, not deleted
        seen.append((out / ".previous" / "stylized.obj").is_file())

    result = run(new, mesh, guidance, out, overwrite=True, callbacks=[look])
    assert all(seen) and not (out / ".previous").exists()
    assert (out / "notes.txt").read_text() == "mine"  # not ours: kept
    assert StylizeConfig.from_yaml(out / "config.yaml") == new
    fresh = stylize(new, mesh, guidance=guidance, progress=False)
    np.testing.assert_array_equal(result.mesh.vertices, fresh.mesh.vertices)
    names = sorted(p.name for p in (out / "checkpoints").iterdir())  # the old run's checkpoints are gone
    assert names == [f"ckpt_{new.schedule.iters:06d}.pt", "latest.pt"]


@pytest.mark.parametrize("bad", ["style", "parts"])
def test_overwrite_with_a_bad_input_changes_nothing(bad, style_dir, tmp_path, capsys):
    out = tmp_path / "run"
    base = ["stylize", "--mesh", "sample:table", "--style", str(style_dir), "--out", str(out), "--iters", "2",
            *SMALL]
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(base) == 0
    before = snapshot(out)
    if bad == "style":
        argv = [*base, "--overwrite"]
        argv[argv.index(str(style_dir))] = str(tmp_path / "style_typo")
    else:
        np.save(tmp_path / "p6.npy", np.zeros(6, dtype=np.int64))
        argv = [*base, "--overwrite", "--parts", str(tmp_path / "p6.npy")]
    capsys.readouterr()
    assert main(argv) == 2
    named = "style_typo" if bad == "style" else "p6.npy"
    assert named in one_error_line(capsys.readouterr().err, "stylize")
    assert snapshot(out) == before


# --- two runs, one folder --------------------------------------------------------------------------------
HOLDER = """
import sys, time, pathlib
import torch
torch.set_num_threads(1)
from geostyle_lab.config import StylizeConfig
from geostyle_lab.run.stylize import stylize
cfg = StylizeConfig.from_yaml(sys.argv[1])
out, marker, go = (pathlib.Path(a) for a in sys.argv[3:6])
def hold(st, record):
    if st.iteration == 1:
        marker.write_text("running")
        for _ in range(30000):
            if go.exists():
                break
            time.sleep(0.01)
stylize(cfg, sys.argv[2], out_dir=out, progress=False, callbacks=[hold])
"""


def test_a_second_run_on_a_folder_in_use_fails_at_once(cfg, mesh, style_dir, tmp_path, capsys):
    from geostyle_lab.geometry.io import save_mesh

    out, marker, go = tmp_path / "run", tmp_path / "marker", tmp_path / "go"
    (tmp_path / "cfg.yaml").write_text(cfg.to_yaml())
    save_mesh(tmp_path / "m.obj", mesh)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    argv = [sys.executable, "-c", HOLDER, str(tmp_path / "cfg.yaml"), str(tmp_path / "m.obj"), str(out),
            str(marker), str(go)]
    first = subprocess.Popen(argv, env=env, stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(60000):  # the first run is past its first iteration, holding the folder
            if marker.exists() or first.poll() is not None:
                break
            time.sleep(0.01)
        assert marker.exists(), first.stderr.read() if first.poll() is not None else "first run never started"
        for extra in ([], ["--overwrite"], ["--resume"]):
            code = main(["stylize", "--mesh", str(tmp_path / "m.obj"), "--style", str(style_dir),
                         "--out", str(out), "--seed", "1", "--iters", "8", *SMALL, *extra])
            line = one_error_line(capsys.readouterr().err, "stylize")
            assert code == 2 and f"pid {first.pid}" in line and "in use" in line, line
    finally:
        go.write_text("go")
        first.wait(600)
    assert first.returncode == 0, first.stderr.read()
    # the first run's result, whole and its own
    assert json.loads((out / "metrics.json").read_text())["iterations"] == cfg.schedule.iters
    assert StylizeConfig.from_yaml(out / "config.yaml").run.seed == 0
    state = torch.load(out / "checkpoints" / "latest.pt", weights_only=True)
    assert state["identity"]["seed"] == 0 and state["iteration"] == cfg.schedule.iters
    assert not (out / ".lock").exists() and not (out / ".staging").exists()


def test_a_lock_left_by_a_dead_process_is_taken_over(cfg, mesh, guidance, tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    out = tmp_path / "run"
    out.mkdir()
    (out / ".lock").write_text(f"{dead.pid}\n")  # a run killed with -9 leaves its lock file
    result = run(cfg, mesh, guidance, out)
    assert result.metrics["iterations"] == cfg.schedule.iters and not (out / ".lock").exists()


def test_the_lock_is_exclusive_and_names_its_holder(tmp_path):
    from geostyle_lab.errors import OutputError
    from geostyle_lab.run.outputs import OutputLock

    with OutputLock(tmp_path):
        assert (tmp_path / ".lock").read_text().strip() == str(os.getpid())
        with pytest.raises(OutputError, match=rf"in use by another run \(pid {os.getpid()}\)"):
            OutputLock(tmp_path).acquire()
    assert not (tmp_path / ".lock").exists()
    with OutputLock(tmp_path):  # released: free again
        pass


# --- SIGTERM --------------------------------------------------------------------------------------------
def test_sigterm_saves_like_ctrl_c_and_resume_gives_the_straight_run(cfg, mesh, guidance, straight, tmp_path):
    out = tmp_path / "run"
    cfg_long = cfg.override({"checkpoint_every": 0})  # as the cpu and demo presets: nothing saved on the way

    class Terminated(Exception):
        pass

    def unhandled(signum, frame):  # reached only when the run does not handle SIGTERM itself
        raise Terminated

    def terminate_at(n):
        def cb(st, record):
            if st.iteration == n:
                os.kill(os.getpid(), signal.SIGTERM)

        return cb

    previous = signal.signal(signal.SIGTERM, unhandled)
    try:
        part = run(cfg_long, mesh, guidance, out, callbacks=[terminate_at(3)])
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert part.interrupted and part.metrics["iterations"] == 3
    assert checkpoint_iteration(out / "checkpoints" / "latest.pt") == 3
    assert json.loads((out / "metrics.json").read_text())["iterations"] == 3
    resumed = run(cfg_long, mesh, guidance, out, resume=True)
    np.testing.assert_array_equal(resumed.mesh.vertices, straight)


def test_sigterm_to_a_cli_run_at_a_random_step_then_resume_gives_the_straight_run(mesh, style_dir, tmp_path):
    from geostyle_lab.geometry.io import save_mesh

    save_mesh(tmp_path / "m.obj", mesh)
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

    def cli(out, *extra):
        return [sys.executable, "-m", "geostyle_lab.cli", "stylize", "--mesh", str(tmp_path / "m.obj"),
                "--style", str(style_dir), "--out", str(out), "--iters", "8", "--set", "checkpoint_every=0",
                "--set", "preview_every=1", *SMALL, *extra]

    straight_run = subprocess.run(cli(tmp_path / "straight"), env=env, capture_output=True, text=True,
                                  timeout=600)
    assert straight_run.returncode == 0, straight_run.stderr
    step = random.Random(int.from_bytes(os.urandom(4), "little")).randrange(1, 7)
    out = tmp_path / "run"
    proc = subprocess.Popen(cli(out), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    preview = out / "previews" / f"iter_{step:06d}.png"
    for _ in range(60000):
        if preview.exists() or proc.poll() is not None:
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 130 and "SIGTERM: stopping after this iteration" in err, (step, err)
    done = json.loads((out / "metrics.json").read_text())["iterations"]
    assert done >= step and checkpoint_iteration(out / "checkpoints" / "latest.pt") == done
    resumed = subprocess.run(cli(out, "--resume"), env=env, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    assert (out / "stylized.obj").read_bytes() == (tmp_path / "straight" / "stylized.obj").read_bytes(), step


# --- a crafted checkpoint --------------------------------------------------------------------------------
class WritesAFile:
    """Unpickling this object creates the file ``path`` (what a hostile checkpoint could do)."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_resume_never_runs_code_from_a_checkpoint(cfg, mesh, guidance, tmp_path):
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    marker = tmp_path / "PICKLE_RAN"
    torch.save({"iteration": 1, "field": WritesAFile(marker)}, out / "checkpoints" / "latest.pt")
    with pytest.raises(ConfigError, match="no readable checkpoint"):
        run(cfg, mesh, guidance, out, resume=True)
    assert not marker.exists()


def test_cli_mismatched_resume_names_the_file(style_dir, tmp_path, capsys):
    out = tmp_path / "run"
    base = ["stylize", "--mesh", "sample:table", "--style", str(style_dir), "--out", str(out), "--iters", "2",
            *SMALL]
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(base) == 0
    assert main([*base, "--resume", "--seed", "1"]) == 2
    line = one_error_line(capsys.readouterr().err, "stylize")
    assert str(out / "checkpoints" / "latest.pt") in line and "seed 0 vs 1" in line and "--overwrite" in line


# --------------------------------------------------------------------------------------------
# kill -9 of the batch driver leaves no Ray process behind (issue 17, item 11)
# --------------------------------------------------------------------------------------------
def _ray_descendants(root: int) -> dict[int, int]:
    """Live descendants of ``root`` whose command line mentions ray: pid -> start time."""
    from geostyle_lab.ray_reaper import _cmdline, _descendants

    return {pid: t for pid, t in _descendants(root).items() if "ray" in _cmdline(pid).lower()}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill_9_of_the_batch_driver_leaves_no_ray_process(tmp_path):
    pytest.importorskip("ray")
    from geostyle_lab.ray_reaper import _alive, _cmdline

    refs = tmp_path / "refs"
    render_references(load_sample("table_tall").mesh, n_views=2, out_dir=refs, resolution=32)
    manifest = tmp_path / "m.yaml"
    manifest.write_text(
        f"base: {{preset: cpu, style: {refs}, overrides: {{iters: 100000, coarse_iters: 100000}}}}\n"
        "jobs:\n  - {mesh: 'sample:table', name: long}\n"
    )
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(REPO), "RAY_USAGE_STATS_ENABLED": "0"}
    log = (tmp_path / "driver.log").open("wb")
    driver = subprocess.Popen(
        [sys.executable, "-m", "geostyle_lab.cli", "batch", str(manifest), "--out", str(out),
         "--local-cpus", "1", "--no-progress"],
        env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    session: dict[int, int] = {}
    try:
        deadline = time.monotonic() + 240
        started = None
        while time.monotonic() < deadline and driver.poll() is None:
            if started is None and list(out.glob("jobs/*/job.json")):
                started = time.monotonic()  # the job runs in a Ray worker: the instance is up
            if started is not None and time.monotonic() > started + 2:
                break
            time.sleep(0.2)
        assert driver.poll() is None, (tmp_path / "driver.log").read_text()[-2000:]
        assert started is not None, "the batch job never started"
        session = _ray_descendants(driver.pid)
        names = [_cmdline(p)[:40] for p in session]
        assert any(n.startswith("ray::") for n in names) and len(session) >= 3, names
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait(timeout=30)
        deadline = time.monotonic() + 60
        while _alive(session) and time.monotonic() < deadline:
            time.sleep(0.5)
        left = {pid: _cmdline(pid)[:60] for pid in _alive(session)}
        assert left == {}, f"Ray processes left after kill -9 of the driver: {left}"
    finally:
        log.close()
        if driver.poll() is None:
            driver.kill()
            driver.wait()
        for pid in _alive(session):  # never leak processes into the rest of the run
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_ray_reaper_ends_only_the_ray_processes_at_a_normal_close(tmp_path):
    from geostyle_lab import ray_reaper

    fake_ray = str(tmp_path / "site-packages" / "ray")
    reaper = ray_reaper.start(fake_ray)
    sleeper = [sys.executable, "-c", "import time; time.sleep(120)"]
    ray_like = subprocess.Popen([*sleeper, fake_ray])  # its command line names the ray folder
    other = subprocess.Popen(sleeper)  # any other child of the driver is left alone
    try:
        deadline = time.monotonic() + 10  # the watchdog records it at its next poll
        while time.monotonic() < deadline and not _ray_descendants(os.getpid()).get(ray_like.pid):
            time.sleep(0.1)
        time.sleep(2 * ray_reaper.POLL_S)
        reaper.close()
        assert ray_like.wait(timeout=10) == -signal.SIGTERM
        assert other.poll() is None and reaper.process.poll() == 0
    finally:
        for proc in (ray_like, other):
            proc.kill()
            proc.wait()

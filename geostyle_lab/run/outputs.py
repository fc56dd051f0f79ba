"""A run's output folder: the files it writes, atomic writes, the lock, staging and commit."""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import torch

from geostyle_lab import viz
from geostyle_lab.errors import ConfigError, OutputError, describe_write_error, write_guard
from geostyle_lab.geometry.io import save_mesh
from geostyle_lab.geometry.mesh import Mesh
from geostyle_lab.geometry.parts import save_parts_png
from geostyle_lab.viz import render_turntable_strip

__all__ = ["ASIDE_NAME", "LOCK_NAME", "OUTPUT_NAMES", "OutputFolder", "OutputLock", "atomic_write_bytes",
           "commit_staged", "json_safe", "prepare_output_dir", "remove_failed_output", "write_before",
           "write_outputs", "write_preview"]

#: What a run writes into its output folder (``stylized.*`` besides); ``--overwrite`` removes these
#: and nothing else, so a user's own files in the folder survive.
OUTPUT_NAMES = (
    "config.yaml",
    "before.png",
    "parts.png",
    "metrics.json",
    "history.json",
    "loss_curves.png",
    "turntable.gif",
    "comparison.png",
    "previews",
    "checkpoints",
    ".staging",
)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to a temp file beside ``path``, fsync it and ``os.replace`` it onto ``path``;
    on any failure the temp file is removed, ``path`` is untouched and OSError becomes
    :class:`~geostyle_lab.errors.OutputError`."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with write_guard(path):
            try:
                with open(tmp, "wb") as f:
                    f.write(data)
                    f.flush()
                    os.fsync(f.fileno())
                os.replace(tmp, path)
            except OSError as exc:  # name the file being written, not its temporary twin
                raise OSError(exc.errno, exc.strerror, str(path)) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise



def prepare_output_dir(out_dir: str | Path, *, overwrite: bool = False, resume: bool = False) -> Path:
    """Create ``out_dir``; an existing non-empty folder needs ``overwrite`` or ``resume``.

    Nothing is removed here: with ``overwrite``, :func:`stylize` moves the previous run's outputs
    aside only once the new run's inputs are validated (see :class:`OutputLock` for the lock that
    keeps a second run out). Failures to create the folder raise
    :class:`~geostyle_lab.errors.OutputError` naming the path.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(p.name != LOCK_NAME for p in out.iterdir()) and not (overwrite or resume):
        raise ConfigError(f"{out}: output folder exists and is not empty (use --overwrite or --resume)")
    with write_guard(out):
        out.mkdir(parents=True, exist_ok=True)
    return out


#: The lock file of an output folder in use (it holds the running process's pid).
LOCK_NAME = ".lock"
#: Where ``--overwrite`` keeps the previous run's outputs until the new run has committed its own.
ASIDE_NAME = ".previous"


class OutputLock:
    """An exclusive lock on an output folder: ``flock`` on ``FOLDER/.lock``, which holds the pid.

    :meth:`acquire` fails at once (:class:`~geostyle_lab.errors.OutputError` naming the other
    process) while another process holds it. The kernel drops the lock of a process that dies,
    however it dies, so a lock file left by a killed run is taken over, not obeyed. :meth:`release`
    removes the file; a process that opened it just before is caught by the inode check.
    """

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.fd: int | None = None

    def acquire(self) -> OutputLock:
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                bare = OSError(exc.errno, exc.strerror)  # named as the folder, not its lock file
                raise OutputError(describe_write_error(bare, self.folder)) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                other = _read_pid(fd)
                os.close(fd)
                who = f"pid {other}" if other else "another process"
                raise OutputError(
                    f"{self.folder}: in use by another run ({who}); wait for it to finish or choose "
                    "another --out"
                ) from None
            except OSError:  # a file system without locks: run unlocked, as before
                os.close(fd)
                warnings.warn(f"{self.folder}: cannot lock the output folder (the file system has no locks)",
                              stacklevel=2)
                return self
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # released and removed between our open and our lock: take the new file
                os.close(fd)
                continue
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            self.fd = fd
            return self

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            self.path.unlink()
        os.close(self.fd)
        self.fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
        return False


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
        return int(text) if text.isdigit() else None
    except OSError:
        return None


def _our_outputs(out: Path) -> list[Path]:
    """The run outputs present in ``out`` (:data:`OUTPUT_NAMES`, ``stylized.*``)."""
    return [p for p in [*(out / n for n in OUTPUT_NAMES), *sorted(out.glob("stylized.*"))]
            if p.exists() or p.is_symlink()]


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


class OutputFolder:
    """One run's hold on its output folder: the lock, whether the run created the folder, and the
    previous outputs that ``--overwrite`` moved aside (put back if the run fails, removed once it
    has committed its own)."""

    def __init__(self, out: Path, *, overwrite: bool, resume: bool):
        self.out = out
        self.created = not out.exists()
        self.aside: Path | None = None
        self.committed = False
        if out.exists() and not out.is_dir():
            raise ConfigError(f"{out}: exists and is not a folder")
        with write_guard(out):
            out.mkdir(parents=True, exist_ok=True)
        self.lock = OutputLock(out).acquire()  # refused: the folder is the other run's, left alone
        try:
            prepare_output_dir(out, overwrite=overwrite, resume=resume)
        except BaseException:
            self.lock.release()
            raise
        self._remove_stale_temporaries()

    def _remove_stale_temporaries(self) -> None:
        """Temporary files of atomic writes a killed run left (``.NAME.tmpPID``): with the lock
        held no other run writes here, so each is stale."""
        for folder in (self.out, self.out / "checkpoints"):
            if folder.is_dir():
                for path in folder.glob(".*.tmp[0-9]*"):
                    if path.is_file() and re.fullmatch(r"\..+\.tmp\d+", path.name):
                        with contextlib.suppress(OSError):
                            path.unlink()

    def move_aside(self) -> None:
        """Move the previous run's outputs into ``.previous`` (renames within the folder). A
        ``.previous`` left by a run killed during an earlier ``--overwrite`` is kept when the
        folder holds no finished result, else replaced by that result."""
        out, prev = self.out, self.out / ASIDE_NAME
        present = _our_outputs(out)
        if not present:
            return
        with write_guard(out):
            if prev.is_dir() and not (out / "metrics.json").is_file():
                for path in present:
                    _remove(path)
            else:
                _remove(prev)
                prev.mkdir()
                for path in present:
                    os.replace(path, prev / path.name)
        self.aside = prev

    def done(self) -> None:
        """The new outputs are committed: the previous ones go."""
        self.committed = True
        if self.aside is not None:
            shutil.rmtree(self.aside, ignore_errors=True)
            self.aside = None

    def failed(self) -> None:
        """The run failed: put the previous outputs back, or remove a folder this run created (see
        :func:`remove_failed_output`)."""
        if self.aside is not None and self.aside.is_dir():
            for path in _our_outputs(self.out):
                with contextlib.suppress(OSError):
                    _remove(path)
            for path in self.aside.iterdir():
                with contextlib.suppress(OSError):
                    os.replace(path, self.out / path.name)
            with contextlib.suppress(OSError):
                self.aside.rmdir()
            self.aside = None
            return
        remove_failed_output(self.out, self.created)

    def close(self) -> None:
        self.lock.release()



def commit_staged(stage: Path, out: Path) -> None:
    """Move every file of ``stage`` to the same place under ``out`` (``os.replace``), metrics.json
    last, then remove ``stage``. A file that is not a run output (the copied material library)
    never replaces an existing file of the same name."""
    files = sorted((p for p in stage.rglob("*") if p.is_file()), key=lambda p: p.name == "metrics.json")
    with write_guard(out):
        for path in files:
            rel = path.relative_to(stage)
            target = out / rel
            ours = rel.parts[0] in OUTPUT_NAMES or rel.parts[0].startswith("stylized.")
            if not ours and (target.exists() or target.is_symlink()):
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)
        shutil.rmtree(stage, ignore_errors=True)


def remove_failed_output(out: Path | None, created: bool) -> None:
    """After a failed run: remove the output folder this run created, unless it holds a checkpoint
    (the user's computing time) or a file this run did not write."""
    if out is None or not created or not out.is_dir():
        return
    if (out / "checkpoints").is_dir() and any((out / "checkpoints").glob("*.pt")):
        shutil.rmtree(out / ".staging", ignore_errors=True)
        return
    names = {p.name for p in out.iterdir()}
    if names <= {"config.yaml", "before.png", "parts.png", "previews", "checkpoints", ".staging", LOCK_NAME}:
        shutil.rmtree(out, ignore_errors=True)



def json_safe(obj):
    """``obj`` with non-finite floats as None and numpy scalars as Python numbers (dicts, lists)."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def write_before(out: Path, st) -> None:
    """``before.png`` (the source's turntable strip) and, with several parts, ``parts.png`` of the
    :class:`~geostyle_lab.run.stylizer.Stylizer` ``st``."""
    render_turntable_strip(st.source_vertices, st.faces, out / "before.png")
    if st.cages.num_parts > 1:  # the parts the cages were fitted to
        save_parts_png(out / "parts.png", st.mesh.vertices, st.mesh.faces, st.face_labels)


def write_preview(out: Path, st) -> None:
    """``previews/iter_NNNNNN.png``: the turntable strip of ``st``'s current mesh."""
    with torch.no_grad():
        v = st.vertices()
    (out / "previews").mkdir(exist_ok=True)
    render_turntable_strip(v, st.faces, out / "previews" / f"iter_{st.iteration:06d}.png")


def write_outputs(out: Path, st, result) -> None:
    """The outputs of the Stylizer ``st`` and its ``result`` (a
    :class:`~geostyle_lab.run.stylizer.StylizeResult`): the mesh (input format and OBJ),
    metrics.json, history, loss curves, GIF and grid."""
    ext = (st.source.source.suffix.lower() if st.source.source is not None else ".obj") or ".obj"
    if ext in (".gltf",):
        ext = ".glb"
    if ext not in (".obj", ".ply", ".glb", ".off", ".stl"):
        ext = ".obj"
    with write_guard(out / f"stylized{ext}"):
        save_mesh(out / f"stylized{ext}", result.mesh)
    _copy_material(st.source, out)
    if ext != ".obj":
        with write_guard(out / "stylized.obj"):
            save_mesh(out / "stylized.obj", result.mesh)
    (out / "metrics.json").write_text(json.dumps(json_safe(result.metrics), indent=2))
    (out / "history.json").write_text(json.dumps(json_safe(result.history)))
    viz.plot_loss_curves(result.history, out / "loss_curves.png", cage_end=st.cfg.schedule.cage_end)
    v = torch.as_tensor(st.normalized_result(), dtype=torch.float32)
    viz.save_turntable_gif(v, st.faces, out / "turntable.gif", frames=st.cfg.run.turntable_frames)
    viz.save_comparison_grid(
        st.source_vertices, v, st.faces, out / "comparison.png", references=st.references
    )


def _copy_material(source: Mesh, out: Path) -> None:
    """Copy the OBJ's material library beside the output so that ``mtllib`` resolves."""
    if source.mtllib and source.source is not None:
        mtl = source.source.parent / source.mtllib
        target = out / source.mtllib
        if mtl.is_file() and not target.exists() and target.resolve().is_relative_to(out.resolve()):
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(mtl, target)


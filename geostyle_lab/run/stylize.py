"""The driver: a whole stylization into an output folder (checkpoints, resume, Ctrl-C, outputs).

:func:`stylize` runs a :class:`~geostyle_lab.run.stylizer.Stylizer` to the end of its schedule;
:func:`stylize_job` is the job of ``geostyle stylize`` and of a batch job (a mesh file or a
``sample:NAME`` into a folder).
"""

from __future__ import annotations

import os
import shutil
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tqdm.auto import tqdm

from geostyle_lab.config import StylizeConfig
from geostyle_lab.errors import ConfigError, GeoStyleError, write_guard
from geostyle_lab.geometry.io import load_mesh
from geostyle_lab.geometry.mesh import Mesh
from geostyle_lab.geometry.samples import load_source_mesh
from geostyle_lab.guidance.build import build_guidance, guidance_inputs
from geostyle_lab.guidance.references_io import load_references
from geostyle_lab.method.objective import TERM_NAMES
from geostyle_lab.run.checkpoints import check_identity, load_checkpoint, run_identity
from geostyle_lab.run.interrupt import SigintGuard
from geostyle_lab.run.outputs import (
    OutputFolder,
    atomic_write_bytes,
    commit_staged,
    write_before,
    write_outputs,
    write_preview,
)
from geostyle_lab.run.source import prepare_mesh
from geostyle_lab.run.stylizer import Stylizer, StylizeResult

Callback = Callable[[Stylizer, dict], None]

__all__ = ["Callback", "stylize", "stylize_job"]


def _check_device(cfg: StylizeConfig) -> None:
    if cfg.run.device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"device={cfg.run.device}: torch sees no CUDA device (use --device cpu)")
        try:
            torch.empty(0, device=cfg.run.device)
        except (RuntimeError, AssertionError) as exc:
            first = str(exc).splitlines()[0]
            raise ConfigError(f"device={cfg.run.device} is not available: {first}") from None


def stylize(
    cfg: StylizeConfig,
    mesh: Mesh | str | Path,
    *,
    guidance=None,
    references=None,
    face_labels=None,
    out_dir: str | Path | None = None,
    overwrite: bool = False,
    resume: bool = False,
    callbacks: Sequence[Callback] = (),
    progress: bool = True,
) -> StylizeResult:
    """Run a whole stylization; with ``out_dir``, write the outputs described in the README.

    Ctrl-C stops the loop after the current iteration, saves that state (checkpoint and outputs,
    so resuming gives the uninterrupted result) and returns with ``interrupted=True``; a second
    Ctrl-C aborts at once, without saving a half-done iteration. The outputs are written into a
    staging folder and moved into place together, so an aborted write leaves the previous
    outputs. ``resume`` continues from the newest readable checkpoint of the same run (same
    mesh, seed and trajectory settings, else :class:`ConfigError`); ``overwrite`` replaces the
    previous run's outputs (see below). A run whose every Jacobian step was skipped (non-finite
    losses), or that diverges, raises :class:`GeoStyleError`. Write failures raise
    :class:`~geostyle_lab.errors.OutputError`.

    The output folder is locked for the run (:class:`OutputLock`): a second run into it fails at
    once. ``overwrite`` touches nothing before the inputs (mesh, style, parts, checkpoint) are
    validated; it then moves the previous outputs aside and removes them only once the new ones
    are in place (a failed run puts them back). SIGTERM is handled as Ctrl-C.
    """
    cfg.validate()
    _check_device(cfg)
    if out_dir is None:
        return _stylize(cfg, mesh, guidance=guidance, references=references, face_labels=face_labels,
                        folder=None, overwrite=overwrite, resume=resume, callbacks=callbacks,
                        progress=progress)
    folder = OutputFolder(Path(out_dir), overwrite=overwrite, resume=resume)
    try:
        return _stylize(cfg, mesh, guidance=guidance, references=references, face_labels=face_labels,
                        folder=folder, overwrite=overwrite, resume=resume, callbacks=callbacks,
                        progress=progress)
    except BaseException:
        if not folder.committed:
            folder.failed()
        raise
    finally:
        folder.close()


def _stylize(cfg, mesh, *, guidance, references, face_labels, folder, overwrite, resume, callbacks,
             progress) -> StylizeResult:
    if not isinstance(mesh, Mesh):
        mesh = load_mesh(mesh)
    out = folder.out if folder is not None else None
    g = cfg.guidance
    if references is None and g.style and (g.backend == "reference" or not g.model):
        references = load_references(g.style)
    run_mesh = prepare_mesh(mesh, frame=cfg.render.frame, preprocess=cfg.cages.preprocess,
                            face_labels=face_labels)
    if guidance is None:
        guidance = build_guidance(**guidance_inputs(cfg), mesh=run_mesh.mesh, references=references)
    st = Stylizer(cfg, run_mesh, guidance, references=references)
    if progress:
        tqdm.write(st.parts_note, file=sys.stderr)
    ckpt_dir = out / "checkpoints" if out is not None else None
    if resume and ckpt_dir is not None:
        found = load_checkpoint(ckpt_dir)
        if found is not None:
            state, path = found
            done = int(state["iteration"])
            saved = state.get("identity") if isinstance(state.get("identity"), dict) else {}
            mine = run_identity(cfg, st.source, st.face_labels)
            if done > cfg.schedule.iters and (saved.get("mesh_hash"), saved.get("seed")) != (
                    mine["mesh_hash"], mine["seed"]):
                check_identity(state, mine, source=str(path))  # another run: say so, not "more --iters"
            if done > cfg.schedule.iters:
                raise ConfigError(
                    f"{path}: checkpoint is at iteration {done}, past iters={cfg.schedule.iters}; "
                    f"resume with --iters {done} or more, or pass --overwrite to start over"
                )
            st.load_state_dict(state, source=str(path))
    if out is not None:
        if overwrite and not resume:  # the inputs are valid: only now do the old results step aside
            folder.move_aside()
        with write_guard(out / "config.yaml"):
            atomic_write_bytes(out / "config.yaml", (cfg.to_yaml() + f"# {st.parts_note}\n").encode())
            write_before(out, st)

    interrupted = False
    bar = _progress(cfg.schedule.iters, st.iteration, progress)
    guard = SigintGuard()
    in_step = False
    with guard:
        try:
            while st.iteration < cfg.schedule.iters:
                if guard.pending:
                    raise KeyboardInterrupt
                in_step = True
                try:
                    record = st.step()  # an interrupt inside leaves a half-done state: never saved
                except torch.linalg.LinAlgError as exc:  # e.g. eigh of exploded vertices
                    raise GeoStyleError(
                        f"iteration {st.iteration}: the optimization diverged ({str(exc).splitlines()[0]}); "
                        "lower the learning rates (lr_jacobians, lr_cage) or the loss weights"
                    ) from None
                in_step = False
                for cb in callbacks:
                    cb(st, record)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(_postfix(record), refresh=False)
                if out is not None:
                    if cfg.run.preview_every and st.iteration % cfg.run.preview_every == 0:
                        with write_guard(out / "previews"):
                            write_preview(out, st)
                    if cfg.run.checkpoint_every and st.iteration % cfg.run.checkpoint_every == 0:
                        st.save_checkpoint(ckpt_dir)
            if guard.pending:
                raise KeyboardInterrupt
        except KeyboardInterrupt:
            if guard.aborted or in_step:
                raise
            interrupted = True
        finally:
            if bar is not None:
                bar.close()

        if not interrupted and st.iteration > 0 and st.skipped_mesh >= st.iteration:
            raise GeoStyleError(
                f"every one of the {st.iteration} iterations had a non-finite loss or gradient in its mesh "
                "(Jacobian) step, so the mesh never moved; lower the loss weights or learning rates "
                "(e.g. lambda_sds, lr_jacobians)"
            )
        result = StylizeResult(
            mesh=st.result_mesh(),
            metrics=st.metrics(),
            history=st.history,
            out_dir=out,
            interrupted=interrupted,
        )
        result.metrics["iterations"] = st.iteration
        result.metrics["skipped_steps"] = st.skipped
        result.metrics["interrupted"] = interrupted
        if out is not None:
            stage = out / ".staging"
            try:
                with write_guard(stage):
                    shutil.rmtree(stage, ignore_errors=True)
                    stage.mkdir()
                    write_outputs(stage, st, result)
                st.save_checkpoint(stage / "checkpoints")
                with guard.masked():
                    commit_staged(stage, out)
                    folder.done()
            except GeoStyleError as exc:  # name the final path, not the staging folder
                shutil.rmtree(stage, ignore_errors=True)
                message = str(exc).replace(f"{stage}{os.sep}", f"{out}{os.sep}").replace(str(stage), str(out))
                raise type(exc)(message) from None
            except BaseException:
                shutil.rmtree(stage, ignore_errors=True)
                raise
    return result


def _progress(total: int, start: int, enabled: bool):
    if not enabled:
        return None
    return tqdm(total=total, initial=start, desc="stylize", unit="it", dynamic_ncols=True)


def _postfix(record: dict) -> dict[str, str]:
    keys = ("stage", *TERM_NAMES)
    return {
        k: (f"{record[k]:.3g}" if isinstance(record[k], float) else str(record[k]))
        for k in keys
        if k in record
    }



def stylize_job(cfg: StylizeConfig, mesh: str | Path, out_dir: str | Path, *, overwrite: bool = False,
                resume: bool = False, progress: bool = True) -> StylizeResult:
    """One job: the mesh file or ``sample:NAME`` ``mesh`` stylized by ``cfg`` into ``out_dir``.

    A sample's own part labels are used unless the config chooses the parts (``parts`` or
    ``num_parts``). The job of ``geostyle stylize`` and of one batch job.
    """
    source, labels = load_source_mesh(mesh)
    if cfg.cages.parts or cfg.cages.num_parts != "auto":  # the user chose the parts
        labels = None
    return stylize(cfg, source, face_labels=labels, out_dir=out_dir, overwrite=overwrite, resume=resume,
                   progress=progress)

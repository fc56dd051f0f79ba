"""The batch's jobs as Ray tasks: the batch folder, the Ray session, resources, crashes, the table."""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm.auto import tqdm

from geostyle_lab import ray_reaper
from geostyle_lab.batch.jobs import job_is_done, job_row, one_line_error, read_json, run_job, write_json
from geostyle_lab.batch.manifest import Job, Manifest
from geostyle_lab.batch.report import check_sort, write_summary
from geostyle_lab.errors import ConfigError, OutputError, write_guard

__all__ = ["RAY_REQUIREMENT", "BatchResult", "import_ray", "prepare_batch_dir", "run_batch"]

RAY_REQUIREMENT = "ray[default]>=2.9"


@dataclass
class BatchResult:
    """A finished (or interrupted) batch: its rows in manifest order and the ids by outcome."""

    out_dir: Path
    rows: list[dict]
    ran: list[str]
    skipped: list[str]
    failed: list[str]
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.failed


def import_ray():
    """``ray``, or a ConfigError saying how to install it; imported on first use and only here.

    Lazy because Ray is the batch extra (``pip install 'geostyle_lab[batch]'``) and takes seconds
    to import: manifests are read, checked and expanded into jobs without it.
    """
    try:
        import ray
    except ImportError:
        raise ConfigError(
            f"batch runs need Ray, which is not installed: pip install '{RAY_REQUIREMENT}'"
        ) from None
    return ray


def prepare_batch_dir(out_dir: str | Path, *, overwrite: bool = False) -> Path:
    """``out_dir`` for a batch: new, empty, an earlier batch's folder (resumed), or ``overwrite``."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / "batch.json").is_file() and not overwrite:
        raise ConfigError(f"{out}: folder exists, is not empty and holds no batch (use --overwrite)")
    with write_guard(out):
        (out / "jobs").mkdir(parents=True, exist_ok=True)
    return out


def run_batch(
    manifest: Manifest,
    out_dir: str | Path,
    *,
    address: str | None = None,
    cpus_per_job: float = 1,
    gpus_per_job: float = 0,
    local_cpus: int | None = None,
    overwrite: bool = False,
    sort: str | None = None,
    progress: bool = True,
    max_retries: int = 1,
) -> BatchResult:
    """Run the manifest's jobs as Ray tasks and write the summary table.

    Ray: an already initialized session is used as is; else ``address`` (``auto``,
    ``ray://host:10001``, ``host:6379``) connects to a cluster; else a local instance with
    ``local_cpus`` CPUs (all by default) is started and shut down at the end; a watchdog
    (:mod:`geostyle_lab.ray_reaper`) ends that instance's processes when this process ends, also
    by kill -9, and the agents ``ray.shutdown()`` leaves running. Each task declares
    ``num_cpus=cpus_per_job``, ``num_gpus=gpus_per_job`` (with GPUs, jobs run on ``cuda`` unless
    they set ``device``). Finished jobs are skipped; with ``overwrite`` their folders are removed
    and every job runs again.
    """
    if cpus_per_job <= 0 or gpus_per_job < 0:
        raise ConfigError(
            f"cpus-per-job must be > 0 and gpus-per-job >= 0, got {cpus_per_job}, {gpus_per_job}"
        )
    if sort is not None:
        check_sort(sort)
    t0 = time.perf_counter()
    out = prepare_batch_dir(out_dir, overwrite=overwrite)
    with write_guard(out / "batch.json"):
        write_json(
            out / "batch.json",
            {
                "manifest": str(manifest.path),
                "created": time.time(),
                "jobs": [j.describe() for j in manifest.jobs],
            },
        )
    rows: dict[str, dict] = {}
    todo: list[Job] = []
    skipped: list[str] = []
    for job in manifest.jobs:
        job_dir = out / "jobs" / job.id
        if overwrite and job_dir.exists():
            with write_guard(job_dir):
                shutil.rmtree(job_dir)
        if job_is_done(job_dir):
            rows[job.id] = job_row(job, read_json(job_dir / "job.json"), out)
            skipped.append(job.id)
        else:
            todo.append(job)
    ran: list[str] = []
    try:
        if todo:
            ran = _run_on_ray(
                todo,
                out,
                rows,
                address=address,
                cpus_per_job=cpus_per_job,
                gpus_per_job=gpus_per_job,
                local_cpus=local_cpus,
                progress=progress,
                initial=len(skipped),
                total=len(manifest.jobs),
                max_retries=max_retries,
            )
    finally:
        ordered = []
        for job in manifest.jobs:
            if job.id not in rows:  # interrupted before it finished
                record = read_json(out / "jobs" / job.id / "job.json") or {}
                record["status"] = (
                    "pending" if record.get("status") in (None, "running") else record["status"]
                )
                rows[job.id] = job_row(job, record, out)
            ordered.append(rows[job.id])
        with write_guard(out):
            write_summary(ordered, out, sort=sort)
    failed = [r["id"] for r in ordered if r["status"] != "done"]
    return BatchResult(out, ordered, ran, skipped, failed, time.perf_counter() - t0)


def _run_on_ray(
    todo, out, rows, *, address, cpus_per_job, gpus_per_job, local_cpus, progress, initial, total, max_retries
) -> list[str]:
    ray = import_ray()
    started_here = False
    reaper = None
    bar = None
    refs: dict = {}
    try:
        if not ray.is_initialized():
            os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
            started_here = True
            if address:
                try:
                    ray.init(address=address, log_to_driver=False, logging_level="WARNING")
                except (ConnectionError, RuntimeError, ValueError) as exc:
                    raise ConfigError(
                        f"--address {address}: cannot connect to Ray ({one_line_error(exc)})"
                    ) from None
            else:
                n_cpus = local_cpus or os.cpu_count() or 1
                if cpus_per_job > n_cpus:
                    raise ConfigError(
                        f"--cpus-per-job {cpus_per_job:g}: the local Ray instance has {n_cpus} CPUs"
                    )
                # the local instance ends with this process, even when it is killed (kill -9)
                reaper = ray_reaper.start(os.path.dirname(ray.__file__))
                ray.init(
                    num_cpus=n_cpus,
                    include_dashboard=False,
                    log_to_driver=False,
                    logging_level="WARNING",
                    object_store_memory=200 * 1024 * 1024,
                )
        _check_fits(ray, cpus_per_job, gpus_per_job)
        task = ray.remote(_job_task).options(
            num_cpus=cpus_per_job, num_gpus=gpus_per_job, max_retries=max_retries, name="geostyle-batch-job"
        )
        device = "cuda" if gpus_per_job > 0 else None
        threads = max(1, int(cpus_per_job))
        for job in todo:
            ref = task.remote(job, str(out / "jobs" / job.id), device, threads)
            refs[ref] = job
        if progress:
            bar = tqdm(total=total, initial=initial, desc="batch", unit="job", dynamic_ncols=True)
        pending = list(refs)
        ran = []
        n_failed = 0
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                job = refs[ref]
                try:
                    row = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - a crashed worker, a lost node...
                    row = _record_crash(job, out, exc)
                rows[job.id] = row
                ran.append(job.id)
                n_failed += row["status"] != "done"
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(failed=n_failed, refresh=False)
        return ran
    except KeyboardInterrupt:
        if ray.is_initialized():
            for ref in refs:
                try:
                    ray.cancel(ref, force=True)
                except Exception:  # noqa: BLE001
                    pass
        raise
    finally:
        if bar is not None:
            bar.close()
        if started_here:
            try:
                ray.shutdown()
            finally:
                if reaper is not None:
                    reaper.close()  # also ends the agents that ray.shutdown() leaves running


def _job_task(job: Job, job_dir: str, device: str | None, threads: int) -> dict:
    """The body of a batch Ray task (module level, so workers import it from geostyle_lab)."""
    return run_job(job, job_dir, device=device, threads=threads)


def _record_crash(job: Job, out: Path, exc: BaseException) -> dict:
    job_dir = out / "jobs" / job.id
    record = read_json(job_dir / "job.json") or {**job.describe(), "runs": 1}
    cause = getattr(exc, "cause", None)
    record.update(
        status="failed",
        error=one_line_error(cause if isinstance(cause, BaseException) else exc),
        finished=time.time(),
    )
    try:
        with write_guard(job_dir):
            job_dir.mkdir(parents=True, exist_ok=True)
            write_json(job_dir / "job.json", record)
    except OutputError:
        pass  # the row still carries the error
    return job_row(job, record, out)


def _check_fits(ray, cpus_per_job: float, gpus_per_job: float) -> None:
    """Refuse resources no node of the cluster has (Ray would wait for them forever)."""
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    if not nodes:
        return
    cpus = max(n.get("Resources", {}).get("CPU", 0) for n in nodes)
    gpus = max(n.get("Resources", {}).get("GPU", 0) for n in nodes)
    if cpus_per_job > cpus:
        raise ConfigError(f"--cpus-per-job {cpus_per_job:g}: the largest Ray node has {cpus:g} CPUs")
    if gpus_per_job > gpus:
        raise ConfigError(f"--gpus-per-job {gpus_per_job:g}: the largest Ray node has {gpus:g} GPUs")

"""One batch job in its folder (inside a Ray task, or directly): ``job.json`` and the run's outputs."""

from __future__ import annotations

import json
import math
import os
import socket
import time
from pathlib import Path

import torch

from geostyle_lab.batch.manifest import Job, format_value
from geostyle_lab.batch.report import METRIC_COLUMNS
from geostyle_lab.errors import OutputError, write_guard
from geostyle_lab.run.outputs import atomic_write_bytes, json_safe
from geostyle_lab.run.stylize import stylize_job

__all__ = ["job_is_done", "job_row", "one_line_error", "read_json", "run_job", "write_json"]


def run_job(job: Job, job_dir: str | Path, *, device: str | None = None, threads: int | None = None) -> dict:
    """Run one job into ``job_dir`` (resuming from its checkpoint); never raises for job errors.

    Writes ``job.json`` (status ``running``, then ``done`` or ``failed`` with a one-line error,
    timestamps, run count, host) next to the pipeline's outputs. Returns the summary row.
    """
    job_dir = Path(job_dir)
    previous = read_json(job_dir / "job.json") or {}
    record = {
        **job.describe(),
        "status": "running",
        "error": None,
        "runs": int(previous.get("runs", 0)) + 1,
        "started": time.time(),
        "finished": None,
        "seconds": None,
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "resumed_from": None,
    }
    t0 = time.perf_counter()
    metrics: dict = {}
    try:
        with write_guard(job_dir):
            job_dir.mkdir(parents=True, exist_ok=True)
            write_json(job_dir / "job.json", record)
    except OutputError as exc:  # nothing can be recorded in the folder: report it in the row only
        record.update(status="failed", error=one_line_error(exc), finished=time.time())
        return job_row(job, record, job_dir.parent.parent)
    try:
        if threads:
            torch.set_num_threads(max(1, int(threads)))
        cfg = job.config
        if device is not None and "device" not in job.overrides:
            cfg = cfg.override({"device": device}, source="batch")
        latest = job_dir / "checkpoints" / "latest.pt"
        if latest.is_file():
            record["resumed_from"] = str(latest)
        result = stylize_job(cfg, job.mesh_path or job.mesh, job_dir, overwrite=True, resume=True,
                             progress=False)
        metrics = result.metrics
        if result.interrupted:
            raise RuntimeError("interrupted")
        bad = [
            k for k in METRIC_COLUMNS if isinstance(metrics.get(k), float) and not math.isfinite(metrics[k])
        ]
        if bad:
            raise FloatingPointError(f"non-finite metric {bad[0]}")
        record["status"] = "done"
    except Exception as exc:  # noqa: BLE001 - a failing job is recorded, never raised
        record["status"] = "failed"
        record["error"] = one_line_error(exc)
    record["finished"] = time.time()
    record["seconds"] = round(time.perf_counter() - t0, 3)
    record["metrics"] = {k: metrics.get(k) for k in METRIC_COLUMNS if k in metrics}
    try:
        with write_guard(job_dir / "job.json"):
            write_json(job_dir / "job.json", record)
    except OutputError as exc:
        record.update(status="failed", error=one_line_error(exc))
    return job_row(job, record, job_dir.parent.parent)


def one_line_error(exc: BaseException) -> str:
    """``Type: first line of the message`` (the GeoStyleError messages already name the file)."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    name = type(exc).__name__
    return f"{name}: {text}" if text else name


def job_row(job: Job, record: dict, out: Path) -> dict:
    """The summary-table row of ``job`` from its ``job.json`` record (``out``: the batch folder)."""
    metrics = record.get("metrics") or {}
    thumb = Path("jobs") / job.id / "comparison.png"
    row = {
        "id": job.id,
        "name": job.name or "",
        "mesh": job.mesh,
        "style": job.style or job.lora or "",
        "overrides": "; ".join(f"{k}={format_value(v)}" for k, v in job.overrides.items()),
        "status": record.get("status"),
        "error": record.get("error") or "",
        "seconds": record.get("seconds"),
        **{k: metrics.get(k) for k in METRIC_COLUMNS},
        "thumbnail": thumb.as_posix() if (out / thumb).is_file() else "",
    }
    return row


def read_json(path: Path) -> dict | None:
    """The JSON object in ``path``, or None when it is missing, unreadable or not an object."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def write_json(path: Path, data: dict) -> None:
    """``data`` as indented JSON in ``path``, written atomically (temp file, fsync, rename)."""
    atomic_write_bytes(path, json.dumps(json_safe(data), indent=2, default=str).encode())


def job_is_done(job_dir: Path) -> bool:
    """Finished: metrics.json present and job.json records status ``done``."""
    record = read_json(job_dir / "job.json")
    return bool(record) and record.get("status") == "done" and (job_dir / "metrics.json").is_file()



"""Batch and sweep runs on Ray: many (mesh, style, settings) jobs, one results table.

A *manifest* (YAML) lists jobs and/or grids of jobs sharing a ``base`` config::

    base:
      preset: demo                 # paper | official | demo
      overrides: {iters: 120}      # or ["iters=120", ...]
      style: refs/table_tall       # default style folder of every job (or lora: FILE)
    jobs:
      - {mesh: sample:table, name: table-default}
      - {mesh: meshes/bunny.obj, style: refs/bunny, overrides: {lambda_sym: 5}}
    grid:                          # a mapping, or a list of them
      mesh: [sample:table, sample:quadruped, sample:humanoid]
      overrides:
        lambda_sym: [0, 1, 10]
        symmetry: [on, off]

Relative paths are relative to the manifest's folder. A grid is the product of its ``mesh``,
``style``/``lora`` and override lists, in that order. Every job gets a stable id: a readable slug
(its name, or mesh, style and overrides) and a short hash of its content (mesh, style, LoRA, base
preset and effective overrides as written in the manifest, after type coercion), so the same
manifest always gives the same ids, reordering keeps them and equal jobs collide (an error).

:func:`run_batch` runs the jobs as Ray tasks with declared resources (a local Ray instance, or a
cluster by address), one output folder per job (``OUT/jobs/<id>/``, the normal output of
:func:`geostyle_lab.run.stylize.stylize_job` plus ``job.json``), skips finished jobs, resumes interrupted
ones from their checkpoints, records a failing job's one-line error without stopping the others,
and writes ``OUT/summary.csv``, ``summary.md`` and ``summary.html`` (thumbnails, sortable
columns). Ray is imported only when jobs run. See docs/batch.md.
"""

from __future__ import annotations

import csv
import hashlib
import html
import io
import itertools
import json
import math
import os
import re
import shutil
import socket
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path

import torch
import yaml
from tqdm.auto import tqdm

from geostyle_lab import ray_reaper
from geostyle_lab.config import (
    PRESETS,
    StylizeConfig,
    configure,
    key_path,
    load_user_yaml,
    parse_overrides,
    preset,
    short_key,
)
from geostyle_lab.errors import ConfigError, OutputError, write_guard
from geostyle_lab.geometry.samples import sample_name
from geostyle_lab.metrics import SUMMARY_KEYS
from geostyle_lab.run.outputs import json_safe
from geostyle_lab.run.stylize import stylize_job

__all__ = [
    "BatchResult",
    "Job",
    "Manifest",
    "SUMMARY_COLUMNS",
    "METRIC_COLUMNS",
    "expand_manifest",
    "load_manifest",
    "run_batch",
    "run_job",
    "sort_rows",
    "write_summary",
]

#: Metrics of each job shown in the summary table (from the job's metrics.json).
METRIC_COLUMNS = SUMMARY_KEYS
#: Columns of summary.csv / summary.md / summary.html, in order.
SUMMARY_COLUMNS = (
    "id",
    "name",
    "mesh",
    "style",
    "overrides",
    "status",
    "error",
    "seconds",
    *METRIC_COLUMNS,
    "thumbnail",
)
_PATH_KEYS = ("style", "lora", "parts", "encoder")
_BASE_KEYS = ("preset", "config", "overrides", "style", "lora")
_JOB_KEYS = ("name", "mesh", "style", "lora", "overrides")
_GRID_KEYS = ("name", "mesh", "style", "lora", "overrides")
_TOP_KEYS = ("base", "jobs", "grid")
RAY_REQUIREMENT = "ray[default]>=2.9"


# --------------------------------------------------------------------------------------------
# manifest
# --------------------------------------------------------------------------------------------
@dataclass
class Job:
    """One (mesh, style, settings) run of a batch.

    ``overrides`` are the job's own overrides and ``base_overrides`` those of the manifest's
    ``base`` it keeps, as written in the manifest after type coercion; ``config`` is the full
    config the job runs with (paths resolved against the manifest's folder).
    """

    id: str
    name: str | None
    mesh: str
    style: str | None
    lora: str | None
    overrides: dict[str, typing.Any]
    config: StylizeConfig
    origin: str
    mesh_path: str = ""
    base_overrides: dict[str, typing.Any] = field(default_factory=dict)

    def describe(self) -> dict[str, typing.Any]:
        """The job's spec as stored in job.json and printed by ``--dry-run``."""
        return {
            "id": self.id,
            "name": self.name,
            "mesh": self.mesh,
            "style": self.style,
            "lora": self.lora,
            "overrides": self.overrides,
            "base_overrides": self.base_overrides,
            "origin": self.origin,
        }


@dataclass
class Manifest:
    path: Path
    preset: str | None
    jobs: list[Job] = field(default_factory=list)


def load_manifest(path: str | Path) -> Manifest:
    """Read and validate a manifest file, and expand it into jobs (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: manifest file not found")
    try:
        data = load_user_yaml(path.read_text(encoding="utf-8"), str(path))
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text (UTF-8) YAML manifest") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the manifest ({exc.strerror or exc})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    return expand_manifest(data, source=str(path), root=path.parent)


def expand_manifest(data: typing.Any, *, source: str = "manifest", root: str | Path = ".") -> Manifest:
    """Validate a parsed manifest (a dict) and expand its jobs and grids; errors name ``source``."""
    root = Path(root)
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping with 'jobs' and/or 'grid', got {_type(data)}")
    _check_keys(data, _TOP_KEYS, source, "top level")
    if not data.get("jobs") and not data.get("grid"):
        raise ConfigError(f"{source}: no jobs (give a 'jobs' list and/or a 'grid')")

    base = data.get("base") or {}
    if not isinstance(base, dict):
        raise ConfigError(f"{source}: base: expected a mapping, got {_type(base)}")
    _check_keys(base, _BASE_KEYS, source, "base")
    preset_name = base.get("preset")
    if preset_name is not None and preset_name not in PRESETS:
        raise ConfigError(f"{source}: base.preset={preset_name!r}: expected one of {', '.join(PRESETS)}")
    base_cfg = preset(preset_name) if preset_name else StylizeConfig()
    base_over: dict[str, typing.Any] = {}
    if base.get("config") is not None:  # on top of the preset, as stylize --preset P --config F
        cfg_file = _resolve(root, _string(base["config"], source, "base.config"))
        file_cfg = StylizeConfig.from_yaml(cfg_file, base=base_cfg, base_name=preset_name)
        defaults = base_cfg.flat_dict()
        base_over.update({k: v for k, v in file_cfg.flat_dict().items() if v != defaults[k]})
        base_cfg = file_cfg  # the schedule's proportions are the preset's and the file's
    base_over.update(_overrides(base.get("overrides"), source, "base.overrides"))
    for key in ("style", "lora"):
        if base.get(key) is not None:
            base_over[key] = _string(base[key], source, f"base.{key}")

    specs: list[tuple[str, dict[str, typing.Any]]] = []
    jobs = data.get("jobs") or []
    if not isinstance(jobs, list):
        raise ConfigError(f"{source}: jobs: expected a list, got {_type(jobs)}")
    for i, entry in enumerate(jobs):
        where = f"jobs[{i}]"
        if not isinstance(entry, dict):
            raise ConfigError(f"{source}: {where}: expected a mapping with 'mesh', got {_type(entry)}")
        _check_keys(entry, _JOB_KEYS, source, where)
        if entry.get("mesh") is None:
            raise ConfigError(f"{source}: {where}: missing key 'mesh'")
        spec = {
            "name": _string(entry["name"], source, f"{where}.name")
            if entry.get("name") is not None
            else None,
            "mesh": _string(entry["mesh"], source, f"{where}.mesh"),
            "style": _opt_string(entry.get("style"), source, f"{where}.style"),
            "lora": _opt_string(entry.get("lora"), source, f"{where}.lora"),
            "overrides": _overrides(entry.get("overrides"), source, f"{where}.overrides"),
        }
        specs.append((where, spec))

    grids = data.get("grid") or []
    if isinstance(grids, dict):
        grids = [grids]
    if not isinstance(grids, list):
        raise ConfigError(f"{source}: grid: expected a mapping or a list of mappings, got {_type(grids)}")
    for g, grid in enumerate(grids):
        gwhere = "grid" if len(grids) == 1 and isinstance(data["grid"], dict) else f"grid[{g}]"
        specs.extend(_expand_grid(grid, source, gwhere))

    manifest = Manifest(path=Path(source), preset=preset_name)
    seen: dict[str, str] = {}
    for where, spec in specs:
        job = _make_job(spec, where, base_cfg, base_over, preset_name, source, root)
        if job.id in seen:
            raise ConfigError(f"{source}: {where}: the same job as {seen[job.id]} (id {job.id})")
        seen[job.id] = where
        manifest.jobs.append(job)
    return manifest


def _expand_grid(grid, source: str, where: str) -> list[tuple[str, dict]]:
    if not isinstance(grid, dict):
        raise ConfigError(f"{source}: {where}: expected a mapping, got {_type(grid)}")
    _check_keys(grid, _GRID_KEYS, source, where)
    if grid.get("mesh") is None:
        raise ConfigError(f"{source}: {where}: missing key 'mesh'")
    if grid.get("style") is not None and grid.get("lora") is not None:
        raise ConfigError(f"{source}: {where}: give 'style' or 'lora', not both")
    axes: list[tuple[str, list]] = []
    for key in ("mesh", "style", "lora"):
        values = grid.get(key)
        if values is None:
            continue
        values = values if isinstance(values, list) else [values]
        if not values:
            raise ConfigError(f"{source}: {where}.{key}: empty list")
        axes.append((key, [_string(v, source, f"{where}.{key}") for v in values]))
    over = grid.get("overrides") or {}
    if not isinstance(over, dict):
        raise ConfigError(
            f"{source}: {where}.overrides: expected a mapping of key: [values], got {_type(over)}"
        )
    for key, values in over.items():
        values = values if isinstance(values, list) else [values]
        if not values:
            raise ConfigError(f"{source}: {where}.overrides.{key}: empty list")
        axes.append((f"overrides.{key}", values))
    prefix = _opt_string(grid.get("name"), source, f"{where}.name")
    out = []
    for n, combo in enumerate(itertools.product(*(values for _, values in axes))):
        spec: dict[str, typing.Any] = {
            "name": None,
            "mesh": None,
            "style": None,
            "lora": None,
            "overrides": {},
        }
        for (key, _), value in zip(axes, combo, strict=True):
            if key.startswith("overrides."):
                spec["overrides"][key.split(".", 1)[1]] = value
            else:
                spec[key] = value
        spec["overrides"] = _overrides(spec["overrides"], source, f"{where}.overrides")
        spec["prefix"] = prefix
        out.append((f"{where} #{n}", spec))
    return out


def _make_job(spec, where, base_cfg, base_over, preset_name, source, root) -> Job:
    over = dict(base_over)
    over.update(spec["overrides"])
    for key in ("style", "lora"):
        if spec[key] is not None:
            over[key] = spec[key]
            over.pop("lora" if key == "style" else "style", None)
    if over.get("style") is not None and over.get("lora") is not None:
        raise ConfigError(f"{source}: {where}: give a style folder or a LoRA, not both")
    mesh = spec["mesh"]
    try:
        is_sample = sample_name(mesh) is not None
    except ConfigError as exc:
        raise ConfigError(f"{source}: {where}.mesh: {exc}") from None
    if is_sample:
        mesh_path = mesh
    else:
        mesh_path = str(_resolve(root, mesh))
    resolved = dict(over)
    for key in _PATH_KEYS:
        if resolved.get(key):
            resolved[key] = str(_resolve(root, resolved[key]))
    if resolved.get("model") and (root / str(resolved["model"])).exists():
        resolved["model"] = str(_resolve(root, resolved["model"]))
    cfg = configure(base_cfg, (resolved, f"{source}: {where}.overrides"))
    if not (cfg.guidance.style or cfg.guidance.model):
        raise ConfigError(f"{source}: {where}: no style (give 'style' to the job or to base, or a model)")
    # the content: the overrides as written, coerced to the config's types (1 and 1.0 agree)
    # (short keys: ``cages.aux_render`` and ``aux_render`` are one setting)
    coerced = {short_key(k): _plain(base_cfg.override({k: v}, source=source).get(k)) for k, v in over.items()}
    coerced = {k: coerced[k] for k in sorted(coerced)}
    style = coerced.get("style")
    lora = coerced.get("lora")
    content = {"mesh": mesh, "preset": preset_name, "overrides": coerced}
    digest = hashlib.sha1(json.dumps(content, sort_keys=True, default=str).encode()).hexdigest()[:8]
    own = set(spec["overrides"])
    shown = {k: v for k, v in coerced.items() if k in own and k not in ("style", "lora")}
    base_shown = {k: v for k, v in coerced.items() if k not in own and k not in ("style", "lora")}
    name = spec["name"]
    if name:
        slug = _slugify(name)
    else:
        slug = _slug_of(mesh, style or lora, shown)
        if spec.get("prefix"):
            name = f"{spec['prefix']}-{slug}"
            slug = _slugify(name)
    return Job(
        id=f"{slug}-{digest}",
        name=name,
        mesh=mesh,
        style=style,
        lora=lora,
        overrides=shown,
        base_overrides=base_shown,
        config=cfg,
        origin=where,
        mesh_path=mesh_path,
    )


def _slug_of(mesh: str, style: str | None, overrides: dict) -> str:
    parts = [sample_name(mesh) or Path(mesh).stem]
    if style:
        parts.append(Path(style.rstrip("/")).stem or "style")
    parts.extend(f"{k}={_short(v)}" for k, v in overrides.items())
    return _slugify("-".join(parts))


def _short(value) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, list | tuple):
        return ",".join(_short(v) for v in value)
    return str(value)


def _slugify(text: str, limit: int = 60) -> str:
    slug = re.sub(r"[^a-z0-9_.=,+-]+", "_", text.lower()).strip("_.-")
    return slug[:limit].rstrip("_.-") or "job"


def _plain(value):
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def _overrides(value, source: str, where: str) -> dict[str, typing.Any]:
    """Overrides as a dict (from a mapping or ``["key=value", ...]``), keys checked."""
    if value is None:
        return {}
    if isinstance(value, list):
        value = parse_overrides(value, source=f"{source}: {where}:")
    if not isinstance(value, dict):
        raise ConfigError(f"{source}: {where}: expected a mapping of config keys, got {_type(value)}")
    out = {}
    for key, v in value.items():
        key = str(key)
        key_path(key, source=f"{source}: {where}")  # a one-line error for an unknown key
        out[key] = v
    return out


def _check_keys(mapping: dict, allowed: tuple[str, ...], source: str, where: str) -> None:
    for key in mapping:
        if key not in allowed:
            raise ConfigError(f"{source}: {where}: unknown key {key!r} (expected {', '.join(allowed)})")


def _string(value, source: str, where: str) -> str:
    if not isinstance(value, str | int | float) or isinstance(value, bool) or str(value) == "":
        raise ConfigError(f"{source}: {where}: expected a non-empty string, got {value!r}")
    return str(value)


def _opt_string(value, source: str, where: str) -> str | None:
    return None if value is None else _string(value, source, where)


def _resolve(root: Path, value: str) -> Path:
    p = Path(value).expanduser()
    return p if p.is_absolute() else (root / p).resolve()


def _type(value) -> str:
    return "nothing" if value is None else type(value).__name__


# --------------------------------------------------------------------------------------------
# one job (runs inside a Ray task, or directly)
# --------------------------------------------------------------------------------------------
def run_job(job: Job, job_dir: str | Path, *, device: str | None = None, threads: int | None = None) -> dict:
    """Run one job into ``job_dir`` (resuming from its checkpoint); never raises for job errors.

    Writes ``job.json`` (status ``running``, then ``done`` or ``failed`` with a one-line error,
    timestamps, run count, host) next to the pipeline's outputs. Returns the summary row.
    """
    job_dir = Path(job_dir)
    previous = _read_json(job_dir / "job.json") or {}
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
            _write_json(job_dir / "job.json", record)
    except OutputError as exc:  # nothing can be recorded in the folder: report it in the row only
        record.update(status="failed", error=one_line_error(exc), finished=time.time())
        return _row(job, record, job_dir.parent.parent)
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
            _write_json(job_dir / "job.json", record)
    except OutputError as exc:
        record.update(status="failed", error=one_line_error(exc))
    return _row(job, record, job_dir.parent.parent)


def one_line_error(exc: BaseException) -> str:
    """``Type: first line of the message`` (the GeoStyleError messages already name the file)."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    name = type(exc).__name__
    return f"{name}: {text}" if text else name


def _row(job: Job, record: dict, out: Path) -> dict:
    metrics = record.get("metrics") or {}
    thumb = Path("jobs") / job.id / "comparison.png"
    row = {
        "id": job.id,
        "name": job.name or "",
        "mesh": job.mesh,
        "style": job.style or job.lora or "",
        "overrides": "; ".join(f"{k}={_short(v)}" for k, v in job.overrides.items()),
        "status": record.get("status"),
        "error": record.get("error") or "",
        "seconds": record.get("seconds"),
        **{k: metrics.get(k) for k in METRIC_COLUMNS},
        "thumbnail": thumb.as_posix() if (out / thumb).is_file() else "",
    }
    return row


def _read_json(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(json_safe(data), indent=2, default=str))
    tmp.replace(path)


def job_is_done(job_dir: Path) -> bool:
    """Finished: metrics.json present and job.json records status ``done``."""
    record = _read_json(job_dir / "job.json")
    return bool(record) and record.get("status") == "done" and (job_dir / "metrics.json").is_file()


# --------------------------------------------------------------------------------------------
# the batch
# --------------------------------------------------------------------------------------------
@dataclass
class BatchResult:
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
        _check_sort(sort)
    t0 = time.perf_counter()
    out = prepare_batch_dir(out_dir, overwrite=overwrite)
    with write_guard(out / "batch.json"):
        _write_json(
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
            rows[job.id] = _row(job, _read_json(job_dir / "job.json"), out)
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
                record = _read_json(out / "jobs" / job.id / "job.json") or {}
                record["status"] = (
                    "pending" if record.get("status") in (None, "running") else record["status"]
                )
                rows[job.id] = _row(job, record, out)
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
    record = _read_json(job_dir / "job.json") or {**job.describe(), "runs": 1}
    cause = getattr(exc, "cause", None)
    record.update(
        status="failed",
        error=one_line_error(cause if isinstance(cause, BaseException) else exc),
        finished=time.time(),
    )
    try:
        with write_guard(job_dir):
            job_dir.mkdir(parents=True, exist_ok=True)
            _write_json(job_dir / "job.json", record)
    except OutputError:
        pass  # the row still carries the error
    return _row(job, record, out)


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


# --------------------------------------------------------------------------------------------
# the summary table
# --------------------------------------------------------------------------------------------
def _check_sort(key: str) -> str:
    name = key[1:] if key.startswith("-") else key
    if name not in SUMMARY_COLUMNS:
        raise ConfigError(
            f"--sort {key!r}: expected one of {', '.join(SUMMARY_COLUMNS)} (prefix - for descending)"
        )
    return name


def sort_rows(rows: list[dict], key: str | None) -> list[dict]:
    """Rows sorted by column ``key`` (``-key``: descending); empty values last, order kept on ties."""
    if not key:
        return list(rows)
    name = _check_sort(key)
    descending = key.startswith("-")
    present = [r for r in rows if r.get(name) not in (None, "")]
    empty = [r for r in rows if r.get(name) in (None, "")]

    def value(r):
        v = r[name]
        return (0, float(v), "") if isinstance(v, int | float) else (1, 0.0, str(v))

    return sorted(present, key=value, reverse=descending) + empty


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def write_summary(rows: list[dict], out_dir: str | Path, *, sort: str | None = None) -> dict[str, Path]:
    """``summary.csv`` and ``summary.md`` (in ``sort`` order) and ``summary.html`` (sortable)."""
    out = Path(out_dir)
    rows = sort_rows(rows, sort)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS), lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: _fmt(r.get(k)) for k in SUMMARY_COLUMNS})
    paths = {"csv": out / "summary.csv", "md": out / "summary.md", "html": out / "summary.html"}
    paths["csv"].write_text(buf.getvalue())
    paths["md"].write_text(_markdown(rows))
    paths["html"].write_text(_html(rows))
    return paths


def _markdown(rows: list[dict]) -> str:
    cols = [c for c in SUMMARY_COLUMNS if c != "thumbnail"]
    done = sum(r["status"] == "done" for r in rows)
    lines = [
        "# geostyle batch summary",
        "",
        f"{len(rows)} jobs: {done} done, {len(rows) - done} failed or pending.",
        "",
        "| before / after | " + " | ".join(cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    for r in rows:
        thumb = f"![{r['id']}]({r['thumbnail']})" if r.get("thumbnail") else ""
        cells = [_fmt(r.get(c)).replace("|", "\\|") for c in cols]
        lines.append(f"| {thumb} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


_SORT_JS = """
document.querySelectorAll('th').forEach(function (th, col) {
  th.addEventListener('click', function () {
    var body = th.closest('table').tBodies[0];
    var asc = th.dataset.dir !== 'asc';
    th.closest('tr').querySelectorAll('th').forEach(function (h) { delete h.dataset.dir; });
    th.dataset.dir = asc ? 'asc' : 'desc';
    var key = function (tr) {
      var v = tr.children[col].dataset.v;
      return (v === '' || v === undefined) ? null : (isNaN(Number(v)) ? v : Number(v));
    };
    Array.from(body.rows).sort(function (a, b) {
      var x = key(a), y = key(b);
      if (x === null) return y === null ? 0 : 1;
      if (y === null) return -1;
      if (typeof x !== typeof y) { x = String(x); y = String(y); }
      return (x < y ? -1 : x > y ? 1 : 0) * (asc ? 1 : -1);
    }).forEach(function (tr) { body.appendChild(tr); });
  });
});
"""


def _html(rows: list[dict]) -> str:
    cols = [c for c in SUMMARY_COLUMNS if c != "thumbnail"]
    head = "<th>before / after</th>" + "".join(
        f"<th title='click to sort'>{html.escape(c)}</th>" for c in cols
    )
    body = []
    for r in rows:
        if r.get("thumbnail"):
            src = html.escape(r["thumbnail"], quote=True)
            thumb = f"<a href='{src}'><img src='{src}' alt='{html.escape(r['id'])}' width='320'></a>"
        else:
            thumb = ""
        cells = []
        for c in cols:
            v = r.get(c)
            data = "" if v is None else (str(int(v)) if isinstance(v, bool) else str(v))
            cls = f" class='{html.escape(str(v))}'" if c == "status" else ""
            cells.append(f"<td data-v='{html.escape(data, quote=True)}'{cls}>{html.escape(_fmt(v))}</td>")
        body.append(f"<tr><td data-v=''>{thumb}</td>" + "".join(cells) + "</tr>")
    return (
        "<!doctype html>\n<html><head><meta charset='utf-8'><title>geostyle batch summary</title>\n<style>"
        "body{font-family:sans-serif;margin:1em}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:3px 6px;font-size:13px}th{cursor:pointer;background:#eee}"
        "th[data-dir=asc]::after{content:' \\25B2'}th[data-dir=desc]::after{content:' \\25BC'}"
        "td.failed{color:#b00;font-weight:bold}td.pending{color:#a60}</style></head><body>\n"
        f"<h1>geostyle batch summary</h1><p>{len(rows)} jobs; click a column header to sort.</p>\n"
        f"<table><thead><tr>{head}</tr></thead><tbody>\n" + "\n".join(body) + "\n</tbody></table>\n"
        f"<script>{_SORT_JS}</script></body></html>\n"
    )


def dry_run_table(manifest: Manifest) -> str:
    """The expanded job list as printed by ``geostyle batch --dry-run``."""
    lines = [f"{len(manifest.jobs)} jobs from {manifest.path} (base preset: {manifest.preset or 'paper'})"]
    common = manifest.jobs[0].base_overrides if manifest.jobs else {}
    if common and all(j.base_overrides == common for j in manifest.jobs):
        lines.append("  base overrides: " + " ".join(f"{k}={_short(v)}" for k, v in common.items()))
    width = max(len(j.id) for j in manifest.jobs)
    for j in manifest.jobs:
        over = " ".join(f"{k}={_short(v)}" for k, v in j.overrides.items()) or "-"
        style = j.style or (f"lora:{j.lora}" if j.lora else "-")
        lines.append(f"  {j.id:<{width}}  mesh={j.mesh}  style={style}  {over}")
    return "\n".join(lines)

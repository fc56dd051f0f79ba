"""The batch manifest: its schema (pydantic), its expansion into jobs and their stable ids.

The schema (:class:`ManifestSpec` of a :class:`BaseSpec`, :class:`JobSpec` entries and
:class:`GridSpec` entries) checks the manifest's keys and value types; its errors become one line
naming the file and the key (``m.yaml: jobs[1]: missing key 'mesh'``), as the config's do. The
overrides are checked against the config (:func:`geostyle_lab.config.key_path`) when a job is made.
The manifest format is described in :mod:`geostyle_lab.batch`.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, ValidationError, model_validator
from pydantic_core import PydanticCustomError

from geostyle_lab.config import (
    PRESETS,
    StylizeConfig,
    configure,
    key_path,
    parse_overrides,
    preset,
    read_user_yaml,
    short_key,
)
from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.samples import sample_name

__all__ = ["BaseSpec", "GridSpec", "Job", "JobSpec", "Manifest", "ManifestSpec", "expand_manifest",
           "format_value", "load_manifest"]

_PATH_KEYS = ("style", "lora", "parts", "encoder")


# --------------------------------------------------------------------------------------------
# the schema
# --------------------------------------------------------------------------------------------
def _type(value) -> str:
    return "nothing" if value is None else type(value).__name__


def _text(value) -> str:
    if not isinstance(value, str | int | float) or isinstance(value, bool) or str(value) == "":
        raise PydanticCustomError("text", "expected a non-empty string, got {value}", {"value": repr(value)})
    return str(value)


def _listed(value) -> list:
    return value if isinstance(value, list) else [value]


def _mapping_of_values(value) -> dict:
    if not isinstance(value, dict):
        raise PydanticCustomError(
            "mapping", "expected a mapping of key: [values], got {kind}", {"kind": _type(value)}
        )
    return value


def _grids(value) -> list:
    if isinstance(value, dict):
        return [value]
    if not isinstance(value, list):
        raise PydanticCustomError(
            "grids", "expected a mapping or a list of mappings, got {kind}", {"kind": _type(value)}
        )
    return value


#: A non-empty string (numbers are taken as their text, as YAML may read ``name: 2024``).
Text = Annotated[str, BeforeValidator(_text)]
#: A value or a list of values: one axis of a grid.
Axis = Annotated[list[Text], BeforeValidator(_listed)]


class _Spec(BaseModel):
    """A manifest mapping: unknown keys are refused and a key set to null counts as absent."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    @model_validator(mode="before")
    @classmethod
    def _drop_nulls(cls, data):
        return {k: v for k, v in data.items() if v is not None} if isinstance(data, dict) else data


class BaseSpec(_Spec):
    """``base``: the preset, config file, overrides and style every job starts from."""

    preset: Any = None  # checked against PRESETS when the manifest is expanded
    config: Text | None = None
    overrides: Any = None  # a mapping or ["key=value", ...]; its keys are checked against the config
    style: Text | None = None
    lora: Text | None = None


class JobSpec(_Spec):
    """One entry of ``jobs``."""

    name: Text | None = None
    mesh: Text
    style: Text | None = None
    lora: Text | None = None
    overrides: Any = None


class GridSpec(_Spec):
    """One grid: the product of its ``mesh``, ``style``/``lora`` and override value lists."""

    name: Text | None = None
    mesh: Axis
    style: Axis | None = None
    lora: Axis | None = None
    overrides: Annotated[dict[str, Any], BeforeValidator(_mapping_of_values)] = {}

    @model_validator(mode="after")
    def _style_or_lora(self):
        if self.style is not None and self.lora is not None:
            raise PydanticCustomError("style_and_lora", "give 'style' or 'lora', not both")
        return self


class ManifestSpec(_Spec):
    """A whole manifest: ``base``, ``jobs`` and ``grid`` (a mapping, or a list of them)."""

    base: BaseSpec = BaseSpec()
    jobs: list[JobSpec] = []
    grid: Annotated[list[GridSpec], BeforeValidator(_grids)] = []


def _where(loc: tuple, data: dict) -> str:
    """``jobs[1].mesh`` for the location ``("jobs", 1, "mesh")`` (a lone grid mapping is ``grid``)."""
    text = ""
    for i, part in enumerate(loc):
        if isinstance(part, int):
            if not (i == 1 and loc[0] == "grid" and isinstance(data.get("grid"), dict)):
                text += f"[{part}]"
        else:
            text += f".{part}" if text else str(part)
    return text


def _one_line(exc: ValidationError, data: dict, source: str) -> ConfigError:
    """The first of pydantic's errors (unknown keys first, as they explain the others) as one line."""
    errors = sorted(exc.errors(), key=lambda e: e["type"] != "extra_forbidden")
    err = errors[0]
    loc = tuple(err["loc"])
    kind = err["type"]
    if kind in ("extra_forbidden", "missing"):
        where = _where(loc[:-1], data) or "top level"
        if kind == "missing":
            return ConfigError(f"{source}: {where}: missing key {loc[-1]!r}")
        model = {"base": BaseSpec, "jobs": JobSpec, "grid": GridSpec}.get(loc[0]) if len(loc) > 1 else None
        allowed = ", ".join((model or ManifestSpec).model_fields)
        return ConfigError(f"{source}: {where}: unknown key {loc[-1]!r} (expected {allowed})")
    where = _where(loc, data)
    if kind == "model_type":
        what = " with 'mesh'" if loc[0] == "jobs" else ""
        return ConfigError(f"{source}: {where}: expected a mapping{what}, got {_type(err['input'])}")
    if kind == "list_type":
        return ConfigError(f"{source}: {where}: expected a list, got {_type(err['input'])}")
    if kind == "string_type":
        return ConfigError(f"{source}: {where}: expected a string, got {_type(err['input'])}")
    return ConfigError(f"{source}: {where}: {err['msg']}")


def _validate(data: typing.Any, source: str) -> ManifestSpec:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping with 'jobs' and/or 'grid', got {_type(data)}")
    try:
        return ManifestSpec.model_validate(data)
    except ValidationError as exc:
        raise _one_line(exc, data, source) from None


# --------------------------------------------------------------------------------------------
# jobs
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
    data = read_user_yaml(path, "manifest")
    return expand_manifest(data, source=str(path), root=path.parent)
def expand_manifest(data: typing.Any, *, source: str = "manifest", root: str | Path = ".") -> Manifest:
    """Validate a parsed manifest (a dict) and expand its jobs and grids; errors name ``source``."""
    root = Path(root)
    spec = _validate(data, source)
    if not spec.jobs and not spec.grid:
        raise ConfigError(f"{source}: no jobs (give a 'jobs' list and/or a 'grid')")
    base_cfg, base_over, preset_name = _base(spec.base, source, root)

    specs: list[tuple[str, dict[str, typing.Any]]] = []
    for i, entry in enumerate(spec.jobs):
        where = f"jobs[{i}]"
        specs.append((where, {
            "name": entry.name,
            "mesh": entry.mesh,
            "style": entry.style,
            "lora": entry.lora,
            "overrides": _overrides(entry.overrides, source, f"{where}.overrides"),
        }))
    lone = isinstance(data.get("grid"), dict)
    for g, grid in enumerate(spec.grid):
        specs.extend(_expand_grid(grid, source, "grid" if lone else f"grid[{g}]"))

    manifest = Manifest(path=Path(source), preset=preset_name)
    seen: dict[str, str] = {}
    for where, job_spec in specs:
        job = _make_job(job_spec, where, base_cfg, base_over, preset_name, source, root)
        if job.id in seen:
            raise ConfigError(f"{source}: {where}: the same job as {seen[job.id]} (id {job.id})")
        seen[job.id] = where
        manifest.jobs.append(job)
    return manifest


def _base(base: BaseSpec, source: str, root: Path) -> tuple[StylizeConfig, dict[str, typing.Any], str | None]:
    """The config every job starts from, the base's overrides as written, and its preset's name."""
    preset_name = base.preset
    if preset_name is not None and preset_name not in PRESETS:
        raise ConfigError(f"{source}: base.preset={preset_name!r}: expected one of {', '.join(PRESETS)}")
    base_cfg = preset(preset_name) if preset_name else StylizeConfig()
    base_over: dict[str, typing.Any] = {}
    if base.config is not None:  # on top of the preset, as stylize --preset P --config F
        cfg_file = _resolve(root, base.config)
        file_cfg = StylizeConfig.from_yaml(cfg_file, base=base_cfg, base_name=preset_name)
        defaults = base_cfg.flat_dict()
        base_over.update({k: v for k, v in file_cfg.flat_dict().items() if v != defaults[k]})
        base_cfg = file_cfg  # the schedule's proportions are the preset's and the file's
    base_over.update(_overrides(base.overrides, source, "base.overrides"))
    for key in ("style", "lora"):
        if getattr(base, key) is not None:
            base_over[key] = getattr(base, key)
    return base_cfg, base_over, preset_name


def _expand_grid(grid: GridSpec, source: str, where: str) -> list[tuple[str, dict]]:
    axes: list[tuple[str, list]] = []
    for key in ("mesh", "style", "lora"):
        values = getattr(grid, key)
        if values is None:
            continue
        if not values:
            raise ConfigError(f"{source}: {where}.{key}: empty list")
        axes.append((key, values))
    for key, values in grid.overrides.items():
        values = values if isinstance(values, list) else [values]
        if not values:
            raise ConfigError(f"{source}: {where}.overrides.{key}: empty list")
        axes.append((f"overrides.{key}", values))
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
        spec["prefix"] = grid.name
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
    parts.extend(f"{k}={format_value(v)}" for k, v in overrides.items())
    return _slugify("-".join(parts))


def format_value(value) -> str:
    """A value as shown in ids, the table and the dry-run list (``0.5``, ``1,2``)."""
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, list | tuple):
        return ",".join(format_value(v) for v in value)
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




def _resolve(root: Path, value: str) -> Path:
    p = Path(value).expanduser()
    return p if p.is_absolute() else (root / p).resolve()



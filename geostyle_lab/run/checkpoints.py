"""Checkpoint files and the run identity a checkpoint must match to be resumed."""

from __future__ import annotations

import hashlib
import io
import json
import warnings
from pathlib import Path

import numpy as np
import torch

from geostyle_lab.config import StylizeConfig
from geostyle_lab.errors import ConfigError, write_guard
from geostyle_lab.geometry.mesh import Mesh
from geostyle_lab.run.outputs import atomic_write_bytes, json_safe

__all__ = ["ADDED_FIELDS", "NON_TRAJECTORY_FIELDS", "check_identity", "load_checkpoint", "run_identity",
           "save_checkpoint"]

#: Config keys (short names, so that checkpoints written before the config had sections still
#: match) that do not change the trajectory of the iterations a checkpoint holds: the
#: run length (its effect on the schedule is covered by ``cage_end``) and output-only settings.
NON_TRAJECTORY_FIELDS = ("iters", "checkpoint_every", "preview_every", "turntable_frames", "extra")


#: Config keys added after checkpoints were first written, with their defaults: left out of the
#: run identity while at the default, so a checkpoint from before the key existed still resumes.
ADDED_FIELDS = {"normal_floor": 0.0, "component_contact": 0.02, "frame": "diagonal",
                "symmetry_rule": "tolerant", "aux_sampling_ratio": None, "cage_stage": "kit",
                "encoder_view_sampling": "kit", "encoder_resize": "area", "preprocess": "none",
                "displacement_filter": 1.0, "shading": "clay", "environment": None, "light_rotations": 32,
                "symmetry_loss_kind": "paper", "symmetry_unchecked": "keep", "reference_edges": "image",
                "lr_jacobians_fine": None, "lr_jacobians_fine_decay": "constant",
                "frame_softness_fine": None}


def _sha256(*parts: bytes) -> str:
    h = hashlib.sha256()
    for part in parts:
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    return h.hexdigest()


def run_identity(cfg: StylizeConfig, mesh: Mesh, face_labels=None) -> dict:
    """What makes two runs' checkpoints interchangeable: ``{"config_hash", "seed", "mesh_hash",
    "config"}``.

    ``config`` holds the fields that change the trajectory (every field but
    :data:`NON_TRAJECTORY_FIELDS` and the :data:`ADDED_FIELDS` at their defaults, plus the
    effective ``cage_end``); ``mesh_hash`` covers the
    source vertices ``(V, 3)``, faces ``(F, 3)`` and the part labels ``(F,)``.
    """
    traj = {k: v for k, v in cfg.flat_dict().items() if k not in NON_TRAJECTORY_FIELDS
            and not (k in ADDED_FIELDS and v == ADDED_FIELDS[k])}
    traj["cage_end"] = cfg.schedule.cage_end
    labels = b"" if face_labels is None else np.ascontiguousarray(face_labels, dtype=np.int64).tobytes()
    return {
        "config_hash": _sha256(json.dumps(json_safe(traj), sort_keys=True, default=str).encode()),
        "seed": int(cfg.run.seed),
        "mesh_hash": _sha256(
            np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes(),
            np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes(),
            labels,
        ),
        "config": traj,
    }


def check_identity(state: dict, identity: dict, *, source: str = "checkpoint") -> None:
    """Raise :class:`ConfigError` naming ``source`` when ``state`` was written by another run."""
    what = "resume with the run's own settings, use another --out, or pass --overwrite to start over"
    saved = state.get("identity") if isinstance(state, dict) else None
    if not isinstance(saved, dict):
        raise ConfigError(f"{source}: checkpoint carries no run identity (older version); {what}")
    diffs = []
    if saved.get("seed") != identity["seed"]:
        diffs.append(f"seed {saved.get('seed')} vs {identity['seed']}")
    if saved.get("config_hash") != identity["config_hash"]:
        old, new = saved.get("config") or {}, identity["config"]
        keys = [k for k in sorted(set(old) | set(new)) if k != "seed" and old.get(k) != new.get(k)]
        diffs.extend(f"{k} {_short_value(old.get(k))} vs {_short_value(new.get(k))}" for k in keys[:3])
        if len(keys) > 3:
            diffs.append(f"{len(keys) - 3} more settings")
        if not keys and saved.get("seed") == identity["seed"]:
            diffs.append("settings differ")
    if saved.get("mesh_hash") != identity["mesh_hash"]:
        diffs.append("another mesh or part labels")
    if diffs:
        raise ConfigError(f"{source}: checkpoint belongs to another run ({'; '.join(diffs)}); {what}")


def _short_value(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."



def _checkpoint_files(folder: Path) -> list[Path]:
    """``latest.pt``, then ``ckpt_NNNNNN.pt`` newest first (those present)."""
    files = sorted(folder.glob("ckpt_*.pt"), key=lambda p: p.name, reverse=True)
    latest = folder / "latest.pt"
    return ([latest] if latest.is_file() else []) + [p for p in files if p.is_file()]


def load_checkpoint(folder: str | Path) -> tuple[dict, Path] | None:
    """The newest readable checkpoint of ``folder`` and its path, or None when it holds none.

    A torn or truncated file (a kill or a full disk during an older, non-atomic write) is
    skipped with a warning naming it and the checkpoint used instead; when every file is
    unreadable, :class:`ConfigError` says so.
    """
    folder = Path(folder)
    files = _checkpoint_files(folder) if folder.is_dir() else []
    if not files:
        return None
    bad: list[Path] = []
    for path in files:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)  # tensors and plain data only
        except Exception:  # noqa: BLE001 - any unreadable file is skipped
            bad.append(path)
            continue
        if not isinstance(state, dict) or "iteration" not in state or "field" not in state:
            bad.append(path)
            continue
        if bad:
            warnings.warn(
                f"{bad[0]}: unreadable checkpoint (torn write?); resuming from {path.name} "
                f"(iteration {int(state['iteration'])})",
                stacklevel=2,
            )
        return state, path
    raise ConfigError(
        f"{folder}: no readable checkpoint ({', '.join(p.name for p in bad)} are torn or not checkpoints); "
        "pass --overwrite to start over"
    )



def save_checkpoint(state: dict, folder: str | Path, iteration: int) -> Path:
    """Write ``state`` as ``ckpt_NNNNNN.pt`` (``iteration``) and ``latest.pt`` atomically (temp
    file, fsync, ``os.replace``): a kill or a full disk during the write leaves the previous files
    intact. A failed write raises :class:`~geostyle_lab.errors.OutputError` naming the file."""
    folder = Path(folder)
    path = folder / f"ckpt_{iteration:06d}.pt"
    buffer = io.BytesIO()
    torch.save(state, buffer)  # in memory: a full disk cannot tear it
    data = buffer.getvalue()
    with write_guard(folder):
        folder.mkdir(parents=True, exist_ok=True)
    for target in (path, folder / "latest.pt"):
        atomic_write_bytes(target, data)
    return path

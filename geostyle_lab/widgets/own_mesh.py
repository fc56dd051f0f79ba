"""Your own mesh in a notebook (notebooks/09_your_mesh.ipynb): load it (a path or an upload),
pick references (a folder of images, or a target mesh rendered to references), choose the parts
(automatic, a count, a ``.npy`` of per-face labels, or a sample's own), run, save the result."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.io import WRITE_FORMATS, save_mesh
from geostyle_lab.geometry.samples import load_sample, load_source_mesh, sample_name
from geostyle_lab.guidance.build import build_guidance, guidance_inputs
from geostyle_lab.guidance.references_io import load_references, render_references
from geostyle_lab.widgets.panels import import_ipywidgets
from geostyle_lab.widgets.stylize import DemoSetup, RunOutput, notebook_config

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".off", ".stl")


@dataclass
class MeshSource:
    """A source mesh as the pipeline notebooks use it: ``mesh``, ``face_labels`` (None: the run
    chooses the parts from its config) and ``part_names``; ``spec`` is what it was loaded from."""

    mesh: Any
    face_labels: np.ndarray | None
    part_names: list[str]
    spec: str


@dataclass
class TargetMesh:
    """The mesh references were rendered from: the known target of :func:`target_measures`."""

    mesh: Any


def mesh_upload():
    """A file-upload widget for one mesh file (OBJ, PLY, GLB, OFF, STL)."""
    w = import_ipywidgets()
    return w.FileUpload(accept=",".join(MESH_SUFFIXES), multiple=False, description="upload a mesh")


def uploaded_mesh_path(upload, folder: str | Path = "uploads") -> Path | None:
    """The file chosen in :func:`mesh_upload`, written to ``folder`` (None when nothing was chosen)."""
    value = upload.value if hasattr(upload, "value") else upload
    if not value:
        return None
    item = value[0] if isinstance(value, (tuple, list)) else next(iter(value.values()))
    name = Path(str(item["name"])).name
    if Path(name).suffix.lower() not in MESH_SUFFIXES:
        raise ConfigError(f"{name}: not a mesh file ({', '.join(MESH_SUFFIXES)})")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_bytes(bytes(item["content"]))
    return path


def load_own_mesh(spec: str | Path, parts: str | int = "auto") -> tuple[MeshSource, dict]:
    """The source ``spec`` (a mesh file or ``sample:NAME``) and the config changes its ``parts`` need.

    ``parts``: ``"auto"`` (the built-in segmentation chooses the count), a count ``K``, a path to a
    ``.npy`` of per-face labels (PartField's format), or ``"sample"`` (a bundled sample's own labels).
    Returns ``(source, overrides)``; the overrides go into the run's config.
    """
    mesh, labels = load_source_mesh(str(spec))
    if parts == "sample":
        if labels is None:
            raise ConfigError(f"parts='sample' needs a sample:NAME mesh, got {spec!r}")
        return MeshSource(mesh, labels, list(_sample(spec).part_names), str(spec)), {}
    if isinstance(parts, str) and parts.lower().endswith(".npy"):
        if not Path(parts).is_file():
            raise ConfigError(f"{parts}: no such part-label file")
        return MeshSource(mesh, None, [], str(spec)), {"parts": str(parts)}
    if parts == "auto" or isinstance(parts, int):
        return MeshSource(mesh, None, [], str(spec)), {"num_parts": parts}
    raise ConfigError(f"parts must be 'auto', a count, a .npy file or 'sample', got {parts!r}")


def _sample(spec):
    return load_sample(sample_name(str(spec)))


def own_references(style: str | Path, cfg, *, n_views: int = 8, resolution: int = 128):
    """References from ``style``: a folder of images (``views.json`` optional) is read as it is; a
    mesh file or ``sample:NAME`` is rendered from ``n_views`` views with the config's camera (as
    ``geostyle references``). Returns ``(references, target)``: ``target`` the rendered mesh
    (:class:`TargetMesh`), None for images."""
    if sample_name(str(style)) is None and Path(style).is_dir():
        return load_references(Path(style)), None
    mesh, _ = load_source_mesh(str(style))
    refs = render_references(mesh, n_views=n_views, resolution=resolution,
                             distance=float(cfg.render.distance), fov=float(cfg.render.fov))
    return refs, TargetMesh(mesh)


def own_setup(mesh: str | Path, style: str | Path, *, parts: str | int = "auto", cfg=None,
              n_views: int = 8) -> DemoSetup:
    """Everything a run needs for your mesh: source, references, config (the notebook size's, with
    the parts' overrides) and guidance; ``setup.style`` is the target mesh when the references were
    rendered from one (then :func:`target_measures` applies), else None."""
    source, overrides = load_own_mesh(mesh, parts)
    cfg = notebook_config() if cfg is None else cfg
    if overrides:
        cfg = cfg.override(overrides, source="notebook")
    refs, target = own_references(style, cfg, n_views=n_views)
    guidance = build_guidance(**guidance_inputs(cfg), mesh=source.mesh, references=refs)
    return DemoSetup(source, target, refs, cfg, guidance)


def save_result(result: RunOutput, path: str | Path) -> Path:
    """The stylized mesh (the source's scale and layout, :meth:`Stylizer.result_mesh`) written to
    ``path``; the format follows the suffix (``.obj``, ``.ply``, ``.glb``, ...)."""
    path = Path(path)
    if path.suffix.lower() not in WRITE_FORMATS:
        raise ConfigError(f"{path.name}: write one of {', '.join(sorted(WRITE_FORMATS))}")
    path.parent.mkdir(parents=True, exist_ok=True)
    save_mesh(path, result.stylizer.result_mesh())
    return path

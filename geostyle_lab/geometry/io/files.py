"""Mesh files: :func:`load_mesh` and :func:`save_mesh` pick the format module by the file's extension."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from geostyle_lab.errors import MeshError
from geostyle_lab.geometry.io.common import (
    _Bad,
)
from geostyle_lab.geometry.io.gltf import _glb_bytes, _read_gltf
from geostyle_lab.geometry.io.obj import _obj_text, _read_obj
from geostyle_lab.geometry.io.off import _off_text, _read_off
from geostyle_lab.geometry.io.ply import _ply_bytes, _read_ply
from geostyle_lab.geometry.io.stl import _read_stl, _stl_bytes
from geostyle_lab.geometry.mesh import (
    GeoStyleWarning,
    Mesh,
    _warn_topology,
)

#: File extensions :func:`load_mesh` reads.
READ_FORMATS = (".obj", ".ply", ".off", ".stl", ".glb", ".gltf")
#: File extensions :func:`save_mesh` writes.
WRITE_FORMATS = (".obj", ".ply", ".off", ".stl", ".glb")


_READERS = {
    ".obj": ("OBJ", _read_obj),
    ".ply": ("PLY", _read_ply),
    ".off": ("OFF", _read_off),
    ".stl": ("STL", _read_stl),
    ".glb": ("GLB", _read_gltf),
    ".gltf": ("glTF", _read_gltf),
}


def _one_line(text: str, limit: int = 200) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def load_mesh(path: str | os.PathLike, *, warn: bool = True) -> Mesh:
    """Read a triangle mesh in exactly the file's vertex and face order.

    Formats by extension:

    - OBJ: ``v`` (optionally ``v x y z r g b``), ``vt``, ``vn``, ``f`` with ``v``, ``v/vt``,
      ``v//vn``, ``v/vt/vn`` and negative indices; ``mtllib`` and ``usemtl`` are kept. Groups,
      objects and smoothing groups are ignored.
    - PLY (ASCII and binary): x y z, nx ny nz, colours, per-vertex (s t / u v) or per-corner
      (``texcoord`` list) UVs. Read here because trimesh re-orders mixed polygon files.
    - OFF: ``[ST][C][N]OFF``, integer colours divided by 255.
    - STL (trimesh's reader): a triangle soup, 3 vertices per face; :func:`weld` connects it.
    - GLB / GLTF: every triangle primitive in scene order (depth-first through the node tree,
      children in order), node transforms applied (a mirroring transform flips the winding),
      UVs flipped to the OBJ convention. Compressed (Draco, meshopt) files are refused.

    Polygons become triangle fans in place: (c0, c1, c2), (c0, c2, c3), ...

    Args:
        path: the mesh file.
        warn: emit one :class:`GeoStyleWarning` counting degenerate or duplicate faces,
            non-manifold and boundary edges, extra connected components and unused vertices.

    Raises:
        MeshError: missing or unreadable file, unknown extension, garbage content, no vertices,
            no faces (a point cloud), NaN or infinite coordinates, face indices out of range.

    See notebooks/00_quickstart.ipynb.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _READERS:
        shown = suffix or "(no extension)"
        raise MeshError(f"{path}: unknown mesh format {shown!r}; supported: {', '.join(READ_FORMATS)}")
    if not path.exists():
        raise MeshError(f"{path}: no such file")
    if not path.is_file():
        raise MeshError(f"{path}: not a regular file")
    fmt, reader = _READERS[suffix]
    try:
        if path.stat().st_size == 0:
            raise _Bad("empty file")
        raw = reader(path)
    except _Bad as exc:
        raise MeshError(f"{path}: {_one_line(exc)}") from None
    except OSError as exc:
        raise MeshError(f"{path}: cannot read file ({_one_line(exc.strerror or exc)})") from None
    except Exception as exc:  # a third-party parser choking on a broken file
        reason = f"{type(exc).__name__}: {_one_line(exc)}"
        raise MeshError(f"{path}: not a readable {fmt} file ({reason})") from None
    vertices = np.asarray(raw["vertices"], dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(raw["faces"], dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0:
        raise MeshError(f"{path}: empty mesh (no vertices)")
    if len(faces) == 0:
        raise MeshError(f"{path}: has {len(vertices)} vertices but no faces (a point cloud?); a triangle "
                        "mesh is needed")
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        count = "1 vertex has" if bad.sum() == 1 else f"{int(bad.sum())} vertices have"
        raise MeshError(f"{path}: {count} NaN or infinite coordinates (first: vertex {int(np.argmax(bad))})")
    if faces.min() < 0 or faces.max() >= len(vertices):
        k = int(np.argmax((faces < 0).any(axis=1) | (faces >= len(vertices)).any(axis=1)))
        raise MeshError(f"{path}: face {k} references vertices {faces[k].tolist()} but the file has "
                        f"{len(vertices)} vertices")
    for values, index, what in (("uvs", "face_uvs", "texture coordinates"), ("normals", "face_normals",
                                                                              "normals")):
        if raw.get(values) is None:
            raw[values] = raw[index] = None
            continue
        vals = np.asarray(raw[values], dtype=np.float64)
        idx = np.asarray(raw[index], dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= len(vals)):
            raise MeshError(f"{path}: {what} indices out of range (the file has {len(vals)})")
        if not np.isfinite(vals).all():
            if values == "uvs":
                raise MeshError(f"{path}: texture coordinates contain NaN or infinite values")
            warnings.warn(f"{path.name}: normals contain NaN or infinite values; normals dropped",
                          GeoStyleWarning, stacklevel=2)
            raw[values] = raw[index] = None
    colors = raw.get("vertex_colors")
    if colors is not None and len(colors) != len(vertices):
        colors = None
    mesh = Mesh(
        vertices=vertices,
        faces=faces,
        uvs=raw.get("uvs"),
        face_uvs=raw.get("face_uvs"),
        normals=raw.get("normals"),
        face_normals=raw.get("face_normals"),
        vertex_colors=colors,
        mtllib=raw.get("mtllib"),
        usemtl=raw.get("usemtl"),
        source=path,
    )
    if warn:
        _warn_topology(mesh, path.name)
    return mesh


def save_mesh(path: str | os.PathLike, mesh: Mesh, overwrite: bool = True) -> Path:
    """Write a mesh; the format comes from the extension.

    - ``.obj``: lossless. Vertices (and colours) written with ``repr`` floats, which read back to
      the identical float64; ``vt``/``vn`` with per-corner ``f v/vt/vn`` indices; ``mtllib`` and
      ``usemtl`` lines kept (the .mtl file itself is not copied).
    - ``.ply`` (binary, float64 positions, float32 normals and UVs) and ``.glb`` (trimesh, float32
      positions): per-vertex attributes only, 8-bit colours. Seamed UVs or normals split vertices
      (:func:`split_seams`) with a :class:`GeoStyleWarning`; the vertex order then differs from the
      source. Materials are not written.
    - ``.off``: text, ``repr`` floats, per-vertex attributes (split like PLY).
    - ``.stl``: a float32 triangle soup; connectivity, UVs, normals and colours are lost.

    Args:
        path: destination file; its directory must exist.
        mesh: the mesh.
        overwrite: when False, an existing file is refused with a MeshError.

    Returns:
        The path written. The whole file is built in memory first, so a conversion error never
        leaves a half-written mesh.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in WRITE_FORMATS:
        shown = suffix or "(no extension)"
        raise MeshError(f"{path}: cannot write format {shown!r}; supported: {', '.join(WRITE_FORMATS)}")
    if path.exists() and not overwrite:
        raise MeshError(f"{path}: file exists; pass overwrite=True (or --overwrite) to replace it")
    if path.is_dir():
        raise MeshError(f"{path}: is a directory")
    if not path.parent.is_dir():
        raise MeshError(f"{path}: directory {path.parent} does not exist")
    if suffix == ".obj":
        payload: bytes = _obj_text(mesh).encode("utf-8")
    elif suffix == ".off":
        payload = _off_text(mesh, path).encode("utf-8")
    elif suffix == ".ply":
        payload = _ply_bytes(mesh, path)
    elif suffix == ".glb":
        payload = _glb_bytes(mesh, path)
    else:
        payload = _stl_bytes(mesh, path)
    try:
        path.write_bytes(payload)
    except OSError as exc:
        raise MeshError(f"{path}: cannot write file ({exc.strerror or exc})") from None
    return path

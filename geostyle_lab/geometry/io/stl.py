"""STL: a float32 triangle soup, read and written by trimesh."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import trimesh
from trimesh.exchange.stl import load_stl

from geostyle_lab.geometry.io.common import (
    _Bad,
)
from geostyle_lab.geometry.mesh import (
    GeoStyleWarning,
    Mesh,
)


def _read_stl(path: Path) -> dict:
    with open(path, "rb") as fh:
        try:
            kw = load_stl(fh)
        except Exception:
            raise _Bad("neither a binary STL (its size does not match its triangle count) nor an ASCII STL "
                       "('solid' ... 'facet normal' ... text)") from None
    v = np.asarray(kw["vertices"], dtype=np.float64).reshape(-1, 3)
    f = np.asarray(kw["faces"], dtype=np.int64).reshape(-1, 3)
    return {"vertices": v, "faces": f}


def _stl_bytes(mesh: Mesh, path: Path) -> bytes:
    soup = np.array_equal(mesh.faces.reshape(-1), np.arange(mesh.num_vertices))
    lost = [n for n, a in (("UVs", mesh.uvs), ("normals", mesh.normals), ("colours", mesh.vertex_colors))
            if a is not None]
    if not soup or lost:
        warnings.warn(
            f"{path.name}: STL stores a triangle soup (3 float32 vertices per face)"
            + (f" without {', '.join(lost)}" if lost else "")
            + "; the vertex layout is not kept",
            GeoStyleWarning,
            stacklevel=3,
        )
    tm = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, process=False)
    return tm.export(file_type="stl")

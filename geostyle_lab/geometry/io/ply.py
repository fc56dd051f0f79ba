"""PLY, ASCII and binary: parsed and written here (trimesh re-orders mixed polygon files on reading
and writes positions as float32)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geostyle_lab.geometry.io.common import (
    _Bad,
    _fan,
    _number_table,
    _warn_split,
)
from geostyle_lab.geometry.mesh import (
    Mesh,
    _colors_from_file,
    split_seams,
)

# trimesh's PLY reader re-orders mixed triangle/quad faces (triangles first) and misreads binary
# files whose polygons have different sizes, so PLY is parsed here; its writer stores positions as
# float32 only, so PLY is written here too (positions as double). plyfile, the
# other well-kept reader, is GPL-3.0 (this package is MIT), so it is not used either (its speed:
# BENCHMARKS.md, Mesh files).

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass
class _PlyProperty:
    name: str
    dtype: np.dtype  # item type
    count: np.dtype | None = None  # list length type; None for a scalar property


@dataclass
class _PlyElement:
    name: str
    rows: int
    props: list[_PlyProperty]


def _ply_header(data: bytes) -> tuple[str, list[_PlyElement], int]:
    if not data.startswith(b"ply"):
        raise _Bad("does not start with 'ply' (not a PLY file)")
    end = data.find(b"end_header")
    if end < 0:
        raise _Bad("PLY header has no 'end_header' line")
    body = data.index(b"\n", end) + 1 if b"\n" in data[end : end + 16] else end + len(b"end_header")
    fmt = None
    elements: list[_PlyElement] = []
    for number, raw in enumerate(data[:end].decode("ascii", errors="replace").splitlines(), 1):
        words = raw.split()
        if not words or words[0] in ("ply", "comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
                if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
                    raise _Bad(f"unknown PLY format {fmt!r}")
            elif words[0] == "element":
                elements.append(_PlyElement(words[1], int(words[2]), []))
            elif words[0] == "property":
                order = "<" if fmt != "binary_big_endian" else ">"
                if words[1] == "list":
                    prop = _PlyProperty(words[4], np.dtype(order + _PLY_TYPES[words[3]]),
                                        np.dtype(order + _PLY_TYPES[words[2]]))
                else:
                    prop = _PlyProperty(words[2], np.dtype(order + _PLY_TYPES[words[1]]))
                elements[-1].props.append(prop)
            else:
                raise _Bad(f"header line {number}: unknown keyword {words[0]!r}")
        except (IndexError, KeyError, ValueError):
            raise _Bad(f"header line {number}: cannot read {raw.strip()!r}") from None
    if fmt is None:
        raise _Bad("PLY header has no 'format' line")
    return fmt, elements, body


def _ply_binary_element(data: bytes, offset: int, el: _PlyElement) -> tuple[dict, int]:
    """Values of one element: scalars (R,), lists (flat items, counts (R,)); and the end offset."""
    n = el.rows
    has_lists = any(p.count is not None for p in el.props)
    # Fast path: every list as long as in the first row (always true for triangle-only meshes).
    fields, lengths, pos = [], [], offset
    for i, p in enumerate(el.props):
        if p.count is None:
            fields.append((f"v{i}", p.dtype))
            pos += p.dtype.itemsize
            continue
        k = int(np.frombuffer(data, p.count, 1, pos)[0]) if n and pos + p.count.itemsize <= len(data) else 0
        fields += [(f"c{i}", p.count), (f"v{i}", p.dtype, (k,))]
        lengths.append((i, k))
        pos += p.count.itemsize + k * p.dtype.itemsize
    dtype = np.dtype(fields)
    end = offset + dtype.itemsize * n
    if end <= len(data):
        rows = np.frombuffer(data, dtype, n, offset)
        if all((rows[f"c{i}"] == k).all() for i, k in lengths):
            out: dict = {}
            for i, p in enumerate(el.props):
                values = rows[f"v{i}"].reshape(-1).copy()
                out[p.name] = values if p.count is None else (values, np.full(n, len(values) // max(n, 1)))
            return out, end
    if not has_lists:
        raise _Bad(f"file ends before its {n} '{el.name}' rows")
    # Slow path: ragged lists. Walk the rows for the offsets (sequential), then gather with numpy.
    starts = np.zeros((len(el.props), n), dtype=np.int64)
    counts = np.zeros((len(el.props), n), dtype=np.int64)
    order = "big" if el.props[0].dtype.byteorder == ">" else "little"
    plan = [(i, p.dtype.itemsize, p.count.itemsize if p.count is not None else 0,
             p.count is not None and p.count.kind == "i") for i, p in enumerate(el.props)]
    if any(p.count is not None and p.count.kind not in "iu" for p in el.props):
        raise _Bad(f"a list of the '{el.name}' element has a non-integer length type")
    pos = offset
    for r in range(n):
        for i, size, csize, signed in plan:
            if csize == 0:
                starts[i, r] = pos
                pos += size
            else:
                k = int.from_bytes(data[pos : pos + csize], order, signed=signed)
                counts[i, r] = k
                starts[i, r] = pos + csize
                pos += csize + k * size
        if pos > len(data):
            raise _Bad(f"file ends before its {n} '{el.name}' rows")
    raw = np.frombuffer(data, np.uint8)
    out = {}
    for i, p in enumerate(el.props):
        size = p.dtype.itemsize
        if p.count is None:
            at = starts[i]
        else:
            c = counts[i]
            k = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
            at = np.repeat(starts[i], c) + k * size
        values = raw[at[:, None] + np.arange(size)].copy().view(p.dtype).reshape(-1)
        out[p.name] = values if p.count is None else (values, counts[i].copy())
    return out, pos


def _ply_ascii_element(lines: list[str], start: int, el: _PlyElement, lineno: Callable[[int], int]) -> dict:
    rows = lines[start : start + el.rows]
    if len(rows) < el.rows:
        raise _Bad(f"file ends before its {el.rows} '{el.name}' rows")

    def row_line(i: int) -> int:
        return lineno(start + i)

    table, widths = _number_table(rows, f"a '{el.name}' row", row_line)
    n = el.rows
    col = np.zeros(n, dtype=np.int64)
    r = np.arange(n)
    out: dict = {}
    for p in el.props:
        if (widths <= col).any():
            raise _Bad(f"line {row_line(int(np.argmax(widths <= col)))}: '{el.name}' row has too few values")
        if p.count is None:
            out[p.name] = table[r, col].astype(p.dtype)
            col = col + 1
            continue
        c = table[r, col].astype(np.int64)
        if (widths < col + 1 + c).any():
            i = int(np.argmax(widths < col + 1 + c))
            raise _Bad(f"line {row_line(i)}: '{el.name}' list {p.name!r} is shorter than its count")
        k = np.arange(table.shape[1])[None, :]
        mask = (k > col[:, None]) & (k <= (col + c)[:, None])
        out[p.name] = (table[mask].astype(p.dtype), c)
        col = col + 1 + c
    return out


def _ply_elements(path: Path) -> dict[str, dict]:
    """The parsed elements up to and including 'vertex' and 'face' (later ones are not read)."""
    data = path.read_bytes()
    fmt, elements, body = _ply_header(data)
    out: dict[str, dict] = {}
    if fmt == "ascii":
        first = data[:body].count(b"\n") + 1
        all_lines = data[body:].decode("ascii", errors="replace").splitlines()
        keep = [i for i, ln in enumerate(all_lines) if ln.strip()]
        lines = [all_lines[i] for i in keep]
        start = 0
        for el in elements:
            out[el.name] = _ply_ascii_element(lines, start, el, lambda i: first + keep[i])
            start += el.rows
            if "vertex" in out and "face" in out:
                break
    else:
        offset = body
        for el in elements:
            out[el.name], offset = _ply_binary_element(data, offset, el)
            if "vertex" in out and "face" in out:
                break
    return out


def _read_ply(path: Path) -> dict:
    elements = _ply_elements(path)
    vertex = elements.get("vertex")
    if vertex is None:
        return {"vertices": np.zeros((0, 3)), "faces": np.zeros((0, 3), dtype=np.int64)}
    if not {"x", "y", "z"} <= set(vertex):
        raise _Bad(f"the vertex element has no x, y, z properties (has {sorted(vertex)})")
    out: dict = {"vertices": np.column_stack([vertex[k] for k in "xyz"]).astype(np.float64)}
    face = elements.get("face", {})
    key = next((k for k in ("vertex_indices", "vertex_index") if isinstance(face.get(k), tuple)), None)
    if key is None:
        if face:
            raise _Bad(f"the face element has no vertex_indices list (has {sorted(face)})")
        out["faces"] = np.zeros((0, 3), dtype=np.int64)
        return out
    flat, sizes = face[key]
    if len(sizes) and sizes.min() < 3:
        raise _Bad(f"face {int(np.argmax(sizes < 3))} has fewer than 3 vertices")
    tri = _fan(sizes)
    faces = flat.astype(np.int64)[tri]
    out["faces"] = faces
    if isinstance(face.get("texcoord"), tuple):
        tflat, tsizes = face["texcoord"]
        if not np.array_equal(tsizes, 2 * sizes):
            raise _Bad("per-face texcoord lists do not match the face sizes")
        out["uvs"] = tflat.astype(np.float64).reshape(-1, 2)
        out["face_uvs"] = tri.copy()
    else:
        for u, v in (("texture_u", "texture_v"), ("u", "v"), ("s", "t"), ("texture_s", "texture_t")):
            if u in vertex and v in vertex:
                out["uvs"] = np.column_stack([vertex[u], vertex[v]]).astype(np.float64)
                out["face_uvs"] = faces.copy()
                break
    if {"nx", "ny", "nz"} <= set(vertex):
        out["normals"] = np.column_stack([vertex[k] for k in ("nx", "ny", "nz")]).astype(np.float64)
        out["face_normals"] = faces.copy()
    for names in (("red", "green", "blue", "alpha"), ("r", "g", "b", "a"),
                  ("diffuse_red", "diffuse_green", "diffuse_blue", "diffuse_alpha")):
        if all(k in vertex for k in names[:3]):
            cols = [vertex[k] for k in names if k in vertex]
            out["vertex_colors"] = _colors_from_file(np.column_stack(cols))
            break
    return out


def _ply_bytes(mesh: Mesh, path: Path) -> bytes:
    """Binary little-endian PLY: positions as double (a float64 mesh far from the origin keeps
    every digit), normals and ``s t`` texture coordinates as float, colours as uchar, triangles
    as ``list uchar int``."""
    split, index = split_seams(mesh)
    _warn_split(mesh, index, "PLY", path)
    columns: list[tuple[str, str, np.ndarray]] = [
        (name, "<f8", split.vertices[:, k]) for k, name in enumerate("xyz")
    ]
    if split.normals is not None:
        columns += [(name, "<f4", split.normals[:, k]) for k, name in enumerate(("nx", "ny", "nz"))]
    if split.uvs is not None:
        columns += [(name, "<f4", split.uvs[:, k]) for k, name in enumerate("st")]
    if split.vertex_colors is not None:
        c = np.round(np.clip(split.vertex_colors, 0.0, 1.0) * 255.0).astype(np.uint8)
        names = ("red", "green", "blue", "alpha")[: c.shape[1]]
        columns += [(name, "u1", c[:, k]) for k, name in enumerate(names)]
    vertex = np.empty(len(split.vertices), dtype=[(name, dt) for name, dt, _ in columns])
    for name, _, values in columns:
        vertex[name] = values
    face = np.empty(len(split.faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face["n"] = 3
    face["v"] = split.faces
    ply_type = {"<f8": "double", "<f4": "float", "u1": "uchar"}
    header = [
        "ply",
        "format binary_little_endian 1.0",
        f"element vertex {len(vertex)}",
        *(f"property {ply_type[dt]} {name}" for name, dt, _ in columns),
        f"element face {len(face)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    return ("\n".join(header) + "\n").encode("ascii") + vertex.tobytes() + face.tobytes()

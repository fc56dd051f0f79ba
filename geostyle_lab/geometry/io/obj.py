"""Wavefront OBJ: the reader (file order, per-corner UVs and normals, fast paths for uniform files)
and the lossless writer."""

from __future__ import annotations

import itertools
import re
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from geostyle_lab.geometry.io.common import (
    _Bad,
    _fan,
    _float_lines,
    _number_table,
    _require_width,
    _triangle_starts,
)
from geostyle_lab.geometry.mesh import (
    GeoStyleWarning,
    Mesh,
)

# The OBJ reader works on the text with a leading newline and no indentation, so that a statement
# is "\n" + key + (whitespace or end of line), a literal prefix that the regex engine finds fast.


def _obj_lines(text: str, key: str) -> list[str]:
    """The rest of every ``key`` statement line, in file order."""
    return re.findall(rf"\n{key}(?![^ \t\n])([^\n]*)", text)


def _obj_positions(text: str, key: str) -> np.ndarray:
    """Character offsets of the ``key`` statement lines (slow path only: errors, negative indices)."""
    starts = [m.start() for m in re.finditer(rf"\n{key}(?![^ \t\n])", text)]
    return np.array(starts, dtype=np.int64)


def _obj_lineno(text: str, key: str) -> Callable[[int], int]:
    cache: dict[str, np.ndarray] = {}

    def lineno(i: int) -> int:
        if "pos" not in cache:
            cache["pos"] = _obj_positions(text, key)
        return text.count("\n", 0, int(cache["pos"][i]) + 1)

    return lineno


#: Face corner forms: v, v/vt, v//vn, v/vt/vn -> (regex, has vt, has vn).
_OBJ_CORNERS = {
    1: (r"-?\d+", False, False),
    2: (r"-?\d+/-?\d+", True, False),
    -2: (r"-?\d+//-?\d+", False, True),
    3: (r"-?\d+/-?\d+/-?\d+", True, True),
}


def _obj_corner_form(token: str) -> int:
    parts = token.split("/")
    if len(parts) == 3 and parts[1] == "":
        return -2
    return len(parts)


def _obj_faces_fast(rows: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Faces whose corners all have one form and whose lines all have one size, via numpy's parser.

    Returns (sizes (P,), v (C,), vt (C,) or empty, vn (C,) or empty) raw OBJ indices, or None when
    the file needs the general path.
    """
    first = rows[0].split()
    if not first:
        return None
    form = _obj_corner_form(first[0])
    if form not in _OBJ_CORNERS:
        return None
    corner, has_t, has_n = _OBJ_CORNERS[form]
    block = "\n".join(rows)
    line = rf"[ \t]*{corner}(?:[ \t]+{corner})*[ \t]*"
    if not re.fullmatch(rf"{line}(?:\n{line})*", block):
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            table = np.loadtxt(block.replace("/", " ").split("\n"), dtype=np.int64, ndmin=2, comments=None)
    except ValueError:  # lines with different corner counts
        return None
    k = 1 + has_t + has_n
    sizes = np.full(len(rows), table.shape[1] // k, dtype=np.int64)
    flat = table.reshape(-1, k)
    empty = np.zeros(0, dtype=np.int64)
    return sizes, flat[:, 0], flat[:, 1] if has_t else empty, flat[:, k - 1] if has_n else empty


def _obj_faces_general(rows: list[str], lineno: Callable[[int], int]):
    """Any mix of corner forms and polygon sizes; 0 marks a missing vt or vn."""
    tokens = [r.split() for r in rows]
    sizes = np.fromiter(map(len, tokens), dtype=np.int64, count=len(tokens))
    vi, ti, ni = [], [], []
    for tok in itertools.chain.from_iterable(tokens):
        a, _, rest = tok.partition("/")
        b, _, c = rest.partition("/")
        vi.append(a)
        ti.append(b or "0")
        ni.append(c or "0")
    poly = np.repeat(np.arange(len(sizes)), sizes)
    if "" in vi:
        raise _Bad(f"line {lineno(int(poly[vi.index('')]))}: a face corner has no vertex index")
    out = []
    for values in (vi, ti, ni):
        try:
            out.append(np.array(values).astype(np.int64) if values else np.zeros(0, dtype=np.int64))
        except ValueError:
            bad = next(i for i, t in enumerate(values) if not t.lstrip("-").isdigit())
            raise _Bad(f"line {lineno(int(poly[bad]))}: bad face index {values[bad]!r}") from None
    return sizes, out[0], out[1], out[2]


def _read_obj(path: Path) -> dict:
    data = path.read_bytes()
    if b"\x00" in data[:4096]:
        raise _Bad("binary data, not a text OBJ file")
    text = data.decode("utf-8", errors="replace")
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    if "#" in text:
        text = re.sub(r"#[^\n]*", "", text)
    if "\\\n" in text:
        text = text.replace("\\\n", " ")  # line continuation
    text = "\n" + text
    if re.search(r"\n[ \t]", text):
        text = re.sub(r"\n[ \t]+", "\n", text)
    rows = {key: _obj_lines(text, key) for key in ("v", "vt", "vn", "f")}
    if not rows["v"] and not rows["f"]:
        raise _Bad("no 'v' or 'f' statements (not an OBJ file?)" if text.strip() else "empty file")
    linenos = {key: _obj_lineno(text, key) for key in rows}

    table, widths = _number_table(rows["v"], "'v'", linenos["v"])
    _require_width(widths, 3, "'v'", linenos["v"])
    vertices = table[:, :3] if len(widths) else np.zeros((0, 3))
    colors = None
    if len(widths) and widths.min() >= 6:
        colors = table[:, 3:7] if (widths == 7).all() else table[:, 3:6]
    elif (widths >= 6).any():
        warnings.warn(f"{path.name}: only some 'v' lines carry a colour; vertex colours dropped",
                      GeoStyleWarning, stacklevel=3)
    attrs = {}
    for key, need in (("vt", 2), ("vn", 3)):
        table, widths = _number_table(rows[key], f"'{key}'", linenos[key])
        _require_width(widths, need, f"'{key}'", linenos[key])
        attrs[key] = table[:, :need] if len(widths) else None

    f_rows = rows["f"]
    parsed = _obj_faces_fast(f_rows) if f_rows else None
    if parsed is None:
        parsed = _obj_faces_general(f_rows, linenos["f"])
    sizes, cv, ct, cn = parsed
    if len(sizes) and sizes.min() < 3:
        bad = int(np.argmin(sizes))
        raise _Bad(f"line {linenos['f'](bad)}: a face needs at least 3 vertices, got {sizes[bad]}")
    poly = np.repeat(np.arange(len(sizes)), sizes)
    corner_count = {"v": len(vertices), "vt": 0, "vn": 0}
    corner_count.update({k: len(a) for k, a in attrs.items() if a is not None})

    def resolve(raw: np.ndarray, key: str, what: str) -> np.ndarray:
        """Raw OBJ indices -> 0-based; negative ones count back from the statements seen so far."""
        total = corner_count[key]
        idx = raw - 1
        negative = raw < 0
        if negative.any():
            before = np.searchsorted(_obj_positions(text, key), _obj_positions(text, "f"))
            idx = np.where(negative, before[poly] + raw, idx)
        present = raw != 0
        wrong = present & ((idx < 0) | (idx >= total))
        if wrong.any():
            k = int(np.argmax(wrong))
            raise _Bad(f"line {linenos['f'](int(poly[k]))}: face {what} index {int(raw[k])} is out of range "
                       f"(the file has {total} '{key}' lines)")
        return np.where(present, idx, -1)

    cv = resolve(cv, "v", "vertex")
    if (cv < 0).any():
        k = int(np.argmax(cv < 0))
        raise _Bad(f"line {linenos['f'](int(poly[k]))}: vertex index 0 is invalid (OBJ counts from 1)")
    tri = _fan(sizes)
    faces = cv[tri]
    poly_starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)

    def per_face(raw: np.ndarray, key: str, what: str) -> np.ndarray | None:
        if len(raw) == 0 or not (raw != 0).any():
            return None
        corner = resolve(raw, key, what)
        per_poly = np.add.reduceat((corner >= 0).astype(np.int64), poly_starts)
        mixed = (per_poly > 0) & (per_poly < sizes)
        if mixed.any():
            raise _Bad(f"line {linenos['f'](int(np.argmax(mixed)))}: some corners of this face have a {what} "
                       "index and some do not")
        if (per_poly == 0).any():
            warnings.warn(f"{path.name}: {int((per_poly == 0).sum())} of {len(sizes)} faces have no {what} "
                          f"index; {what}s dropped", GeoStyleWarning, stacklevel=4)
            return None
        return corner[tri]

    face_uvs = per_face(ct, "vt", "texture coordinate")
    face_nrm = per_face(cn, "vn", "normal")

    mtllib = [r.strip() for r in _obj_lines(text, "mtllib") if r.strip()]
    usemtl = None
    if _obj_lines(text, "usemtl"):
        # Count the faces before each usemtl line: split the text at usemtl lines.
        pieces = re.split(r"\nusemtl(?![^ \t\n])([^\n]*)", text)
        tri_starts = _triangle_starts(sizes)
        polygons = np.cumsum([len(_obj_lines(p, "f")) for p in pieces[0::2]])
        usemtl = [(int(tri_starts[polygons[i]]), name.strip()) for i, name in enumerate(pieces[1::2])]
    return {
        "vertices": vertices,
        "faces": faces,
        "uvs": None if face_uvs is None else attrs["vt"],
        "face_uvs": face_uvs,
        "normals": None if face_nrm is None else attrs["vn"],
        "face_normals": face_nrm,
        "vertex_colors": colors,
        "mtllib": " ".join(mtllib) if mtllib else None,
        "usemtl": usemtl,
    }


def _obj_text(mesh: Mesh) -> str:
    lines = ["# written by geostyle_lab"]
    if mesh.mtllib:
        lines.append(f"mtllib {mesh.mtllib}")
    if mesh.vertex_colors is not None:
        lines += _float_lines("v ", np.concatenate([mesh.vertices, mesh.vertex_colors], axis=1))
    else:
        lines += _float_lines("v ", mesh.vertices)
    if mesh.uvs is not None:
        lines += _float_lines("vt ", mesh.uvs)
    if mesh.normals is not None:
        lines += _float_lines("vn ", mesh.normals)
    cols = [mesh.faces + 1]
    if mesh.face_uvs is not None and mesh.face_normals is not None:
        corner = "{}/{}/{}"
        cols += [mesh.face_uvs + 1, mesh.face_normals + 1]
    elif mesh.face_uvs is not None:
        corner = "{}/{}"
        cols.append(mesh.face_uvs + 1)
    elif mesh.face_normals is not None:
        corner = "{}//{}"
        cols.append(mesh.face_normals + 1)
    else:
        corner = "{}"
    # (F, 3 corners, k) -> "f a/b/c a/b/c a/b/c"
    fmt = "f " + " ".join([corner] * 3)
    table = np.stack(cols, axis=2).reshape(len(mesh.faces), -1).tolist()
    face_lines = [fmt.format(*row) for row in table]
    materials = sorted(mesh.usemtl or [], key=lambda m: m[0])
    k = 0
    for i, line in enumerate(face_lines):
        while k < len(materials) and materials[k][0] == i:
            lines.append(f"usemtl {materials[k][1]}")
            k += 1
        lines.append(line)
    lines += [f"usemtl {name}" for _, name in materials[k:]]
    return "\n".join(lines) + "\n"

"""OFF (``[ST][C][N]OFF``): reader and writer."""

from __future__ import annotations

import itertools
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from geostyle_lab.geometry.io.common import (
    _Bad,
    _fan,
    _float_lines,
    _number_table,
    _require_width,
    _warn_split,
)
from geostyle_lab.geometry.mesh import (
    Mesh,
    _colors_from_file,
    split_seams,
)


def _read_off(path: Path) -> dict:
    data = path.read_bytes()
    if b"\x00" in data[:4096]:
        raise _Bad("binary data, not a text OFF file")
    text = data.decode("utf-8", errors="replace")
    if "#" in text:
        text = re.sub(r"#[^\n]*", "", text)
    all_lines = text.splitlines()
    keep = [i for i, line in enumerate(all_lines) if line and not line.isspace()]
    if not keep:
        raise _Bad("empty file")
    lines = [all_lines[i] for i in keep]
    head = lines[0].split()
    keyword = head[0].upper()
    match = re.fullmatch(r"(ST)?(C)?(N)?OFF", keyword)
    if match is None:
        if keyword.endswith("OFF"):
            raise _Bad(f"unsupported OFF variant {head[0]!r} (supported: [ST][C][N]OFF)")
        raise _Bad(f"does not start with an OFF header (found {head[0][:20]!r})")
    has_st, has_c, has_n = (g is not None for g in match.groups())
    pos = 1
    counts = head[1:]
    if not counts:
        if len(lines) < 2:
            raise _Bad("missing the vertex/face count line")
        counts, pos = lines[1].split(), 2
    try:
        nv, nf = int(counts[0]), int(counts[1])
    except (ValueError, IndexError):
        raise _Bad(f"line {keep[pos - 1] + 1}: expected 'vertices faces edges' counts") from None
    if len(lines) < pos + nv + nf:
        raise _Bad(f"header announces {nv} vertices and {nf} faces but the file ends early")

    def lineno_from(start: int) -> Callable[[int], int]:
        return lambda i: keep[start + i] + 1

    table, widths = _number_table(lines[pos : pos + nv], "vertex", lineno_from(pos))
    width = 3 + 3 * has_n + 2 * has_st
    _require_width(widths, width, "a vertex line", lineno_from(pos))
    out: dict = {"vertices": table[:, :3] if nv else np.zeros((0, 3))}
    if has_c:
        ncol = np.unique(widths - width)
        if len(ncol) != 1 or ncol[0] not in (3, 4):
            raise _Bad("COFF vertex lines must carry 3 or 4 colour values each")
        start = 3 + 3 * has_n
        stop = start + int(ncol[0])
        colors = table[:, start:stop]
        tokens = itertools.chain.from_iterable(r.split()[start:stop] for r in lines[pos : pos + nv])
        if not any("." in t or "e" in t or "E" in t for t in tokens):
            colors = colors / 255.0  # integer colours are 0..255
        out["vertex_colors"] = _colors_from_file(colors)
    face_rows = lines[pos + nv : pos + nv + nf]
    ftable, fwidths = _number_table(face_rows, "face", lineno_from(pos + nv))
    sizes = ftable[:, 0].astype(np.int64) if nf else np.zeros(0, dtype=np.int64)
    if nf and (sizes.min() < 3 or (fwidths < sizes + 1).any()):
        i = int(np.argmax((sizes < 3) | (fwidths < sizes + 1)))
        raise _Bad(f"line {keep[pos + nv + i] + 1}: a face needs a count >= 3 and that many vertex indices")
    k = np.arange(ftable.shape[1])[None, :]
    corner = ftable[(k >= 1) & (k <= sizes[:, None])]  # row-major: polygons in order
    if not np.array_equal(corner, np.round(corner)):
        raise _Bad("face indices must be integers")
    faces = corner.astype(np.int64)[_fan(sizes)]
    out["faces"] = faces
    if has_n:
        out.update(normals=table[:, 3:6], face_normals=faces.copy())
    if has_st:
        end = widths[:, None] - np.array([2, 1])[None, :]
        out.update(uvs=np.take_along_axis(table, end, axis=1), face_uvs=faces.copy())
    return out


def _off_text(mesh: Mesh, path: Path) -> str:
    split, index = split_seams(mesh)
    _warn_split(mesh, index, "OFF", path)
    has_n = split.normals is not None
    has_c = split.vertex_colors is not None
    has_st = split.uvs is not None
    keyword = ("ST" if has_st else "") + ("C" if has_c else "") + ("N" if has_n else "") + "OFF"
    cols = [split.vertices]
    if has_n:
        cols.append(split.normals)
    if has_c:
        c = split.vertex_colors
        cols.append(c if c.shape[1] == 4 else np.column_stack([c, np.ones(len(c))]))
    if has_st:
        cols.append(split.uvs)
    lines = [keyword, f"{split.num_vertices} {split.num_faces} 0"]
    lines += _float_lines("", np.concatenate(cols, axis=1))
    lines += ["3 {} {} {}".format(*row) for row in split.faces.tolist()]
    return "\n".join(lines) + "\n"

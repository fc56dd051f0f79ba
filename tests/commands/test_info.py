"""Tests of ``geostyle info``: table and JSON output, one-line errors with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import geostyle_lab
from geostyle_lab.cli import main
from geostyle_lab.geometry.io import save_mesh
from geostyle_lab.geometry.mesh import Mesh

UV_CUBE = Path(geostyle_lab.__file__).parent / "data" / "meshes" / "uv_cube.obj"

KEYS = {
    "vertices", "faces", "welded_vertices", "unreferenced_vertices", "connected_components", "boundary_edges",
    "non_manifold_edges", "degenerate_faces", "duplicate_faces", "euler_characteristic", "watertight",
    "bbox_min", "bbox_max", "has_uvs", "has_normals", "has_vertex_colors",
}


def run_info(capsys, *args) -> tuple[int, str, str]:
    code = main(["info", *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


def test_info_json_on_the_cube(capsys):
    code, out, err = run_info(capsys, UV_CUBE, "--json")
    assert code == 0 and err == ""
    stats = json.loads(out)
    assert set(stats) == KEYS
    assert stats["vertices"] == 24 and stats["faces"] == 12 and stats["welded_vertices"] == 8
    assert stats["euler_characteristic"] == 2 and stats["watertight"] is True
    assert stats["connected_components"] == 1 and stats["boundary_edges"] == 0
    assert stats["bbox_min"] == [-0.5, -0.5, -0.5] and stats["bbox_max"] == [0.5, 0.5, 0.5]
    assert stats["has_uvs"] is True and stats["has_normals"] is True and stats["has_vertex_colors"] is False


def test_info_table_is_aligned(capsys):
    code, out, _ = run_info(capsys, UV_CUBE)
    assert code == 0
    lines = out.strip().splitlines()
    assert len(lines) == len(KEYS) + 1 and lines[0].split()[0] == "file"
    column = {line.index(line.split()[1]) for line in lines}
    assert len(column) == 1  # every value starts in the same column
    rows = dict(line.split(None, 1) for line in lines)
    assert rows["watertight"] == "yes" and rows["welded_vertices"] == "8"
    assert rows["bbox_max"] == "(0.5, 0.5, 0.5)"


def test_info_open_two_component_mesh(tmp_path, capsys):
    # an open square (two triangles) and a far triangle, saved as PLY
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [5, 5, 5], [6, 5, 5], [5, 6, 5]], dtype=float)
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]])
    path = save_mesh(tmp_path / "open.ply", Mesh(v, f))
    code, out, err = run_info(capsys, path, "--json")
    assert code == 0 and err == ""  # the topology is reported in the output, not warned about
    stats = json.loads(out)
    assert stats["connected_components"] == 2 and stats["watertight"] is False
    assert stats["boundary_edges"] == 4 + 3 and stats["non_manifold_edges"] == 0
    assert stats["euler_characteristic"] == 2 and stats["welded_vertices"] == 7
    assert stats["has_uvs"] is False


@pytest.mark.parametrize(
    "name, content, pattern",
    [
        ("missing.obj", None, "no such file"),
        ("garbage.ply", bytes(range(256)), "not a PLY file"),
        ("points.obj", "v 0 0 0\nv 1 0 0\n", "no faces"),
        ("mesh.xyz", "1 2 3\n", "unknown mesh format"),
    ],
)
def test_info_errors_are_one_line_exit_2(tmp_path, capsys, name, content, pattern):
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        path.write_text(content)
    code, out, err = run_info(capsys, path)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("geostyle info: error: ") and name in err and pattern in err


def test_info_subprocess(tmp_path):
    exe = Path(sys.executable).parent / "geostyle"
    assert exe.exists(), exe
    ok = subprocess.run([str(exe), "info", str(UV_CUBE)], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert "welded_vertices" in ok.stdout and "watertight" in ok.stdout
    bad = subprocess.run([str(exe), "info", str(tmp_path / "nope.glb")], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and bad.stdout == ""
    assert bad.stderr.strip().count("\n") == 0 and "nope.glb" in bad.stderr and "Traceback" not in bad.stderr


def test_info_reports_reader_warnings_as_lines(tmp_path, capsys):
    path = tmp_path / "partial.obj"
    path.write_text("v 0 0 0 1 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")  # a colour on one vertex only
    code, out, err = run_info(capsys, path, "--json")
    assert code == 0 and json.loads(out)["has_vertex_colors"] is False
    assert err.startswith("geostyle info: warning: partial.obj: only some 'v' lines carry a colour")
    assert err.count("\n") == 1

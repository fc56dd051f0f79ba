"""Tests of geostyle_lab.geometry.mesh: order-preserving I/O, welding, normalization, topology stats."""

from __future__ import annotations

import base64
import json
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

import geostyle_lab
from geostyle_lab.geometry.io import load_mesh, save_mesh
from geostyle_lab.geometry.mesh import (
    GeoStyleWarning,
    Mesh,
    MeshError,
    Normalization,
    face_normals,
    from_trimesh,
    mesh_hash,
    mesh_stats,
    normalize,
    split_seams,
    to_trimesh,
    vertex_normals,
    weld,
)

UV_CUBE = Path(geostyle_lab.__file__).parent / "data" / "meshes" / "uv_cube.obj"


def write(tmp_path: Path, name: str, text: str | bytes) -> Path:
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def load_quiet(path, **kwargs) -> Mesh:
    """load_mesh that fails on any warning (clean inputs must load silently)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return load_mesh(path, **kwargs)


def seamed_cube() -> Mesh:
    """8 shared vertices with per-corner UVs (24 corners, 24 vt) and per-face normals: OBJ style."""
    cube = load_quiet(UV_CUBE)
    w = weld(cube.vertices, cube.faces)
    return Mesh(vertices=w.vertices, faces=w.faces, uvs=cube.uvs, face_uvs=cube.face_uvs,
                normals=cube.normals, face_normals=cube.face_normals, mtllib="cube.mtl",
                usemtl=[(0, "red"), (4, "green"), (10, "blue")])


def octahedron() -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
    f = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    return v, f


# ------------------------------------------------------------------------------------------------
# The bundled cube and the Mesh container
# ------------------------------------------------------------------------------------------------


def test_uv_cube_bundled():
    m = load_quiet(UV_CUBE)
    assert (m.num_vertices, m.num_faces) == (24, 12)
    assert m.uvs.shape == (24, 2) and m.normals.shape == (6, 3)
    assert m.mtllib == "uv_cube.mtl" and m.usemtl == [(0, "cube_material")]
    assert (UV_CUBE.parent / m.mtllib).is_file()
    # quads fan-triangulated in place: f 1 2 3 4 -> (0, 1, 2), (0, 2, 3)
    np.testing.assert_array_equal(m.faces[:2], [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(m.face_uvs, m.faces)
    np.testing.assert_array_equal(m.face_normals, np.repeat(np.arange(6), 2)[:, None].repeat(3, axis=1))
    # the file's normals agree with the geometric normals (counter-clockwise seen from outside)
    np.testing.assert_allclose(face_normals(m.vertices, m.faces), m.normals[m.face_normals[:, 0]], atol=1e-15)


def test_mesh_validation_and_helpers():
    v, f = octahedron()
    m = Mesh(v, f.astype(np.int32))
    assert m.faces.dtype == np.int64 and m.num_vertices == 6 and m.num_faces == 8
    with pytest.raises(ValueError, match=r"faces must be \(F, 3\) int64"):
        Mesh(v, np.zeros((2, 4), dtype=np.int64))
    with pytest.raises(ValueError, match=r"faces must be \(F, 3\) int64"):
        Mesh(v, f.astype(np.float64))
    with pytest.raises(ValueError, match="out of range"):
        Mesh(v, f + 1)
    with pytest.raises(ValueError, match=r"vertices must be \(V, 3\)"):
        Mesh(v[:, :2], f)
    with pytest.raises(ValueError, match="both"):
        Mesh(v, f, uvs=np.zeros((3, 2)))


def test_with_vertices_copies_and_keeps_attributes():
    m = seamed_cube()
    new = m.vertices * 2.0
    m2 = m.with_vertices(torch.as_tensor(new))
    np.testing.assert_array_equal(m2.vertices, new)
    for name in ("faces", "uvs", "face_uvs", "normals", "face_normals"):
        np.testing.assert_array_equal(getattr(m2, name), getattr(m, name))
        assert not np.shares_memory(getattr(m2, name), getattr(m, name))
    assert (m2.mtllib, m2.usemtl) == (m.mtllib, m.usemtl)
    with pytest.raises(ValueError, match="V = 8"):
        m.with_vertices(np.zeros((7, 3)))


def test_mesh_hash_stable_and_sensitive():
    v, f = octahedron()
    h = mesh_hash(Mesh(v, f))
    # a fixed value: changing what the hash covers must be a conscious decision (cached fits use it)
    assert h == "7718bd5ddf267ff94bfae367e1e7e02ec6d93b3a1610c2d92567447cab00e09a"
    assert h == mesh_hash(Mesh(v.copy(), f.astype(np.int32)))
    assert h == mesh_hash(Mesh(v, f, uvs=np.zeros((1, 2)), face_uvs=np.zeros_like(f)))
    v2 = v.copy()
    v2[0, 0] = np.nextafter(1.0, 2.0)
    assert mesh_hash(Mesh(v2, f)) != h
    assert mesh_hash(Mesh(v, f[:, [0, 2, 1]])) != h


def test_face_and_vertex_normals():
    v, f = octahedron()
    fn = face_normals(v, f)
    np.testing.assert_allclose(fn, np.sign(v[f].sum(axis=1)) / np.sqrt(3), atol=1e-15)
    np.testing.assert_allclose(vertex_normals(v, f), v, atol=1e-15)  # symmetric: normal = position
    # against a naive loop on a random mesh, with an unused vertex (normal 0)
    rng = np.random.default_rng(0)
    rv = rng.normal(size=(12, 3))
    rf = rng.integers(0, 11, size=(20, 3))
    ref = np.zeros_like(rv)
    for a, b, c in rf:
        n = np.cross(rv[b] - rv[a], rv[c] - rv[a])
        for i in (a, b, c):
            ref[i] += n
    norm = np.linalg.norm(ref, axis=1, keepdims=True)
    ref = np.where(norm > 0, ref / np.where(norm > 0, norm, 1), 0)
    np.testing.assert_allclose(vertex_normals(rv, rf), ref, atol=1e-12)
    assert np.all(vertex_normals(rv, rf)[11] == 0)
    assert np.all(face_normals(rv, np.array([[0, 0, 1]]))[0] == 0)


# ------------------------------------------------------------------------------------------------
# OBJ
# ------------------------------------------------------------------------------------------------

SHUFFLED_OBJ = """\
# vertices deliberately out of spatial order; a triangle, a quad and a pentagon
v 2 0 0
v 0 0 0
v 1 1 0
v 0 1 0
v 1 0 0
v 2 1 0
v 1.5 2 0
f 2 5 4
f 5 1 6 3
f 3 6 7 4 5
"""


def test_obj_keeps_order_and_fans_polygons(tmp_path):
    m = load_quiet(write(tmp_path, "shuffled.obj", SHUFFLED_OBJ), warn=False)  # open surface
    np.testing.assert_array_equal(
        m.vertices, [[2, 0, 0], [0, 0, 0], [1, 1, 0], [0, 1, 0], [1, 0, 0], [2, 1, 0], [1.5, 2, 0]]
    )
    expected = [[1, 4, 3],  # triangle
                [4, 0, 5], [4, 5, 2],  # quad 5 1 6 3
                [2, 5, 6], [2, 6, 3], [2, 3, 4]]  # pentagon 3 6 7 4 5
    np.testing.assert_array_equal(m.faces, expected)
    assert m.faces.dtype == np.int64 and m.uvs is None and m.normals is None


@pytest.mark.parametrize(
    "corner, has_uv, has_n",
    [("{v}", False, False), ("{v}/{t}", True, False), ("{v}//{n}", False, True), ("{v}/{t}/{n}", True, True)],
)
def test_obj_corner_forms(tmp_path, corner, has_uv, has_n):
    lines = ["v 0 0 0", "v 1 0 0", "v 0 1 0", "v 1 1 0", "vt 0 0", "vt 1 0", "vt 0 1", "vt 1 1", "vt 0.5 0.5",
             "vn 0 0 1", "vn 0 0 -1"]
    faces = [(1, 2, 3), (2, 4, 3)]
    uv_idx = [(5, 1, 2), (4, 3, 5)]
    n_idx = [(1, 1, 2), (2, 2, 1)]
    for fv, ft, fn in zip(faces, uv_idx, n_idx):
        lines.append("f " + " ".join(corner.format(v=a, t=b, n=c) for a, b, c in zip(fv, ft, fn)))
    m = load_quiet(write(tmp_path, "forms.obj", "\n".join(lines)), warn=False)
    np.testing.assert_array_equal(m.faces, np.array(faces) - 1)
    if has_uv:
        np.testing.assert_array_equal(m.face_uvs, np.array(uv_idx) - 1)
        assert m.uvs.shape == (5, 2)
    else:
        assert m.uvs is None and m.face_uvs is None
    if has_n:
        np.testing.assert_array_equal(m.face_normals, np.array(n_idx) - 1)
    else:
        assert m.normals is None


def test_obj_negative_indices(tmp_path):
    relative = """\
v 0 0 0
v 1 0 0
v 0 1 0
vt 0 0
vt 1 0
vt 0 1
f -3/-3 -2/-2 -1/-1
v 1 1 0
vt 1 1
f 2/-3 -1/-1 3/-2
f -4/1 -3/2 -2/3 -1/-1
"""
    absolute = """\
v 0 0 0
v 1 0 0
v 0 1 0
vt 0 0
vt 1 0
vt 0 1
f 1/1 2/2 3/3
v 1 1 0
vt 1 1
f 2/2 4/4 3/3
f 1/1 2/2 3/3 4/4
"""
    a = load_quiet(write(tmp_path, "relative.obj", relative), warn=False)
    b = load_quiet(write(tmp_path, "absolute.obj", absolute), warn=False)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.face_uvs, b.face_uvs)
    np.testing.assert_array_equal(a.faces, [[0, 1, 2], [1, 3, 2], [0, 1, 2], [0, 2, 3]])


def test_obj_general_path_matches_fast_path(tmp_path):
    """Tabs, indentation, comments, line continuations and mixed polygon sizes parse the same."""
    m = seamed_cube()
    fast = save_mesh(tmp_path / "fast.obj", m)
    text = fast.read_text().splitlines()
    messy = []
    for i, line in enumerate(text):
        if line.startswith("f ") and i % 2:
            a, b, c, d = line.split()
            line = f"\t{a}\t{b} \\\n  {c}   {d}   # comment"
        messy.append(line)
    messy.append("f 1/1/1 2/2/1 3/3/1 4/4/1")  # a quad at the end: mixed polygon sizes
    slow = load_quiet(write(tmp_path, "slow.obj", "\r\n".join(messy)), warn=False)  # the quad duplicates
    assert slow.num_faces == m.num_faces + 2
    for name in ("vertices", "uvs", "normals"):
        np.testing.assert_array_equal(getattr(slow, name), getattr(m, name))
    np.testing.assert_array_equal(slow.faces[: m.num_faces], m.faces)
    np.testing.assert_array_equal(slow.face_uvs[: m.num_faces], m.face_uvs)
    np.testing.assert_array_equal(slow.faces[m.num_faces :], [[0, 1, 2], [0, 2, 3]])
    assert slow.usemtl == m.usemtl


def test_obj_round_trip_seams_mtllib_exact(tmp_path):
    m = seamed_cube()
    rng = np.random.default_rng(1)
    m = m.with_vertices(m.vertices + rng.normal(scale=1e-3, size=m.vertices.shape))  # awkward floats
    m.uvs = m.uvs + rng.uniform(0, 1e-3, size=m.uvs.shape)
    p = save_mesh(tmp_path / "seams.obj", m)
    text = p.read_text()
    assert "mtllib cube.mtl" in text and text.count("usemtl") == 3
    m2 = load_quiet(p, warn=False)
    for name in ("vertices", "faces", "uvs", "face_uvs", "normals", "face_normals"):
        np.testing.assert_array_equal(getattr(m2, name), getattr(m, name), err_msg=name)
    assert (m2.mtllib, m2.usemtl) == (m.mtllib, m.usemtl)
    # and again: save(load(save(m))) is byte-identical
    p2 = save_mesh(tmp_path / "seams2.obj", m2)
    assert p2.read_bytes() == p.read_bytes()


def test_obj_vertex_colors_round_trip(tmp_path):
    text = ("v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 0 1 0 0 0 1\nv 0 0 1 0.25 0.5 0.75\n"
            "f 1 3 2\nf 1 2 4\nf 2 3 4\nf 1 4 3\n")
    m = load_quiet(write(tmp_path, "colors.obj", text))
    np.testing.assert_array_equal(m.vertex_colors[3], [0.25, 0.5, 0.75])
    m2 = load_quiet(save_mesh(tmp_path / "colors2.obj", m))
    np.testing.assert_array_equal(m2.vertex_colors, m.vertex_colors)


def test_obj_partial_attributes_are_dropped_with_warning(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nvt 0 0\nf 1/1 2/1 3/1\nf 1 3 4\nf 1 4 2\nf 2 4 3\n"
    with pytest.warns(GeoStyleWarning, match="3 of 4 faces have no texture coordinate index"):
        m = load_mesh(write(tmp_path, "partial.obj", text))
    assert m.uvs is None and m.num_faces == 4


# ------------------------------------------------------------------------------------------------
# PLY, OFF, STL, GLB / glTF
# ------------------------------------------------------------------------------------------------


def test_ply_colors_round_trip(tmp_path):
    v, f = octahedron()
    rng = np.random.default_rng(2)
    colors = rng.integers(0, 256, size=(6, 3)) / 255.0
    m = Mesh(v * 0.3 + 0.1, f, vertex_colors=colors)
    m1 = load_quiet(save_mesh(tmp_path / "c.ply", m))
    np.testing.assert_array_equal(m1.faces, f)
    np.testing.assert_array_equal(m1.vertices, m.vertices)  # PLY stores double positions
    np.testing.assert_array_equal(m1.vertex_colors, colors)
    m2 = load_quiet(save_mesh(tmp_path / "c2.ply", m1))
    for name in ("vertices", "faces", "vertex_colors"):
        np.testing.assert_array_equal(getattr(m2, name), getattr(m1, name))


def test_ply_rgba_and_uvs_round_trip(tmp_path):
    cube = load_quiet(UV_CUBE)
    colors = np.random.default_rng(3).integers(0, 256, size=(24, 4)) / 255.0
    m = Mesh(cube.vertices, cube.faces, uvs=cube.uvs, face_uvs=cube.face_uvs, vertex_colors=colors)
    m2 = load_quiet(save_mesh(tmp_path / "uv.ply", m))
    np.testing.assert_array_equal(m2.vertex_colors, colors)
    np.testing.assert_array_equal(m2.faces, m.faces)
    np.testing.assert_allclose(m2.uvs[m2.face_uvs], m.uvs[m.face_uvs], atol=1e-7)


def test_ply_keeps_a_float64_mesh_far_from_the_origin(tmp_path):
    v, f = octahedron()
    m = Mesh(v * 0.37 + [1e7, -3e6, 0.1], f)
    back = load_quiet(save_mesh(tmp_path / "far.ply", m))
    np.testing.assert_array_equal(back.vertices, m.vertices)  # every bit
    assert len(np.unique(back.vertices[:, 0])) == len(np.unique(m.vertices[:, 0]))
    tm = trimesh.load(tmp_path / "far.ply", process=False)  # a standard reader agrees
    np.testing.assert_array_equal(np.asarray(tm.vertices), m.vertices)
    np.testing.assert_array_equal(np.asarray(tm.faces), f)


PLY_MIXED = """\
ply
format ascii 1.0
element vertex 6
property float x
property float y
property float z
property uchar red
property uchar green
property uchar blue
element face 3
property list uchar int vertex_indices
end_header
0 0 0 255 0 0
1 0 0 0 255 0
1 1 0 0 0 255
0 1 0 10 20 30
2 0 0 40 50 60
2 1 0 70 80 90
4 0 1 2 3
3 1 4 2
5 1 4 5 2 3
"""


def test_ply_polygons_fan_in_file_order(tmp_path):
    """trimesh's own triangulation groups triangles before quads; ours keeps the file order."""
    m = load_quiet(write(tmp_path, "mixed.ply", PLY_MIXED), warn=False)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [1, 4, 2], [1, 4, 5], [1, 5, 2], [1, 2, 3]])
    np.testing.assert_array_equal(m.vertex_colors[3], np.array([10, 20, 30]) / 255)


@pytest.mark.parametrize("order", ["<", ">"])
def test_binary_ply_with_mixed_polygon_sizes(tmp_path, order):
    """Binary lists of different lengths (trimesh misreads these) and per-corner texcoords."""
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    header = (f"ply\nformat {fmt} 1.0\nelement vertex 6\nproperty float x\nproperty float y\n"
              "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
              "element face 3\nproperty list uchar int vertex_indices\nproperty list uchar float texcoord\n"
              "end_header\n").encode()
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [2, 1, 0]], dtype=np.float32)
    body = b"".join(struct.pack(order + "3f3B", *p, i, 2 * i, 3 * i) for i, p in enumerate(v))
    polygons = [[0, 1, 2, 3], [1, 4, 2], [1, 4, 5, 2, 3]]
    uv = np.arange(24, dtype=np.float32) / 32
    k = 0
    for poly in polygons:
        n = len(poly)
        body += struct.pack(f"{order}B{n}i", n, *poly)
        body += struct.pack(f"{order}B{2 * n}f", 2 * n, *uv[k : k + 2 * n])
        k += 2 * n
    m = load_mesh(write(tmp_path, "mixed.ply", header + body), warn=False)
    np.testing.assert_array_equal(m.vertices, v)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [1, 4, 2], [1, 4, 5], [1, 5, 2], [1, 2, 3]])
    np.testing.assert_array_equal(m.uvs, uv.reshape(-1, 2))
    np.testing.assert_array_equal(m.face_uvs[2], [4, 5, 6])
    np.testing.assert_array_equal(m.vertex_colors[5] * 255, [5, 10, 15])
    with pytest.raises(MeshError, match="truncated.ply: file ends before its 3 'face' rows"):
        load_mesh(write(tmp_path, "truncated.ply", header + body[:-6]))


def test_ply_per_corner_texcoords(tmp_path):
    text = """\
ply
format ascii 1.0
element vertex 4
property float x
property float y
property float z
element face 2
property list uchar int vertex_indices
property list uchar float texcoord
end_header
0 0 0
1 0 0
0 1 0
1 1 0
3 0 1 2 6 0 0 1 0 0 1
3 1 3 2 6 0.5 0 1 1 0 1
"""
    m = load_mesh(write(tmp_path, "tex.ply", text), warn=False)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [1, 3, 2]])
    np.testing.assert_array_equal(m.face_uvs, [[0, 1, 2], [3, 4, 5]])
    np.testing.assert_array_equal(m.uvs[m.face_uvs[1]], [[0.5, 0], [1, 1], [0, 1]])  # vertex 1 has 2 UVs


def test_ply_and_trimesh_agree_on_order(tmp_path):
    import trimesh

    rng = np.random.default_rng(4)
    v = rng.normal(size=(30, 3))
    f = rng.permutation(np.array([[i, (i + 7) % 30, (i + 13) % 30] for i in range(30)]))
    p = tmp_path / "rand.ply"
    trimesh.Trimesh(v, f, process=False).export(p)
    ours = load_mesh(p, warn=False)
    theirs = trimesh.load(p, process=False, maintain_order=True)
    np.testing.assert_array_equal(ours.vertices, theirs.vertices)
    np.testing.assert_array_equal(ours.faces, f)


def test_off_round_trip_and_variants(tmp_path):
    text = """OFF 5 3 0
# a comment line
0 0 0
1 0 0
1 1 0   # trailing comment
0 1 0
0.5 0.5 1
4 0 1 2 3
3 0 1 4
3 1 2 4
"""
    m = load_quiet(write(tmp_path, "a.off", text), warn=False)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 1, 4], [1, 2, 4]])
    m2 = load_quiet(save_mesh(tmp_path / "b.off", m), warn=False)
    np.testing.assert_array_equal(m2.vertices, m.vertices)
    np.testing.assert_array_equal(m2.faces, m.faces)
    coff = "COFF\n3 1 0\n0 0 0 255 0 0 255\n1 0 0 0 255 0 255\n0 1 0 0 0 255 128\n3 0 1 2\n"
    c = load_mesh(write(tmp_path, "c.off", coff), warn=False)
    np.testing.assert_array_equal(c.vertex_colors[:, 3], [1, 1, 128 / 255])
    c2 = load_mesh(save_mesh(tmp_path / "c2.off", c), warn=False)
    np.testing.assert_array_equal(c2.vertex_colors, c.vertex_colors)
    cube = load_quiet(UV_CUBE)
    cube2 = load_quiet(save_mesh(tmp_path / "cube.off", cube))
    for name in ("vertices", "faces"):
        np.testing.assert_array_equal(getattr(cube2, name), getattr(cube, name))
    np.testing.assert_array_equal(cube2.uvs[cube2.face_uvs], cube.uvs[cube.face_uvs])
    np.testing.assert_array_equal(cube2.normals[cube2.face_normals], cube.normals[cube.face_normals])


def test_stl_round_trip_keeps_triangle_soup(tmp_path):
    cube = load_quiet(UV_CUBE)
    with pytest.warns(GeoStyleWarning, match="triangle soup"):
        p = save_mesh(tmp_path / "cube.stl", cube)
    soup = load_quiet(p)
    assert (soup.num_vertices, soup.num_faces) == (36, 12)
    np.testing.assert_array_equal(soup.faces, np.arange(36).reshape(12, 3))
    np.testing.assert_array_equal(soup.vertices, cube.vertices[cube.faces].reshape(-1, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a soup without attributes saves without warning
        again = load_quiet(save_mesh(tmp_path / "again.stl", soup))
    np.testing.assert_array_equal(again.vertices, soup.vertices)
    assert weld(soup.vertices, soup.faces).num_vertices == 8
    assert mesh_stats(soup)["watertight"]


def test_glb_round_trip(tmp_path):
    import trimesh

    cube = load_quiet(UV_CUBE)
    colors = np.random.default_rng(5).integers(0, 256, size=(24, 3)) / 255.0
    m = Mesh(cube.vertices, cube.faces, uvs=cube.uvs, face_uvs=cube.face_uvs, vertex_colors=colors)
    p = save_mesh(tmp_path / "cube.glb", m)
    m2 = load_quiet(p)
    np.testing.assert_array_equal(m2.vertices, m.vertices)
    np.testing.assert_array_equal(m2.faces, m.faces)
    np.testing.assert_allclose(m2.uvs, m.uvs, atol=1e-7)  # float32
    np.testing.assert_array_equal(m2.vertex_colors, colors)
    theirs = trimesh.load(p, force="mesh", process=False, maintain_order=True)
    np.testing.assert_array_equal(theirs.vertices, m2.vertices)
    np.testing.assert_allclose(theirs.visual.uv, m2.uvs, atol=1e-7)  # same UV convention as trimesh
    m3 = load_quiet(save_mesh(tmp_path / "again.glb", m2))
    for name in ("vertices", "faces", "uvs", "vertex_colors"):
        np.testing.assert_array_equal(getattr(m3, name), getattr(m2, name))


def test_glb_splits_seams_with_warning(tmp_path):
    m = seamed_cube()
    with pytest.warns(GeoStyleWarning, match="split at seams into 24"):
        p = save_mesh(tmp_path / "seams.glb", m)
    m2 = load_quiet(p)
    _, index = split_seams(m)
    np.testing.assert_array_equal(m2.vertices, m.vertices[index])
    np.testing.assert_allclose(m2.uvs[m2.face_uvs], m.uvs[m.face_uvs], atol=1e-7)
    np.testing.assert_allclose(m2.normals[m2.face_normals], m.normals[m.face_normals], atol=1e-7)


def _gltf_scene(mirror: bool = False) -> dict:
    """Mesh 0: a triangle; mesh 1: a quad and a triangle primitive.

    Nodes: root 0 (translate, mesh 0) > child 1 (scale, mesh 1); root 2 (rotate) reuses mesh 0.
    """
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float32)
    quad = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float32)
    tri_idx = np.array([0, 1, 2], dtype=np.uint16)
    quad_idx = np.array([0, 1, 2, 0, 2, 3], dtype=np.uint32)
    chunks = [tri.tobytes(), tri_idx.tobytes() + b"\0\0", quad.tobytes(), quad_idx.tobytes()]
    views, offset = [], 0
    for c in chunks:
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(c)})
        offset += len(c)
    blob = b"".join(chunks)
    s = np.sqrt(0.5)
    return {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0, 2]}],
        "nodes": [
            {"mesh": 0, "translation": [10, 0, 0], "children": [1]},
            {"mesh": 1, "scale": [-2, 2, 2] if mirror else [2, 2, 2]},
            {"mesh": 0, "rotation": [0, 0, s, s]},  # 90 degrees about +z
        ],
        "meshes": [
            {"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]},
            {"primitives": [{"attributes": {"POSITION": 2}, "indices": 3},
                            {"attributes": {"POSITION": 0}, "indices": 1}]},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"},
            {"bufferView": 1, "componentType": 5123, "count": 3, "type": "SCALAR"},
            {"bufferView": 2, "componentType": 5126, "count": 4, "type": "VEC3"},
            {"bufferView": 3, "componentType": 5125, "count": 6, "type": "SCALAR"},
        ],
        "bufferViews": views,
        "buffers": [{"byteLength": len(blob), "uri": "data:application/octet-stream;base64,"
                     + base64.b64encode(blob).decode()}],
    }, blob


def _glb_bytes(tree: dict, blob: bytes) -> bytes:
    tree = dict(tree, buffers=[{"byteLength": len(blob)}])
    js = json.dumps(tree).encode()
    js += b" " * (-len(js) % 4)
    blob += b"\0" * (-len(blob) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(blob), 0x004E4942) + blob
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def test_gltf_scene_order_and_transforms(tmp_path):
    tree, blob = _gltf_scene()
    expected_v = np.concatenate([
        [[10, 0, 0], [11, 0, 0], [10, 1, 0]],  # node 0: mesh 0 translated
        [[10, 0, 0], [12, 0, 0], [12, 2, 0], [10, 2, 0]],  # node 1 (child): scaled, then parent's move
        [[10, 0, 0], [12, 0, 0], [10, 2, 0]],  # node 1, second primitive
        [[0, 0, 0], [0, 1, 0], [-1, 0, 0]],  # node 2: mesh 0 rotated 90 deg about z
    ])
    expected_f = [[0, 1, 2], [3, 4, 5], [3, 5, 6], [7, 8, 9], [10, 11, 12]]
    for name, data in (("scene.gltf", json.dumps(tree)), ("scene.glb", _glb_bytes(tree, blob))):
        m = load_quiet(write(tmp_path, name, data), warn=False)
        np.testing.assert_allclose(m.vertices, expected_v, atol=1e-12)
        np.testing.assert_array_equal(m.faces, expected_f)


def test_gltf_mirror_transform_keeps_faces_front_facing(tmp_path):
    tree, _ = _gltf_scene(mirror=True)
    m = load_mesh(write(tmp_path, "mirror.gltf", json.dumps(tree)), warn=False)
    n = face_normals(m.vertices, m.faces)
    np.testing.assert_allclose(n[:, 2], 1.0)  # every source triangle faces +z; so must the result


def test_unknown_extension(tmp_path):
    p = write(tmp_path, "mesh.xyz", "1 2 3\n")
    with pytest.raises(MeshError, match="mesh.xyz.*unknown mesh format"):
        load_mesh(p)
    with pytest.raises(MeshError, match="out.fbx.*cannot write"):
        save_mesh(tmp_path / "out.fbx", load_quiet(UV_CUBE))


def test_save_refuses_without_overwrite(tmp_path):
    m = load_quiet(UV_CUBE)
    p = save_mesh(tmp_path / "a.obj", m)
    with pytest.raises(MeshError, match="a.obj.*exists"):
        save_mesh(p, m, overwrite=False)
    with pytest.raises(MeshError, match="does not exist"):
        save_mesh(tmp_path / "missing" / "a.obj", m)


# ------------------------------------------------------------------------------------------------
# Bad input
# ------------------------------------------------------------------------------------------------

TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"

BAD_INPUTS = {
    "garbage.obj": (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(range(256)), "binary data"),
    "words.obj": ("hello world\nthis is not a mesh\n", "no 'v' or 'f'"),
    "empty.obj": ("", "empty"),
    "points.obj": (TRI, "no faces"),
    "nan.obj": (TRI + "v nan 0 0\nf 1 2 3\n", "NaN or infinite"),
    "inf.obj": (TRI + "v 0 inf 0\nf 1 2 4\n", "NaN or infinite"),
    "range.obj": (TRI + "f 1 2 4\n", "out of range"),
    "zero.obj": (TRI + "f 0 1 2\n", "index 0"),
    "negative.obj": (TRI + "f -1 -2 -4\n", "out of range"),
    "uvrange.obj": (TRI + "vt 0 0\nf 1/1 2/2 3/1\n", "out of range"),
    "text.obj": (TRI + "v 1 two 3\nf 1 2 3\n", "line 4"),
    "short.obj": (TRI + "f 1 2\n", "at least 3"),
    "garbage.ply": (bytes(range(256)) * 4, "not a PLY"),
    "broken.ply": (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n",
                   "ends before"),
    "noxyz.ply": (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n",
                  "no x, y, z"),
    "header.ply": (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "end_header"),
    "points.ply": (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                   b"property float z\nend_header\n0 0 0\n1 1 1\n", "no faces"),
    "range.ply": (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                  b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                  b"0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "references vertices"),
    "garbage.stl": (bytes(range(256)) * 3, "STL"),
    "empty.stl": (b"", "empty file"),
    "garbage.glb": (bytes(range(256)), "glTF"),
    "garbage.gltf": ("{not json", "glTF"),
    "draco.gltf": (json.dumps({"asset": {"version": "2.0"},
                               "extensionsRequired": ["KHR_draco_mesh_compression"]}), "draco"),
    "nomesh.gltf": (json.dumps({"asset": {"version": "2.0"}}), "empty mesh"),
    "garbage.off": ("MESH\n1 2 3\n", "OFF header"),
    "variant.off": ("4OFF\n1 2 3\n", "unsupported OFF variant"),
    "short.off": ("OFF\n3 1 0\n0 0 0\n1 0 0\n", "ends early"),
    "range.off": ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n", "references vertices"),
    "points.off": ("OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n", "no faces"),
}


@pytest.mark.parametrize("name", sorted(BAD_INPUTS))
def test_bad_input_raises_mesh_error_naming_the_file(tmp_path, name):
    content, pattern = BAD_INPUTS[name]
    path = write(tmp_path, name, content)
    with pytest.raises(MeshError, match=pattern) as info:
        load_mesh(path)
    message = str(info.value)
    assert name in message and "\n" not in message, message


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(MeshError, match="nothere.obj: no such file"):
        load_mesh(tmp_path / "nothere.obj")
    (tmp_path / "folder.obj").mkdir()
    with pytest.raises(MeshError, match="folder.obj: not a regular file"):
        load_mesh(tmp_path / "folder.obj")


def test_normalize_rejects_degenerate_vertices():
    with pytest.raises(MeshError, match="same position"):
        normalize(np.ones((4, 3)))
    with pytest.raises(MeshError, match="NaN"):
        normalize(np.array([[0, 0, 0], [np.nan, 0, 0]]))


# ------------------------------------------------------------------------------------------------
# Topology warnings and statistics
# ------------------------------------------------------------------------------------------------

TETRA_V = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n"
TETRA_F = "f 1 3 2\nf 1 2 4\nf 2 3 4\nf 1 4 3\n"


def test_clean_mesh_loads_silently(tmp_path):
    m = load_quiet(write(tmp_path, "tetra.obj", TETRA_V + TETRA_F))
    s = mesh_stats(m)
    assert s["watertight"] and s["euler_characteristic"] == 2 and s["connected_components"] == 1


@pytest.mark.parametrize(
    "extra, pattern",
    [
        ("f 1 2 2\n", r"with 1 degenerate face[ ,]"),
        ("v 2 0 0\nf 1 2 5\n", r"with 1 degenerate face[ ,]"),  # collinear: zero area
        ("f 1 3 2\nf 2 1 3\n", r"2 duplicate faces"),
        ("v 5 5 5\nv 6 5 5\nv 5 6 5\nf 5 6 7\n", r"3 boundary edges \(open surface\), 2 connected comp"),
        ("v 1 1 1\nf 1 2 5\n", r"with 1 non-manifold edge, 2 boundary edges"),
        ("v 9 9 9\n", r"with 1 vertex used by no face"),
    ],
)
def test_imperfect_meshes_warn_with_counts(tmp_path, extra, pattern):
    p = write(tmp_path, "imperfect.obj", TETRA_V + TETRA_F + extra)
    with pytest.warns(GeoStyleWarning, match=pattern) as record:
        m = load_mesh(p)
    assert len([w for w in record if issubclass(w.category, GeoStyleWarning)]) == 1
    assert "imperfect.obj" in str(record[0].message)
    assert m.num_faces == 4 + extra.count("f ")


def test_open_boundary_and_non_manifold_counts(tmp_path):
    with pytest.warns(GeoStyleWarning, match=r"3 boundary edges"):
        load_mesh(write(tmp_path, "open.obj", TETRA_V + "f 1 3 2\nf 1 2 4\nf 2 3 4\n"))
    # three triangles on one edge (0, 1): one non-manifold edge, 6 boundary edges
    fan = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 -1 0\nv 0 0 1\nf 1 2 3\nf 2 1 4\nf 1 2 5\n"
    with pytest.warns(GeoStyleWarning, match=r"1 non-manifold edge, 6 boundary edges"):
        m = load_mesh(write(tmp_path, "fan.obj", fan))
    s = mesh_stats(m)
    assert (s["non_manifold_edges"], s["boundary_edges"], s["watertight"]) == (1, 6, False)


def test_mesh_stats_cube_and_open_two_component_mesh():
    cube = load_quiet(UV_CUBE)
    s = mesh_stats(cube)
    assert s["vertices"] == 24 and s["welded_vertices"] == 8 and s["faces"] == 12
    assert s["euler_characteristic"] == 2 and s["watertight"] is True
    assert s["boundary_edges"] == s["non_manifold_edges"] == 0 and s["connected_components"] == 1
    assert s["bbox_min"] == [-0.5] * 3 and s["bbox_max"] == [0.5] * 3
    assert (s["has_uvs"], s["has_normals"], s["has_vertex_colors"]) == (True, True, False)
    json.dumps(s)  # serializable
    # open box (cube minus its +Y face) plus a far triangle
    keep = np.ones(12, dtype=bool)
    keep[4:6] = False
    faces = np.concatenate([cube.faces[keep], [[24, 25, 26]]])
    verts = np.concatenate([cube.vertices, [[5, 5, 5], [6, 5, 5], [5, 6, 5]]])
    s = mesh_stats(Mesh(verts, faces))
    assert s["connected_components"] == 2 and s["watertight"] is False
    assert s["boundary_edges"] == 4 + 3
    assert s["euler_characteristic"] == 1 + 1  # a disc and a triangle
    # the removed face's 4 file vertices are unused, but they weld onto corners that are used
    assert s["unreferenced_vertices"] == 0
    assert mesh_stats(Mesh(np.concatenate([verts, [[9, 9, 9]]]), faces))["unreferenced_vertices"] == 1


def _naive_topology(vertices, faces):
    """Dictionary-and-loops reference for the counts of mesh_stats."""
    key = {}
    ids = [key.setdefault(tuple(p), len(key)) for p in vertices.tolist()]
    f = [[ids[i] for i in face] for face in faces.tolist()]
    edges: dict = {}
    for a, b, c in f:
        if len({a, b, c}) < 3:
            continue
        for e in ((a, b), (b, c), (c, a)):
            e = tuple(sorted(e))
            edges[e] = edges.get(e, 0) + 1
    seen, dup = set(), 0
    for face in f:
        k = tuple(sorted(face))
        dup += k in seen
        seen.add(k)
    parent = list(range(len(key)))

    def find(i):
        while parent[i] != i:
            i = parent[i]
        return i

    for a, b, c in f:
        for x in (b, c):
            parent[find(x)] = find(a)
    used = {i for face in f for i in face}
    return {
        "welded_vertices": len(key),
        "boundary_edges": sum(n == 1 for n in edges.values()),
        "non_manifold_edges": sum(n > 2 for n in edges.values()),
        "duplicate_faces": dup,
        "connected_components": len({find(i) for i in used}),
        "unreferenced_vertices": len(key) - len(used),
        "euler_characteristic": len(used) - len(edges) + len(f),
    }


def test_mesh_stats_against_naive_reference():
    rng = np.random.default_rng(6)
    grid = rng.integers(0, 4, size=(40, 3)).astype(np.float64)  # many coincident vertices
    faces = rng.integers(0, 40, size=(60, 3))
    faces = np.concatenate([faces, faces[:5, [1, 2, 0]]])  # some duplicates
    s = mesh_stats(Mesh(grid, faces))
    ref = _naive_topology(grid, faces)
    assert {k: s[k] for k in ref} == ref


# ------------------------------------------------------------------------------------------------
# Welding
# ------------------------------------------------------------------------------------------------


def test_weld_uv_cube():
    cube = load_quiet(UV_CUBE)
    w = weld(cube.vertices, cube.faces)
    assert w.num_vertices == 8 and w.index.shape == (24,) and w.index.dtype == np.int64
    np.testing.assert_array_equal(w.vertices[w.index], cube.vertices)
    np.testing.assert_array_equal(w.faces, w.index[cube.faces])
    np.testing.assert_array_equal(w.index[w.first], np.arange(8))
    # first-occurrence order, against a naive loop
    order: dict = {}
    for p in cube.vertices.tolist():
        order.setdefault(tuple(p), len(order))
    np.testing.assert_array_equal(w.index, [order[tuple(p)] for p in cube.vertices.tolist()])
    np.testing.assert_array_equal(w.vertices, np.array(list(order)))
    np.testing.assert_array_equal(w.index[:8], np.arange(8))  # the first 8 file vertices are distinct
    again = weld(cube.vertices, cube.faces)
    np.testing.assert_array_equal(again.index, w.index)


def test_weld_without_duplicates_is_identity_and_merges_signed_zero():
    v, f = octahedron()
    w = weld(v, f)
    np.testing.assert_array_equal(w.index, np.arange(6))
    np.testing.assert_array_equal(w.faces, f)
    v2 = np.concatenate([v, [[-0.0, 1.0, 0.0]]])
    assert weld(v2, f).index[-1] == 2


def test_weld_tolerance():
    cube = load_quiet(UV_CUBE)
    noisy = cube.vertices + np.random.default_rng(7).uniform(-1e-12, 1e-12, size=cube.vertices.shape)
    assert weld(noisy, cube.faces).num_vertices == 24
    w = weld(noisy, cube.faces, tol=1e-9)
    assert w.num_vertices == 8
    np.testing.assert_array_equal(w.vertices, noisy[w.first])
    np.testing.assert_array_equal(w.index, weld(cube.vertices, cube.faces).index)
    assert weld(noisy, cube.faces, tol=0.9).num_vertices == 1  # transitive: everything is one group


def test_deformation_on_welded_mesh_maps_back_without_crack():
    cube = load_quiet(UV_CUBE)
    w = weld(cube.vertices, cube.faces)
    deformed = w.vertices * [1.0, 2.0, 0.5] + np.sin(3 * w.vertices[:, [1, 2, 0]])  # (W, 3)
    result = cube.with_vertices(w.unweld(deformed))
    assert weld(result.vertices, result.faces).num_vertices == 8  # every seam copy moved together
    np.testing.assert_array_equal(result.uvs, cube.uvs)
    np.testing.assert_array_equal(result.face_uvs, cube.face_uvs)
    np.testing.assert_array_equal(result.faces, cube.faces)
    # a per-copy deformation of the 24 vertices does crack: the check above can fail
    cracked = cube.vertices + np.random.default_rng(8).normal(scale=1e-3, size=(24, 3))
    assert weld(cracked, cube.faces).num_vertices == 24
    t = w.unweld(torch.tensor(deformed, requires_grad=True))
    assert isinstance(t, torch.Tensor) and t.shape == (24, 3) and t.requires_grad
    np.testing.assert_array_equal(t.detach().numpy(), w.unweld(deformed))


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_unweld_and_normalization_keep_the_cuda_device():
    cube = load_quiet(UV_CUBE)
    w = weld(cube.vertices, cube.faces)
    values = torch.tensor(w.vertices, device="cuda", dtype=torch.float32, requires_grad=True)
    t = w.unweld(values)
    assert t.device == values.device and t.dtype == torch.float32 and t.requires_grad
    np.testing.assert_array_equal(t.detach().cpu().numpy(), w.unweld(w.vertices.astype(np.float32)))
    vn, norm = normalize(cube.vertices)
    out = norm.apply(torch.tensor(cube.vertices, device="cuda"))
    assert out.device == values.device and out.dtype == torch.float64
    np.testing.assert_allclose(out.cpu().numpy(), vn, rtol=0, atol=1e-15)


# ------------------------------------------------------------------------------------------------
# Normalization
# ------------------------------------------------------------------------------------------------


def test_normalize_numpy():
    rng = np.random.default_rng(9)
    v = rng.normal(size=(100, 3)) * [3.0, 0.1, 7.0] + [100.0, -50.0, 3.0]
    vn, norm = normalize(v)
    lo, hi = vn.min(axis=0), vn.max(axis=0)
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-14)
    assert abs(np.linalg.norm(hi - lo) - 2.0) < 1e-14
    assert np.linalg.norm(vn, axis=1).max() <= 1.0 + 1e-14
    back = norm.invert(vn)
    np.testing.assert_allclose(back, v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(norm.apply(v), vn, rtol=0, atol=0)
    restored = Normalization.from_dict(json.loads(json.dumps(norm.to_dict())))
    np.testing.assert_array_equal(restored.apply(v), vn)  # exact through JSON
    assert vn.dtype == np.float64
    assert norm.apply(v.astype(np.float32)).dtype == np.float32


def test_normalize_torch_keeps_dtype_and_is_differentiable():
    rng = np.random.default_rng(10)
    v = rng.normal(size=(20, 3)) * 5 + 2
    vt = torch.tensor(v, dtype=torch.float64)
    vn, norm = normalize(vt)
    assert isinstance(vn, torch.Tensor) and vn.dtype == torch.float64
    np.testing.assert_allclose(vn.numpy(), normalize(v)[0], rtol=0, atol=0)
    np.testing.assert_allclose(norm.invert(vn).numpy(), v, rtol=0, atol=1e-13)
    x = torch.tensor(rng.normal(size=(5, 3)), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(norm.apply, (x,))
    assert torch.autograd.gradcheck(norm.invert, (x,))
    f32 = norm.apply(vt.float())
    assert f32.dtype == torch.float32 and f32.device == vt.device
    batch = norm.invert(torch.zeros(2, 4, 3))  # (..., 3)
    np.testing.assert_allclose(batch[1, 2].numpy(), norm.center, rtol=1e-6)


# ------------------------------------------------------------------------------------------------
# Seams and trimesh conversion
# ------------------------------------------------------------------------------------------------


def test_split_seams():
    m = seamed_cube()
    split, index = split_seams(m)
    assert split.num_vertices == 24 and split.num_faces == 12
    np.testing.assert_array_equal(split.vertices, m.vertices[index])
    np.testing.assert_array_equal(split.uvs[split.faces], m.uvs[m.face_uvs])
    np.testing.assert_array_equal(split.normals[split.faces], m.normals[m.face_normals])
    np.testing.assert_array_equal(split.face_uvs, split.faces)
    assert np.all(np.diff(index) >= 0)  # copies follow their source vertex order
    cube = load_quiet(UV_CUBE)
    same, ident = split_seams(cube)  # already per-vertex: unchanged layout
    np.testing.assert_array_equal(ident, np.arange(24))
    np.testing.assert_array_equal(same.faces, cube.faces)


def test_trimesh_conversion_round_trip():
    cube = load_quiet(UV_CUBE)
    colors = np.random.default_rng(11).integers(0, 256, size=(24, 3)) / 255.0
    m = Mesh(cube.vertices, cube.faces, uvs=cube.uvs, face_uvs=cube.face_uvs, vertex_colors=colors)
    tm = to_trimesh(m)
    np.testing.assert_array_equal(tm.vertices, m.vertices)
    np.testing.assert_array_equal(tm.faces, m.faces)
    back = from_trimesh(tm)
    np.testing.assert_array_equal(back.uvs[back.face_uvs], m.uvs[m.face_uvs])
    np.testing.assert_array_equal(back.vertex_colors, colors)
    tm2 = to_trimesh(seamed_cube())  # seamed UVs cannot be per-vertex: layout kept, UVs left out
    assert len(tm2.vertices) == 8 and from_trimesh(tm2).uvs is None
    assert from_trimesh(tm2, normals=True).normals.shape == (8, 3)


# -- one rule for a degenerate face -------------------------------------------------------------


def test_one_degenerate_face_rule_for_stats_operators_and_rasterizer():
    import geostyle_lab.geometry.deform.operators as operators
    import geostyle_lab.render.search as search
    from geostyle_lab.geometry.mesh import DEGENERATE_EPS, Mesh, degenerate_faces, is_degenerate, mesh_stats

    # a unit triangle, a tiny but well-shaped one far away, a sliver, and collinear corners
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0],
                  [5, 5, 5], [5 + 1e-7, 5, 5], [5, 5 + 1e-7, 5],
                  [0, 0, 1], [1, 0, 1], [0.5, 1e-14, 1],
                  [0, 2, 0], [1, 2, 0], [2, 2, 0]], dtype=float)  # fmt: skip
    f = np.arange(12).reshape(4, 3)
    expected = np.array([False, False, True, True])
    assert np.array_equal(degenerate_faces(v, f), expected)
    # the same faces count as degenerate in `geostyle info` and get zero weight in the operators
    assert mesh_stats(Mesh(v, f))["degenerate_faces"] == int(expected.sum())
    assert np.array_equal(operators.discrete_operators(v, f).degenerate, expected)
    assert operators.degenerate_faces is degenerate_faces and operators.DEGENERATE_EPS == DEGENERATE_EPS
    assert search.is_degenerate is is_degenerate
    # elementwise on numpy and torch alike
    assert is_degenerate(torch.tensor([0.0, 1.0]), torch.tensor([1.0, 1.0])).tolist() == [True, False]
    assert is_degenerate(np.array([1e-13]), np.array([1.0]))[0]

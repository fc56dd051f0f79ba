"""glTF 2.0 (``.gltf`` and binary ``.glb``): a small reader in scene order; GLB written by trimesh."""

from __future__ import annotations

import base64
import json
import struct
import urllib.parse
import warnings
from pathlib import Path

import numpy as np

from geostyle_lab.geometry.io.common import (
    _Bad,
    _warn_split,
)
from geostyle_lab.geometry.mesh import (
    GeoStyleWarning,
    Mesh,
    _colors_from_file,
    split_seams,
    to_trimesh,
)

# trimesh's glTF loader walks the node tree with a stack, so scene order comes back reversed;
# this small reader keeps primitives in the file's scene order (depth-first, children in order).

_GLTF_DTYPES = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_GLTF_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_GLTF_UNSUPPORTED = ("KHR_draco_mesh_compression", "EXT_meshopt_compression", "KHR_meshopt_compression")


def _gltf_document(path: Path) -> tuple[dict, list[bytes]]:
    data = path.read_bytes()
    bin_chunk = None
    if data[:4] == b"glTF":
        if len(data) < 20:
            raise _Bad("truncated GLB header")
        _, version, _ = struct.unpack_from("<4sII", data, 0)
        if version != 2:
            raise _Bad(f"GLB version {version}; only glTF 2.0 is supported")
        offset, tree = 12, None
        while offset + 8 <= len(data):
            length, kind = struct.unpack_from("<II", data, offset)
            chunk = data[offset + 8 : offset + 8 + length]
            if len(chunk) < length:
                raise _Bad("truncated GLB chunk")
            if kind == 0x4E4F534A:
                tree = json.loads(chunk.rstrip(b"\0 ").decode("utf-8"))
            elif kind == 0x004E4942 and bin_chunk is None:
                bin_chunk = chunk
            offset += 8 + length
        if tree is None:
            raise _Bad("GLB has no JSON chunk")
    else:
        if path.suffix.lower() == ".glb":
            raise _Bad("does not start with the 'glTF' magic bytes (not a GLB file)")
        try:
            tree = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise _Bad(f"not a glTF JSON document ({exc})") from None
    if not isinstance(tree, dict):
        raise _Bad("not a glTF document")
    version = str(tree.get("asset", {}).get("version", "2.0"))
    if not version.startswith("2"):
        raise _Bad(f"glTF version {version}; only 2.0 is supported")
    used = set(tree.get("extensionsUsed", [])) | set(tree.get("extensionsRequired", []))
    for ext in _GLTF_UNSUPPORTED:
        if ext in used:
            raise _Bad(f"uses {ext}, which geostyle_lab cannot decode; re-export without compression")
    buffers = []
    for i, buf in enumerate(tree.get("buffers", [])):
        uri = buf.get("uri")
        if uri is None:
            if i != 0 or bin_chunk is None:
                raise _Bad(f"buffer {i} has no uri and there is no GLB binary chunk")
            buffers.append(bin_chunk)
        elif uri.startswith("data:"):
            buffers.append(base64.b64decode(uri.split(",", 1)[1]))
        else:
            target = path.parent / urllib.parse.unquote(uri)
            if not target.is_file():
                raise _Bad(f"buffer file {uri!r} not found next to the glTF file")
            buffers.append(target.read_bytes())
    return tree, buffers


def _gltf_accessor(tree: dict, buffers: list[bytes], index: int) -> np.ndarray:
    acc = tree["accessors"][index]
    dtype = np.dtype(_GLTF_DTYPES[acc["componentType"]])
    width = _GLTF_WIDTH.get(acc["type"])
    if width is None:
        raise _Bad(f"accessor {index} has unsupported type {acc['type']}")
    count = int(acc["count"])

    def view_array(view_index: int, offset: int, n: int, dt: np.dtype, w: int) -> np.ndarray:
        view = tree["bufferViews"][view_index]
        buf = buffers[view["buffer"]]
        view_start = int(view.get("byteOffset", 0))
        start = view_start + offset
        stride = int(view.get("byteStride") or dt.itemsize * w)
        end = start + stride * (n - 1) + dt.itemsize * w if n else start
        if end > len(buf) or end > view_start + int(view["byteLength"]):
            raise _Bad(f"accessor {index} reads past the end of its buffer view")
        return np.ndarray((n, w), dtype=dt, buffer=buf, offset=start, strides=(stride, dt.itemsize)).copy()

    if "bufferView" in acc:
        arr = view_array(acc["bufferView"], int(acc.get("byteOffset", 0)), count, dtype, width)
    else:
        arr = np.zeros((count, width), dtype=dtype)
    sparse = acc.get("sparse")
    if sparse:
        n = int(sparse["count"])
        ind, val = sparse["indices"], sparse["values"]
        where = view_array(ind["bufferView"], int(ind.get("byteOffset", 0)), n,
                           np.dtype(_GLTF_DTYPES[ind["componentType"]]), 1)[:, 0]
        arr[where.astype(np.int64)] = view_array(val["bufferView"], int(val.get("byteOffset", 0)), n, dtype,
                                                 width)
    if acc.get("normalized") and dtype.kind in "iu":
        top = float(np.iinfo(dtype).max)
        arr = np.maximum(arr.astype(np.float64) / top, -1.0)
    return arr


def _gltf_local_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T  # column-major
    x, y, z, w = node.get("rotation", [0.0, 0.0, 0.0, 1.0])
    rot = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    m = np.eye(4)
    m[:3, :3] = rot * np.asarray(node.get("scale", [1.0, 1.0, 1.0]), dtype=np.float64)[None, :]
    m[:3, 3] = node.get("translation", [0.0, 0.0, 0.0])
    return m


def _gltf_instances(tree: dict) -> list[tuple[int, np.ndarray]]:
    """(mesh index, world matrix) for every mesh instance, in scene order (depth-first)."""
    nodes = tree.get("nodes", [])
    scenes = tree.get("scenes", [])
    if scenes:
        roots = scenes[int(tree.get("scene", 0))].get("nodes", [])
    elif nodes:
        children = {c for n in nodes for c in n.get("children", [])}
        roots = [i for i in range(len(nodes)) if i not in children]
    else:
        return [(i, np.eye(4)) for i in range(len(tree.get("meshes", [])))]
    out = []
    seen: set[int] = set()
    stack = [(r, np.eye(4)) for r in reversed(roots)]
    while stack:
        i, parent = stack.pop()
        if i in seen:
            raise _Bad(f"node {i} appears twice in the scene hierarchy (not a tree)")
        seen.add(i)
        world = parent @ _gltf_local_matrix(nodes[i])
        if "mesh" in nodes[i]:
            out.append((int(nodes[i]["mesh"]), world))
        stack.extend((c, world) for c in reversed(nodes[i].get("children", [])))
    return out


def _gltf_triangles(mode: int, count: int) -> np.ndarray | None:
    """Corner indices (T, 3) into the primitive's index list for triangle modes, None otherwise."""
    if mode == 4:
        if count % 3:
            raise _Bad(f"a triangle primitive has {count} indices, not a multiple of 3")
        return np.arange(count).reshape(-1, 3)
    if mode == 5:  # strip: p_i = (v_i, v_{i+1+i%2}, v_{i+2-i%2})
        i = np.arange(max(count - 2, 0))
        return np.stack([i, i + 1 + i % 2, i + 2 - i % 2], axis=1)
    if mode == 6:  # fan: p_i = (v_{i+1}, v_{i+2}, v_0)
        i = np.arange(max(count - 2, 0))
        return np.stack([i + 1, i + 2, np.zeros_like(i)], axis=1)
    return None


def _read_gltf(path: Path) -> dict:
    tree, buffers = _gltf_document(path)
    parts: list[dict] = []
    offset = 0
    skipped = 0
    for mesh_index, world in _gltf_instances(tree):
        linear = world[:3, :3]
        flip = np.linalg.det(linear) < 0
        normal_matrix = np.linalg.inv(linear).T if abs(np.linalg.det(linear)) > 0 else linear
        for prim in tree["meshes"][mesh_index].get("primitives", []):
            attrs = prim.get("attributes", {})
            if "POSITION" not in attrs:
                raise _Bad(f"a primitive of mesh {mesh_index} has no POSITION attribute")
            pos = _gltf_accessor(tree, buffers, attrs["POSITION"]).astype(np.float64)
            if "indices" in prim:
                indices = _gltf_accessor(tree, buffers, prim["indices"])[:, 0].astype(np.int64)
            else:
                indices = np.arange(len(pos))
            tri = _gltf_triangles(int(prim.get("mode", 4)), len(indices))
            if tri is None:
                skipped += 1
                continue
            faces = indices[tri]
            if flip:  # a mirroring node transform reverses the winding (glTF spec)
                faces = faces[:, [0, 2, 1]]
            if faces.size and (faces.min() < 0 or faces.max() >= len(pos)):
                raise _Bad(f"a primitive of mesh {mesh_index} has indices out of range of its "
                           f"{len(pos)} vertices")
            part = {"vertices": pos @ world[:3, :3].T + world[:3, 3], "faces": faces + offset}
            if "NORMAL" in attrs:
                n = _gltf_accessor(tree, buffers, attrs["NORMAL"]).astype(np.float64) @ normal_matrix.T
                length = np.linalg.norm(n, axis=1, keepdims=True)
                part["normals"] = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
            if "TEXCOORD_0" in attrs:
                uv = _gltf_accessor(tree, buffers, attrs["TEXCOORD_0"]).astype(np.float64)
                uv[:, 1] = 1.0 - uv[:, 1]  # glTF's v points down; OBJ's (ours) points up
                part["uvs"] = uv
            if "COLOR_0" in attrs:
                part["colors"] = _gltf_accessor(tree, buffers, attrs["COLOR_0"]).astype(np.float64)
            parts.append(part)
            offset += len(pos)
    if skipped:
        warnings.warn(f"{path.name}: {skipped} point or line primitives skipped", GeoStyleWarning,
                      stacklevel=3)
    if not parts:
        return {"vertices": np.zeros((0, 3)), "faces": np.zeros((0, 3), dtype=np.int64)}
    out = {
        "vertices": np.concatenate([p["vertices"] for p in parts]),
        "faces": np.concatenate([p["faces"] for p in parts]).astype(np.int64),
    }
    for key, field, index_field in (("uvs", "uvs", "face_uvs"), ("normals", "normals", "face_normals"),
                                    ("colors", "vertex_colors", None)):
        have = [key in p for p in parts]
        if all(have):
            values = [p[key] for p in parts]
            if key == "colors":
                if len({v.shape[1] for v in values}) > 1:  # mixed RGB and RGBA: pad RGB with alpha 1
                    values = [v if v.shape[1] == 4 else np.column_stack([v, np.ones(len(v))]) for v in values]
                out[field] = _colors_from_file(np.concatenate(values))
            else:
                out[field] = np.concatenate(values)
                out[index_field] = out["faces"].copy()
        elif any(have):
            label = {"uvs": "texture coordinates", "normals": "normals", "colors": "vertex colours"}[key]
            warnings.warn(f"{path.name}: only some primitives have {label}; {label} dropped", GeoStyleWarning,
                          stacklevel=3)
    return out


def _glb_bytes(mesh: Mesh, path: Path) -> bytes:
    split, index = split_seams(mesh)
    _warn_split(mesh, index, "GLB", path)
    tm = to_trimesh(split)
    return tm.export(file_type="glb", include_normals=split.normals is not None)

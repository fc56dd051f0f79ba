"""Mesh files, one module per format family; :func:`load_mesh` and :func:`save_mesh` pick one by extension.

- :func:`load_mesh` reads OBJ, PLY, OFF, STL, GLB and GLTF into a
  :class:`~geostyle_lab.geometry.mesh.Mesh` in *exactly* the file's vertex and face order
  (polygons become triangle fans in place; UVs and normals per face corner).
- :func:`save_mesh` writes OBJ (lossless), OFF, PLY, STL and GLB.

Bad files raise :class:`~geostyle_lab.errors.MeshError` with one line naming the file and the
problem.
"""

from geostyle_lab.geometry.io.files import READ_FORMATS, WRITE_FORMATS, load_mesh, save_mesh

__all__ = ["READ_FORMATS", "WRITE_FORMATS", "load_mesh", "save_mesh"]

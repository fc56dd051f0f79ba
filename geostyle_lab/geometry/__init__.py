"""Geometry: the mesh type and its files, part labels, cages, symmetry, the Jacobian deformer, samples.

Nothing here renders or knows a diffusion prior; :mod:`geostyle_lab.render`,
:mod:`geostyle_lab.guidance` and the pipeline build on it.

- :mod:`~geostyle_lab.geometry.mesh`: :class:`Mesh` (the file's layout kept), welding, normalization;
- :mod:`~geostyle_lab.geometry.io`: ``load_mesh`` / ``save_mesh``, one module per format family;
- :mod:`~geostyle_lab.geometry.parts`, :mod:`~geostyle_lab.geometry.cage`,
  :mod:`~geostyle_lab.geometry.symmetry`: the method's part labels, cages and symmetry terms;
- :mod:`~geostyle_lab.geometry.deform`: operators, the Poisson solve, Jacobian and offset fields;
- :mod:`~geostyle_lab.geometry.samples`: procedural sample meshes with ground-truth parts.
"""

"""Coarse level: auxiliary sphere mesh, oriented-box cages and the cage loss (docs/method.md §6, §8).

The pieces, each a small function or class:

- :func:`farthest_point_sampling` picks well-spread vertices; :func:`build_aux_mesh` places a small
  icosphere at each (official code: subdivision 0, radius 0.03 in normalized coordinates), adds the
  symmetric partner of every sample when mirror planes are given, and returns an :class:`AuxMesh`.
- :func:`fit_obb` fits an :class:`OrientedBox` (PCA frame and extents) to a part's points;
  :func:`fit_part_boxes` does it for every part at once (a stacked box, leading dimension L).
- :class:`CageTransform` holds per-part scale s_l, rotation R_l and translation T_l, initialized to
  identity; a point of part l moves to ``p' = s_l R_l (p - c_l) + c_l + T_l`` about its box centre
  c_l, and the part's box moves with it (:meth:`CageTransform.transform_boxes`).
- :func:`trilinear_coordinates` gives the 8 cage coefficients of points w.r.t. a box's corners.
- :class:`Cages` bundles the source boxes, the source coefficients of every vertex and the
  transform; :func:`cage_loss` is docs/method.md §6::

      L_cage = (1/L) sum_l (1/|C_l|) sum_{v_i in C_l} || W_i^aux - W_i^tgt ||^2

  with W^aux the coefficients of the SOURCE vertex in its SOURCE box (equal to those of the
  cage-transformed source vertex in the transformed box, because trilinear coordinates are
  invariant under a similarity transform of point and box together; computed once) and W^tgt those
  of the DEFORMED vertex in the TRANSFORMED box.
- The cage-loss weight lambda_6(t) (paper, official) is :func:`geostyle_lab.method.schedule.cage_weight`.

Modules: :mod:`~geostyle_lab.geometry.cage.aux_mesh` (sampling, the auxiliary mesh),
:mod:`~geostyle_lab.geometry.cage.boxes` (oriented boxes, trilinear coordinates),
:mod:`~geostyle_lab.geometry.cage.transform` (per-part transforms), :mod:`~geostyle_lab.geometry.cage.cages`
(the cages and the cage and attachment losses); everything is importable from here.

Conventions: boxes store ``axes`` as ROWS (``axes[..., k, :]`` is the k-th unit axis, descending
variance, right-handed), ``extents`` as full side lengths along those axes, ``center`` as the box
centre (not the centroid). Corner ``k`` (0..7) has bits ``b_a = (k >> a) & 1`` for axes a = 0, 1, 2:
``corner_k = center + sum_a (b_a - 1/2) extents_a axes_a``; its trilinear weight is
``prod_a (u_a if b_a else 1 - u_a)`` with ``u`` the point's box coordinates in [0, 1] inside the box.

See notebooks/04_parts_and_cages.ipynb.
"""

from geostyle_lab.geometry.cage.aux_mesh import (
    AuxMesh,
    aux_mesh_from_config,
    build_aux_mesh,
    farthest_point_sampling,
)
from geostyle_lab.geometry.cage.boxes import (
    OrientedBox,
    corner_bits,
    fit_obb,
    fit_part_boxes,
    trilinear_coordinates,
)
from geostyle_lab.geometry.cage.cages import (
    Cages,
    attachment_loss,
    cage_loss,
    part_junctions,
)
from geostyle_lab.geometry.cage.transform import (
    CageTransform,
    axis_angle_to_matrix,
    rotation_6d_to_matrix,
    transform_points,
)

__all__ = [
    "AuxMesh",
    "aux_mesh_from_config",
    "CageTransform",
    "Cages",
    "OrientedBox",
    "build_aux_mesh",
    "cage_loss",
    "attachment_loss",
    "part_junctions",
    "corner_bits",
    "farthest_point_sampling",
    "fit_obb",
    "fit_part_boxes",
    "rotation_6d_to_matrix",
    "axis_angle_to_matrix",
    "transform_points",
    "trilinear_coordinates",
]


"""Jacobian deformer: per-face Jacobians integrated to vertices by a prefactored Poisson solve.

- ``operators``: ``grad_operator`` G (3F, V), ``face_areas``, ``mass_matrix`` M, ``laplacian`` L = GᵀMG
  (``discrete_operators`` builds them all in one pass).
- ``poisson``: ``PoissonSolver`` (one pin per connected component, Cholesky factor reused every
  step, autograd backward = a second solve); ``poisson_solve`` for a one-off solve.
- ``components``: ``ComponentMotion``, the translation of each connected component (the solve's
  null space), toward its cages, touching components kept touching.
- ``jacobian_field``: ``JacobianField``, the nn.Module that owns the Jacobians.
- ``deformers``: ``DEFORMERS`` and ``make_deformer``, the method and the baselines by name
  (``offset_field``, ``paparazzi``, ``n3mr``, ``text2mesh``, ``meshup``; ``vertex_ops`` their
  shared operators).

See notebooks/03_jacobian_deformer.ipynb and docs/method.md §5.
"""

from geostyle_lab.geometry.deform.components import ComponentMotion, contact_pairs
from geostyle_lab.geometry.deform.deformers import DEFORMERS, make_deformer
from geostyle_lab.geometry.deform.jacobian_field import JacobianField
from geostyle_lab.geometry.deform.meshup import MeshUpField
from geostyle_lab.geometry.deform.n3mr import N3MRField
from geostyle_lab.geometry.deform.offset_field import OffsetField
from geostyle_lab.geometry.deform.operators import (
    DEGENERATE_EPS,
    Operators,
    degenerate_faces,
    discrete_operators,
    face_areas,
    grad_operator,
    hat_gradients,
    laplacian,
    mass_matrix,
)
from geostyle_lab.geometry.deform.paparazzi import PaparazziField
from geostyle_lab.geometry.deform.poisson import (
    BACKENDS,
    PoissonSolver,
    component_pins,
    component_shift,
    connected_components,
    pinned_system,
    poisson_solve,
    rhs_operator,
)
from geostyle_lab.geometry.deform.text2mesh import Text2MeshField

__all__ = [
    "ComponentMotion",
    "contact_pairs",
    "DEFORMERS",
    "MeshUpField",
    "N3MRField",
    "OffsetField",
    "PaparazziField",
    "Text2MeshField",
    "make_deformer",
    "BACKENDS",
    "DEGENERATE_EPS",
    "JacobianField",
    "Operators",
    "PoissonSolver",
    "component_pins",
    "component_shift",
    "connected_components",
    "degenerate_faces",
    "discrete_operators",
    "face_areas",
    "grad_operator",
    "hat_gradients",
    "laplacian",
    "mass_matrix",
    "pinned_system",
    "poisson_solve",
    "rhs_operator",
]

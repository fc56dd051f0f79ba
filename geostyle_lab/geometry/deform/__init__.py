"""Jacobian deformer: per-face Jacobians integrated to vertices by a prefactored Poisson solve.

- ``operators``: ``grad_operator`` G (3F, V), ``face_areas``, ``mass_matrix`` M, ``laplacian`` L = GᵀMG
  (``discrete_operators`` builds them all in one pass).
- ``poisson``: ``PoissonSolver`` (one pin per connected component, Cholesky factor reused every
  step, autograd backward = a second solve); ``poisson_solve`` for a one-off solve.
- ``components``: ``ComponentMotion``, the translation of each connected component (the solve's
  null space), toward its cages, touching components kept touching.
- ``jacobian_field``: ``JacobianField``, the nn.Module that owns the Jacobians.

See notebooks/03_jacobian_deformer.ipynb and docs/method.md §5.
"""

from geostyle_lab.geometry.deform.components import ComponentMotion, contact_pairs
from geostyle_lab.geometry.deform.jacobian_field import JacobianField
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

__all__ = [
    "ComponentMotion",
    "contact_pairs",
    "OffsetField",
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

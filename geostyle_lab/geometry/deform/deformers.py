"""The deformers the pipeline can optimize, by name: the method and the baselines.

Every deformer is an ``nn.Module`` built from ``(mesh, face_mask=..., device=...)`` with

- ``vertices() -> (V, 3)``: the deformed vertices in the mesh's layout;
- ``effective_jacobians() -> (F, 3, 3)``: the per-face Jacobians of the current deformation (the
  cage loss compares them with the cage maps);
- ``integrate(J) -> (V, 3)``: the Poisson solve of given Jacobians (the glued cage render);
- ``regularization(reduction) -> scalar``: its own regularizer, weighted by ``lambda_reg``;
- ``reset()``; and optionally ``after_step()``, run after each optimizer step (Paparazzi's filter).

:data:`DEFORMERS` maps each name to its class; :func:`make_deformer` builds one, passing each the
options it takes. ``textdeformer`` is the method's Jacobian field itself: the baseline is the
pipeline without cages and symmetry, which is configuration (``coarse_iters=0``,
``symmetry=off``), not another parameterization.
"""

from __future__ import annotations

from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.deform.jacobian_field import JacobianField
from geostyle_lab.geometry.deform.meshup import MeshUpField
from geostyle_lab.geometry.deform.n3mr import N3MRField
from geostyle_lab.geometry.deform.offset_field import OffsetField
from geostyle_lab.geometry.deform.paparazzi import PaparazziField
from geostyle_lab.geometry.deform.text2mesh import Text2MeshField

__all__ = ["DEFORMERS", "make_deformer"]

#: name -> deformer class (the names of ``StylizeConfig.optim.deformer``).
DEFORMERS = {
    "jacobians": JacobianField,
    "offsets": OffsetField,
    "paparazzi": PaparazziField,
    "n3mr": N3MRField,
    "text2mesh": Text2MeshField,
    "textdeformer": JacobianField,
    "meshup": MeshUpField,
}


def make_deformer(
    name: str, mesh, *, face_mask=None, device=None, seed: int = 0, filter_strength: float = 1.0,
    contact: float | None = None, **kwargs
):
    """The deformer ``name`` of ``mesh``. ``face_mask`` pins the other faces (MeshUp takes it as
    its soft region of interest instead); ``seed`` draws Text2Mesh's features and weights;
    ``filter_strength`` is Paparazzi's λ; ``contact`` the component motion of the Jacobian
    fields (:class:`JacobianField`). Other ``kwargs`` go to every constructor."""
    if name not in DEFORMERS:
        raise ConfigError(f"unknown deformer {name!r}; expected one of {', '.join(DEFORMERS)}")
    cls = DEFORMERS[name]
    if issubclass(cls, JacobianField):
        kwargs["contact"] = contact
    if cls is MeshUpField:
        return cls(mesh, roi=face_mask, device=device, **kwargs)
    if cls is Text2MeshField:
        kwargs["seed"] = seed
    if cls is PaparazziField:
        kwargs["filter_strength"] = filter_strength
    return cls(mesh, face_mask=face_mask, device=device, **kwargs)

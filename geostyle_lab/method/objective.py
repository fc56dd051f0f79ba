"""The objective: every loss term of the method, and the weighted sum each stage minimizes.

One function per term, named as in the paper (and as in ``history`` and ``metrics.json``)::

    coarse, cages:   L_aux = λ1 aux_sds + λ2 aux_sym + λ_attach attach
    Jacobians:       L_tgt = λ3 sds + λ4 reg + λ5 sym + λ6(t) cage         (fine: λ6 = 0)

- ``sds`` / ``aux_sds`` — score distillation of the mesh render / the auxiliary sphere render
  (the guidance's ``"sds"``, see :mod:`geostyle_lab.guidance`);
- ``reg`` — ‖J − I‖² of the Jacobians (:meth:`JacobianField.regularization`);
- ``sym`` / ``aux_sym`` — L_mid + L_dir of the mesh / the sphere centres (:func:`symmetry_loss`);
- ``cage`` — the trilinear cage loss pulling the mesh after its part cages (:func:`cage_loss`), or
  (``cage_loss_kind="jacobian"``, kit) :func:`cage_jacobian_loss`, each face's Jacobian toward the
  linear map of its part's cage;
- ``attach`` — a kit term, not the paper's: adjacent part cages kept attached where their parts
  meet (:func:`attachment_loss`); off (λ = 0) in the ``paper`` and ``official`` presets.

:func:`aux_terms` and :func:`mesh_terms` evaluate the terms of one micro-batch and return them by
name; :func:`aux_weights` and :func:`mesh_weights` give their weights from the config's
``weights`` section (λ6(t) is :func:`geostyle_lab.method.schedule.cage_weight`); :func:`weighted_sum`
combines the two. The pipeline, the
notebook helpers and batch only weight and log these terms. Adding a term is a change here.
"""

from __future__ import annotations

import torch

from geostyle_lab.config import StylizeConfig
from geostyle_lab.geometry.cage import attachment_loss, cage_loss
from geostyle_lab.geometry.symmetry import symmetry_loss
from geostyle_lab.method.schedule import cage_weight

__all__ = [
    "AUX_TERMS",
    "MESH_TERMS",
    "aux_terms",
    "aux_weights",
    "cage_weight",
    "mesh_terms",
    "mesh_weights",
    "weighted_sum",
]

#: Terms of the cage (auxiliary) step and of the Jacobian step, in the order they are logged.
AUX_TERMS = ("aux_sds", "aux_sym", "attach")
MESH_TERMS = ("sds", "reg", "sym", "cage")


def cage_jacobians(st) -> torch.Tensor:
    """``(F, 3, 3)`` the linear map ``A_l = R_l S_l`` of each face's part cage, times the whole-shape
    cage's with ``root_cage`` (differentiable in the cage parameters)."""
    return st.cages.linear_maps().index_select(0, st.face_labels_tensor)


def cage_jacobian_loss(jacobians: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """``mean_f ‖J_f − A_f‖²_F`` for ``jacobians, targets: (F, 3, 3)`` (targets detached: the cages
    are fixed in the Jacobian step, as for the trilinear cage loss)."""
    return (jacobians - targets.detach()).square().sum((-2, -1)).mean()


def aux_weights(cfg: StylizeConfig) -> dict[str, float]:
    """λ1, λ2 and λ_attach of the cage step."""
    w = cfg.weights
    return {"aux_sds": w.lambda_aux_sds, "aux_sym": w.lambda_aux_sym, "attach": w.lambda_attach}


def mesh_weights(cfg: StylizeConfig, iteration: int) -> dict[str, float]:
    """λ3, λ4, λ5 and λ6(t) of the Jacobian step at ``iteration``."""
    w = cfg.weights
    coarse = cfg.schedule.stage(iteration) == "coarse"
    return {
        "sds": w.lambda_sds_coarse if coarse and w.lambda_sds_coarse is not None else w.lambda_sds,
        "reg": w.lambda_reg,
        "sym": w.lambda_sym,
        "cage": cage_weight(cfg, iteration),
    }


def weighted_sum(terms: dict[str, torch.Tensor], weights: dict[str, float]) -> torch.Tensor:
    """``Σ weights[k] · terms[k]`` over the terms present (a term with weight 0 is left out)."""
    total = None
    for name, value in terms.items():
        w = float(weights.get(name, 0.0))
        if w == 0.0:
            continue
        total = w * value if total is None else total + w * value
    if total is None:
        return next(iter(terms.values())) * 0.0
    return total


def aux_terms(st, views) -> tuple[dict[str, torch.Tensor], dict]:
    """The cage-step terms of :class:`~geostyle_lab.run.stylizer.Stylizer` ``st`` for ``views``.

    Renders the auxiliary sphere mesh moved by the cages (``aux_render="spheres"``), or the source
    surface moved by them (``"surface"``). Returns the terms by name and the guidance's output
    (diagnostics). Terms whose weight is 0 are not computed.
    """
    cfg = st.cfg
    centres = st.aux_centres()
    if cfg.cages.aux_render == "surface":
        moved = st.cages.transform_points(st.source_vertices, st.vertex_labels_tensor)
        out = st.renderer(st.framed(moved), st.faces, views)
    elif cfg.cages.aux_render == "glued":
        glued = st.field.integrate(cage_jacobians(st), anchors=st.anchors())
        out = st.renderer(st.framed(glued), st.faces, views)
    else:
        out = st.renderer(st.framed(st.aux.mesh_vertices(centres)), st.aux.faces_tensor(st.device), views)
    g = st.guidance(out["rgb"], views, generator=st.generator)
    terms = {"aux_sds": g["sds"]}
    if st.aux_pairs is not None and cfg.weights.lambda_aux_sym > 0:
        terms["aux_sym"] = symmetry_loss(centres, st.aux_pairs)["sym"]
    if cfg.weights.lambda_attach > 0:
        terms["attach"] = attachment_loss(st.cages, *st.junctions)
    return terms, g


def mesh_terms(st, views, iteration: int) -> tuple[dict[str, torch.Tensor], dict]:
    """The Jacobian-step terms of ``st`` for ``views`` at ``iteration`` (the cage term only while
    λ6(t) > 0; no render when λ3 is 0). Returns the terms by name and the guidance's output."""
    cfg = st.cfg
    verts = st.vertices()
    terms, g = {}, {}
    if mesh_weights(cfg, iteration)["sds"] != 0:
        out = st.renderer(st.framed(verts), st.faces, views)
        g = st.guidance(out["rgb"], views, generator=st.generator)
        terms["sds"] = g["sds"]
    terms["reg"] = st.field.regularization(reduction=cfg.weights.reg_reduction)
    if st.pairs is not None and cfg.weights.lambda_sym > 0:
        terms["sym"] = symmetry_loss(verts, st.pairs)["sym"]
    if cage_weight(cfg, iteration) > 0:
        if cfg.cages.cage_stage == "official" and st.refit_boxes is not None:
            terms["cage"] = st.official_cage_term(verts)
        elif cfg.cages.cage_loss_kind == "jacobian":
            terms["cage"] = cage_jacobian_loss(st.field.effective_jacobians(), cage_jacobians(st))
        else:
            terms["cage"] = cage_loss(verts, st.vertex_labels_tensor, st.cages, detach_cage=True)
    return terms, g

"""The objective: every loss term of the method, its weight, and the weighted sum each step minimizes.

Each term is named as in the paper (and as in ``history`` and ``metrics.json``)::

    coarse, cages:   L_aux = λ1 aux_sds + λ2 aux_sym + λ_attach attach
    Jacobians:       L_tgt = λ3 sds + λ4 reg + λ5 sym + λ6(t) cage         (fine: λ6 = 0)

- ``sds`` / ``aux_sds`` — score distillation of the mesh render / the auxiliary render
  (the guidance's ``"sds"``, see :mod:`geostyle_lab.guidance`);
- ``reg`` — ‖J − I‖² of the Jacobians (:meth:`JacobianField.regularization`);
- ``sym`` / ``aux_sym`` — L_mid + L_dir of the mesh / the sphere centres (:func:`symmetry_loss`);
- ``cage`` — the trilinear cage loss pulling the mesh after its part cages (:func:`cage_loss`), or
  (``cage_loss_kind="jacobian"``) :func:`cage_jacobian_loss`, each face's Jacobian toward the
  linear map of its part's cage, or (``cage_stage="official"``) :func:`official_cage_term`;
- ``attach`` — not the paper's: adjacent part cages kept attached where their parts meet
  (:func:`attachment_loss`); off (λ = 0) in the ``paper`` and ``official`` presets.

:data:`TERMS` lists them with their step and weight; it drives the loss (:func:`weighted_sum`),
the weights (:func:`weights`), the history, the progress bar, the plots and the notebook
sliders. :func:`cage_step_terms` and :func:`mesh_step_terms` evaluate the terms of one
micro-batch on a :class:`StepState`. Adding a term: an entry of :data:`TERMS`, its weight in
:class:`~geostyle_lab.config.LossWeights`, and its computation in the step function.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from geostyle_lab.config import StylizeConfig
from geostyle_lab.geometry.cage import AuxMesh, Cages, attachment_loss, cage_loss
from geostyle_lab.geometry.obb_refit import RefitBoxes, box_weights, refit_cage_loss
from geostyle_lab.geometry.symmetry import symmetry_excess, symmetry_loss
from geostyle_lab.method.schedule import cage_weight

__all__ = [
    "TERMS",
    "TERM_NAMES",
    "OfficialRefit",
    "StepState",
    "Term",
    "anchors",
    "aux_centres",
    "cage_jacobian_loss",
    "cage_jacobians",
    "cage_step_terms",
    "cage_weight",
    "deformed_vertices",
    "mesh_step_terms",
    "official_cage_term",
    "weighted_sum",
    "weights",
]


@dataclass(frozen=True)
class Term:
    """One loss term: its ``name`` (history, metrics.json), the ``step`` that minimizes it
    (``"cage"``: the coarse stage's auxiliary step, ``"mesh"``: the Jacobian step), the
    :class:`~geostyle_lab.config.LossWeights` field of its weight, a ``label`` for plots and
    sliders, and the usual ``span`` ``(lo, hi)`` of that weight (the sliders' bounds)."""

    name: str
    step: str
    weight: str
    label: str
    span: tuple[float, float]


#: Every term, in the order they are summed and logged (docs/method.md §8).
TERMS: tuple[Term, ...] = (
    Term("aux_sds", "cage", "lambda_aux_sds", "λ1 SDS (aux)", (0.1, 100.0)),
    Term("aux_sym", "cage", "lambda_aux_sym", "λ2 L_sym (aux)", (0.01, 100.0)),
    Term("attach", "cage", "lambda_attach", "λ_attach L_attach (aux)", (0.0, 100.0)),
    Term("sds", "mesh", "lambda_sds", "λ3 SDS", (0.1, 100.0)),
    Term("reg", "mesh", "lambda_reg", "λ4 L_reg", (1e-5, 1.0)),
    Term("sym", "mesh", "lambda_sym", "λ5 L_sym", (0.01, 100.0)),
    Term("cage", "mesh", "lambda_cage", "λ6 L_cage", (1.0, 1e4)),
)
#: The terms' names, in :data:`TERMS` order.
TERM_NAMES: tuple[str, ...] = tuple(t.name for t in TERMS)


def weights(cfg: StylizeConfig, iteration: int) -> dict[str, float]:
    """Every term's weight at ``iteration``, by name: the ``weights`` section's λ, with
    ``lambda_sds_coarse`` for ``sds`` in the coarse stage (when set) and λ6(t)
    (:func:`~geostyle_lab.method.schedule.cage_weight`) for ``cage``."""
    w = cfg.weights
    out = {t.name: float(getattr(w, t.weight)) for t in TERMS}
    if cfg.schedule.stage(iteration) == "coarse" and w.lambda_sds_coarse is not None:
        out["sds"] = float(w.lambda_sds_coarse)
    out["cage"] = cage_weight(cfg, iteration)
    return out


def weighted_sum(terms: dict[str, torch.Tensor], weights: dict[str, float]) -> torch.Tensor:
    """``Σ weights[k] · terms[k]`` over the terms present, in :data:`TERMS` order (a term with
    weight 0 is left out; with none left, 0 times the first term). A term not in :data:`TERMS`
    raises KeyError."""
    unknown = set(terms) - set(TERM_NAMES)
    if unknown:
        raise KeyError(f"terms {sorted(unknown)} are not in objective.TERMS")
    total = None
    for name in TERM_NAMES:
        if name not in terms:
            continue
        w = float(weights.get(name, 0.0))
        if w == 0.0:
            continue
        total = w * terms[name] if total is None else total + w * terms[name]
    if total is None:
        return next(iter(terms.values())) * 0.0
    return total


# --------------------------------------------------------------------------------------------
# the state the terms read
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class OfficialRefit:
    """The official coarse stage's boxes of this iteration (:mod:`geostyle_lab.geometry.obb_refit`):
    the stepped ``boxes``, every vertex's ``(V, 8)`` trilinear ``weights`` in the boxes refitted at
    the iteration's start, and which parts were ``fitted``."""

    boxes: RefitBoxes
    weights: torch.Tensor
    fitted: Any


@dataclass(frozen=True, eq=False)
class StepState:
    """What the terms of one iteration read, built by the
    :class:`~geostyle_lab.run.stylizer.Stylizer` (and replaced when its cages are refitted).

    Shapes: ``faces (F, 3)`` long, ``source_vertices``/``anchor_base (V, 3)``, ``face_labels (F,)``
    and ``vertex_labels (V,)`` long, ``pairs`` one ``(P, 2)`` per symmetry plane (or None),
    ``aux_pairs (Q, 2)`` of the sphere centres (or None). ``frame`` re-frames rendered points
    (the identity when renders are not re-framed).
    """

    cfg: StylizeConfig
    device: torch.device
    faces: torch.Tensor
    field: Any
    cages: Cages
    aux: AuxMesh
    source_vertices: torch.Tensor
    anchor_base: torch.Tensor
    face_labels: torch.Tensor
    vertex_labels: torch.Tensor
    pairs: list[torch.Tensor] | None
    aux_pairs: torch.Tensor | None
    junctions: tuple
    renderer: Callable
    guidance: Callable
    generator: torch.Generator
    frame: Callable[[torch.Tensor], torch.Tensor]
    refit: OfficialRefit | None = None


def anchors(state: StepState, detach: bool = False) -> torch.Tensor | None:
    """``(V, 3)`` where the cages take each vertex, the target of each component's translation
    (``cages.component_contact``); None when the components do not move."""
    if getattr(state.field, "motion", None) is None:
        return None
    with torch.set_grad_enabled(torch.is_grad_enabled() and not detach):
        return state.cages.transform_points(state.anchor_base, state.vertex_labels)


def deformed_vertices(state: StepState) -> torch.Tensor:
    """The deformed vertices ``(V, 3)`` in the normalized frame; on a mesh of several components
    each is translated after its cages (held fixed here)."""
    a = anchors(state, detach=True)
    return state.field.vertices() if a is None else state.field.vertices(anchors=a)


def aux_centres(state: StepState) -> torch.Tensor:
    """The sphere centres ``(S, 3)`` moved by the cages (``cage_stage="official"``, once refitted:
    the sampled vertices' weights in the refitted boxes times the boxes' corners now)."""
    if state.refit is not None:
        idx = state.aux.indices
        corners = state.refit.boxes.corners()[state.vertex_labels[idx]]  # (S, 8, 3)
        return torch.einsum("sk,skc->sc", state.refit.weights[idx], corners)
    return state.cages.transform_points(state.aux.centres_tensor(state.device),
                                        state.aux.labels_tensor(state.device))


def cage_jacobians(state: StepState) -> torch.Tensor:
    """``(F, 3, 3)`` the linear map ``A_l = R_l S_l`` of each face's part cage, times the whole-shape
    cage's with ``root_cage`` (differentiable in the cage parameters)."""
    return state.cages.linear_maps().index_select(0, state.face_labels)


def cage_jacobian_loss(jacobians: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """``mean_f ‖J_f − A_f‖²_F`` for ``jacobians, targets: (F, 3, 3)`` (targets detached: the cages
    are fixed in the Jacobian step, as for the trilinear cage loss)."""
    return (jacobians - targets.detach()).square().sum((-2, -1)).mean()


def official_cage_term(state: StepState, verts: torch.Tensor) -> torch.Tensor:
    """The official cage loss of ``verts (V, 3)``: their weights in the stepped boxes (boxes
    detached) against their weights in this iteration's refitted boxes."""
    center, axes, size = (t.detach() for t in state.refit.boxes.frames())
    labels = state.vertex_labels
    w = box_weights(verts, center[labels], axes[labels], size[labels])
    return refit_cage_loss(w, state.refit.weights, labels, state.refit.fitted)


# --------------------------------------------------------------------------------------------
# the terms of each step
# --------------------------------------------------------------------------------------------
def cage_step_terms(state: StepState, views, weights: dict[str, float]
                    ) -> tuple[dict[str, torch.Tensor], dict]:
    """The cage-step terms for ``views`` (with ``weights`` from :func:`weights`).

    Renders the auxiliary sphere mesh moved by the cages (``aux_render="spheres"``), the source
    surface moved by them (``"surface"``), or the surface integrated from the cages' linear maps
    (``"glued"``). Returns the terms by name and the guidance's output (diagnostics). Terms whose
    weight is 0 are not computed, except ``aux_sds``.
    """
    st = state
    aux_render = st.cfg.cages.aux_render
    centres = aux_centres(st)
    if aux_render == "surface":
        moved = st.cages.transform_points(st.source_vertices, st.vertex_labels)
        out = st.renderer(st.frame(moved), st.faces, views)
    elif aux_render == "glued":
        glued = st.field.integrate(cage_jacobians(st), anchors=anchors(st))
        out = st.renderer(st.frame(glued), st.faces, views)
    else:
        out = st.renderer(st.frame(st.aux.mesh_vertices(centres)), st.aux.faces_tensor(st.device), views)
    g = st.guidance(out["rgb"], views, generator=st.generator)
    terms = {"aux_sds": g["sds"]}
    if st.aux_pairs is not None and weights["aux_sym"] > 0:
        terms["aux_sym"] = _symmetry(st, centres, st.aux.centres_tensor(st.device), st.aux_pairs)
    if weights["attach"] > 0:
        terms["attach"] = attachment_loss(st.cages, *st.junctions)
    return terms, g


def _symmetry(st: StepState, points: torch.Tensor, source: torch.Tensor, pairs) -> torch.Tensor:
    """L_sym of ``points`` as ``symmetry.symmetry_loss_kind`` says (``source``: the same points
    undeformed, for ``excess``)."""
    if st.cfg.symmetry.symmetry_loss_kind == "excess":
        return symmetry_excess(points, source, pairs)["sym"]
    return symmetry_loss(points, pairs)["sym"]


def mesh_step_terms(state: StepState, views, weights: dict[str, float]
                    ) -> tuple[dict[str, torch.Tensor], dict]:
    """The Jacobian-step terms for ``views`` (with ``weights`` from :func:`weights`): the cage term
    only while λ6(t) > 0, no render when λ3 is 0. Returns the terms by name and the guidance's
    output."""
    st = state
    cages_cfg = st.cfg.cages
    verts = deformed_vertices(st)
    terms, g = {}, {}
    if weights["sds"] != 0:
        out = st.renderer(st.frame(verts), st.faces, views)
        g = st.guidance(out["rgb"], views, generator=st.generator)
        terms["sds"] = g["sds"]
    terms["reg"] = st.field.regularization(reduction=st.cfg.weights.reg_reduction)
    if st.pairs is not None and weights["sym"] > 0:
        terms["sym"] = _symmetry(st, verts, st.source_vertices, st.pairs)
    if weights["cage"] > 0:
        if cages_cfg.cage_stage == "official" and st.refit is not None:
            terms["cage"] = official_cage_term(st, verts)
        elif cages_cfg.cage_loss_kind == "jacobian":
            terms["cage"] = cage_jacobian_loss(st.field.effective_jacobians(), cage_jacobians(st))
        else:
            terms["cage"] = cage_loss(verts, st.vertex_labels, st.cages, detach_cage=True)
    return terms, g

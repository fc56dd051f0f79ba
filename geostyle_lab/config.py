"""Configuration of a stylization run: every hyperparameter of the method, with its source.

A run's settings come in typed sections, one per component of the method, each a dataclass that
checks its own values (types, ranges, choices) when it is made:

============  =====================  ==========================================================
``cfg.``      section                holds
============  =====================  ==========================================================
schedule      :class:`ScheduleConfig`  stage lengths N1, N2, the official cage window, views per step
weights       :class:`LossWeights`     λ1 … λ6 and how λ6(t) decays
optim         :class:`OptimConfig`     deformer, optimizers, learning rates, gradient clipping
cages         :class:`CageConfig`      parts, auxiliary mesh, cage parametrization and loss
symmetry      :class:`SymmetryConfig`  symmetry detection and which planes are kept
guidance      :class:`GuidanceConfig`  SDXL / reference prior, prompt, CFG, noise range, SDS form
render        :class:`RenderConfig`    resolution, cameras, edge softness, re-framing
run           :class:`RunConfig`       seed, device, checkpoints, previews
============  =====================  ==========================================================

:class:`StylizeConfig` composes them (``cfg.cages.lr_cage`` is not a thing: learning rates are
``cfg.optim.lr_cage``; :func:`key_path` says where any key lives). Each field's docstring says
where its default comes from: ``paper`` (the CVPR 2026 text), ``official`` (the authors' code), or
``kit`` (a choice of geostyle_lab, e.g. for the offline reference prior on CPU). Validation and
type coercion are pydantic's (``pydantic.dataclasses``); every refusal is turned into one
:class:`~geostyle_lab.errors.ConfigError` line naming the key, the value and the problem.

Keys. Every field has one short name, unique over all sections, which is also its name in
configs written before the sections existed: ``lambda_cage``, ``aux_render``, ``seed`` … Three
short names are the sections' kinds: ``schedule`` (= ``schedule.kind``), ``guidance``
(= ``guidance.backend``) and ``symmetry`` (= ``symmetry.mode``). So all of these work:

- ``geostyle stylize --set lambda_cage=10 --set cages.aux_render=glued --set guidance=reference``;
- a YAML file with sections (what :meth:`StylizeConfig.to_yaml` writes), flat keys (an older
  ``config.yaml``), or both, optionally with ``preset: NAME`` as its base;
- ``cfg.override({"lr_cage": 0.01})`` and ``cfg.get("weights.lambda_sym")``.

Presets (:func:`preset`):

- ``paper`` (default): the paper's schedule — a coarse stage of N1 = 1800 iterations with the cage
  loss weight decaying linearly to 1 %, then a fine stage to N2 = 3600.
- ``official``: the authors' code — Jacobians updated every iteration for 3600 iterations, the cage
  loss and the auxiliary (cage) steps only during the first 1000, overlapping with the fine updates.
- ``cpu``: the offline reference prior on a CPU in a few minutes (``geostyle demo``), chosen on
  the quality benchmark (benchmarks/bench_quality.py); its departures from the paper are listed in
  :func:`cpu_config`.
- ``demo``: the earlier miniature of ``paper`` (kept for comparison; its coarse stage folds and
  tears, see BENCHMARKS.md).

See notebooks/06_coarse_to_fine.ipynb.
"""

from __future__ import annotations

import contextvars
import dataclasses
import difflib
import functools
import re
import typing
from pathlib import Path
from typing import Annotated, Literal

import pydantic
import pydantic.dataclasses
import yaml
from pydantic import AfterValidator, BeforeValidator, Field

from geostyle_lab.errors import ConfigError

PRESETS = ("paper", "official", "demo", "cpu")

#: Prompt of the SDS stage (official); :func:`style_prompt` puts a text condition in it.
DEFAULT_PROMPT = "A TOK style sculpture"


def style_prompt(condition: str | None = None, prompt: str = DEFAULT_PROMPT) -> str:
    """The SDS prompt with the text condition ``condition`` (paper §9); the kit's one prompt rule.

    The condition replaces the word "sculpture" ("A TOK style sculpture" + ``giraffe`` →
    "A TOK style giraffe"); a prompt without that word gets the condition appended
    ("A TOK vase" + ``tall`` → "A TOK vase tall"). No (or a blank) condition leaves the prompt as is.
    """
    condition = (condition or "").strip()
    if not condition:
        return prompt
    if "sculpture" in prompt:
        return prompt.replace("sculpture", condition)
    return f"{prompt} {condition}"


# --- field types: what a value must be, checked by pydantic -------------------------------------
def _not_bool(value):
    """YAML and Python booleans are ints to pydantic's lax mode; a number field refuses them."""
    if isinstance(value, bool):
        raise ValueError("must be a number, not true/false")
    return value


def _word(value):
    """YAML reads ``off``/``on`` as booleans; a choice field takes them back as words."""
    if isinstance(value, bool):
        return "on" if value else "off"
    return value


def _sequence(value):
    """``"(0, 40)"`` and ``"0, 40"`` (a ``--set`` value YAML leaves a string) as a list."""
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("(") and text.endswith(")"):
            text = text[1:-1]
        try:
            return [yaml.safe_load(v) for v in text.split(",")] if "," in text else value
        except yaml.YAMLError:
            return value
    return value


def _part_ids(value):
    """``3`` → ``[3]``, ``"1,3"`` / ``"1 3"`` → ``[1, 3]``."""
    if isinstance(value, int) and not isinstance(value, bool):
        return [value]
    if isinstance(value, str):
        return value.replace(",", " ").split()
    return value


def _non_blank(value: str) -> str:
    if not value.strip():
        raise ValueError("must be a non-empty string")
    return value


def _non_empty(value: list) -> list:
    if not value:
        raise ValueError("must list at least one part id")
    return value


def _ordered(lo: float, hi: float):
    def check(value: tuple[float, float]) -> tuple[float, float]:
        if not lo <= value[0] <= value[1] <= hi:
            raise ValueError(f"need {lo:g} <= low <= high <= {hi:g} (degrees)")
        return value

    return check


def _cage_bounds(value: tuple[float, float, float]) -> tuple[float, float, float]:
    if not value[0] > 1.0 or not min(value[1:]) > 0.0:
        raise ValueError("expected (s_max > 1, angle_max > 0, t_max > 0), or null")
    return value


def _device(value: str) -> str:
    if not re.fullmatch(r"cpu|cuda(:\d+)?", value):
        raise ValueError("expected cpu, cuda or cuda:N")
    return value


def Choice(*values: str):  # noqa: N802 (a type, spelled like one)
    """One of ``values`` (a YAML ``on``/``off`` boolean counts as the word)."""
    return Annotated[Literal[values], BeforeValidator(_word)]


def IntIn(lo: int, hi: int):  # noqa: N802
    """An integer in ``[lo, hi]`` (``5.0`` is 5; ``5.5`` and ``true`` are refused)."""
    return Annotated[int, Field(ge=lo, le=hi), BeforeValidator(_not_bool)]


def DegreeRange(lo: float, hi: float):  # noqa: N802
    """``(low, high)`` in degrees within ``[lo, hi]``."""
    return Annotated[tuple[Real, Real], BeforeValidator(_sequence), AfterValidator(_ordered(lo, hi))]


#: A finite number (every float field refuses NaN and ±inf: ``allow_inf_nan=False``).
Real = Annotated[float, BeforeValidator(_not_bool)]
NonNegative = Annotated[Real, Field(ge=0.0)]
Positive = Annotated[Real, Field(gt=0.0)]
Fraction = Annotated[Real, Field(gt=0.0, le=1.0)]
Text = Annotated[str, AfterValidator(_non_blank)]
Device = Annotated[str, AfterValidator(_device)]
PartIds = Annotated[list[Annotated[int, Field(ge=0), BeforeValidator(_not_bool)]],
                    BeforeValidator(_part_ids), AfterValidator(_non_empty)]
Colour = Annotated[tuple[Annotated[Real, Field(ge=0.0, le=1.0)], Annotated[Real, Field(ge=0.0, le=1.0)],
                         Annotated[Real, Field(ge=0.0, le=1.0)]], BeforeValidator(_sequence)]
BlurRange = Annotated[tuple[Annotated[Real, Field(ge=0.0, le=0.5)], Annotated[Real, Field(ge=0.0, le=0.5)]],
                      BeforeValidator(_sequence)]
CageBounds = Annotated[tuple[Real, Real, Real], BeforeValidator(_sequence), AfterValidator(_cage_bounds)]

_PYDANTIC = pydantic.ConfigDict(extra="forbid", allow_inf_nan=False, coerce_numbers_to_str=True)


def _one_line(exc: pydantic.ValidationError, source: str, section: str | None = None) -> ConfigError:
    """The first of pydantic's errors as one line, e.g.
    ``--set cages.aux_radius=-1.0: must be greater than 0``."""
    err = exc.errors(include_url=False)[0]
    loc = ".".join(str(p) for p in (section, *err["loc"]) if p is not None and not isinstance(p, int))
    message = err["msg"].removeprefix("Value error, ")
    if err["type"] == "unexpected_keyword_argument":
        return ConfigError(f"{source}: unknown config key {loc!r}")
    if err["type"] == "missing":
        return ConfigError(f"{source} {loc}: expected more values")
    message = message.replace("Input should be", "must be")
    return ConfigError(f"{source} {loc}={err['input']!r}: {message}")


def section(cls):
    """A pydantic dataclass whose refusals are one-line :class:`ConfigError` s."""
    cls = pydantic.dataclasses.dataclass(cls, config=_PYDANTIC)
    init = cls.__init__

    @functools.wraps(init)
    def __init__(self, *args, **kwargs):  # noqa: N807
        try:
            init(self, *args, **kwargs)
        except pydantic.ValidationError as exc:
            names = {c.__name__: name for name, c in SECTIONS.items()}
            raise _one_line(exc, _SOURCE.get(), names.get(cls.__name__)) from None

    cls.__init__ = __init__
    return cls


#: The ``source`` named in one-line errors while :meth:`StylizeConfig.override` builds a section.
_SOURCE: contextvars.ContextVar[str] = contextvars.ContextVar("config_source", default="config")


# --- the sections --------------------------------------------------------------------------------

@section
class ScheduleConfig:
    """The iteration schedule (DESIGN.md §7): how long each stage runs and how many views each step
    renders."""

    kind: Choice("paper", "official") = "paper"
    """``paper``: coarse stage for ``coarse_iters``, then fine to ``iters``; ``official``: the
    Jacobians move every iteration, cage loss and aux steps only for the first ``cage_iters``."""
    iters: IntIn(1, 10**9) = 3600
    """Total iterations N2 (paper: 3600; official code: 3600)."""
    coarse_iters: IntIn(0, 10**9) = 1800
    """Coarse-stage length N1 of the paper schedule (paper: 1800)."""
    cage_iters: IntIn(0, 10**9) = 1000
    """Iterations with cage loss and aux steps in the official schedule (official: 1000 or 1500)."""
    views_per_iter: IntIn(1, 1024) = 4
    """Views rendered per iteration (paper and official: 4)."""
    aux_views_per_iter: IntIn(0, 1024) = 0
    """Views of the auxiliary render per cage step (kit; 0 = ``views_per_iter``)."""
    grad_accum: IntIn(1, 1024) = 1
    """Gradient-accumulation steps per optimizer step (kit; 1 = none)."""

    @property
    def cage_end(self) -> int:
        """Last iteration (exclusive) with cage loss and auxiliary steps: N1 in the paper
        schedule, ``cage_iters`` in the official one (never past ``iters``)."""
        end = self.coarse_iters if self.kind == "paper" else self.cage_iters
        return min(end, self.iters)

    def stage(self, it: int) -> str:
        """``coarse`` while the cage is active, else ``fine``."""
        return "coarse" if it < self.cage_end else "fine"



@section
class LossWeights:
    """The weights of the loss terms, λ1–λ6 of the paper (DESIGN.md §7; the terms themselves are in
    :mod:`geostyle_lab.objective`)."""

    lambda_aux_sds: NonNegative = 10.0
    """λ1, SDS on the auxiliary (sphere) render (official: the SDS weight 10)."""
    lambda_aux_sym: NonNegative = 1.0
    """λ2, symmetry of the sphere centres (paper: not stated; kit: 1)."""
    lambda_attach: NonNegative = 0.0
    """λ_attach, keeps adjacent part cages attached where their parts meet (kit; the paper has no
    such term, so 0 in the ``paper`` and ``official`` presets)."""
    lambda_sds: NonNegative = 10.0
    """λ3, SDS on the mesh render (official: SDS weight 10 with mean reduction)."""
    lambda_sds_coarse: NonNegative | None = None
    """λ3 during the coarse stage (kit; None = ``lambda_sds``, as the paper)."""
    lambda_reg: NonNegative = 0.001
    """λ4, Jacobian regularizer ‖J − I‖² (official: 0.001, with ``reg_reduction="entry"``)."""
    reg_reduction: Choice("entry", "face") = "entry"
    """``entry``: mean over the 9F entries, as the official code (its weight 0.001 refers to it);
    ``face``: mean over faces of the Frobenius norm², as the paper writes (9× larger)."""
    lambda_sym: NonNegative = 1.0
    """λ5, symmetry of the mesh (paper: not stated; kit: 1)."""
    lambda_cage: NonNegative = 1000.0
    """λ6, cage loss weight at the start (official: 1000–2000)."""
    cage_decay: Choice("linear", "constant") = "linear"
    """λ6(t): ``linear`` = λ6 (1 − 0.99 t / N) (paper), ``constant`` = λ6 until the end of the
    cage window, then 0 (one official variant)."""


@section
class OptimConfig:
    """What the mesh step optimizes and how both steps take their steps (optimizers, learning rates)."""

    deformer: Choice("jacobians", "offsets", "paparazzi", "n3mr", "text2mesh", "textdeformer",
                     "meshup") = "jacobians"
    """What the mesh step optimizes: ``jacobians`` (the method: per-face Jacobians and the Poisson
    solve) or ``offsets`` (baseline: per-vertex offsets, ``lambda_reg`` weighting a Laplacian
    penalty ``mean ‖L d‖²`` instead of ``‖J − I‖²``; ``deform.OffsetField``), or one of the
    paper's baselines (``deform.DEFORMERS``; each with its own regularizer under ``lambda_reg``):
    ``paparazzi`` (displacements, filtered every step, ``displacement_filter``), ``n3mr`` (offsets,
    Laplacian + flatten), ``text2mesh`` (Fourier-feature MLP, displacement along the normal),
    ``textdeformer`` (the Jacobian field; the baseline also sets ``coarse_iters=0``,
    ``symmetry=off``), ``meshup`` (Jacobians, regularizer weighted by the ``local_parts`` region)."""
    displacement_filter: NonNegative = 1.0
    """λ of the ``paparazzi`` deformer's filter ``d <- (I + λ L)⁻¹ d`` after every step (kit; the
    other deformers ignore it)."""
    optimizer: Choice("adam", "uniform_adam") = "adam"
    """Optimizer of the Jacobians: ``adam`` (paper, official) or ``uniform_adam`` (one second
    moment per tensor, "Large Steps", Nicolet et al. 2021; kit)."""
    cage_optimizer: Choice("adam", "uniform_adam") = "adam"
    """Optimizer of the cage parameters: ``adam`` (official) or ``uniform_adam`` (kit)."""
    lr_jacobians: NonNegative = 0.002
    """Adam learning rate of the Jacobians (official: 0.002)."""
    lr_cage: NonNegative = 1e-4
    """Adam learning rate of the cage parameters (official: 1e-4)."""
    jacobian_smoothing: NonNegative = 0.0
    """λ of the face-graph preconditioner (I + λ L)⁻¹ applied to the Jacobians' gradient before
    each step ("Large Steps"; kit). 0 = off (paper, official)."""
    spike_clip: NonNegative = 0.0
    """Clip a step's gradient (cage step and Jacobian step, each on its own) to ``spike_clip`` ×
    the median norm of its last 50 steps (kit; 0: off, the paper's plain Adam). The clay
    shading's normals make the render's gradient spike now and then (a thousandfold on the
    benchmark's table); Adam's slow second moment then shrinks every later step as much, and
    the cages stop moving where they are (:class:`optim.SpikeClip`)."""


@section
class CageConfig:
    """Parts, the auxiliary mesh and the per-part cages of the coarse stage (DESIGN.md §5, §6, §9)."""

    parts: Text | None = None
    """Per-face part labels (.npy, PartField's format)."""
    num_parts: IntIn(1, 10**6) = 1
    """Parts of the built-in segmentation when ``parts`` is unset (1 = the whole mesh is one part)."""
    local_parts: PartIds | None = None
    """Localized deformation: only the faces of these parts move (paper §9)."""
    aux_render: Choice("spheres", "surface", "glued") = "spheres"
    """What the cage step renders: ``spheres`` (the paper's auxiliary sphere mesh), ``surface``
    (kit: the source surface moved by the cages vertex by vertex, parts free to come apart) or
    ``glued`` (kit: the surface whose per-face Jacobians are the linear maps of the part cages,
    integrated by the Poisson solve, so parts stay attached; solid, like the references)."""
    aux_samples: IntIn(1, 10**7) = 256
    """Farthest-point samples of the auxiliary mesh (kit; the official count varies)."""
    aux_radius: Positive = 0.03
    """Icosphere radius relative to the normalized mesh (official: 0.03)."""
    aux_subdivisions: IntIn(0, 6) = 0
    """Icosphere subdivisions (official: 0)."""
    cage_refit: bool = False
    """Official code: every iteration refits the OBBs and takes one Adam step on fresh cage
    parameters. ``False`` (kit default) keeps one set of cage parameters for the whole stage."""
    per_axis_scale: bool = False
    """Cage scale per box axis instead of one scalar (paper: scalar)."""
    cage_rotation: Choice("6d", "axis_angle") = "6d"
    """Rotation parametrization of the cages: ``6d`` or ``axis_angle`` (kit)."""
    cage_bounds: CageBounds | None = None
    """Bounded cage transforms (kit): ``(s_max, angle_max, t_max)`` limits each scale to
    [1/s_max, s_max], each axis-angle entry to ±angle_max degrees and each translation entry to
    ±t_max (normalized units) through tanh maps; None (paper) leaves s, R, T free."""
    root_cage: bool = False
    """A whole-shape cage on top of the part cages (kit): its bounded per-axis scale and rotation
    multiply every part's linear map in the ``glued`` render and the ``jacobian`` cage loss."""
    cage_loss_kind: Choice("trilinear", "jacobian") = "trilinear"
    """How the cage pulls the mesh: ``trilinear`` (paper: trilinear cage coordinates of every
    vertex) or ``jacobian`` (kit: mean over faces of ‖J_f − A_l(f)‖², each face's Jacobian toward
    the linear map of its part's cage; the Poisson solve glues the parts)."""


@section
class SymmetryConfig:
    """Reflective symmetry (DESIGN.md §6): detection of the planes and which are kept."""

    mode: Choice("auto", "on", "off") = "auto"
    """``auto`` (detect), ``on`` (detect, error when none is found) or ``off``."""
    max_symmetry_planes: IntIn(0, 100) = 3
    """At most this many detected planes are used (best first): each adds mirrored partners to
    the auxiliary mesh, and near-spherical shapes have many (kit)."""
    symmetry_reference_iou: Fraction | None = None
    """Keep a detected symmetry plane only when the view-tagged references agree with it (kit):
    the smallest silhouette IoU between a reference and the mirrored picture from the mirrored
    camera must reach this value (``symmetry.reference_mirror_agreement``). The paper takes the
    source's symmetry as the target's, which holds an asymmetric style back. None = off (paper)."""


@section
class GuidanceConfig:
    """Score distillation and its backends (DESIGN.md §3 and "Guidance backends"): SDXL with a style
    LoRA, or the offline reference prior."""

    backend: Choice("auto", "sdxl", "reference") = "auto"
    """``sdxl`` (the paper's), ``reference`` (offline prior) or ``auto`` (sdxl when a model is set)."""
    model: Text | None = None
    """SDXL model folder in diffusers layout, or a repo id present in the local HF cache."""
    lora: Text | None = None
    """Style LoRA (diffusers safetensors file or folder)."""
    lora_scale: Real = 1.0
    """LoRA scale (kit)."""
    encoder: Text | None = None
    """Fitted linear encoder file from ``geostyle fit-encoder`` (fitted on the fly when unset)."""
    encoder_mode: Choice("approx", "vae") = "approx"
    """``approx``: fitted 4×4 map on the 128² render (paper: crucial); ``vae``: the real encoder."""
    encoder_views: IntIn(1, 10**6) = 500
    """Views used to fit the approximate encoder (paper: 500)."""
    prompt: Text = "A TOK style sculpture"
    """SDS prompt (official)."""
    text_condition: Text | None = None
    """Replaces "sculpture" in the prompt, e.g. ``giraffe`` → "A TOK style giraffe" (paper)."""
    cfg_scale: NonNegative = 100.0
    """Classifier-free guidance scale (official: 100 in the form e_text + s(e_text − e_uncond))."""
    cfg_form: Choice("official", "standard") = "official"
    """``official``: e_text + s(e_text − e_uncond); ``standard``: e_uncond + s(e_text − e_uncond)."""
    t_min: Annotated[Real, Field(ge=0.0, le=1.0)] = 0.02
    """Lowest diffusion time as a fraction of 1000 (official: t = 20)."""
    t_max: Annotated[Real, Field(gt=0.0, le=1.0)] = 0.98
    """Highest diffusion time as a fraction of 1000 (official: t = 980)."""
    weighting: Choice("1-alpha_bar", "uniform", "sqrt_alpha_bar_1m") = "1-alpha_bar"
    """SDS weight w(t): ``1-alpha_bar`` (paper), ``uniform``, ``sqrt_alpha_bar_1m``."""
    grad_clamp: Positive | None = 2.0
    """Clamp of the SDS gradient (official: ±2)."""
    sds_reduction: Choice("mean", "sum") = "mean"
    """Reduction of the detached-target MSE (official: mean)."""
    sds_blur: BlurRange = (0.0, 0.0)
    """Std of the Gaussian blur of the SDS gradient, as a fraction of the image side, at the first
    and at the last iteration (linear in between; kit, coarse to fine). A blurred gradient reaches
    residuals a few std away from a silhouette edge: large part changes need it. (0, 0) = off."""
    style: Text | None = None
    """Folder of reference images (optionally with views.json) for the reference prior."""
    reference_space: Choice("pixel", "latent") = "pixel"
    """Where the reference posterior works: ``pixel`` or ``latent`` (kit)."""
    reference_resolution: IntIn(4, 4096) = 64
    """Resolution of the reference posterior (kit: 64 keeps CPU runs fast)."""
    view_window: Annotated[Real, Field(gt=0.0, le=360.0)] = 30.0
    """Angular window (degrees) of the view-conditioned posterior (kit)."""
    reference_augment: bool = True
    """Shift/scale/rotation augmentation of the reference bank (kit)."""

    def __post_init__(self) -> None:
        if not self.t_min < self.t_max:
            raise ConfigError(f"{_SOURCE.get()} guidance.t_min={self.t_min}, guidance.t_max={self.t_max}: "
                              "need 0 <= t_min < t_max <= 1")

    @property
    def full_prompt(self) -> str:
        """The SDS prompt with the text condition in it (:func:`style_prompt`)."""
        return style_prompt(self.text_condition, self.prompt)



@section
class RenderConfig:
    """The soft renderer and the cameras of the optimization (DESIGN.md §8)."""

    resolution: IntIn(8, 4096) = 128
    """Render resolution of the optimization (paper: 1024 rendered, 128² for the latent path;
    kit: renders 128² directly)."""
    fov: Annotated[Real, Field(gt=0.0, lt=180.0)] = 30.0
    """Field of view in degrees (paper: 30)."""
    distance: Positive = 5.0
    """Camera distance (paper: 5; official: 5 × bbox extent, see ``distance_relative``)."""
    distance_relative: bool = False
    """Multiply ``distance`` by the normalized mesh's bbox extent (official code)."""
    elevation: DegreeRange(-90.0, 90.0) = (10.0, 30.0)
    """Elevation range in degrees (paper: U[10, 30])."""
    azimuth: DegreeRange(-720.0, 720.0) = (0.0, 360.0)
    """Azimuth range in degrees (paper: U[0, 360))."""
    view_sampling: Choice("random", "references") = "random"
    """``random`` (paper: elevation and azimuth ranges) or ``references`` (kit, for the reference
    prior: each view is one of the references' own cameras, so every render has a reference of
    exactly its view; falls back to ``random`` with a warning when the references carry no views)."""
    reference_view_draw: Choice("replacement", "permutation") = "replacement"
    """With ``view_sampling="references"``: how the views of one step are drawn among the
    references' cameras: ``replacement`` (independently; a step may repeat a view and miss
    others) or ``permutation`` (without replacement: ``n`` views of ``n`` references are each
    of them once)."""
    sigma: Positive = 0.2
    """Soft-rasterizer edge softness in output pixels: silhouette gradients reach about 5 sigma
    beyond the edge (kit: the renderer's default; the paper's nvdiffrast antialiasing spreads
    about one pixel; the demo uses 0.5 for a stronger silhouette signal at 96-128 px shapes)."""
    background: Colour = (1.0, 1.0, 1.0)
    """Render background (official: white). The reference prior composites its references on the
    same colour; a dark background gives it a stronger silhouette signal against the ivory clay."""
    render_normalized: bool = False
    """Render the mesh (and the auxiliary render) moved to its bounding-box centre and scaled to a
    bounding-box diagonal of 2 (factors detached), as the references' meshes were (kit). The
    optimization then ignores a global translation or scale, which the Poisson solve (it keeps
    each component's centroid) cannot express; the result is returned at the source's size
    and position. False: the paper's fixed frame."""
    frame_gradient: bool = False
    """With ``render_normalized``: differentiate through the re-framing's centre and scale (kit).
    Detached factors (False) leave the loss a gradient along the global scale that no step can
    satisfy (the next render is re-framed), so the part cages drift toward their scale bounds
    together and saturate there."""
    frame_softness: Annotated[Real, Field(ge=0.0, le=0.5)] = 0.0
    """With ``frame_gradient``: how the re-framing's gradient reaches the points (kit). 0: through
    the hard bounding box, i.e. to the one extreme vertex of each side, chosen by float rounding
    among tied ones (four table legs of one length: one leg gets the whole frame gradient, the
    others none). > 0: shared by the vertices within about ``frame_softness`` × the extent of
    each extreme (softmax weights); the box keeps its exact values and still moves and scales
    with the points, so a global move or scale has no gradient (:func:`pipeline.bounding_box`)."""
    normal_floor: Annotated[Real, Field(ge=0.0, lt=1.0)] = 0.0
    """Floor of the shading normal's length (kit): each pixel's normal is the blend ``n`` of its
    faces' normals over ``max(|n|, normal_floor)`` (``render.pixel_normal``). 0 (paper): unit
    normals, whose derivative 1/|n| spikes where the blend nearly cancels (silhouettes, creases):
    on the benchmark's table such pixels made the cage gradient spike 260x its median. A floor
    bounds it by 1/normal_floor and changes only those pixels (shaded toward the ambient)."""


@section
class RunConfig:
    """Seed, device and outputs of a run (none of them changes the method)."""

    seed: IntIn(0, 2**63 - 2) = 0
    """Seed of every random draw (views, noise, t); a CPU run is bitwise reproducible."""
    device: Device = "cpu"
    """``cpu`` or ``cuda``."""
    checkpoint_every: IntIn(0, 10**9) = 500
    """Checkpoint interval in iterations (0 = only at the end)."""
    preview_every: IntIn(0, 10**9) = 100
    """Preview-image interval in iterations (0 = none)."""
    turntable_frames: IntIn(1, 10000) = 24
    """Frames of the result's turntable GIF."""
    extra: dict[str, typing.Any] = dataclasses.field(default_factory=dict)
    """Free-form notes saved with the result (kit)."""


#: The sections of :class:`StylizeConfig`, by attribute name.
SECTIONS: dict[str, type] = {
    "schedule": ScheduleConfig,
    "weights": LossWeights,
    "optim": OptimConfig,
    "cages": CageConfig,
    "symmetry": SymmetryConfig,
    "guidance": GuidanceConfig,
    "render": RenderConfig,
    "run": RunConfig,
}
#: Short names that are a section's kind rather than a field of the same name.
_ALIASES = {"schedule": "schedule.kind", "guidance": "guidance.backend", "symmetry": "symmetry.mode"}
#: Every short key (the flat names of configs written before the sections) -> ``section.field``.
KEYS: dict[str, str] = {
    **{f.name: f"{sec}.{f.name}" for sec, cls in SECTIONS.items() for f in dataclasses.fields(cls)
       if f.name not in ("kind", "backend", "mode")},
    **_ALIASES,
}
_PATHS = {path: key for key, path in KEYS.items()}


def key_path(key: str, *, source: str = "config") -> str:
    """``section.field`` of a short key (``lr_cage`` -> ``optim.lr_cage``, ``guidance`` ->
    ``guidance.backend``) or of a path (returned as is); one-line :class:`ConfigError` otherwise."""
    if key in KEYS:
        return KEYS[key]
    if key in _PATHS:
        return key
    close = difflib.get_close_matches(key, [*KEYS, *_PATHS], n=3)
    hint = f" (did you mean {', '.join(close)}?)" if close else " (see geostyle_lab/config.py)"
    raise ConfigError(f"{source}: unknown config key {key!r}{hint}")


def short_key(path: str) -> str:
    """The short key of ``section.field`` (``optim.lr_cage`` -> ``lr_cage``)."""
    return _PATHS[key_path(path)]


@section
class StylizeConfig:
    """Every hyperparameter of a GeoStyle run (DESIGN.md §3–§9), in typed sections.

    Each section validates itself when made; so does a changed copy (:meth:`override`).
    """

    schedule: ScheduleConfig = dataclasses.field(default_factory=ScheduleConfig)
    weights: LossWeights = dataclasses.field(default_factory=LossWeights)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    cages: CageConfig = dataclasses.field(default_factory=CageConfig)
    symmetry: SymmetryConfig = dataclasses.field(default_factory=SymmetryConfig)
    guidance: GuidanceConfig = dataclasses.field(default_factory=GuidanceConfig)
    render: RenderConfig = dataclasses.field(default_factory=RenderConfig)
    run: RunConfig = dataclasses.field(default_factory=RunConfig)

    def __getattr__(self, name: str):
        # only reached when normal lookup fails: say where a short key lives now
        if name in KEYS:
            raise AttributeError(f"StylizeConfig has no attribute {name!r}; it is cfg.{KEYS[name]}")
        raise AttributeError(f"StylizeConfig has no attribute {name!r}")

    def validate(self) -> None:
        """Raise :class:`ConfigError` (one line naming the key) for any invalid value; sections
        check themselves when made, so this re-checks a config whose fields were assigned to."""
        for name in SECTIONS:
            dataclasses.replace(getattr(self, name))

    def get(self, key: str) -> typing.Any:
        """The value of a short key or ``section.field`` path."""
        sec, name = key_path(key).split(".")
        return getattr(getattr(self, sec), name)

    def blur(self, it: int) -> float:
        """The SDS-gradient blur at iteration ``it``: linear from ``sds_blur[0]`` at the first to
        ``sds_blur[1]`` at the last iteration."""
        start, end = (float(b) for b in self.guidance.sds_blur)
        frac = min(max(it / max(self.schedule.iters - 1, 1), 0.0), 1.0)
        return start + (end - start) * frac

    # --- serialization --------------------------------------------------------------------------
    def to_dict(self) -> dict[str, dict[str, typing.Any]]:
        """``{section: {field: value}}`` with tuples as lists (what :meth:`to_yaml` writes)."""
        return {name: {k: list(v) if isinstance(v, tuple) else v
                       for k, v in dataclasses.asdict(getattr(self, name)).items()}
                for name in SECTIONS}

    def flat_dict(self) -> dict[str, typing.Any]:
        """``{short key: value}`` over every field (tuples as lists), in section order."""
        nested = self.to_dict()
        return {_PATHS[f"{sec}.{k}"]: v for sec, fields in nested.items() for k, v in fields.items()}

    def to_yaml(self, path: str | Path | None = None) -> str:
        text = yaml.safe_dump(self.to_dict(), sort_keys=False)
        if path is not None:
            Path(path).write_text(text)
        return text

    @classmethod
    def from_dict(cls, data: dict[str, typing.Any], *, source: str = "config") -> StylizeConfig:
        """A config from sections (``{cages: {aux_render: glued}}``), short keys
        (``{aux_render: glued}``, as older ``config.yaml`` files) or both, on top of ``preset``
        when the mapping names one (else the defaults)."""
        data = dict(data)
        base = preset(data.pop("preset")) if "preset" in data else cls()
        flat: dict[str, typing.Any] = {}
        for key, value in data.items():
            if key in SECTIONS and isinstance(value, dict):
                flat.update({f"{key}.{k}": v for k, v in value.items()})
            else:
                flat[str(key)] = value
        return base.override(flat, source=source)

    @classmethod
    def from_yaml(cls, path: str | Path) -> StylizeConfig:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: config file not found")
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
        except UnicodeDecodeError:
            raise ConfigError(f"{path}: not a text (UTF-8) YAML file") from None
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read the config file ({exc.strerror or exc})") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of config keys, got {type(data).__name__}")
        return cls.from_dict(data, source=str(path))

    def override(self, values: dict[str, typing.Any] | list[str], *, source: str = "--set") -> StylizeConfig:
        """A copy with ``values`` applied: a dict or ``["key=value", ...]`` strings (YAML values);
        keys are short (``lr_cage``) or paths (``optim.lr_cage``). Each changed section is
        validated, and a refusal names ``source`` and the key."""
        if isinstance(values, list | tuple):
            values = parse_overrides(values, source=source)
        changes: dict[str, dict[str, typing.Any]] = {}
        for key, value in values.items():
            sec, name = key_path(str(key), source=source).split(".")
            changes.setdefault(sec, {})[name] = value
        sections = {}
        for sec, fields in changes.items():
            token = _SOURCE.set(source)
            try:
                sections[sec] = dataclasses.replace(getattr(self, sec), **fields)
            finally:
                _SOURCE.reset(token)
        return dataclasses.replace(self, **sections)


def parse_overrides(items: typing.Sequence[str], *, source: str = "--set") -> dict[str, typing.Any]:
    """``["key=value", ...]`` to a dict; values are read as YAML (``5`` -> int, ``[0, 40]`` -> list),
    an empty value is None and unparsable YAML stays a string."""
    parsed: dict[str, typing.Any] = {}
    for item in items:
        if not isinstance(item, str) or "=" not in item:
            raise ConfigError(f"{source} {item!r}: expected key=value")
        key, raw = item.split("=", 1)
        try:
            parsed[key.strip()] = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError:
            parsed[key.strip()] = raw
    return parsed


def preset(name: str) -> StylizeConfig:
    """The named preset: ``paper``, ``official``, ``demo`` or ``cpu``."""
    if name == "paper":
        return StylizeConfig()
    if name == "official":
        return StylizeConfig(schedule=ScheduleConfig(kind="official", iters=3600, cage_iters=1000),
                             weights=LossWeights(cage_decay="linear"))
    if name == "demo":
        return demo_config()
    if name == "cpu":
        return cpu_config()
    raise ConfigError(f"unknown preset {name!r}: expected one of {', '.join(PRESETS)}")


def fit_schedule(cfg: StylizeConfig, coarse_fraction: float = 0.5) -> StylizeConfig:
    """``cfg`` with its cage window fitted to a run shorter than the window: ``coarse_fraction`` of
    the run is coarse (the paper's preset: half; the coarse-only ``cpu`` preset: all of it).
    Used by ``geostyle stylize`` (with the preset's own fraction) and by batch jobs."""
    sched = cfg.schedule
    key = "coarse_iters" if sched.kind == "paper" else "cage_iters"
    if sched.iters < sched.cage_end or (sched.iters == sched.cage_end and coarse_fraction < 1.0):
        cfg = cfg.override({key: int(sched.iters * min(coarse_fraction, 1.0))}, source="option")
    return cfg


def demo_config() -> StylizeConfig:
    """The offline demo: the paper's schedule in miniature for the reference prior on CPU.

    Miniature: 260 iterations instead of 3600 (coarse 150, fine 110), renders at 128² (the latent
    size) with the posterior at 64², per-axis cage scales (the prototype in DESIGN.md showed the
    coarse stage needs them with this prior), learning rates 2.5× (Jacobians) and 200× (cages) the
    official ones to make up for the short schedule, a stronger Jacobian regularizer (0.2) and
    symmetry weight (10) to keep the short, noisy run smooth, a closer camera (distance 3.5 instead of 5)
    so the shape covers more pixels, a black background and 0.5 px soft edges so that the
    silhouette carries the signal. Everything else is the paper's method.
    """
    return StylizeConfig(
        schedule=ScheduleConfig(kind="paper", iters=260, coarse_iters=150, views_per_iter=4),
        weights=LossWeights(lambda_cage=100.0, lambda_reg=0.2, lambda_sym=10.0),
        optim=OptimConfig(lr_cage=0.02, lr_jacobians=0.005),
        cages=CageConfig(per_axis_scale=True, aux_samples=128, aux_radius=0.06),
        guidance=GuidanceConfig(reference_resolution=64),
        render=RenderConfig(resolution=128, distance=3.5, background=(0.0, 0.0, 0.0), sigma=0.5),
        run=RunConfig(checkpoint_every=0, preview_every=0, turntable_frames=12),
    )


def cpu_config() -> StylizeConfig:
    """The offline reference prior on a 2-core CPU: the ``cpu`` preset, used by ``geostyle demo``.

    The paper's two stages, with what the quality benchmark (benchmarks/bench_quality.py, see
    BENCHMARKS.md) showed a short noisy run needs. Departures from the paper, each a named option:

    - the coarse stage renders the *glued* cage surface (``aux_render="glued"``: each face takes the
      linear map of its part's cage and the Poisson solve integrates them, so parts stay attached)
      instead of the sparse sphere cloud, and pulls the mesh with the Jacobian-space cage loss
      (``cage_loss_kind="jacobian"``);
    - bounded cage transforms (``cage_bounds``: scales in [1/3, 3], rotations ±10° per axis-angle
      entry, translations ±0.3) with per-axis scales;
    - renders are re-framed to the mesh's bounding box (``render_normalized``), as the references'
      meshes were, so no stage has to express a global move or scale, and the re-framing is
      differentiated through (``frame_gradient``), so the loss has no gradient along them, with
      the frame's gradient shared by the vertices near each extreme (``frame_softness=0.05``),
      not given to whichever of four tied table legs float rounding puts first;
    - gradient spikes removed at their source and clipped: the shading normal of a pixel whose
      blended normals nearly cancel is floored in length (``normal_floor=0.05``) instead of
      normalized, which bounds its derivative (unit normals made the cage gradient spike up to a
      thousandfold; Adam's second moment then shrank every later step as much and the cages froze
      where they were, a different place for every seed and thread count), and what remains is
      clipped (``spike_clip=3``: a step's gradient norm at most 3x the median of the last 50;
      BENCHMARKS.md, Quality);
    - a narrow noise range (``t_min=0.4, t_max=0.6``): with one reference per view window the
      noise level only rescales the step;
    - the source's symmetry planes are kept only where the references are mirror-symmetric
      too (``symmetry_reference_iou=0.9``);
    - cage scales bounded to [1/3, 3] (a leg that must grow 1.9x stays clear of the bound,
      where tanh saturates), a cage learning rate of 0.015 over 300 coarse iterations (half the
      step, more of them: the table's seeds then agree);
    - views drawn among the references' own cameras (``view_sampling="references"``), references
      without augmentation, and a blurred SDS gradient, coarse to fine (``sds_blur``), so that
      a part whose target is far away still gets a pull;
    - no mesh SDS during the coarse stage (``lambda_sds_coarse=0``: the mesh follows its cages),
      and no fine stage (``iters == coarse_iters``): on the benchmark, 60 fine iterations (even
      with the gradients smoothed over the face graph, ``jacobian_smoothing``, and ``uniform_adam``
      steps, "Large Steps", Nicolet et al. 2021, both kept on for a fine stage added with
      ``--set iters=...``) took the table from 0.23 to 0.65 of the source's Chamfer distance to the
      target and bent its legs before the spike clip; with it they neither harm nor help much
      (0.056 -> 0.054; BENCHMARKS.md, Quality);
    - 64² renders (the posterior's size), a 3.5 camera distance, a black background and 0.5 px
      soft edges, as the ``demo`` preset.
    """
    return StylizeConfig(
        schedule=ScheduleConfig(kind="paper", iters=300, coarse_iters=300, views_per_iter=4),
        weights=LossWeights(lambda_sds_coarse=0.0, lambda_cage=10.0, lambda_reg=0.001, lambda_sym=10.0),
        optim=OptimConfig(lr_cage=0.015, lr_jacobians=0.005, optimizer="uniform_adam",
                          jacobian_smoothing=10.0, spike_clip=3.0),
        cages=CageConfig(per_axis_scale=True, cage_rotation="axis_angle", cage_bounds=(3.0, 10.0, 0.3),
                         aux_render="glued", cage_loss_kind="jacobian", aux_samples=128, aux_radius=0.06),
        symmetry=SymmetryConfig(symmetry_reference_iou=0.9),
        guidance=GuidanceConfig(reference_resolution=64, t_min=0.4, t_max=0.6, reference_augment=False,
                                sds_blur=(0.1, 0.02)),
        render=RenderConfig(resolution=64, distance=3.5, background=(0.0, 0.0, 0.0), sigma=0.5,
                            render_normalized=True, frame_gradient=True, frame_softness=0.05,
                            normal_floor=0.05, view_sampling="references"),
        run=RunConfig(checkpoint_every=0, preview_every=0, turntable_frames=12),
    )

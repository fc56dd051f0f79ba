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

- ``paper``: the paper's method — a coarse stage of N1 = 1800 iterations with the cage loss weight
  decaying linearly to 1 %, then a fine stage to N2 = 3600 — with the official code's values
  wherever the paper states none (SDS scale, λ1, framing, renders, encoder fit; :func:`paper_config`).
- ``official``: the authors' code — Jacobians updated every iteration for 3600 iterations, the cage
  loss and the auxiliary (cage) steps only during the first 1000, overlapping with the fine updates,
  its coarse stage (boxes refitted every iteration) and its symmetry rule (:func:`official_config`).

The field defaults (``StylizeConfig()``, ``geostyle stylize`` without ``--preset``) are the kit's:
the ``paper`` schedule and weights, but the kit's SDS scale, λ1 = 10, diagonal framing, 128²
renders and detected symmetry. docs/fidelity.md (from :mod:`geostyle_lab.fidelity`) lists every
mechanic and its value in each preset.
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
    """The SDS prompt with the text condition ``condition`` (paper §9).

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


#: How deeply a YAML config or manifest may nest (its own layout needs 3 levels; more is refused).
MAX_YAML_DEPTH = 32


class _UserYamlLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` for files a user gives: no aliases (an alias bomb expands to billions of
    nodes once walked), no nesting deeper than :data:`MAX_YAML_DEPTH`, no key given twice in one
    mapping (YAML keeps the last one silently). Each refusal is a :class:`ConfigError`."""

    source = "config"

    def __init__(self, stream):
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            mark = self.peek_event().start_mark
            raise ConfigError(f"{self.source}: line {mark.line + 1}: YAML aliases (*name) are not supported "
                              "here; write the value out")
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                mark = self.peek_event().start_mark
                raise ConfigError(f"{self.source}: line {mark.line + 1}: nested more than {MAX_YAML_DEPTH} "
                                  "levels deep")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                duplicate = key in seen
                seen.add(key)
            except TypeError:  # an unhashable key: refused by the caller's own checks
                continue
            if duplicate:
                raise ConfigError(f"{self.source}: line {key_node.start_mark.line + 1}: key {key!r} is given "
                                  "twice in one mapping")
        return super().construct_mapping(node, deep=deep)


def load_user_yaml(text: str, source: str):
    """Parse the YAML ``text`` of a user's file named ``source`` with :class:`_UserYamlLoader`;
    ``yaml.YAMLError`` for malformed YAML, :class:`ConfigError` for what the loader refuses."""
    loader = type("Loader", (_UserYamlLoader,), {"source": source})
    try:
        return yaml.load(text, Loader=loader)  # noqa: S506 - a SafeLoader subclass
    except RecursionError:
        raise ConfigError(f"{source}: nested too deeply") from None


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


def _part_count(value):
    if isinstance(value, str) and value.strip().lower() == "auto":
        return "auto"
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, str) and value.strip().isdigit():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"expected a positive integer or 'auto', got {value!r}")
    return value


def _device(value: str) -> str:
    if not re.fullmatch(r"cpu|cuda(:\d+)?", value):
        raise ValueError("expected cpu, cuda or cuda:N")
    return value


#: Allowed values that components check too (guidance.sds, guidance.sdxl, guidance.reference).
SDS_WEIGHTINGS = ("1-alpha_bar", "uniform", "sqrt_alpha_bar_1m")
SDS_REDUCTIONS = ("mean", "sum", "batch_mean")
CFG_FORMS = ("official", "standard")
ENCODER_MODES = ("approx", "vae")
REFERENCE_SPACES = ("pixel", "latent")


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
PartCount = Annotated[int | str, BeforeValidator(_part_count)]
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
    """The iteration schedule (docs/method.md §8): how long each stage runs and how many views each step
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
    """The weights of the loss terms, λ1–λ6 of the paper (docs/method.md §8; the terms themselves are in
    :mod:`geostyle_lab.method.objective`)."""

    lambda_aux_sds: NonNegative = 10.0
    """λ1, SDS on the auxiliary (sphere) render. Kit default (and ``cpu`` preset) 10; the official
    configs' ``aux_sds_weight`` is 1 (``paper`` and ``official`` presets; the paper gives no value)."""
    lambda_aux_sym: NonNegative = 1.0
    """λ2, symmetry of the sphere centres (paper: not stated; kit: 1)."""
    lambda_attach: NonNegative = 0.0
    """λ_attach, keeps adjacent part cages attached where their parts meet (kit; the paper has no
    such term, so 0 in the ``paper`` and ``official`` presets)."""
    lambda_sds: NonNegative = 10.0
    """λ3, SDS on the mesh render (official: 10, with the ``batch_mean`` reduction)."""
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
    """λ6(t): ``linear`` = λ6 (1 − 0.99 t / N) (paper; the official code decays the same way, over
    N − 1), ``constant`` = λ6 until the end of the cage window, then 0 (a kit ablation: neither the
    paper nor the official code has it)."""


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
    the median norm of its last 50 steps (kit; 0: off, the paper's plain Adam): one spike would
    shrink Adam's later steps for about a thousand iterations (:class:`geostyle_lab.method.optim.
    SpikeClip`; the measured spikes: BENCHMARKS.md, Quality)."""


@section
class CageConfig:
    """Parts, the auxiliary mesh and the per-part cages of the coarse stage (docs/method.md §6, §7, §10)."""

    parts: Text | None = None
    """Per-face part labels (.npy, PartField's format). With ``preprocess=official`` a file may
    count the user's faces or, as the official code's files do, the cleaned mesh's."""
    preprocess: Choice("none", "official") = "none"
    """What is done to the source mesh first: ``none`` (kit default, ``paper`` and ``cpu``: the
    user's mesh as it is, every component kept) or ``official`` (``official`` preset: the
    official code's clean-up, :mod:`geostyle_lab.geometry.preprocess`: coincident vertices merged,
    unused ones dropped, connected components under 80 % of the mesh's diagonal deleted). The
    result keeps the user's vertex and face order: removed vertices stay where they were. The
    paper says nothing; the ``paper`` preset keeps the mesh (deleting a user's parts is not a
    default the kit takes)."""
    num_parts: PartCount = "auto"
    """Parts of the built-in segmentation when ``parts`` is unset: ``auto`` (kit default; a mesh
    of several connected components is cut along them, a connected one into the count its
    spectral gap suggests, :func:`geometry.parts.auto_parts`), or a count (1 = the whole mesh is
    one part). A bundled sample keeps its own labels unless a count is given."""
    local_parts: PartIds | None = None
    """Localized deformation: only the faces of these parts move (paper §9)."""
    aux_render: Choice("spheres", "surface", "glued") = "spheres"
    """What the cage step renders: ``spheres`` (the paper's auxiliary sphere mesh), ``surface``
    (kit: the source surface moved by the cages vertex by vertex, parts free to come apart) or
    ``glued`` (kit: the surface whose per-face Jacobians are the linear maps of the part cages,
    integrated by the Poisson solve, so parts stay attached; solid, like the references)."""
    aux_samples: IntIn(1, 10**7) = 256
    """Farthest-point samples of the auxiliary mesh (kit; the paper gives no count). Unused when
    ``aux_sampling_ratio`` is set."""
    aux_sampling_ratio: Fraction | None = None
    """Sphere count as a fraction of the vertex count, ``int(ratio × V)`` (the official code's
    ``aux_sampling_ratio``, 0.05–1.0 in its example configs; the ``official`` preset takes 0.5,
    its bunny's). None: ``aux_samples`` (kit default, ``paper`` and ``cpu``)."""
    aux_radius: Positive = 0.03
    """Icosphere radius in units of the normalized source's half bounding-box diagonal (official:
    0.03 in its ``largest_side`` frame; with ``frame=largest_side`` the kit takes the radius in
    normalized units, as the official code, so the spheres do not grow with the frame)."""
    aux_subdivisions: IntIn(0, 6) = 0
    """Icosphere subdivisions (official: 0)."""
    cage_refit: bool = False
    """Kit variant: every coarse iteration commits the cages' motion to the sphere centres, refits
    the boxes on the current mesh and starts fresh cage parameters and optimizer. Not the official
    code's stage (its spheres keep their own motion, its boxes keep the kit's parametrization):
    that is ``cage_stage="official"``. ``False`` (default) keeps one set of cage parameters."""
    cage_stage: Choice("kit", "official") = "kit"
    """How the coarse stage moves the parts. ``kit`` (default; ``paper`` and ``cpu`` presets): the
    paper's reading, one :class:`~geostyle_lab.geometry.cage.Cages` transform per part for the
    whole stage, the cage loss comparing each vertex's source and target cage coordinates.
    ``official`` (``official`` preset): the authors' code (:mod:`geostyle_lab.geometry.obb_refit`):
    every iteration the part boxes are refitted on the current mesh (PCA, axes matched to the
    previous ones), the sphere centres re-derived from the current mesh's sampled vertices
    (trilinear in the refitted box), one step (``cage_optimizer``, ``lr_cage``: official Adam,
    1e-4) taken on fresh box parameters (centre, per-axis size, 6D rotation), and the cage loss
    compares the mesh's weights in the stepped boxes with those in the refitted ones. Needs
    ``aux_render="spheres"``, ``cage_loss_kind="trilinear"``, no ``root_cage`` or ``cage_refit``;
    ``per_axis_scale``, ``cage_rotation`` and ``cage_bounds`` do not apply."""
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
    component_contact: NonNegative | None = 0.02
    """On a mesh of several connected components, each component is translated after its cages
    and components closer than this fraction of the diagonal stay touching
    (:class:`geometry.deform.ComponentMotion`; kit: the official code's Poisson solve fails on
    such meshes, the paper is silent). None: each component keeps its centroid (pinned)."""
    cage_loss_kind: Choice("trilinear", "jacobian") = "trilinear"
    """How the cage pulls the mesh: ``trilinear`` (paper: trilinear cage coordinates of every
    vertex) or ``jacobian`` (kit: mean over faces of ‖J_f − A_l(f)‖², each face's Jacobian toward
    the linear map of its part's cage; the Poisson solve glues the parts)."""


@section
class SymmetryConfig:
    """Reflective symmetry (docs/method.md §7): detection of the planes and which are kept."""

    mode: Choice("auto", "on", "off") = "auto"
    """``auto`` (detect), ``on`` (detect, error when none is found) or ``off``. The paper calls
    symmetry optional and 8 of the 10 official example configs leave it off, so the ``paper`` and
    ``official`` presets have ``off`` (ask for it with ``--symmetry auto``); the kit default and the
    ``cpu`` preset detect it (``auto``)."""
    symmetry_rule: Choice("tolerant", "paper", "official") = "tolerant"
    """Which detection rule decides whether a plane is a symmetry (``geometry.symmetry.MODES``):
    ``tolerant`` (kit default, ``cpu``: refined planes, robust to 0.5 % vertex noise), ``paper``
    (``paper`` preset: every vertex's mirror distance below τ1, their mean below τ2; the paper gives
    no values, the kit's are 0.01 and 0.005 of the diagonal) or ``official`` (``official`` preset:
    the PCA planes through the centroid as they are, pairs closer than 0.001 × the largest side,
    accepted with at least V/10 pairs whose mean error is below 0.001 × the largest side)."""
    max_symmetry_planes: IntIn(0, 100) = 3
    """At most this many detected planes are used (best first): each adds mirrored partners to
    the auxiliary mesh, and near-spherical shapes have many (kit)."""
    symmetry_reference_iou: Fraction | None = None
    """Keep a detected symmetry plane only when the view-tagged references agree with it (kit):
    the smallest silhouette IoU between a reference and the mirrored picture from the mirrored
    camera must reach this value (``symmetry.reference_mirror_agreement``). The paper takes the
    source's symmetry as the target's, which holds an asymmetric style back. None = off (paper)."""
    symmetry_loss_kind: Choice("paper", "excess") = "paper"
    """``paper``: L_mid + L_dir as the paper writes them, 0 only on an exactly symmetric mesh.
    ``excess`` (kit): only what exceeds the source's own L_mid and L_dir (per plane), so a source
    that is symmetric only up to its mesh (most real meshes) is not pulled into exact symmetry;
    the same as ``paper`` on an exactly symmetric source (``geometry.symmetry.symmetry_excess``)."""


@section
class GuidanceConfig:
    """Score distillation and its backends (docs/method.md §4 and §11): SDXL with a style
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
    encoder_mode: Choice(*ENCODER_MODES) = "approx"
    """``approx``: the fitted 4×4 map on the render brought to 128² (paper: crucial); ``vae``: the
    real encoder on the render, the paper's ablation when the render is 1024² (``resolution=1024``,
    as the ``paper`` and ``official`` presets; a smaller render is upsampled, with a warning)."""
    encoder_views: IntIn(1, 10**6) = 500
    """Views used to fit the approximate encoder (paper: 500)."""
    encoder_resize: Choice("area", "bilinear_aa") = "area"
    """How the approximate encoder brings the render to the latent size (128² for SDXL): ``area``
    (kit default: block mean) or ``bilinear_aa`` (``paper`` and ``official`` presets: the official
    code's antialiased bilinear resize of its 1024² renders). Used when fitting and applying."""
    encoder_view_sampling: Choice("kit", "official") = "kit"
    """Where the encoder's fitting views are drawn: ``kit`` (default, ``cpu``: the optimization's
    ranges, elevation U[10°, 30°], azimuth U[0°, 360°)) or ``official`` (``paper`` and ``official``
    presets: the official code's elevation 30° × Beta(1, 5), azimuth U[0°, 361°); the paper says
    only "random viewpoints")."""
    prompt: Text = "A TOK style sculpture"
    """SDS prompt (official)."""
    text_condition: Text | None = None
    """Replaces "sculpture" in the prompt, e.g. ``giraffe`` → "A TOK style giraffe" (paper)."""
    cfg_scale: NonNegative = 100.0
    """Classifier-free guidance scale (official: 100 in the form e_text + s(e_text − e_uncond))."""
    cfg_form: Choice(*CFG_FORMS) = "official"
    """``official``: e_text + s(e_text − e_uncond); ``standard``: e_uncond + s(e_text − e_uncond)."""
    t_min: Annotated[Real, Field(ge=0.0, le=1.0)] = 0.02
    """Lowest diffusion time as a fraction of 1000 (official: t = 20)."""
    t_max: Annotated[Real, Field(gt=0.0, le=1.0)] = 0.98
    """Highest diffusion time as a fraction of 1000 (official: t = 980)."""
    weighting: Choice(*SDS_WEIGHTINGS) = "1-alpha_bar"
    """SDS weight w(t): ``1-alpha_bar`` (official code; the paper writes w_t), ``uniform``,
    ``sqrt_alpha_bar_1m``."""
    grad_clamp: Positive | None = 2.0
    """Clamp of the SDS gradient (official: ±2)."""
    sds_reduction: Choice(*SDS_REDUCTIONS) = "mean"
    """Reduction of the detached-target MSE: ``batch_mean`` is the official code's
    ``(0.5 / B) · mse_mean`` over the B views of a step (``paper`` and ``official`` presets; the
    paper states no scale); ``mean`` (kit default, the ``cpu`` preset) is B times larger, so the same
    λ3 weighs the SDS term B× (4× at 4 views) against the other terms."""
    sds_blur: BlurRange = (0.0, 0.0)
    """Std of the Gaussian blur of the SDS gradient, as a fraction of the image side, at the first
    and at the last iteration (linear in between; kit, coarse to fine). A blurred gradient reaches
    residuals a few std away from a silhouette edge: large part changes need it. (0, 0) = off."""
    style: Text | None = None
    """Folder of reference images (optionally with views.json) for the reference prior."""
    reference_space: Choice(*REFERENCE_SPACES) = "pixel"
    """Where the reference posterior works: ``pixel`` or ``latent`` (kit)."""
    reference_resolution: IntIn(4, 4096) = 64
    """Resolution of the reference posterior (kit: 64 keeps CPU runs fast)."""
    view_window: Annotated[Real, Field(gt=0.0, le=360.0)] = 30.0
    """Angular window (degrees) of the view-conditioned posterior (kit)."""
    reference_augment: bool = True
    """Shift/scale/rotation augmentation of the reference bank (kit)."""

    def __post_init__(self) -> None:
        if not self.t_min <= self.t_max:  # equal: one noise level
            raise ConfigError(f"{_SOURCE.get()} guidance.t_min={self.t_min}, guidance.t_max={self.t_max}: "
                              "need 0 <= t_min <= t_max <= 1")

    @property
    def full_prompt(self) -> str:
        """The SDS prompt with the text condition in it (:func:`style_prompt`)."""
        return style_prompt(self.text_condition, self.prompt)



@section
class RenderConfig:
    """The soft renderer and the cameras of the optimization (docs/method.md §9)."""

    resolution: IntIn(8, 4096) = 128
    """Render resolution of the optimization. ``paper`` and ``official`` presets: 1024 (the official
    code's ``train_res``; the paper does not say), brought to 128² for the approximate encoder
    (``encoder_resize``) and fed whole to the VAE in the ``vae`` ablation. Kit default 128 (the
    latent size: the approximate path needs no more), ``cpu`` 64."""
    fov: Annotated[Real, Field(gt=0.0, lt=180.0)] = 30.0
    """Field of view in degrees (paper: 30)."""
    frame: Choice("diagonal", "largest_side") = "diagonal"
    """How the source is normalized before anything is rendered: bounding-box centre at the origin
    and ``diagonal`` 2 (kit default, the ``cpu`` preset) or ``largest_side`` 2 (the official code,
    nvdiffrec's ``unit_size``; ``paper`` and ``official`` presets, the paper does not say). At the
    same camera the object covers up to √3× more of the image in the ``largest_side`` frame
    (a cube: 1.73×, the bundled table: about 1.35×)."""
    distance: Positive = 5.0
    """Camera distance in normalized units (paper: 5; the official code: a fixed 5)."""
    distance_relative: bool = False
    """Multiply ``distance`` by the normalized source's bounding-box diagonal (kit: 2 in the
    ``diagonal`` frame, 2 to 2√3 in the ``largest_side`` frame). Not the official code: its
    ``adapt_dist`` sets attributes its camera never reads, so its distance stays 5."""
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
    sigma: NonNegative = 0.2
    """Soft-rasterizer edge softness in output pixels: silhouette gradients reach about 5 sigma
    beyond the edge; 0 is the hard render, without silhouette gradients (kit: the renderer's
    default; the paper's nvdiffrast antialiasing spreads about one pixel; the demo uses 0.5 for a
    stronger silhouette signal at 96-128 px shapes)."""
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
    with the points, so a global move or scale has no gradient
    (:func:`geostyle_lab.render.framing.bounding_box`)."""
    normal_floor: Annotated[Real, Field(ge=0.0, lt=1.0)] = 0.0
    """Floor of the shading normal's length (kit): each pixel's normal is the blend ``n`` of its
    faces' normals over ``max(|n|, normal_floor)`` (``render.pixel_normal``). 0 (paper): unit
    normals, whose derivative 1/|n| spikes where the blend nearly cancels (silhouettes, creases;
    BENCHMARKS.md, Quality). A floor bounds it by 1/normal_floor and changes only those pixels
    (shaded toward the ambient)."""
    shading: Choice("clay", "environment") = "clay"
    """How the optimization's renders are shaded. ``clay`` (kit): matte ivory under an ambient and
    three directional lights, display values as they are. ``environment`` (official code; the
    paper does not say, so ``paper`` takes it too): diffuse ivory under an environment light, turned
    about the vertical by one of ``light_rotations`` angles per camera, sRGB-encoded
    (``render.environment``, docs/method.md §9)."""
    environment: Text | None = None
    """With ``shading=environment``: the equirectangular environment map (``.hdr``, ``.npy`` or an
    8-bit image), Y up. None: the built-in studio light (a sky, a ground, a soft sun), a stand-in
    for the official code's HDR file, which the kit does not ship."""
    light_rotations: IntIn(1, 4096) = 32
    """With ``shading=environment``: how many fixed random turns of the environment the cameras
    share (official: 32; 1: the map as it is)."""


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


@section
class StyleTrainingConfig:
    """The DreamBooth LoRA recipe of ``geostyle train-style`` (style extraction, before any run;
    not a section of :class:`StylizeConfig`). :func:`training_recipe` names the two recipes.

    The paper states rank 16, lr 1e-4, 800 steps, the prompt and no prior preservation, and nothing
    else: resolution, crops, flips and text-encoder training are the kit's (``kit`` recipe) or the
    official ``train.sh``'s (``official`` recipe) choices, not the paper's.
    """

    steps: IntIn(1, 10**7) = 800
    """Optimizer steps (paper: 800)."""
    rank: IntIn(1, 1024) = 16
    """LoRA rank, ``lora_alpha = rank`` (paper: 16)."""
    lr: Positive = 1e-4
    """AdamW learning rate of the UNet LoRA (paper: 1e-4)."""
    weight_decay: NonNegative = 1e-4
    """AdamW weight decay of the UNet LoRA (official script's default: 1e-4)."""
    resolution: IntIn(8, 4096) = 1024
    """Training image size (kit: 1024, SDXL's native size; official ``train.sh``: 512)."""
    center_crop: bool = True
    """Centre crop after resizing the shorter side (kit); False: random crop (official)."""
    random_flip: bool = True
    """Horizontal flips with p = 0.5 (kit); the official script has none."""
    train_text_encoder: bool = False
    """LoRA on both CLIP text encoders too (official: yes; kit: no)."""
    text_encoder_lr: Positive | None = None
    """AdamW learning rate of the text-encoder LoRA (official: 5e-6; None: ``lr``)."""
    text_encoder_weight_decay: NonNegative | None = None
    """AdamW weight decay of the text-encoder LoRA (official: 1e-3; None: ``weight_decay``)."""

    def kwargs(self) -> dict[str, typing.Any]:
        """Keyword arguments of :func:`geostyle_lab.guidance.lora.train_style_lora`."""
        return dataclasses.asdict(self)


#: The DreamBooth recipes of ``geostyle train-style --recipe``.
TRAINING_RECIPES = ("kit", "official")


def training_recipe(name: str) -> StyleTrainingConfig:
    """``kit`` (default: 1024 px, centre crop, random flips, UNet LoRA only) or ``official`` (the
    official ``train.sh``: 512 px, random crop, no flips, LoRA on both text encoders too with
    lr 5e-6 and weight decay 1e-3). Both: rank 16, lr 1e-4, 800 steps, as the paper."""
    if name == "kit":
        return StyleTrainingConfig()
    if name == "official":
        return StyleTrainingConfig(resolution=512, center_crop=False, random_flip=False,
                                   train_text_encoder=True, text_encoder_lr=5e-6,
                                   text_encoder_weight_decay=1e-3)
    raise ConfigError(f"unknown training recipe {name!r}: expected one of {', '.join(TRAINING_RECIPES)}")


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
    """Every hyperparameter of a GeoStyle run (docs/method.md §4–§10), in typed sections.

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
    def from_dict(cls, data: dict[str, typing.Any], *, source: str = "config",
                  base: StylizeConfig | None = None, base_name: str | None = None) -> StylizeConfig:
        """A config from sections (``{cages: {aux_render: glued}}``), short keys
        (``{aux_render: glued}``, as older ``config.yaml`` files) or both, on top of ``preset``
        when the mapping names one, else on top of ``base`` (default: the paper's defaults).

        ``base_name`` is the preset ``base`` was made from (e.g. ``--preset cpu``): a mapping
        naming another preset is refused (ConfigError) rather than one of the two being ignored.
        """
        data = dict(data)
        if "preset" in data:
            named = data.pop("preset")
            if base_name is not None and named != base_name:
                raise ConfigError(f"{source}: preset: {named!r} conflicts with the preset {base_name!r} "
                                  "given beside it; name one preset")
            base = preset(named)
        elif base is None:
            base = cls()
        flat: dict[str, typing.Any] = {}
        given: dict[str, str] = {}  # section.field -> how the mapping spelled it
        for key, value in data.items():
            if key in SECTIONS and value is None:
                continue  # an empty section (``cages:`` with nothing under it)
            nested = key in SECTIONS and isinstance(value, dict)
            items = {f"{key}.{k}": v for k, v in value.items()} if nested else {str(key): value}
            for name, v in items.items():
                try:
                    path = key_path(name, source=source)
                except ConfigError:
                    path = name  # refused with its own message by override below
                if path in given:
                    raise ConfigError(f"{source}: {path} is given twice (as {given[path]} and as {name}); "
                                      "keep one")
                given[path] = name
                flat[name] = v
        return base.override(flat, source=source)

    @classmethod
    def from_yaml(cls, path: str | Path, *, base: StylizeConfig | None = None,
                  base_name: str | None = None) -> StylizeConfig:
        """The config of a YAML file, on top of ``base`` (see :meth:`from_dict`)."""
        path = Path(path)
        if not path.exists():
            raise ConfigError(f"{path}: config file not found")
        if path.is_dir():
            raise ConfigError(f"{path}: is a folder, not a config file")
        try:
            data = load_user_yaml(path.read_text(encoding="utf-8"), str(path)) or {}
        except UnicodeDecodeError:
            raise ConfigError(f"{path}: not a text (UTF-8) YAML file") from None
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read the config file ({exc.strerror or exc})") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of config keys, got {type(data).__name__}")
        return cls.from_dict(data, source=str(path), base=base, base_name=base_name)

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
            parsed[key.strip()] = load_user_yaml(raw, f"{source} {key.strip()}") if raw.strip() else None
        except yaml.YAMLError:
            parsed[key.strip()] = raw
    return parsed


def preset(name: str) -> StylizeConfig:
    """The named preset: ``paper``, ``official``, ``demo`` or ``cpu``."""
    if name == "paper":
        return paper_config()
    if name == "official":
        return official_config()
    if name == "demo":
        return demo_config()
    if name == "cpu":
        return cpu_config()
    raise ConfigError(f"unknown preset {name!r}: expected one of {', '.join(PRESETS)}")


def paper_config() -> StylizeConfig:
    """The ``paper`` preset: the paper's method, with the official code's values where the paper
    states none. Each choice is a row of :data:`geostyle_lab.fidelity.MECHANICS` (docs/fidelity.md).

    Against the field defaults (the kit's): the SDS loss at the official scale
    (``sds_reduction="batch_mean"``), the official auxiliary SDS weight (λ1 = 1), the official
    framing (largest side 2, camera at a fixed 5), symmetry off unless asked for, with the
    paper's detection rule when it is, the encoder fitted on the official view distribution,
    1024² renders resized to 128² by antialiased bilinear for the approximate encoder.
    """
    return StylizeConfig(
        weights=LossWeights(lambda_aux_sds=1.0),
        symmetry=SymmetryConfig(mode="off", symmetry_rule="paper"),
        guidance=GuidanceConfig(sds_reduction="batch_mean", encoder_view_sampling="official",
                                encoder_resize="bilinear_aa"),
        render=RenderConfig(frame="largest_side", resolution=1024, shading="environment"),
    )


def official_config() -> StylizeConfig:
    """The ``official`` preset: the authors' code (``changwoonchoi/GeoStyle``) where it and the paper
    differ: the official schedule (Jacobians every iteration for 3600, cage window 1000) and the
    official symmetry-detection rule (symmetry still off unless asked for) and the official coarse
    stage (``cage_stage="official"``, spheres for half the vertices), on top of
    :func:`paper_config`'s official values where the paper is silent."""
    cfg = paper_config()
    return dataclasses.replace(
        cfg,
        schedule=ScheduleConfig(kind="official", iters=3600, cage_iters=1000),
        symmetry=SymmetryConfig(mode="off", symmetry_rule="official"),
        cages=CageConfig(cage_stage="official", aux_sampling_ratio=0.5, preprocess="official"),
    )


def fit_schedule(cfg: StylizeConfig, coarse_fraction: float = 0.5) -> StylizeConfig:
    """``cfg`` with its cage window fitted to a run shorter than the window: ``coarse_fraction`` of
    the run is coarse (the paper's preset: half; the coarse-only ``cpu`` preset: all of it).
    Used by ``geostyle stylize`` (with the preset's own fraction) and by batch jobs."""
    sched = cfg.schedule
    key = "coarse_iters" if sched.kind == "paper" else "cage_iters"
    if sched.iters < sched.cage_end or (sched.iters == sched.cage_end and coarse_fraction < 1.0):
        cfg = cfg.override({key: int(sched.iters * min(coarse_fraction, 1.0))}, source="option")
    return cfg


def configure(base: StylizeConfig, *changes: tuple[typing.Any, str]) -> StylizeConfig:
    """The run config of ``base`` (a preset, or a preset and a config file) with the user's
    ``changes`` applied in order, each ``(values, source)`` as :meth:`StylizeConfig.override`
    takes them, then the cage window fitted with ``base``'s own proportions (:func:`fit_schedule`).

    The one way ``geostyle stylize``, ``demo`` and ``batch`` turn settings into a run: the same
    settings give the same schedule everywhere.
    """
    coarse_fraction = base.schedule.cage_end / max(base.schedule.iters, 1)
    cfg = base
    for values, source in changes:
        if values:
            cfg = cfg.override(values, source=source)
    return fit_schedule(cfg, coarse_fraction)


def demo_config() -> StylizeConfig:
    """The offline demo: the paper's schedule in miniature for the reference prior on CPU.

    Miniature: 260 iterations instead of 3600 (coarse 150, fine 110), renders at 128² (the latent
    size) with the posterior at 64², per-axis cage scales (the coarse stage needs them with this
    prior), learning rates 2.5× (Jacobians) and 200× (cages) the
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

    The paper's two stages in 600 iterations (300 coarse, 300 fine). Its departures, each a named
    option off in ``paper`` and ``official``, were chosen on the quality benchmark (BENCHMARKS.md,
    Quality): the glued cage surface rendered and the Jacobian-space cage loss in the coarse stage,
    with bounded per-axis cage transforms and no mesh SDS; smoothed Jacobian gradients and
    ``uniform_adam`` in the fine stage; renders re-framed to the bounding box with a shared frame
    gradient; ``normal_floor`` and ``spike_clip``; a narrow noise range, a blurred SDS gradient,
    the references' own cameras, no augmentation; symmetry planes the references agree with, and
    only the asymmetry beyond the source's own penalized; a light cage weight (λ6 = 1);
    128² renders, camera distance 3.5, black background, 0.5 px soft edges.
    """
    return StylizeConfig(
        schedule=ScheduleConfig(kind="paper", iters=600, coarse_iters=300, views_per_iter=4),
        weights=LossWeights(lambda_sds_coarse=0.0, lambda_cage=1.0, lambda_reg=0.001, lambda_sym=10.0),
        optim=OptimConfig(lr_cage=0.015, lr_jacobians=0.01, optimizer="uniform_adam",
                          jacobian_smoothing=10.0, spike_clip=3.0),
        cages=CageConfig(per_axis_scale=True, cage_rotation="axis_angle", cage_bounds=(3.0, 10.0, 0.3),
                         aux_render="glued", cage_loss_kind="jacobian", aux_samples=128, aux_radius=0.06),
        symmetry=SymmetryConfig(symmetry_reference_iou=0.9, symmetry_loss_kind="excess"),
        guidance=GuidanceConfig(reference_resolution=128, t_min=0.4, t_max=0.6, reference_augment=False,
                                sds_blur=(0.1, 0.02)),
        render=RenderConfig(resolution=128, distance=3.5, background=(0.0, 0.0, 0.0), sigma=0.5,
                            render_normalized=True, frame_gradient=True, frame_softness=0.05,
                            normal_floor=0.05, view_sampling="references"),
        run=RunConfig(checkpoint_every=0, preview_every=0, turntable_frames=12),
    )

"""The sections of a run's config, one per component of the method (see :mod:`geostyle_lab.config`)."""

from __future__ import annotations

import dataclasses
import typing
from typing import Annotated

from pydantic import Field

from geostyle_lab.config.fields import (
    _SOURCE,
    CFG_FORMS,
    ENCODER_MODES,
    REFERENCE_SPACES,
    SDS_REDUCTIONS,
    SDS_WEIGHTINGS,
    BlurRange,
    CageBounds,
    Choice,
    Colour,
    DegreeRange,
    Device,
    Fraction,
    IntIn,
    NonNegative,
    PartCount,
    PartIds,
    Positive,
    Real,
    Text,
    section,
)
from geostyle_lab.errors import ConfigError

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
    lr_jacobians_fine: NonNegative | None = None
    """The Jacobians' learning rate in the fine stage (kit). None (paper, official): one optimizer
    over both stages at ``lr_jacobians``, its moments carried into the fine stage. A value: the
    fine stage starts a fresh optimizer at this rate. The moments a coarse stage leaves are those
    of the cage loss, whose gradients are far larger than the image's: carried over, they set the
    first fine steps by the ratio of the two (docs/method.md §11); a fresh optimizer sets them on
    purpose."""
    lr_jacobians_fine_decay: Choice("constant", "linear") = "constant"
    """How the fine stage's own rate (``lr_jacobians_fine``, which must then be set) changes over
    the fine stage (kit): ``constant``, or ``linear`` from ``lr_jacobians_fine`` at the stage's
    first iteration down to 0 at ``iters``. A constant rate keeps the steps of a fresh optimizer
    at their full size to the end, where the guidance's noise is all that is left to follow; a
    thin flat part can then curl (docs/method.md §11)."""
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

    def __post_init__(self) -> None:
        if self.lr_jacobians_fine_decay != "constant" and self.lr_jacobians_fine is None:
            raise ConfigError(f"{_SOURCE.get()} optim.lr_jacobians_fine_decay="
                              f"{self.lr_jacobians_fine_decay!r} "
                              "decays the fine stage's own rate: set optim.lr_jacobians_fine too")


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
    one part). A bundled sample keeps its own labels unless a count is given. The segmentation
    does not depend on ``seed``: every run cuts the same mesh the same way
    (:data:`geometry.parts.SEGMENTATION_SEED`)."""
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
    symmetry_unchecked: Choice("keep", "follow", "drop") = "keep"
    """With ``symmetry_reference_iou``: what becomes of a plane that no pair of reference views
    can check (no reference was taken from its mirrored camera, e.g. a horizontal plane seen by a
    turntable). ``keep`` it; ``drop`` it; or ``follow`` the checked planes (kit, ``cpu``): drop it
    when the references contradict some checked plane (the style breaks a symmetry of the source,
    so an unchecked one may be broken as well), keep it otherwise."""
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
    reference_edges: Choice("image", "renderer") = "image"
    """The references' silhouette edges in the reference prior (kit): ``image`` as they are (hard,
    as photographs and antialiased renders are); ``renderer`` redrawn as the optimization's soft
    renderer draws an edge of ``render.sigma`` (:mod:`geostyle_lab.guidance.edges`), which takes
    away the inward bias of fitting a soft render to a hard image (about ``2 ln 2 sigma`` pixels
    along every silhouette)."""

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
    default; the paper's nvdiffrast antialiasing spreads about one pixel; the ``demo`` preset uses
    0.5 for a stronger silhouette signal at 96-128 px shapes; the ``cpu`` preset 0.15, where its
    blurred SDS gradient gives the loss its reach and a thin edge resolves tapers and thin legs)."""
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
    frame_softness_fine: Annotated[Real, Field(ge=0.0, le=0.5)] | None = None
    """``frame_softness`` in the fine stage (kit); None: ``frame_softness`` in both stages. The
    shared gradient is not the box's own: it moves the near-extreme vertices, which do not move
    the box. A cage carries them together (the four legs of a table), but the per-face Jacobians
    of the fine stage move them one by one, and steady steps then fold a table top's rim: the
    ``cpu`` preset's 0 differentiates the fine stage's box exactly (docs/method.md §11)."""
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


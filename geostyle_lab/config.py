"""Configuration of a stylization run: every hyperparameter of the method, with its source.

:class:`StylizeConfig` holds all of DESIGN.md's hyperparameters. Each field's comment says where
its default comes from: ``paper`` (the CVPR 2026 text), ``official`` (the authors' code), or
``kit`` (a choice of geostyle_lab, e.g. for the offline reference prior on CPU).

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

A config round-trips through YAML (:meth:`StylizeConfig.to_yaml`, :meth:`StylizeConfig.from_yaml`)
and takes ``key=value`` overrides (:meth:`StylizeConfig.override`), as ``geostyle stylize --set``.
See notebooks/06_coarse_to_fine.ipynb.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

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


@dataclass
class StylizeConfig:
    """Every hyperparameter of a GeoStyle run (DESIGN.md §3–§9)."""

    # --- schedule (DESIGN.md §7) -------------------------------------------------------------
    schedule: str = "paper"
    """``paper``: coarse stage for ``coarse_iters``, then fine to ``iters``; ``official``: the
    Jacobians move every iteration, cage loss and aux steps only for the first ``cage_iters``."""
    iters: int = 3600
    """Total iterations N2 (paper: 3600; official code: 3600)."""
    coarse_iters: int = 1800
    """Coarse-stage length N1 of the paper schedule (paper: 1800)."""
    cage_iters: int = 1000
    """Iterations with cage loss and aux steps in the official schedule (official: 1000 or 1500)."""
    views_per_iter: int = 4
    """Views rendered per iteration (paper and official: 4)."""
    grad_accum: int = 1
    """Gradient-accumulation steps per optimizer step (kit; 1 = none)."""

    # --- loss weights (DESIGN.md §7) ---------------------------------------------------------
    lambda_aux_sds: float = 10.0
    """λ1, SDS on the auxiliary (sphere) render (official: the SDS weight 10)."""
    lambda_aux_sym: float = 1.0
    """λ2, symmetry of the sphere centres (paper: not stated; kit: 1)."""
    lambda_sds: float = 10.0
    """λ3, SDS on the mesh render (official: SDS weight 10 with mean reduction)."""
    lambda_reg: float = 0.001
    """λ4, Jacobian regularizer ‖J − I‖² (official: 0.001, with ``reg_reduction="entry"``)."""
    reg_reduction: str = "entry"
    """``entry``: mean over the 9F entries, as the official code (its weight 0.001 refers to it);
    ``face``: mean over faces of the Frobenius norm², as the paper writes (9× larger)."""
    lambda_sym: float = 1.0
    """λ5, symmetry of the mesh (paper: not stated; kit: 1)."""
    lambda_cage: float = 1000.0
    """λ6, cage loss weight at the start (official: 1000–2000)."""
    cage_decay: str = "linear"
    """λ6(t): ``linear`` = λ6 (1 − 0.99 t / N) (paper), ``constant`` = λ6 until the end of the
    cage window, then 0 (one official variant)."""

    # --- optimizers --------------------------------------------------------------------------
    lr_jacobians: float = 0.002
    """Adam learning rate of the Jacobians (official: 0.002)."""
    lr_cage: float = 1e-4
    """Adam learning rate of the cage parameters (official: 1e-4)."""
    cage_refit: bool = False
    """Official code: every iteration refits the OBBs and takes one Adam step on fresh cage
    parameters. ``False`` (kit default) keeps one set of cage parameters for the whole stage."""
    per_axis_scale: bool = False
    """Cage scale per box axis instead of one scalar (paper: scalar)."""
    cage_rotation: str = "6d"
    """Rotation parametrization of the cages: ``6d`` or ``axis_angle`` (kit)."""
    cage_bounds: tuple[float, float, float] | None = None
    """Bounded cage transforms (kit): ``(s_max, angle_max, t_max)`` limits each scale to
    [1/s_max, s_max], each axis-angle entry to ±angle_max degrees and each translation entry to
    ±t_max (normalized units) through tanh maps; None (paper) leaves s, R, T free."""
    root_cage: bool = False
    """A whole-shape cage on top of the part cages (kit): its bounded per-axis scale and rotation
    multiply every part's linear map in the ``glued`` render and the ``jacobian`` cage loss."""
    lambda_attach: float = 0.0
    """λ_attach, keeps adjacent part cages attached where their parts meet (kit; the paper has no
    such term, so 0 in the ``paper`` and ``official`` presets)."""
    aux_render: str = "spheres"
    """What the cage step renders: ``spheres`` (the paper's auxiliary sphere mesh), ``surface``
    (kit: the source surface moved by the cages vertex by vertex, parts free to come apart) or
    ``glued`` (kit: the surface whose per-face Jacobians are the linear maps of the part cages,
    integrated by the Poisson solve, so parts stay attached; solid, like the references)."""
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
    frame_softness: float = 0.0
    """With ``frame_gradient``: how the re-framing's gradient reaches the points (kit). 0: through
    the hard bounding box, i.e. to the one extreme vertex of each side, chosen by float rounding
    among tied ones (four table legs of one length: one leg gets the whole frame gradient, the
    others none). > 0: shared by the vertices within about ``frame_softness`` × the extent of
    each extreme (softmax weights); the box keeps its exact values and still moves and scales
    with the points, so a global move or scale has no gradient (:func:`pipeline.bounding_box`)."""
    cage_loss_kind: str = "trilinear"
    """How the cage pulls the mesh: ``trilinear`` (paper: trilinear cage coordinates of every
    vertex) or ``jacobian`` (kit: mean over faces of ‖J_f − A_l(f)‖², each face's Jacobian toward
    the linear map of its part's cage; the Poisson solve glues the parts)."""
    view_sampling: str = "random"
    """``random`` (paper: elevation and azimuth ranges) or ``references`` (kit, for the reference
    prior: each view is one of the references' own cameras, so every render has a reference of
    exactly its view; falls back to ``random`` with a warning when the references carry no views)."""
    spike_clip: float = 0.0
    """Clip a step's gradient (cage step and Jacobian step, each on its own) to ``spike_clip`` ×
    the median norm of its last 50 steps (kit; 0: off, the paper's plain Adam). The clay
    shading's normals make the render's gradient spike now and then (a thousandfold on the
    benchmark's table); Adam's slow second moment then shrinks every later step as much, and
    the cages stop moving where they are (:class:`optim.SpikeClip`)."""
    reference_view_draw: str = "replacement"
    """With ``view_sampling="references"``: how the views of one step are drawn among the
    references' cameras: ``replacement`` (independently; a step may repeat a view and miss
    others) or ``permutation`` (without replacement: ``n`` views of ``n`` references are each
    of them once)."""
    sds_blur: tuple[float, float] = (0.0, 0.0)
    """Std of the Gaussian blur of the SDS gradient, as a fraction of the image side, at the first
    and at the last iteration (linear in between; kit, coarse to fine). A blurred gradient reaches
    residuals a few std away from a silhouette edge: large part changes need it. (0, 0) = off."""
    lambda_sds_coarse: float | None = None
    """λ3 during the coarse stage (kit; None = ``lambda_sds``, as the paper)."""
    symmetry_reference_iou: float | None = None
    """Keep a detected symmetry plane only when the view-tagged references agree with it (kit):
    the smallest silhouette IoU between a reference and the mirrored picture from the mirrored
    camera must reach this value (``symmetry.reference_mirror_agreement``). The paper takes the
    source's symmetry as the target's, which holds an asymmetric style back. None = off (paper)."""
    aux_views_per_iter: int = 0
    """Views of the auxiliary render per cage step (kit; 0 = ``views_per_iter``)."""
    deformer: str = "jacobians"
    """What the mesh step optimizes: ``jacobians`` (the method: per-face Jacobians and the Poisson
    solve) or ``offsets`` (baseline: per-vertex offsets, ``lambda_reg`` weighting a Laplacian
    penalty ``mean ‖L d‖²`` instead of ``‖J − I‖²``; ``deform.OffsetField``)."""
    optimizer: str = "adam"
    """Optimizer of the Jacobians: ``adam`` (paper, official) or ``uniform_adam`` (one second
    moment per tensor, "Large Steps", Nicolet et al. 2021; kit)."""
    cage_optimizer: str = "adam"
    """Optimizer of the cage parameters: ``adam`` (official) or ``uniform_adam`` (kit)."""
    jacobian_smoothing: float = 0.0
    """λ of the face-graph preconditioner (I + λ L)⁻¹ applied to the Jacobians' gradient before
    each step ("Large Steps"; kit). 0 = off (paper, official)."""

    # --- score distillation (DESIGN.md §3) ---------------------------------------------------
    guidance: str = "auto"
    """``sdxl`` (the paper's), ``reference`` (offline prior) or ``auto`` (sdxl when a model is set)."""
    model: str | None = None
    """SDXL model folder in diffusers layout, or a repo id present in the local HF cache."""
    lora: str | None = None
    """Style LoRA (diffusers safetensors file or folder)."""
    lora_scale: float = 1.0
    """LoRA scale (kit)."""
    encoder: str | None = None
    """Fitted linear encoder file from ``geostyle fit-encoder`` (fitted on the fly when unset)."""
    encoder_mode: str = "approx"
    """``approx``: fitted 4×4 map on the 128² render (paper: crucial); ``vae``: the real encoder."""
    encoder_views: int = 500
    """Views used to fit the approximate encoder (paper: 500)."""
    prompt: str = "A TOK style sculpture"
    """SDS prompt (official)."""
    text_condition: str | None = None
    """Replaces "sculpture" in the prompt, e.g. ``giraffe`` → "A TOK style giraffe" (paper)."""
    cfg_scale: float = 100.0
    """Classifier-free guidance scale (official: 100 in the form e_text + s(e_text − e_uncond))."""
    cfg_form: str = "official"
    """``official``: e_text + s(e_text − e_uncond); ``standard``: e_uncond + s(e_text − e_uncond)."""
    t_min: float = 0.02
    """Lowest diffusion time as a fraction of 1000 (official: t = 20)."""
    t_max: float = 0.98
    """Highest diffusion time as a fraction of 1000 (official: t = 980)."""
    weighting: str = "1-alpha_bar"
    """SDS weight w(t): ``1-alpha_bar`` (paper), ``uniform``, ``sqrt_alpha_bar_1m``."""
    grad_clamp: float | None = 2.0
    """Clamp of the SDS gradient (official: ±2)."""
    sds_reduction: str = "mean"
    """Reduction of the detached-target MSE (official: mean)."""

    # --- offline reference prior (DESIGN.md "Guidance backends") -----------------------------
    style: str | None = None
    """Folder of reference images (optionally with views.json) for the reference prior."""
    reference_space: str = "pixel"
    """Where the reference posterior works: ``pixel`` or ``latent`` (kit)."""
    reference_resolution: int = 64
    """Resolution of the reference posterior (kit: 64 keeps CPU runs fast)."""
    view_window: float = 30.0
    """Angular window (degrees) of the view-conditioned posterior (kit)."""
    reference_augment: bool = True
    """Shift/scale/rotation augmentation of the reference bank (kit)."""

    # --- rendering (DESIGN.md §8) ------------------------------------------------------------
    resolution: int = 128
    """Render resolution of the optimization (paper: 1024 rendered, 128² for the latent path;
    kit: renders 128² directly)."""
    fov: float = 30.0
    """Field of view in degrees (paper: 30)."""
    distance: float = 5.0
    """Camera distance (paper: 5; official: 5 × bbox extent, see ``distance_relative``)."""
    distance_relative: bool = False
    """Multiply ``distance`` by the normalized mesh's bbox extent (official code)."""
    elevation: tuple[float, float] = (10.0, 30.0)
    """Elevation range in degrees (paper: U[10, 30])."""
    azimuth: tuple[float, float] = (0.0, 360.0)
    """Azimuth range in degrees (paper: U[0, 360))."""
    sigma: float = 0.2
    """Soft-rasterizer edge softness in output pixels: silhouette gradients reach about 5 sigma
    beyond the edge (kit: the renderer's default; the paper's nvdiffrast antialiasing spreads
    about one pixel; the demo uses 0.5 for a stronger silhouette signal at 96-128 px shapes)."""
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Render background (official: white). The reference prior composites its references on the
    same colour; a dark background gives it a stronger silhouette signal against the ivory clay."""

    # --- auxiliary mesh, parts, symmetry (DESIGN.md §5–§6, §9) -------------------------------
    parts: str | None = None
    """Per-face part labels (.npy, PartField's format)."""
    num_parts: int = 1
    """Parts of the built-in segmentation when ``parts`` is unset (1 = the whole mesh is one part)."""
    aux_samples: int = 256
    """Farthest-point samples of the auxiliary mesh (kit; the official count varies)."""
    aux_radius: float = 0.03
    """Icosphere radius relative to the normalized mesh (official: 0.03)."""
    aux_subdivisions: int = 0
    """Icosphere subdivisions (official: 0)."""
    symmetry: str = "auto"
    """``auto`` (detect), ``on`` (detect, error when none is found) or ``off``."""
    max_symmetry_planes: int = 3
    """At most this many detected planes are used (best first): each adds mirrored partners to
    the auxiliary mesh, and near-spherical shapes have many (kit)."""
    local_parts: list[int] | None = None
    """Localized deformation: only the faces of these parts move (paper §9)."""

    # --- run ---------------------------------------------------------------------------------
    seed: int = 0
    """Seed of every random draw (views, noise, t); a CPU run is bitwise reproducible."""
    device: str = "cpu"
    """``cpu`` or ``cuda``."""
    checkpoint_every: int = 500
    """Checkpoint interval in iterations (0 = only at the end)."""
    preview_every: int = 100
    """Preview-image interval in iterations (0 = none)."""
    turntable_frames: int = 24
    """Frames of the result's turntable GIF."""
    extra: dict[str, typing.Any] = field(default_factory=dict)
    """Free-form notes saved with the result (kit)."""

    # ------------------------------------------------------------------------------------------
    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ConfigError` (one line naming the field) for any invalid or inconsistent value."""
        _validate(self)

    # --- schedule helpers -----------------------------------------------------------------------
    @property
    def cage_end(self) -> int:
        """Last iteration (exclusive) with cage loss and auxiliary steps."""
        end = self.coarse_iters if self.schedule == "paper" else self.cage_iters
        return min(end, self.iters)

    def stage(self, it: int) -> str:
        """``coarse`` while the cage is active, else ``fine``."""
        return "coarse" if it < self.cage_end else "fine"

    def cage_weight(self, it: int) -> float:
        """λ6(t), the cage-loss weight at iteration ``it`` (0-based); the kit's one definition of it.

        Over the cage window ``[0, cage_end)`` (the coarse stage N1 of the paper schedule, the
        first ``cage_iters`` of the official one): ``cage_decay="linear"`` gives the paper's
        ``lambda_cage * (1 - 0.99 it / cage_end)``, a decay to about 1/100; ``"constant"`` gives
        ``lambda_cage``. After the window (the fine stage) it is 0.
        """
        end = self.cage_end
        if it >= end or end == 0:
            return 0.0
        if self.cage_decay == "constant":
            return float(self.lambda_cage)
        return float(self.lambda_cage) * (1.0 - 0.99 * it / end)

    def blur(self, it: int) -> float:
        """The SDS-gradient blur at iteration ``it``: linear from ``sds_blur[0]`` to ``sds_blur[1]``."""
        start, end = (float(b) for b in self.sds_blur)
        frac = min(max(it / max(self.iters - 1, 1), 0.0), 1.0)
        return start + (end - start) * frac

    @property
    def full_prompt(self) -> str:
        """The SDS prompt with the text condition in it (:func:`style_prompt`)."""
        return style_prompt(self.text_condition, self.prompt)

    # --- serialization --------------------------------------------------------------------------
    def to_dict(self) -> dict[str, typing.Any]:
        out = dataclasses.asdict(self)
        for key, value in out.items():
            if isinstance(value, tuple):
                out[key] = list(value)
        return out

    def to_yaml(self, path: str | Path | None = None) -> str:
        text = yaml.safe_dump(self.to_dict(), sort_keys=False)
        if path is not None:
            Path(path).write_text(text)
        return text

    @classmethod
    def from_dict(cls, data: dict[str, typing.Any], *, source: str = "config") -> StylizeConfig:
        data = dict(data)
        base = preset(data.pop("preset")) if "preset" in data else cls()
        return base.override({k: v for k, v in data.items()}, source=source)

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
        """A copy with ``values`` applied: a dict, or ``["key=value", ...]`` strings (YAML values)."""
        if isinstance(values, list | tuple):
            values = parse_overrides(values, source=source)
        hints = typing.get_type_hints(StylizeConfig)
        changes = {}
        for key, value in values.items():
            if key not in hints:
                known = ", ".join(sorted(hints))
                raise ConfigError(f"{source}: unknown config key {key!r} (known: {known})")
            changes[key] = _coerce(key, value, hints[key], source)
        return dataclasses.replace(self, **changes)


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


def _coerce(key: str, value: typing.Any, hint: typing.Any, source: str) -> typing.Any:
    """Convert a YAML value to the field's type, with a clear error."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if value is None:
        if type(None) in args or hint is typing.Any:
            return None
        raise ConfigError(f"{source}: {key} cannot be null")
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        inner = [a for a in args if a is not type(None)]
        return _coerce(key, value, inner[0], source) if len(inner) == 1 else value
    try:
        if hint is bool:
            if isinstance(value, str):
                if value.lower() in ("true", "yes", "1", "on"):
                    return True
                if value.lower() in ("false", "no", "0", "off"):
                    return False
                raise ValueError(value)
            return bool(value)
        if hint is int:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if hint is float:
            return float(value)
        if hint is str:
            return str(value)
        if origin is tuple:
            if isinstance(value, str):
                value = yaml.safe_load(value.replace("(", "[").replace(")", "]"))
            seq = [float(v) for v in value]
            if len(seq) != len(args):
                raise ValueError(value)
            return tuple(seq)
        if origin is list:
            if isinstance(value, int):
                value = [value]
            if isinstance(value, str):
                value = [v for v in value.replace(",", " ").split()]
            return [int(v) for v in value]
        if origin is dict:
            if not isinstance(value, dict):
                raise ValueError(value)
            return dict(value)
    except (TypeError, ValueError):
        raise ConfigError(
            f"{source}: {key}={value!r} is not a valid {getattr(hint, '__name__', hint)}"
        ) from None
    return value


def preset(name: str) -> StylizeConfig:
    """The named preset: ``paper``, ``official`` or ``demo``."""
    if name == "paper":
        return StylizeConfig()
    if name == "official":
        return StylizeConfig(schedule="official", iters=3600, cage_iters=1000, cage_decay="linear")
    if name == "demo":
        return demo_config()
    if name == "cpu":
        return cpu_config()
    raise ConfigError(f"unknown preset {name!r}: expected one of {', '.join(PRESETS)}")


def fit_schedule(cfg: StylizeConfig, coarse_fraction: float = 0.5) -> StylizeConfig:
    """``cfg`` with its cage window fitted to a run shorter than the window: ``coarse_fraction`` of
    the run is coarse (the paper's preset: half; the coarse-only ``cpu`` preset: all of it).
    Used by ``geostyle stylize`` (with the preset's own fraction) and by batch jobs."""
    key = "coarse_iters" if cfg.schedule == "paper" else "cage_iters"
    if cfg.iters < cfg.cage_end or (cfg.iters == cfg.cage_end and coarse_fraction < 1.0):
        cfg = cfg.override({key: int(cfg.iters * min(coarse_fraction, 1.0))}, source="option")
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
        schedule="paper",
        iters=260,
        coarse_iters=150,
        views_per_iter=4,
        resolution=128,
        reference_resolution=64,
        distance=3.5,
        background=(0.0, 0.0, 0.0),
        sigma=0.5,
        per_axis_scale=True,
        lr_cage=0.02,
        lr_jacobians=0.005,
        lambda_cage=100.0,
        lambda_reg=0.2,
        lambda_sym=10.0,
        aux_samples=128,
        aux_radius=0.06,
        checkpoint_every=0,
        preview_every=0,
        turntable_frames=12,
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
    - gradient spikes clipped (``spike_clip=3``: a step's gradient norm at most 3x the median of
      the last 50): the shading normals made the cage gradient spike a thousandfold now and
      then, Adam's second moment then shrank every later step as much and the cages froze where
      they were, a different place for every seed and thread count (BENCHMARKS.md, Quality);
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
        schedule="paper",
        iters=300,
        coarse_iters=300,
        views_per_iter=4,
        resolution=64,
        reference_resolution=64,
        distance=3.5,
        background=(0.0, 0.0, 0.0),
        sigma=0.5,
        per_axis_scale=True,
        cage_rotation="axis_angle",
        cage_bounds=(3.0, 10.0, 0.3),
        aux_render="glued",
        cage_loss_kind="jacobian",
        render_normalized=True,
        frame_gradient=True,
        frame_softness=0.05,
        spike_clip=3.0,
        symmetry_reference_iou=0.9,
        t_min=0.4,
        t_max=0.6,
        view_sampling="references",
        reference_augment=False,
        sds_blur=(0.1, 0.02),
        lambda_sds_coarse=0.0,
        lambda_cage=10.0,
        lambda_reg=0.001,
        lambda_sym=10.0,
        lr_cage=0.015,
        lr_jacobians=0.005,
        optimizer="uniform_adam",
        jacobian_smoothing=10.0,
        aux_samples=128,
        aux_radius=0.06,
        checkpoint_every=0,
        preview_every=0,
        turntable_frames=12,
    )


# --- validation ---------------------------------------------------------------------------------
_CHOICES = {
    "schedule": ("paper", "official"),
    "cage_decay": ("linear", "constant"),
    "reg_reduction": ("entry", "face"),
    "cage_rotation": ("6d", "axis_angle"),
    "guidance": ("auto", "sdxl", "reference"),
    "encoder_mode": ("approx", "vae"),
    "cfg_form": ("official", "standard"),
    "weighting": ("1-alpha_bar", "uniform", "sqrt_alpha_bar_1m"),
    "sds_reduction": ("mean", "sum"),
    "reference_space": ("pixel", "latent"),
    "symmetry": ("auto", "on", "off"),
    "deformer": ("jacobians", "offsets"),
    "optimizer": ("adam", "uniform_adam"),
    "cage_optimizer": ("adam", "uniform_adam"),
    "reference_view_draw": ("replacement", "permutation"),
    "aux_render": ("spheres", "surface", "glued"),
    "cage_loss_kind": ("trilinear", "jacobian"),
    "view_sampling": ("random", "references"),
}
#: Integer fields: (lowest, highest) allowed value.
_INT_RANGES = {
    "iters": (1, 10**9),
    "coarse_iters": (0, 10**9),
    "cage_iters": (0, 10**9),
    "views_per_iter": (1, 1024),
    "grad_accum": (1, 1024),
    "encoder_views": (1, 10**6),
    "reference_resolution": (4, 4096),
    "resolution": (8, 4096),
    "num_parts": (1, 10**6),
    "aux_samples": (1, 10**7),
    "aux_subdivisions": (0, 6),
    "max_symmetry_planes": (0, 100),
    "seed": (0, 2**63 - 2),  # seed + 1 seeds the view generator; both must fit torch's int64
    "checkpoint_every": (0, 10**9),
    "preview_every": (0, 10**9),
    "turntable_frames": (1, 10000),
    "aux_views_per_iter": (0, 1024),
}
#: Float fields: (lowest, highest, lowest allowed itself); all must be finite.
_FLOAT_RANGES = {
    "lambda_aux_sds": (0.0, math.inf, True),
    "lambda_aux_sym": (0.0, math.inf, True),
    "lambda_sds": (0.0, math.inf, True),
    "lambda_reg": (0.0, math.inf, True),
    "lambda_sym": (0.0, math.inf, True),
    "lambda_cage": (0.0, math.inf, True),
    "lr_jacobians": (0.0, math.inf, True),
    "lr_cage": (0.0, math.inf, True),
    "lora_scale": (-math.inf, math.inf, True),
    "cfg_scale": (0.0, math.inf, True),
    "t_min": (0.0, 1.0, True),
    "t_max": (0.0, 1.0, False),
    "view_window": (0.0, 360.0, False),
    "fov": (0.0, 180.0, False),
    "distance": (0.0, math.inf, False),
    "sigma": (0.0, math.inf, False),
    "aux_radius": (0.0, math.inf, False),
    "lambda_attach": (0.0, math.inf, True),
    "jacobian_smoothing": (0.0, math.inf, True),
    "frame_softness": (0.0, 0.5, True),
    "spike_clip": (0.0, math.inf, True),
}
_BOOLS = ("cage_refit", "per_axis_scale", "reference_augment", "distance_relative", "render_normalized",
          "frame_gradient",
          "root_cage")
_OPTIONAL_STRINGS = ("model", "lora", "encoder", "text_condition", "style", "parts")


def _bad(name: str, value, expected: str) -> ConfigError:
    return ConfigError(f"config {name}={value!r}: {expected}")


def _is_int(value) -> bool:
    import numbers

    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_real(value) -> bool:
    import numbers

    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _validate(cfg: StylizeConfig) -> None:
    """Every field of ``cfg``: type, range, choices, and the consistency of related fields."""
    for name, allowed in _CHOICES.items():
        value = getattr(cfg, name)
        if value not in allowed:
            raise _bad(name, value, f"expected one of {', '.join(allowed)}")
    for name, (lo, hi) in _INT_RANGES.items():
        value = getattr(cfg, name)
        if not _is_int(value):
            raise _bad(name, value, "must be an integer")
        if value < lo:
            raise _bad(name, value, f"must be >= {lo}")
        if value > hi:
            raise _bad(name, value, f"must be <= {hi}")
    for name, (lo, hi, closed) in _FLOAT_RANGES.items():
        value = getattr(cfg, name)
        if not _is_real(value) or not math.isfinite(value):
            raise _bad(name, value, "must be a finite number")
        if not (lo <= value if closed else lo < value) or value > hi:
            left = "[" if closed else "("
            raise _bad(name, value, f"must lie in {left}{lo:g}, {hi:g}]")
    if cfg.fov >= 180.0:
        raise _bad("fov", cfg.fov, "must lie in (0, 180) degrees")
    if not cfg.t_min < cfg.t_max:
        raise ConfigError(f"config t_min={cfg.t_min}, t_max={cfg.t_max}: need 0 <= t_min < t_max <= 1")
    if cfg.grad_clamp is not None and (
        not _is_real(cfg.grad_clamp) or not math.isfinite(cfg.grad_clamp) or cfg.grad_clamp <= 0
    ):
        raise _bad("grad_clamp", cfg.grad_clamp, "must be a finite number > 0, or null for no clamp")
    for name in _BOOLS:
        if not isinstance(getattr(cfg, name), bool):
            raise _bad(name, getattr(cfg, name), "must be true or false")
    for name in _OPTIONAL_STRINGS:
        value = getattr(cfg, name)
        if value is not None and (not isinstance(value, str) or not value.strip()):
            raise _bad(name, value, "must be a non-empty string or null")
    if not isinstance(cfg.prompt, str) or not cfg.prompt.strip():
        raise _bad("prompt", cfg.prompt, "must be a non-empty string")
    for name, lo, hi in (("elevation", -90.0, 90.0), ("azimuth", -720.0, 720.0)):
        value = getattr(cfg, name)
        if (
            not isinstance(value, tuple | list)
            or len(value) != 2
            or not all(_is_real(v) and math.isfinite(v) for v in value)
        ):
            raise _bad(name, value, "must be two finite numbers (low, high) in degrees")
        if not lo <= value[0] <= value[1] <= hi:
            raise _bad(name, value, f"need {lo:g} <= low <= high <= {hi:g}")
    bg = cfg.background
    if (
        not isinstance(bg, tuple | list)
        or len(bg) != 3
        or not all(_is_real(c) and math.isfinite(c) and 0.0 <= c <= 1.0 for c in bg)
    ):
        raise _bad("background", bg, "must be three numbers R, G, B in [0, 1]")
    lp = cfg.local_parts
    if lp is not None:
        if not isinstance(lp, list) or not lp or not all(_is_int(v) and v >= 0 for v in lp):
            raise _bad("local_parts", lp, "must be a non-empty list of part ids >= 0, or null")
    if not isinstance(cfg.device, str) or not (
        cfg.device in ("cpu", "cuda")
        or (cfg.device.startswith("cuda:") and cfg.device[5:].isdigit())
    ):
        raise _bad("device", cfg.device, "expected cpu, cuda or cuda:N")
    if not isinstance(cfg.extra, dict):
        raise _bad("extra", cfg.extra, "must be a mapping")
    blur = cfg.sds_blur
    if (
        not isinstance(blur, tuple | list)
        or len(blur) != 2
        or not all(_is_real(b) and math.isfinite(b) and 0.0 <= b <= 0.5 for b in blur)
    ):
        raise _bad("sds_blur", blur, "must be two numbers (start, end) in [0, 0.5]")
    bounds = cfg.cage_bounds
    if bounds is not None and (
        not isinstance(bounds, tuple | list)
        or len(bounds) != 3
        or not all(_is_real(b) and math.isfinite(b) for b in bounds)
        or not bounds[0] > 1.0
        or not min(bounds[1:]) > 0.0
    ):
        raise _bad("cage_bounds", bounds, "expected (s_max > 1, angle_max > 0, t_max > 0), or null")
    si = cfg.symmetry_reference_iou
    if si is not None and (not _is_real(si) or not math.isfinite(si) or not 0.0 < si <= 1.0):
        raise _bad("symmetry_reference_iou", si, "must be a number in (0, 1], or null")
    sc = cfg.lambda_sds_coarse
    if sc is not None and (not _is_real(sc) or not math.isfinite(sc) or sc < 0):
        raise _bad("lambda_sds_coarse", sc, "must be a finite number >= 0, or null")

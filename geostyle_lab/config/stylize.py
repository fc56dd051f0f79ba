"""The composed config :class:`StylizeConfig`, its short keys, ``--set`` parsing, and the presets."""

from __future__ import annotations

import dataclasses
import difflib
import typing
from pathlib import Path

import yaml

from geostyle_lab.config.fields import (
    _SOURCE,
    SECTION_NAMES,
    load_user_yaml,
    read_user_yaml,
    section,
)
from geostyle_lab.config.sections import (
    CageConfig,
    GuidanceConfig,
    LossWeights,
    OptimConfig,
    RenderConfig,
    RunConfig,
    ScheduleConfig,
    SymmetryConfig,
)
from geostyle_lab.errors import ConfigError

PRESETS = ("paper", "official", "demo", "cpu")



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
SECTION_NAMES.update({cls.__name__: name for name, cls in SECTIONS.items()})


def key_path(key: str, *, source: str = "config") -> str:
    """``section.field`` of a short key (``lr_cage`` -> ``optim.lr_cage``, ``guidance`` ->
    ``guidance.backend``) or of a path (returned as is); one-line :class:`ConfigError` otherwise."""
    if key in KEYS:
        return KEYS[key]
    if key in _PATHS:
        return key
    close = difflib.get_close_matches(key, [*KEYS, *_PATHS], n=3)
    hint = f" (did you mean {', '.join(close)}?)" if close else " (see geostyle_lab/config/sections.py)"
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
        data = read_user_yaml(path, "config file") or {}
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

    The paper's two stages in 900 iterations (300 coarse, 600 fine). Its departures, each a named
    option off in ``paper`` and ``official``, were chosen on the quality benchmark (BENCHMARKS.md,
    Quality): the glued cage surface rendered and the Jacobian-space cage loss in the coarse stage,
    with bounded per-axis cage transforms and no mesh SDS; in the fine stage a fresh ``uniform_adam``
    at a rate of its own (``lr_jacobians_fine``) on smoothed Jacobian gradients; renders re-framed
    to the bounding box, with a shared frame gradient in the coarse stage and the box's own in the
    fine stage (``frame_softness_fine``); ``normal_floor`` and ``spike_clip``; a narrow noise range,
    a blurred SDS gradient, the references' own cameras, no augmentation; symmetry planes the
    references agree with (and none they cannot check once they contradict one), and only the
    asymmetry beyond the source's own penalized; the references' silhouettes redrawn with the
    renderer's soft edges (``reference_edges="renderer"``: a soft render no longer has to shrink
    to match a hard image);
    128² renders, camera distance 3.5, black background, 0.15 px soft edges (the SDS gradient's
    blur, not a wide edge, gives the loss its reach; sharper edges resolve a taper or a thin leg
    that a 0.5 px edge smears over a pixel); that blur falls from 0.05 to 0.01 of the image side
    (0.1 to 0.02 before 2026-12-25; the narrower blur took the arched spider from a median of
    0.44 to 0.33 over five seeds, BENCHMARKS.md).
    """
    return StylizeConfig(
        schedule=ScheduleConfig(kind="paper", iters=900, coarse_iters=300, views_per_iter=4),
        weights=LossWeights(lambda_sds_coarse=0.0, lambda_cage=10.0, lambda_reg=0.001, lambda_sym=10.0),
        optim=OptimConfig(lr_cage=0.015, lr_jacobians=0.01, lr_jacobians_fine=0.02, optimizer="uniform_adam",
                          jacobian_smoothing=30.0, spike_clip=3.0),
        cages=CageConfig(per_axis_scale=True, cage_rotation="axis_angle", cage_bounds=(3.0, 10.0, 0.3),
                         aux_render="glued", cage_loss_kind="jacobian", aux_samples=128, aux_radius=0.06),
        symmetry=SymmetryConfig(symmetry_reference_iou=0.9, symmetry_unchecked="follow",
                                symmetry_loss_kind="excess"),
        guidance=GuidanceConfig(reference_resolution=128, t_min=0.4, t_max=0.6, reference_augment=False,
                                sds_blur=(0.05, 0.01), reference_edges="renderer"),
        render=RenderConfig(resolution=128, distance=3.5, background=(0.0, 0.0, 0.0), sigma=0.15,
                            render_normalized=True, frame_gradient=True, frame_softness=0.05,
                            frame_softness_fine=0.0,
                            normal_floor=0.05, view_sampling="references"),
        run=RunConfig(checkpoint_every=0, preview_every=0, turntable_frames=12),
    )

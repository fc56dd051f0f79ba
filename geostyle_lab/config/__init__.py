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

Modules: :mod:`~geostyle_lab.config.fields` (the field kinds and the :func:`section` decorator),
:mod:`~geostyle_lab.config.sections` (the sections), :mod:`~geostyle_lab.config.stylize`
(:class:`StylizeConfig`, its short keys and the presets). Everything is importable from here.
"""

from geostyle_lab.config.fields import (
    CFG_FORMS,
    ENCODER_MODES,
    MAX_YAML_DEPTH,
    REFERENCE_SPACES,
    SDS_REDUCTIONS,
    SDS_WEIGHTINGS,
    SECTION_NAMES,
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
    load_user_yaml,
    read_user_yaml,
    section,
)
from geostyle_lab.config.sections import (
    DEFAULT_PROMPT,
    TRAINING_RECIPES,
    CageConfig,
    GuidanceConfig,
    LossWeights,
    OptimConfig,
    RenderConfig,
    RunConfig,
    ScheduleConfig,
    StyleTrainingConfig,
    SymmetryConfig,
    style_prompt,
    training_recipe,
)
from geostyle_lab.config.stylize import (
    KEYS,
    PRESETS,
    SECTIONS,
    StylizeConfig,
    configure,
    cpu_config,
    demo_config,
    fit_schedule,
    key_path,
    official_config,
    paper_config,
    parse_overrides,
    preset,
    short_key,
)

__all__ = [
    "BlurRange",
    "CFG_FORMS",
    "CageBounds",
    "CageConfig",
    "Choice",
    "Colour",
    "DEFAULT_PROMPT",
    "DegreeRange",
    "Device",
    "ENCODER_MODES",
    "Fraction",
    "GuidanceConfig",
    "IntIn",
    "KEYS",
    "LossWeights",
    "MAX_YAML_DEPTH",
    "NonNegative",
    "OptimConfig",
    "PRESETS",
    "PartCount",
    "PartIds",
    "Positive",
    "REFERENCE_SPACES",
    "Real",
    "RenderConfig",
    "RunConfig",
    "SDS_REDUCTIONS",
    "SDS_WEIGHTINGS",
    "SECTIONS",
    "SECTION_NAMES",
    "ScheduleConfig",
    "StyleTrainingConfig",
    "StylizeConfig",
    "SymmetryConfig",
    "TRAINING_RECIPES",
    "Text",
    "configure",
    "cpu_config",
    "demo_config",
    "fit_schedule",
    "key_path",
    "load_user_yaml",
    "read_user_yaml",
    "official_config",
    "paper_config",
    "parse_overrides",
    "preset",
    "section",
    "short_key",
    "style_prompt",
    "training_recipe",
]

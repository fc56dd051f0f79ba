"""The methods of the paper's comparison as configurations of one pipeline (docs/method.md §13).

Each baseline is the kit's pipeline with the baseline's deformer (``geostyle_lab.geometry.deform.
DEFORMERS``: its parameterization and its regularizer) and the same guidance, renderer, views,
optimizer and iterations as GeoStyle, so that the comparison isolates the representation. None of
the baselines has part cages or symmetry terms (``coarse_iters=0``, ``symmetry=off``).

:data:`METHODS` maps a method to its overrides of a base config (the ``cpu`` preset by default,
:func:`method_config`). The learning rates and regularization weights of the baselines are the
values a sweep picked on a developers' pair (benchmarks/results/comparison_sweep.md; the full
sweep is ``benchmarks/bench_comparison.py --sweep``): the lowest Chamfer ratio to the target among
the settings that keep the roughness within 1.5x the target's. ``lambda_reg`` weights each
deformer's own regularizer.
"""

from __future__ import annotations

from geostyle_lab.config import StylizeConfig, preset
from geostyle_lab.errors import ConfigError

__all__ = ["METHODS", "method_config"]

#: (no coarse stage, so no fine stage of its own: one optimizer at the method's ``lr_jacobians``)
_NO_PARTS = {"coarse_iters": 0, "symmetry": "off", "lr_jacobians_fine": None,
             "lr_jacobians_fine_decay": "constant"}
#: The vertex-space baselines step with per-entry Adam, as their papers do: the preset's
#: ``uniform_adam`` (one second moment per tensor) lets the few silhouette vertices, whose gradient
#: is largest, set every vertex's step, and free offsets then hardly move at all.
_VERTEX_STEPS = {"optimizer": "adam"}

#: method -> overrides of the base config (GeoStyle: none).
METHODS: dict[str, dict] = {
    "geostyle": {},
    "paparazzi": {
        **_NO_PARTS,
        **_VERTEX_STEPS,
        "deformer": "paparazzi",
        "lambda_reg": 0.0,
        "lr_jacobians": 0.005,
        "displacement_filter": 50.0,
    },
    "n3mr": {**_NO_PARTS, **_VERTEX_STEPS, "deformer": "n3mr", "lr_jacobians": 0.002, "lambda_reg": 1e4},
    "text2mesh": {**_NO_PARTS, **_VERTEX_STEPS, "deformer": "text2mesh", "lambda_reg": 0.0,
                  "lr_jacobians": 1e-4},
    "textdeformer": {**_NO_PARTS, "deformer": "textdeformer"},
    "meshup": {**_NO_PARTS, "deformer": "meshup"},
}


def method_config(name: str, base: StylizeConfig | None = None, **overrides) -> StylizeConfig:
    """``base`` (default: the ``cpu`` preset) with the overrides of method ``name``, then
    ``overrides`` (short keys, as ``--set``)."""
    if name not in METHODS:
        raise ConfigError(f"unknown method {name!r}; expected one of {', '.join(METHODS)}")
    cfg = (preset("cpu") if base is None else base).override(METHODS[name])
    return cfg.override(overrides) if overrides else cfg

"""Where each preset stands against the paper and the official code: the one table of it.

:data:`MECHANICS` has one row per mechanic of the method: what the paper says, what the authors'
code (``changwoonchoi/GeoStyle``) does, the config key that chooses it, and the value the ``paper``,
``official`` and ``cpu`` presets give that key. :data:`RECIPES` does the same for the DreamBooth
recipes of ``geostyle train-style``. docs/fidelity.md is generated from these tables
(``python -m geostyle_lab.fidelity > docs/fidelity.md``), and tests/test_fidelity_doc.py builds
every preset and checks every row, so the document, the table and the presets cannot drift apart.

The rule where the paper says nothing: the ``paper`` preset takes the official code's value. Where
the two disagree, both are options; ``paper`` takes the paper's and ``official`` the code's.
"""

from __future__ import annotations

import dataclasses
import typing

from geostyle_lab.config import preset, training_recipe

__all__ = ["MECHANICS", "RECIPES", "Mechanic", "markdown"]

PRESET_COLUMNS = ("paper", "official", "cpu")
RECIPE_COLUMNS = ("kit", "official")


@dataclasses.dataclass(frozen=True)
class Mechanic:
    """One row: ``key`` is a config key (``section.field`` of :class:`StylizeConfig`, or a field of
    :class:`StyleTrainingConfig` in :data:`RECIPES`); ``values`` maps each column to its value."""

    name: str
    paper: str
    official: str
    key: str
    values: dict[str, typing.Any]


def _row(name, paper, official, key, *values, columns=PRESET_COLUMNS) -> Mechanic:
    return Mechanic(name, paper, official, key, dict(zip(columns, values, strict=True)))


NOT_STATED = "not stated"

MECHANICS: tuple[Mechanic, ...] = (
    # score distillation
    _row("SDS loss scale", NOT_STATED, "(0.5 / B) · mse_mean over the B views", "guidance.sds_reduction",
         "batch_mean", "batch_mean", "mean"),
    _row("mesh SDS weight λ3", NOT_STATED, "10 (`sds_weight`)", "weights.lambda_sds", 10.0, 10.0, 10.0),
    _row("aux SDS weight λ1", NOT_STATED, "1 (`aux_sds_weight`)", "weights.lambda_aux_sds", 1.0, 1.0, 10.0),
    _row("CFG scale", NOT_STATED, "100, as e_text + 100 (e_text − e_uncond)", "guidance.cfg_scale",
         100.0, 100.0, 100.0),
    _row("CFG form", NOT_STATED, "e_text + s (e_text − e_uncond)", "guidance.cfg_form",
         "official", "official", "official"),
    _row("noise range t_min", NOT_STATED, "t ∈ {20 … 980} of 1000", "guidance.t_min", 0.02, 0.02, 0.4),
    _row("noise range t_max", NOT_STATED, "t ∈ {20 … 980} of 1000", "guidance.t_max", 0.98, 0.98, 0.6),
    _row("SDS weight w(t)", "w_t", "1 − ᾱ_t", "guidance.weighting",
         "1-alpha_bar", "1-alpha_bar", "1-alpha_bar"),
    _row("SDS gradient clamp", NOT_STATED, "±2 (`grad_clamp_val`)", "guidance.grad_clamp", 2.0, 2.0, 2.0),
    _row("SDS prompt", "A TOK style sculpture", "A TOK style sculpture", "guidance.prompt",
         "A TOK style sculpture", "A TOK style sculpture", "A TOK style sculpture"),
    # approximate encoder
    _row("encoder fitting views", "500", "500", "guidance.encoder_views", 500, 500, 500),
    _row("encoder view distribution", "random viewpoints",
         "elevation 30° · Beta(1, 5), azimuth U[0°, 361°)", "guidance.encoder_view_sampling",
         "official", "official", "kit"),
    _row("render → 128² for the encoder", NOT_STATED, "antialiased bilinear", "guidance.encoder_resize",
         "bilinear_aa", "bilinear_aa", "area"),
    # rendering and cameras
    _row("render resolution", NOT_STATED, "1024² (`train_res`)", "render.resolution", 1024, 1024, 128),
    _row("shading", NOT_STATED, "diffuse ivory under an HDR environment map, 32 random turns, sRGB",
         "render.shading", "environment", "environment", "clay"),
    _row("light rotations", NOT_STATED, "32 (`num_envlight_rotations`)", "render.light_rotations",
         32, 32, 32),
    _row("normalization", NOT_STATED, "largest bounding-box side 2 (nvdiffrec `unit_size`)", "render.frame",
         "largest_side", "largest_side", "diagonal"),
    _row("camera distance", "5", "5 (fixed: `adapt_dist` is never read)", "render.distance", 5.0, 5.0, 3.5),
    _row("distance × mesh extent", "no", "no", "render.distance_relative", False, False, False),
    _row("field of view", "30°", "30°", "render.fov", 30.0, 30.0, 30.0),
    _row("elevation", "U[10°, 30°]", "U[10°, 30°]", "render.elevation",
         (10.0, 30.0), (10.0, 30.0), (10.0, 30.0)),
    _row("azimuth", "U[0°, 360°)", "U[0°, 360°)", "render.azimuth", (0.0, 360.0), (0.0, 360.0), (0.0, 360.0)),
    _row("background", NOT_STATED, "white", "render.background", (1.0, 1.0, 1.0), (1.0, 1.0, 1.0),
         (0.0, 0.0, 0.0)),
    _row("silhouette edge width", NOT_STATED, "nvdiffrast `antialias` (a hard render, edges blended over "
         "about one pixel)", "render.sigma", 0.2, 0.2, 0.15),
    _row("views per iteration", "4", "4 (`batch_size`)", "schedule.views_per_iter", 4, 4, 4),
    # schedule
    _row("schedule", "coarse N1, then fine", "Jacobians every iteration, cage window overlapping",
         "schedule.kind", "paper", "official", "paper"),
    _row("iterations N2", "3600", "3600 (`epochs`)", "schedule.iters", 3600, 3600, 900),
    _row("coarse stage N1", "1800", "—", "schedule.coarse_iters", 1800, 1800, 300),
    _row("cage window", "—", "1000 (`cage_loss_epoch`; 1500 in 2 configs)", "schedule.cage_iters",
         1000, 1000, 1000),
    _row("cage weight λ6", NOT_STATED, "1000 (2000 in 1 config)", "weights.lambda_cage",
         1000.0, 1000.0, 10.0),
    _row("λ6(t)", "λ6 (1 − 0.99 t / N1)", "linear to λ6/100 over the window (no constant variant)",
         "weights.cage_decay", "linear", "linear", "linear"),
    # deformation
    _row("Jacobian regularizer λ4", NOT_STATED, "0.001 · mean over the 9F entries", "weights.lambda_reg",
         0.001, 0.001, 0.001),
    _row("regularizer mean", "‖J − I‖² (no formula)", "over the 9F entries", "weights.reg_reduction",
         "entry", "entry", "entry"),
    _row("Jacobian learning rate", NOT_STATED, "Adam 0.002 (`lr`)", "optim.lr_jacobians",
         0.002, 0.002, 0.01),
    _row("fine-stage Jacobian optimizer", NOT_STATED, "the run's one Adam, its moments carried over",
         "optim.lr_jacobians_fine", None, None, 0.02),
    _row("mesh clean-up", NOT_STATED, "coincident and unused vertices removed, components under 80 % "
         "of the diagonal deleted (labels count the cleaned faces)", "cages.preprocess",
         "none", "official", "none"),
    # parts
    _row("parts without a label file", "PartField", "PartField (a label file per mesh)", "cages.num_parts",
         "auto", "auto", "auto"),
    _row("connected components' position", NOT_STATED,
         "one pinned vertex (the solve fails on several components)", "cages.component_contact",
         0.02, 0.02, 0.02),
    # auxiliary mesh and cages
    _row("coarse stage", "one SDS step on the sphere render per iteration, cages per part",
         "boxes refitted on the current mesh every iteration, fresh parameters, one Adam step",
         "cages.cage_stage", "kit", "official", "kit"),
    _row("cage learning rate", NOT_STATED, "Adam 1e-4 (`aux_lr`)", "optim.lr_cage", 1e-4, 1e-4, 0.015),
    _row("sphere count (ratio of V)", NOT_STATED, "`aux_sampling_ratio` × V (0.05–1.0; 0.5 for the bunny)",
         "cages.aux_sampling_ratio", None, 0.5, None),
    _row("sphere count (fixed)", NOT_STATED, "—", "cages.aux_samples", 256, 256, 128),
    _row("sphere radius", NOT_STATED, "0.03 of the normalized mesh", "cages.aux_radius", 0.03, 0.03, 0.06),
    _row("sphere subdivisions", NOT_STATED, "0", "cages.aux_subdivisions", 0, 0, 0),
    _row("cage scale per axis", "one scale s_l", "per-axis size (of the refitted box)",
         "cages.per_axis_scale",
         False, False, True),
    _row("what the cage step renders", "sphere mesh", "sphere mesh", "cages.aux_render",
         "spheres", "spheres", "glued"),
    _row("cage loss", "trilinear cage coordinates (Eq. 6)", "trilinear, per iteration",
         "cages.cage_loss_kind",
         "trilinear", "trilinear", "jacobian"),
    # symmetry
    _row("symmetry", "optional", "off in 8 of 10 configs", "symmetry.mode", "off", "off", "auto"),
    _row("symmetry rule", "every mirror distance < τ1, sum < τ2 (values not stated)",
         "pairs < 0.001 × largest side; ≥ V/10 pairs, mean error < 0.001 × largest side",
         "symmetry.symmetry_rule", "paper", "official", "tolerant"),
    _row("symmetry loss", "L_mid + L_dir", "L_mid + L_dir", "symmetry.symmetry_loss_kind",
         "paper", "paper", "excess"),
    _row("symmetry weight λ5", NOT_STATED, "1 where on (2 configs), else 0", "weights.lambda_sym",
         1.0, 1.0, 10.0),
    _row("aux symmetry weight λ2", NOT_STATED, "1 where on (2 configs), else 0", "weights.lambda_aux_sym",
         1.0, 1.0, 1.0),
)

RECIPES: tuple[Mechanic, ...] = (
    _row("LoRA rank", "16", "16", "rank", 16, 16, columns=RECIPE_COLUMNS),
    _row("learning rate", "1e-4", "1e-4", "lr", 1e-4, 1e-4, columns=RECIPE_COLUMNS),
    _row("steps", "800", "800", "steps", 800, 800, columns=RECIPE_COLUMNS),
    _row("UNet weight decay", NOT_STATED, "1e-4", "weight_decay", 1e-4, 1e-4, columns=RECIPE_COLUMNS),
    _row("image size", NOT_STATED, "512", "resolution", 1024, 512, columns=RECIPE_COLUMNS),
    _row("centre crop", NOT_STATED, "no (random crop)", "center_crop", True, False, columns=RECIPE_COLUMNS),
    _row("horizontal flips", NOT_STATED, "no", "random_flip", True, False, columns=RECIPE_COLUMNS),
    _row("text-encoder LoRA", NOT_STATED, "both CLIP encoders", "train_text_encoder", False, True,
         columns=RECIPE_COLUMNS),
    _row("text-encoder learning rate", NOT_STATED, "5e-6", "text_encoder_lr", None, 5e-6,
         columns=RECIPE_COLUMNS),
    _row("text-encoder weight decay", NOT_STATED, "1e-3", "text_encoder_weight_decay", None, 1e-3,
         columns=RECIPE_COLUMNS),
)


def preset_value(name: str, key: str) -> typing.Any:
    """The value of ``key`` (``section.field``) in preset ``name``."""
    return preset(name).get(key)


def recipe_value(name: str, key: str) -> typing.Any:
    """The value of field ``key`` in training recipe ``name``."""
    return getattr(training_recipe(name), key)


def _fmt(value: typing.Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (tuple, list)):
        return "(" + ", ".join(_fmt(v) for v in value) + ")"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _table(rows: typing.Sequence[Mechanic], columns: typing.Sequence[str], key_title: str) -> list[str]:
    head = ["mechanic", "paper says", "official code", key_title, *(f"`{c}`" for c in columns)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r.name, r.paper, r.official, f"`{r.key}`", *(f"`{_fmt(r.values[c])}`" for c in columns)]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def markdown() -> str:
    """docs/fidelity.md, generated from :data:`MECHANICS` and :data:`RECIPES`."""
    lines = [
        "# Fidelity: the presets against the paper and the official code",
        "",
        "<!-- generated by `python -m geostyle_lab.fidelity > docs/fidelity.md`; "
        "tests/test_fidelity_doc.py checks it -->",
        "",
        "One row per mechanic of the method: what the paper (Choi et al., CVPR 2026) says, what the",
        "authors' code (`changwoonchoi/GeoStyle`) does, the config key that chooses it (`--set KEY=VALUE`),",
        "and the value each preset gives it. Where the paper states nothing, the `paper` preset takes the",
        "official code's value; where the two disagree, both are options, and `paper` follows the paper",
        "(its schedule, its single cage transform per part, its symmetry rule) while `official` follows",
        "the code. `cpu` is the offline reference prior on a CPU, not the paper's method (docs/method.md,",
        "§11): its departures are listed for comparison only.",
        "",
        "One exception to that rule: the mesh clean-up deletes parts of the user's mesh, so `paper`",
        "keeps the mesh as it is (`cages.preprocess=none`). And one approximation: the renderer is the",
        "kit's soft rasterizer, not nvdiffrast. `render.shading=environment` gives the official look (a",
        "diffuse ivory material under an environment light, as order-2 spherical-harmonic irradiance,",
        "turned by 32 fixed random rotations), but neither nvdiffrec's split-sum shading nor the",
        "official HDR file, which the kit does not ship (a built-in studio light stands in for it).",
        "",
        "## Stylization (`geostyle stylize --preset paper|official|cpu`)",
        "",
        *_table(MECHANICS, PRESET_COLUMNS, "key"),
        "",
        "## Style extraction (`geostyle train-style --recipe kit|official`)",
        "",
        "The paper states the rank, the learning rate, the steps, the prompt (\"A photo of TOK sculpture\")",
        "and no prior preservation; nothing else. The `kit` recipe is the default: SDXL's native 1024²",
        "images, centre crops and flips, UNet LoRA only. `official` is the authors' `train.sh`.",
        "",
        *_table(RECIPES, RECIPE_COLUMNS, "field"),
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(markdown(), end="")

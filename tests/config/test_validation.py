"""Property test of StylizeConfig.validate(): every field's invalid values are refused with a
one-line ConfigError naming the field, from --set strings, YAML values and Python alike; every
valid preset and the boundary values pass (issue #17, item 4)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from geostyle_lab.cli import main
from geostyle_lab.config import KEYS, PRESETS, SECTIONS, StylizeConfig, key_path, preset
from geostyle_lab.errors import ConfigError

NAN, INF = float("nan"), float("inf")
NUM = ["abc", [1, 2], {"a": 1}]  # not numbers at all (only through override / YAML)

#: Invalid values of every field. A field added to StylizeConfig must be added here.
INVALID: dict[str, list] = {
    "schedule": ["fast", 3, ""],
    "cage_bounds": [(1.0, 10.0, 0.3), (2.0, -1.0, 0.3), (2.0, 10.0, NAN), (2.0, 10.0)],
    "lambda_attach": [-1.0, NAN, INF],
    "aux_render": ["points"],
    "view_sampling": ["grid"],
    "lambda_sds_coarse": [-1.0, NAN, INF],
    "symmetry_reference_iou": [0.0, 1.5, NAN, "high"],
    "deformer": ["vertices"],
    "frame_gradient": ["maybe"],
    "aux_views_per_iter": [-1, 2.5],
    "optimizer": ["sgd"],
    "cage_optimizer": ["lbfgs"],
    "reference_view_draw": ["shuffle"],
    "spike_clip": [-1.0, NAN],
    "jacobian_smoothing": [-1.0, NAN, INF],
    "lr_jacobians_fine": [-1.0, NAN, INF],
    "lr_jacobians_fine_decay": ["cosine", 1],
    "displacement_filter": [-1.0, NAN, INF],
    "frame_softness": [-0.1, 0.6, NAN, INF],
    "frame_softness_fine": [-0.1, 0.6, NAN, INF],
    "normal_floor": [-0.1, 1.0, NAN, INF],
    "render_normalized": ["yes please"],
    "root_cage": ["sure"],
    "cage_loss_kind": ["l1"],
    "sds_blur": [(0.6, 0.0), (-0.1, 0.0), (NAN, 0.0)],
    "iters": [0, -1, 1.5, "many", 10**12],
    "coarse_iters": [-1, 2.5],
    "cage_iters": [-1, 0.5],
    "views_per_iter": [0, -4, 10**6],
    "grad_accum": [0, -1],
    "lambda_aux_sds": [-1.0, NAN, INF, *NUM],
    "lambda_aux_sym": [-0.1, NAN, INF],
    "lambda_sds": [-10.0, NAN, INF, -INF],
    "lambda_reg": [-1e-3, NAN, INF],
    "reg_reduction": ["mean", None],
    "lambda_sym": [-5.0, NAN, INF],
    "lambda_cage": [-1.0, NAN, INF],
    "cage_decay": ["exp"],
    "lr_jacobians": [-1.0, NAN, INF, "fast"],
    "lr_cage": [-0.1, NAN, INF],
    "cage_refit": ["maybe"],
    "per_axis_scale": ["perhaps"],
    "cage_rotation": ["quat"],
    "guidance": ["clip"],
    "model": [""],
    "lora": ["  "],
    "lora_scale": [NAN, INF],
    "encoder": [""],
    "encoder_mode": ["exact"],
    "encoder_views": [0, -5],
    "prompt": ["", "   ", None],
    "text_condition": [""],
    "cfg_scale": [-1.0, NAN, INF],
    "cfg_form": ["other"],
    "t_min": [-0.1, 1.0, NAN, 0.99],  # 0.99 >= t_max (0.98)
    "t_max": [0.0, 1.5, NAN, 0.01],  # 0.01 <= t_min (0.02)
    "weighting": ["linear"],
    "grad_clamp": [0.0, -2.0, NAN, INF],
    "sds_reduction": ["max", "batch"],
    "style": [""],
    "reference_space": ["clip"],
    "reference_resolution": [0, 2, -64, 10**5],
    "view_window": [0.0, -30.0, NAN, 400.0],
    "reference_augment": ["sometimes"],
    "reference_edges": ["soft", "", True],
    "resolution": [0, 4, -128, 10**5, 64.5],
    "fov": [0.0, 180.0, -30.0, NAN, INF],
    "distance": [0.0, -5.0, NAN, INF],
    "distance_relative": ["yes please"],
    "elevation": [[30.0, 10.0], [NAN, 10.0], [-100.0, 0.0], [1.0], [1.0, 2.0, 3.0], "up"],
    "azimuth": [[360.0, 0.0], [0.0, INF], [0.0]],
    "sigma": [-0.2, NAN, INF],
    "background": [[1.0, 1.0], [2.0, 0.0, 0.0], [NAN, 0.0, 0.0], [-0.5, 0.0, 0.0]],
    "shading": ["pbr", "normal", ""],
    "symmetry_loss_kind": ["relative", ""],
    "symmetry_unchecked": ["ignore", "", True],
    "environment": ["", "   "],
    "light_rotations": [0, -2, 4097, 1.5],
    "parts": [""],
    "num_parts": [0, -3, 2.5, "many", True],
    "component_contact": [-0.1, NAN, INF, "near"],
    "aux_samples": [0, -1],
    "aux_radius": [0.0, -0.03, NAN, INF],
    "aux_subdivisions": [-1, 7],
    "symmetry": ["maybe"],
    "max_symmetry_planes": [-1, 1000],
    "local_parts": [[-1], [], "a,b"],
    "seed": [-1, 2**63, 99999999999999999999, 1.5, "x"],
    "device": ["tpu", "cuda:x", 3],
    "checkpoint_every": [-1, 0.5],
    "preview_every": [-100],
    "turntable_frames": [0, -1],
    "extra": ["notes", [1, 2]],
    "frame": ["unit", 2],
    "symmetry_rule": ["strict"],
    "encoder_view_sampling": ["beta"],
    "encoder_resize": ["nearest"],
    "cage_stage": ["refit"],
    "aux_sampling_ratio": [0.0, -0.5, 1.5, NAN],
    "preprocess": ["pymeshlab"],
}


def test_every_field_has_invalid_values_listed():
    fields = {f"{name}.{f.name}" for name, cls in SECTIONS.items() for f in dataclasses.fields(cls)}
    assert {key_path(k) for k in INVALID} == fields and len(INVALID) == len(fields) == len(KEYS)


CASES = [(name, value) for name, values in INVALID.items() for value in values]


@pytest.mark.parametrize("name,value", CASES, ids=[f"{n}={v!r}" for n, v in CASES])
def test_invalid_value_is_one_line_config_error(name, value):
    with pytest.raises(ConfigError) as info:
        StylizeConfig().override({name: value}, source="--set")
    message = str(info.value)
    assert "\n" not in message and name.split("_")[0] in message


@pytest.mark.parametrize("name,value", [c for c in CASES if not isinstance(c[1], str | list | dict)
                                         and c[1] is not None],
                         ids=lambda c: repr(c))
def test_invalid_value_refused_when_constructed_directly(name, value):
    """Each section validates itself: made directly, or inside a StylizeConfig from a mapping."""
    section, field = key_path(name).split(".")
    with pytest.raises(ConfigError, match=field):
        SECTIONS[section](**{field: value})
    with pytest.raises(ConfigError, match=f"{section}.{field}"):
        StylizeConfig(**{section: {field: value}})


@pytest.mark.parametrize("name", PRESETS)
def test_presets_and_boundary_values_are_valid(name):
    cfg = preset(name)
    cfg.validate()
    edge = cfg.override({"lr_jacobians": 0, "lr_cage": 0.0, "lambda_sym": 0, "seed": 2**63 - 2,
                         "max_symmetry_planes": 0, "coarse_iters": 0, "checkpoint_every": 0,
                         "t_min": 0.0, "t_max": 1.0, "grad_clamp": None, "local_parts": [0, 7],
                         "device": "cuda:1", "elevation": [-90, 90]})
    assert edge.run.seed == 2**63 - 2 and math.isclose(edge.guidance.t_max, 1.0)


@pytest.mark.parametrize(
    "args",
    [
        ["--set", "lr_jacobians=-1"],
        ["--set", "lr_jacobians=nan"],
        ["--set", "lr_cage=-0.1"],
        ["--seed", "-1"],
        ["--set", "seed=99999999999999999999"],
        ["--set", "max_symmetry_planes=-1"],
    ],
)
def test_cli_refuses_bad_values_with_one_line_exit_2(args, tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["stylize", "--mesh", "sample:table", "--style", str(tmp_path), "--out", str(out),
                 "--no-progress", *args])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("geostyle stylize: error: "), err
    assert not out.exists()


def test_binary_config_file_is_one_line_error(tmp_path, capsys):
    path = tmp_path / "cfg.yaml"
    path.write_bytes(bytes(range(128, 256)) * 4)
    with pytest.raises(ConfigError, match="cfg.yaml: not a text"):
        StylizeConfig.from_yaml(path)
    assert main(["stylize", "--mesh", "sample:table", "--config", str(path), "--out",
                 str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.count("\n") == 1

"""StylizeConfig: presets, schedules, YAML round trip, overrides and their errors."""

import pytest

from geostyle_lab.config import StylizeConfig, preset
from geostyle_lab.errors import ConfigError


def test_paper_schedule_linear_decay_to_one_percent():
    cfg = preset("paper")
    assert (cfg.coarse_iters, cfg.iters) == (1800, 3600)
    assert cfg.cage_weight(0) == pytest.approx(cfg.lambda_cage)
    assert cfg.cage_weight(900) == pytest.approx(cfg.lambda_cage * (1 - 0.99 * 0.5))
    # λ6(t) → λ6 / 100 at the end of the coarse stage, then off
    assert cfg.cage_weight(1799) == pytest.approx(cfg.lambda_cage * (1 - 0.99 * 1799 / 1800))
    assert cfg.cage_weight(1800) == 0.0
    assert cfg.stage(1799) == "coarse" and cfg.stage(1800) == "fine"


def test_official_schedule_overlaps_and_constant_variant():
    cfg = preset("official")
    assert cfg.schedule == "official" and cfg.cage_end == 1000
    assert cfg.stage(999) == "coarse" and cfg.stage(1000) == "fine"
    const = cfg.override({"cage_decay": "constant"})
    assert const.cage_weight(0) == const.cage_weight(999) == const.lambda_cage
    assert const.cage_weight(1000) == 0.0


def test_official_schedule_linear_decay_over_cage_iters():
    cfg = preset("official").override({"cage_iters": 1000, "lambda_cage": 1000.0})
    assert cfg.cage_weight(0) == 1000.0
    assert cfg.cage_weight(500) == pytest.approx(505.0)
    assert cfg.cage_weight(1000) == 0.0 and cfg.cage_weight(3599) == 0.0
    assert StylizeConfig(iters=10, coarse_iters=0).cage_weight(0) == 0.0


def test_lambda6_is_defined_once():
    """λ6(t) has one definition, the one the pipeline calls: no other cage-weight schedule."""
    import ast
    from pathlib import Path

    import geostyle_lab

    root = Path(geostyle_lab.__file__).parent
    defs = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef) and "cage_weight" in node.name:
                defs.append(f"{path.relative_to(root)}:{node.name}")
    assert defs == ["config.py:cage_weight"]


def test_official_defaults_cited():
    cfg = StylizeConfig()
    assert cfg.lr_jacobians == 0.002 and cfg.lambda_reg == 0.001 and cfg.cfg_scale == 100.0
    assert cfg.grad_clamp == 2.0 and (cfg.t_min, cfg.t_max) == (0.02, 0.98)
    assert cfg.lambda_sds == 10.0 and cfg.views_per_iter == 4 and cfg.fov == 30.0


def test_yaml_round_trip(tmp_path):
    cfg = StylizeConfig().override(
        ["lambda_sym=5", "elevation=[0, 40]", "local_parts=1,3", "cage_refit=true"]
    )
    path = tmp_path / "c.yaml"
    cfg.to_yaml(path)
    back = StylizeConfig.from_yaml(path)
    assert back == cfg
    assert back.elevation == (0.0, 40.0) and back.local_parts == [1, 3] and back.cage_refit is True


def test_yaml_with_preset_key(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("preset: official\nlambda_cage: 2000\n")
    cfg = StylizeConfig.from_yaml(path)
    assert cfg.schedule == "official" and cfg.lambda_cage == 2000.0


def test_text_condition_replaces_sculpture():
    assert StylizeConfig(text_condition="giraffe").full_prompt == "A TOK style giraffe"
    assert StylizeConfig().full_prompt == "A TOK style sculpture"


def test_one_prompt_rule_for_config_and_sdxl_guidance():
    """The config's prompt and the SDXL guidance's prompt are one function with one behaviour."""
    from geostyle_lab.config import style_prompt
    from geostyle_lab.guidance import sdxl

    assert sdxl.style_prompt is style_prompt
    assert style_prompt("giraffe") == "A TOK style giraffe" and style_prompt() == "A TOK style sculpture"
    # a prompt without "sculpture" gets the condition appended (the SDXL copy used to raise)
    assert style_prompt("tall", "A TOK vase") == "A TOK vase tall"
    assert style_prompt("  ", "A TOK vase") == "A TOK vase"
    for prompt, cond in [("A TOK vase", "tall"), ("A TOK style sculpture", " giraffe "), ("x", None)]:
        cfg = StylizeConfig(prompt=prompt, text_condition=cond)
        assert cfg.full_prompt == style_prompt(cond, prompt)


@pytest.mark.parametrize(
    "item, match",
    [
        ("foo=1", "unknown config key 'foo'"),
        ("iters=abc", "iters='abc'"),
        ("schedule=weird", "schedule"),
        ("iters=0", "must be >= 1"),
        ("noequals", "expected key=value"),
        ("t_min=0.99", "t_min"),
    ],
)
def test_bad_overrides(item, match):
    with pytest.raises(ConfigError, match=match):
        StylizeConfig().override([item])


def test_bad_yaml_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        StylizeConfig.from_yaml(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("- just\n- a list\n")
    with pytest.raises(ConfigError, match="bad.yaml"):
        StylizeConfig.from_yaml(bad)
    with pytest.raises(ConfigError, match="unknown preset"):
        preset("nope")


def test_parse_overrides_reads_yaml_values():
    from geostyle_lab.config import parse_overrides

    assert parse_overrides(["a=5", "b=[0, 40]", "c=", "d=text", " e = 1.5"]) == {
        "a": 5,
        "b": [0, 40],
        "c": None,
        "d": "text",
        "e": 1.5,
    }
    with pytest.raises(ConfigError, match="m.yaml: jobs\\[0\\]: 3: expected key=value"):
        parse_overrides([3], source="m.yaml: jobs[0]:")

"""StylizeConfig: presets, schedules, YAML round trip, overrides and their errors."""

import pytest

from geostyle_lab.config import GuidanceConfig, ScheduleConfig, StylizeConfig, preset
from geostyle_lab.errors import ConfigError
from geostyle_lab.method.objective import cage_weight


def test_paper_schedule_linear_decay_to_one_percent():
    cfg = preset("paper")
    assert (cfg.schedule.coarse_iters, cfg.schedule.iters) == (1800, 3600)
    assert cage_weight(cfg, 0) == pytest.approx(cfg.weights.lambda_cage)
    assert cage_weight(cfg, 900) == pytest.approx(cfg.weights.lambda_cage * (1 - 0.99 * 0.5))
    # λ6(t) → λ6 / 100 at the end of the coarse stage, then off
    assert cage_weight(cfg, 1799) == pytest.approx(cfg.weights.lambda_cage * (1 - 0.99 * 1799 / 1800))
    assert cage_weight(cfg, 1800) == 0.0
    assert cfg.schedule.stage(1799) == "coarse" and cfg.schedule.stage(1800) == "fine"


def test_official_schedule_overlaps_and_constant_variant():
    cfg = preset("official")
    assert cfg.schedule.kind == "official" and cfg.schedule.cage_end == 1000
    assert cfg.schedule.stage(999) == "coarse" and cfg.schedule.stage(1000) == "fine"
    const = cfg.override({"cage_decay": "constant"})
    assert cage_weight(const, 0) == cage_weight(const, 999) == const.weights.lambda_cage
    assert cage_weight(const, 1000) == 0.0


def test_official_schedule_linear_decay_over_cage_iters():
    cfg = preset("official").override({"cage_iters": 1000, "lambda_cage": 1000.0})
    assert cage_weight(cfg, 0) == 1000.0
    assert cage_weight(cfg, 500) == pytest.approx(505.0)
    assert cage_weight(cfg, 1000) == 0.0 and cage_weight(cfg, 3599) == 0.0
    assert cage_weight(StylizeConfig(schedule=ScheduleConfig(iters=10, coarse_iters=0)), 0) == 0.0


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
    assert defs == ["method/schedule.py:cage_weight"]


def test_official_defaults_cited():
    cfg = StylizeConfig()
    assert (
        cfg.optim.lr_jacobians == 0.002
        and cfg.weights.lambda_reg == 0.001
        and cfg.guidance.cfg_scale == 100.0
    )
    assert cfg.guidance.grad_clamp == 2.0 and (cfg.guidance.t_min, cfg.guidance.t_max) == (0.02, 0.98)
    assert cfg.weights.lambda_sds == 10.0 and cfg.schedule.views_per_iter == 4 and cfg.render.fov == 30.0


def test_yaml_round_trip(tmp_path):
    cfg = StylizeConfig().override(
        ["lambda_sym=5", "elevation=[0, 40]", "local_parts=1,3", "cage_refit=true"]
    )
    path = tmp_path / "c.yaml"
    cfg.to_yaml(path)
    back = StylizeConfig.from_yaml(path)
    assert back == cfg
    assert (
        back.render.elevation == (0.0, 40.0)
        and back.cages.local_parts == [1, 3]
        and back.cages.cage_refit is True
    )


def test_yaml_with_preset_key(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("preset: official\nlambda_cage: 2000\n")
    cfg = StylizeConfig.from_yaml(path)
    assert cfg.schedule.kind == "official" and cfg.weights.lambda_cage == 2000.0


def test_text_condition_replaces_sculpture():
    assert GuidanceConfig(text_condition="giraffe").full_prompt == "A TOK style giraffe"
    assert StylizeConfig().guidance.full_prompt == "A TOK style sculpture"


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
        cfg = StylizeConfig(guidance=GuidanceConfig(prompt=prompt, text_condition=cond))
        assert cfg.guidance.full_prompt == style_prompt(cond, prompt)


@pytest.mark.parametrize(
    "item, match",
    [
        ("foo=1", "unknown config key 'foo'"),
        ("iters=abc", "iters='abc'"),
        ("schedule=weird", "schedule"),
        ("iters=0", "greater than or equal to 1"),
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


# --- typed sections, short keys and paths ------------------------------------------------------
DATA = __import__("pathlib").Path(__file__).parents[1] / "data"


def test_config_yaml_written_before_sections_still_loads():
    """A flat config.yaml of the earlier layout loads to the same settings, and its flat view is
    the file's mapping itself, so run identities (checkpoint hashes, batch digests) are unchanged."""
    import yaml

    path = DATA / "config_flat_v0.yaml"
    cfg = StylizeConfig.from_yaml(path)
    # (the file predates normal_floor, symmetry_loss_kind, symmetry_unchecked and reference_edges,
    # which the cpu preset sets now: unit normals, the paper's symmetry loss, unchecked planes kept
    # and the references' own edges then, and the preset's learning rate of that time; it also
    # predates lr_jacobians_fine and frame_softness_fine: one optimizer, one frame gradient; and
    # the preset's 0.5 px edges and SDS blur of that time, which the file records)
    expected = preset("cpu").override({"seed": 3, "symmetry": "off", "local_parts": [1, 2],
                                       "extra": {"note": "v0"}, "normal_floor": 0.0,
                                       "lr_jacobians": 0.005,
                                       "symmetry_loss_kind": "paper", "symmetry_unchecked": "keep",
                                       "reference_edges": "image",
                                       "lr_jacobians_fine": None, "frame_softness_fine": None,
                                       "jacobian_smoothing": 10.0, "sigma": 0.5, "sds_blur": [0.1, 0.02],
                                           "num_parts": 1, "iters": 300, "resolution": 64,
                                           "reference_resolution": 64})
    assert cfg == expected
    flat, written = cfg.flat_dict(), yaml.safe_load(path.read_text())
    assert {k: flat[k] for k in written} == written
    # keys added since are at their defaults, and left out of the run identity while they are
    from geostyle_lab.run.checkpoints import ADDED_FIELDS, run_identity

    assert set(flat) - set(written) == set(ADDED_FIELDS)
    assert all(flat[k] == v for k, v in ADDED_FIELDS.items())
    mesh = __import__("geostyle_lab.geometry.samples", fromlist=["x"]).load_sample("table").mesh
    assert set(run_identity(cfg, mesh)["config"]) == (set(written) | {"cage_end"}) - {
        "iters", "checkpoint_every", "preview_every", "turntable_frames", "extra"}
    assert "normal_floor" in run_identity(cfg.override({"normal_floor": 0.05}), mesh)["config"]
    assert cfg.symmetry.mode == "off" and cfg.cages.local_parts == [1, 2] and cfg.run.seed == 3


def test_sections_round_trip_and_mixed_keys(tmp_path):
    cfg = preset("cpu").override(["cages.aux_render=surface", "lr_cage=0.02", "guidance=reference",
                                  "render.elevation=[5, 25]"])
    assert cfg.cages.aux_render == "surface" and cfg.optim.lr_cage == 0.02
    assert cfg.guidance.backend == "reference" and cfg.render.elevation == (5.0, 25.0)
    text = cfg.to_yaml(tmp_path / "c.yaml")
    assert text.startswith("schedule:\n  kind: paper\n")  # sections, in order
    assert StylizeConfig.from_yaml(tmp_path / "c.yaml") == cfg
    # a file may mix sections and short keys, on top of a preset
    (tmp_path / "m.yaml").write_text("preset: cpu\ncages:\n  aux_render: spheres\nlambda_sym: 2\n")
    mixed = StylizeConfig.from_yaml(tmp_path / "m.yaml")
    assert mixed.cages.aux_render == "spheres" and mixed.weights.lambda_sym == 2.0
    assert mixed.optim.spike_clip == preset("cpu").optim.spike_clip


def test_short_keys_and_paths_name_one_field_each():
    from geostyle_lab.config import KEYS, SECTIONS, key_path, short_key

    cfg = preset("official")
    for key, path in KEYS.items():
        assert key_path(key) == key_path(path) == path and short_key(path) == key
        assert cfg.get(key) == cfg.get(path)
    assert len(set(KEYS.values())) == len(KEYS) == sum(len(__import__("dataclasses").fields(c))
                                                      for c in SECTIONS.values())
    assert cfg.get("schedule") == cfg.schedule.kind == "official"


def test_unknown_key_and_old_attribute_say_where_to_look():
    from geostyle_lab.config import key_path

    with pytest.raises(ConfigError, match=r"unknown config key 'lamda_cage' \(did you mean lambda_cage"):
        key_path("lamda_cage", source="--set")
    with pytest.raises(ConfigError, match="cages.bogus"):
        StylizeConfig().override({"cages.bogus": 1})
    with pytest.raises(AttributeError, match=r"it is cfg\.weights\.lambda_cage"):
        _ = StylizeConfig().lambda_cage


def test_a_refusal_names_its_source_and_section():
    refused = r"^job\.yaml render\.sigma=-1: must be greater than or equal to 0$"
    with pytest.raises(ConfigError, match=refused):
        StylizeConfig().override({"sigma": -1}, source="job.yaml")
    with pytest.raises(ConfigError, match=r"^config cages\.aux_render='points'"):
        StylizeConfig(cages={"aux_render": "points"})
    # a failed override leaves the original untouched (configs are values)
    cfg = StylizeConfig()
    with pytest.raises(ConfigError):
        cfg.override({"lr_cage": 0.5, "iters": 0})
    assert cfg == StylizeConfig()


def test_paper_and_official_presets_use_the_official_sds_scale():
    for name in ("paper", "official"):
        cfg = preset(name)
        assert cfg.guidance.sds_reduction == "batch_mean" and cfg.weights.lambda_aux_sds == 1.0
        assert cfg.weights.lambda_sds == 10.0
    cpu = preset("cpu")  # the cpu preset keeps its own scale
    assert cpu.guidance.sds_reduction == "mean" and cpu.weights.lambda_aux_sds == 10.0


def test_one_rule_per_value_the_sections_accept_what_the_components_document():
    """sigma=0 is the renderer's hard render and t_min == t_max one noise level: the config
    sections, the only validators of these values, accept both."""
    from geostyle_lab.guidance.sds import SDSConfig, timestep_range
    from geostyle_lab.render import Renderer

    cfg = StylizeConfig().override({"sigma": 0.0, "t_min": 0.5, "t_max": 0.5})
    assert Renderer.from_config(cfg.render).hard
    assert timestep_range(SDSConfig.from_config(cfg.guidance)) == (500, 500)

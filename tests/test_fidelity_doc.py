"""docs/fidelity.md, geostyle_lab.fidelity and the presets agree, row by row."""

from __future__ import annotations

from pathlib import Path

import pytest

from geostyle_lab.config import key_path, preset, training_recipe
from geostyle_lab.fidelity import MECHANICS, PRESET_COLUMNS, RECIPE_COLUMNS, RECIPES, markdown

DOC = Path(__file__).resolve().parents[1] / "docs" / "fidelity.md"


@pytest.mark.parametrize("row", MECHANICS, ids=lambda r: r.key)
def test_every_preset_has_the_value_of_its_row(row):
    for name in PRESET_COLUMNS:
        value = preset(name).get(row.key)
        expected = row.values[name]
        assert value == expected, f"{name}: {row.key} = {value!r}, the table says {expected!r}"


@pytest.mark.parametrize("row", RECIPES, ids=lambda r: r.key)
def test_every_recipe_has_the_value_of_its_row(row):
    for name in RECIPE_COLUMNS:
        assert getattr(training_recipe(name), row.key) == row.values[name]


def test_every_difference_between_paper_and_official_is_a_row():
    paper, official = preset("paper").flat_dict(), preset("official").flat_dict()
    keys = {row.key for row in MECHANICS}
    differ = {key_path(k) for k in paper if paper[k] != official[k]}
    assert differ and differ <= keys, f"not in the fidelity table: {sorted(differ - keys)}"


def test_rows_are_unique_and_keys_exist():
    keys = [row.key for row in MECHANICS]
    assert len(keys) == len(set(keys))
    for key in keys:
        preset("paper").get(key)  # raises ConfigError for an unknown key


def test_the_document_is_the_table():
    assert DOC.read_text(encoding="utf-8") == markdown(), (
        "docs/fidelity.md is stale: python -m geostyle_lab.fidelity > docs/fidelity.md")

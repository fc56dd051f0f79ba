"""Shape checks raise one exception type: ShapeError (a GeoStyleError and a ValueError)."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import torch

import geostyle_lab
from geostyle_lab.errors import GeoStyleError, ShapeError


def _raises(tree):
    for node in ast.walk(tree):
        if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call) and node.exc.args:
            msg = node.exc.args[0]
            text = "".join(
                p.value for p in (msg.values if isinstance(msg, ast.JoinedStr) else [msg])
                if isinstance(p, ast.Constant) and isinstance(p.value, str)
            )
            yield node, getattr(node.exc.func, "id", getattr(node.exc.func, "attr", "?")), text


def test_every_shape_check_raises_shape_error():
    root = Path(geostyle_lab.__file__).parent
    wrong = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        for node, kind, text in _raises(ast.parse(path.read_text(encoding="utf-8"))):
            if " must be (" in f" {text}" and kind != "ShapeError":
                wrong.append(f"{rel}:{node.lineno} {kind}: {text[:60]}")
    assert wrong == []


def test_shape_error_is_a_value_error_and_a_kit_error():
    assert issubclass(ShapeError, ValueError) and issubclass(ShapeError, GeoStyleError)


@pytest.mark.parametrize(
    "call",
    [
        lambda: __import__("geostyle_lab.geometry.mesh", fromlist=["x"]).face_normals(
            np.zeros((4, 2)), [[0, 1, 2]]
        ),
        lambda: __import__("geostyle_lab.geometry.deform", fromlist=["x"]).laplacian(
            np.zeros((3, 3)), [[0, 1, 2, 0]]
        ),
        lambda: __import__("geostyle_lab.guidance.base", fromlist=["x"]).check_images(
            torch.zeros(1, 4, 8, 8)),
        lambda: __import__("geostyle_lab.render", fromlist=["x"]).rasterize(
            torch.zeros(1, 3, 3), torch.zeros(1, 4, dtype=torch.int64), 8, 8),
    ],
    ids=["mesh", "deform", "guidance", "render"],
)
def test_entry_points_raise_shape_error(call):
    with pytest.raises(ShapeError, match=r"must be \("):
        call()

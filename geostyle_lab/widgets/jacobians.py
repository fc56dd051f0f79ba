"""Jacobians edited by hand (notebooks/03_jacobian_deformer.ipynb)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.deform import JacobianField
from geostyle_lab.widgets.figures import _numpy
from geostyle_lab.widgets.panels import Panel, import_ipywidgets, slider
from geostyle_lab.widgets.views import MeshItem, show_mesh

MATRIX_KEYS = tuple(f"J{r}{c}" for r in range(3) for c in range(3))


def matrix_from_values(values: Mapping[str, float], prefix: str = "J") -> np.ndarray:
    """The 3×3 matrix of slider values ``J00 … J22`` (row, column)."""
    return np.array([[float(values[f"{prefix}{r}{c}"]) for c in range(3)] for r in range(3)])


def matrix_sliders(prefix: str = "J", lo: float = -1.5, hi: float = 2.5) -> dict[str, Any]:
    """Nine sliders ``J00 … J22`` at the identity."""
    return {
        f"{prefix}{r}{c}": slider(1.0 if r == c else 0.0, lo, hi, step=0.05, description=f"{prefix}[{r},{c}]")
        for r in range(3)
        for c in range(3)
    }


class JacobianEditor:
    """A :class:`~geostyle_lab.geometry.deform.JacobianField` on a mesh with one matrix set on a region.

    ``deform(matrix, region)`` sets ``J_f = matrix`` on the region's faces (all faces, or one
    part of ``face_labels``), the identity elsewhere, and returns the Poisson-solved vertices
    ``(V, 3)`` float64. The solver is factored once, in the constructor.
    """

    def __init__(self, vertices, faces, face_labels=None, part_names: Sequence[str] | None = None):
        self.vertices0 = _numpy(vertices, np.float64)
        self.faces = _numpy(faces, np.int64)
        self.face_labels = None if face_labels is None else _numpy(face_labels, np.int64)
        labels = [] if self.face_labels is None else sorted(set(self.face_labels.tolist()))
        names = list(part_names) if part_names is not None else [f"part {i}" for i in labels]
        self.regions = {"all": None, **{names[i]: i for i in labels}}
        self.field = JacobianField((self.vertices0, self.faces), dtype=torch.float64)

    def region_mask(self, region: str) -> np.ndarray:
        """(F,) bool faces of ``region`` (``"all"`` or a part name)."""
        if region not in self.regions:
            raise ConfigError(f"unknown region {region!r}; expected one of {', '.join(self.regions)}")
        label = self.regions[region]
        if label is None:
            return np.ones(len(self.faces), dtype=bool)
        return self.face_labels == label

    @torch.no_grad()
    def deform(self, matrix, region: str = "all") -> np.ndarray:
        mask = torch.as_tensor(self.region_mask(region))
        jac = torch.eye(3, dtype=torch.float64).repeat(len(self.faces), 1, 1)
        jac[mask] = torch.as_tensor(np.asarray(matrix, np.float64))
        self.field.jacobians.copy_(jac)
        return self.field.vertices().numpy()


def jacobian_panel(editor: JacobianEditor, *, auto: bool = True, window_size=(360, 300)) -> Panel:
    """Nine sliders for a Jacobian and a region picker; each change re-solves the Poisson system."""
    w = import_ipywidgets()

    sliders = matrix_sliders()
    region = w.Dropdown(options=list(editor.regions), value="all", description="region")

    def action(values):
        matrix = matrix_from_values(values)
        verts = editor.deform(matrix, values["region"])
        return {"vertices": verts, "matrix": matrix, "region": values["region"]}

    def picture(result):
        mask = editor.region_mask(result["region"]).astype(float)
        return show_mesh(
            MeshItem(result["vertices"], editor.faces, scalars=mask, cmap="coolwarm", clim=(0.0, 1.0)),
            window_size=window_size,
            display=False,
        )

    def show(result):
        det = float(np.linalg.det(result["matrix"]))
        ext = np.ptp(result["vertices"], axis=0)
        return f"det J = {det:.3g}   bbox extents x, y, z = {ext[0]:.3f}, {ext[1]:.3f}, {ext[2]:.3f}"

    return Panel(
        "Jacobian of a region",
        action,
        sliders=sliders,
        controls={"region": region},
        show=show,
        picture=picture,
        auto=auto,
    )

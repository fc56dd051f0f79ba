"""Symmetry: a bump that breaks it, planes found, a symmetrizing loop (notebooks/05_symmetry.ipynb)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from geostyle_lab.geometry.symmetry import MODES, detect_symmetry, symmetry_loss
from geostyle_lab.widgets.figures import _numpy
from geostyle_lab.widgets.panels import Panel, import_ipywidgets, slider
from geostyle_lab.widgets.views import MeshItem, show_mesh


def asymmetric_bump(vertices, amplitude: float, normal=(1.0, 0.0, 0.0), width: float = 0.35) -> np.ndarray:
    """``vertices (V, 3)`` with a smooth bump on the positive side of the plane ``normal · x = 0``.

    The vertices with ``normal · x > 0`` move by ``amplitude · exp(-|x - c|² / width²)`` along the
    normal, ``c`` the farthest vertex on that side: a deterministic break of the mirror symmetry.
    """
    v = _numpy(vertices, np.float64)
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    side = v @ n
    c = v[int(np.argmax(side))]
    weight = np.exp(-np.sum((v - c) ** 2, axis=1) / width**2) * (side > 0)
    return v + amplitude * weight[:, None] * n


def symmetrize(vertices, pairs, *, steps: int = 50, lr: float = 0.01) -> tuple[np.ndarray, list[dict]]:
    """Adam on the vertices minimizing L_sym alone (a demo of its gradient); returns (vertices, history)."""

    v = torch.tensor(_numpy(vertices, np.float64), requires_grad=True)
    opt = torch.optim.Adam([v], lr=lr)
    history = []
    for it in range(steps):
        terms = symmetry_loss(v, pairs)
        history.append({"iteration": it, **{k: float(t.detach()) for k, t in terms.items()}})
        opt.zero_grad()
        terms["sym"].backward()
        opt.step()
    return v.detach().numpy(), history


def symmetry_panel(samples: Mapping[str, Any], *, window_size=(360, 300), auto: bool = True) -> Panel:
    """Detect mirror planes of a sample after an asymmetric bump; show the pairs of the best plane.

    ``samples``: name -> :class:`~geostyle_lab.geometry.samples.Sample`. Controls: the sample, the bump
    amplitude, the acceptance rule (``mode``) and the pair tolerance τ1; each change re-detects
    (``auto``). Choosing a rule resets τ1 to the rule's value.
    """
    w = import_ipywidgets()

    controls = {
        "sample": w.Dropdown(options=list(samples), description="sample"),
        "mode": w.Dropdown(options=list(MODES), value="tolerant", description="mode"),
    }
    sliders = {
        "bump": slider(0.0, 0.0, 0.2, step=0.005, description="bump amplitude"),
        "pair_tol": slider(0.02, 0.001, 0.1, log=True, description="τ1 pair tolerance"),
    }

    panel: Panel

    def mode_default(change):  # a new rule set starts from its own tolerance (one detection, not two)
        with panel.hold():
            sliders["pair_tol"].value = MODES[change["new"]]["pair_tol"]

    controls["mode"].observe(mode_default, names="value")

    def action(values):
        s = samples[values["sample"]]
        verts = asymmetric_bump(s.mesh.vertices, values["bump"])
        planes = detect_symmetry(verts, mode=values["mode"], pair_tol=values["pair_tol"])
        return {"vertices": verts, "faces": s.mesh.faces, "planes": planes}

    def show(result):
        if not result["planes"]:
            return "no symmetry plane accepted"
        return "\n".join(
            f"plane {i}: n = {np.round(p.normal, 3).tolist()}, pairs = {len(p.pairs)}, score = {p.score:.3f}"
            for i, p in enumerate(result["planes"])
        )

    def picture(result):
        pts = None
        if result["planes"]:
            pairs = result["planes"][0].pairs
            pick = pairs[:: max(len(pairs) // 60, 1)]
            pts = result["vertices"][pick.ravel()]
        return show_mesh(
            MeshItem(result["vertices"], result["faces"], points=pts), window_size=window_size, display=False
        )

    panel = Panel(
        "Symmetry detection",
        action,
        sliders=sliders,
        controls=controls,
        show=show,
        picture=picture,
        auto=auto,
    )
    return panel


def planes_found(sample, bump: float, mode: str = "tolerant", pair_tol: float | None = None) -> int:
    """How many mirror planes ``detect_symmetry`` accepts on ``sample`` after :func:`asymmetric_bump`.

    ``pair_tol`` default: the rule's own τ1 (:data:`geostyle_lab.geometry.symmetry.MODES`).
    """

    verts = asymmetric_bump(sample.mesh.vertices, bump)
    return len(detect_symmetry(verts, mode=mode, pair_tol=pair_tol))

"""Symmetry: a bump that breaks it, planes found, a symmetrizing loop, and stylizations with and
without the symmetry losses toward references that pull one side (notebooks/05_symmetry.ipynb)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from geostyle_lab.geometry.mesh import Mesh
from geostyle_lab.geometry.parts import face_to_vertex_labels
from geostyle_lab.geometry.samples import load_sample
from geostyle_lab.geometry.symmetry import MODES, detect_symmetry, reflect_points, symmetry_loss
from geostyle_lab.guidance.build import build_guidance, guidance_inputs
from geostyle_lab.guidance.references_io import render_references
from geostyle_lab.widgets.figures import _numpy
from geostyle_lab.widgets.panels import Panel, import_ipywidgets, slider, toggle
from geostyle_lab.widgets.stylize import (
    LAMBDAS,
    DemoSetup,
    RunOutput,
    config_from_values,
    notebook_config,
    run_ablations,
    run_stylizer,
    target_measures,
)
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


# --- stylization with and without the symmetry losses -------------------------------------------

ASYMMETRY_CLIM = (0.0, 0.04)
"""Colour range of the asymmetry heat maps (mirror-pair distance, bounding-box diagonals)."""


def lengthen_part(sample, part: str, factor: float) -> np.ndarray:
    """The vertices ``(V, 3)`` of ``sample`` with one part stretched ``factor`` times along its
    principal axis, from its end nearest the centroid of the rest (an arm from the shoulder).

    A known affine map of one part: its mirror part is left as it is, so the result is not
    mirror-symmetric. The part's vertices are those whose faces are mostly of that part.
    """
    v = np.asarray(sample.mesh.vertices, np.float64)
    labels = face_to_vertex_labels(sample.mesh.faces, sample.face_labels, len(v))
    sel = labels == sample.part_names.index(part)
    x = v[sel]
    centre = x.mean(0)
    axis = np.linalg.svd(x - centre, full_matrices=False)[2][0]
    if np.dot(v[~sel].mean(0) - centre, axis) > 0:  # the axis points away from the rest
        axis = -axis
    t = (x - centre) @ axis
    out = v.copy()
    out[sel] = x + ((factor - 1.0) * (t - t.min()))[:, None] * axis
    return out


def one_sided_setup(
    cfg=None, *, source: str = "humanoid", part: str = "arm_right", factor: float = 1.6, ref_views: int = 8
) -> DemoSetup:
    """A stylization whose references pull one side only: ``source`` toward references rendered
    from the same sample with ``part`` lengthened (:func:`lengthen_part`); its mirror part stays.

    The setup's ``style`` is the source sample with the one-sided mesh (the known target of
    :func:`~geostyle_lab.widgets.target_measures`). ``cfg`` default: the notebook config with
    ``symmetry="on"``: the source's planes are kept whatever the references show (the paper's
    rule; the kit's ``auto`` with ``symmetry_reference_iou`` would check them against the
    references first).
    """
    cfg = notebook_config(symmetry="on") if cfg is None else cfg
    src = load_sample(source)
    target = Mesh(vertices=lengthen_part(src, part, factor), faces=np.asarray(src.mesh.faces).copy())
    style = dataclasses.replace(src, name=f"{source}, {part} x{factor:g}", mesh=target)
    refs = render_references(
        target, n_views=ref_views, resolution=128,
        distance=float(cfg.render.distance), fov=float(cfg.render.fov),
    )
    guidance = build_guidance(**guidance_inputs(cfg), mesh=src.mesh, references=refs)
    return DemoSetup(src, style, refs, cfg, guidance)


def pair_asymmetry(vertices, pairs) -> np.ndarray:
    """``(P,)``: for each mirror pair ``(i, j)``, the distance from ``v_j`` to the mirror image of
    ``v_i``, in units of the bounding-box diagonal (0 for a mirror-symmetric mesh).

    The plane is fitted as the symmetry loss fits it (docs/method.md §7), through the mean of the
    pair midpoints and normal to their direction of least spread, then refitted to the half of the
    midpoints nearest it: a part that moved to one side would otherwise tilt the plane and make
    the rest of the mesh look asymmetric too.
    """
    v = _numpy(vertices, np.float64)
    p = np.asarray(pairs, np.int64)
    mid = 0.5 * (v[p[:, 0]] + v[p[:, 1]])
    point = mid.mean(0)
    normal = np.linalg.svd(mid - point, full_matrices=False)[2][-1]
    off = np.abs((mid - point) @ normal)
    near = mid[off <= np.median(off)]
    point = near.mean(0)
    normal = np.linalg.svd(near - point, full_matrices=False)[2][-1]
    mirrored = reflect_points(v[p[:, 0]], normal, point)
    diag = max(float(np.linalg.norm(v.max(0) - v.min(0))), 1e-12)
    return np.linalg.norm(mirrored - v[p[:, 1]], axis=1) / diag


def vertex_asymmetry(vertices, pairs) -> np.ndarray:
    """``(V,)``: :func:`pair_asymmetry` on both vertices of each pair (0 for unpaired vertices)."""
    v = _numpy(vertices, np.float64)
    p = np.asarray(pairs, np.int64)
    d = pair_asymmetry(v, p)
    out = np.zeros(len(v))
    np.maximum.at(out, p[:, 0], d)
    np.maximum.at(out, p[:, 1], d)
    return out


def mirror_asymmetry(vertices, pairs) -> dict[str, float]:
    """Mean and max of :func:`pair_asymmetry` (bounding-box diagonals)."""
    d = pair_asymmetry(vertices, pairs)
    return {"mean": float(d.mean()), "max": float(d.max())}


def source_pairs(setup: DemoSetup):
    """The mirror pairs of the best plane of the source, as the stylizer detects them."""
    return detect_symmetry(setup.source.mesh.vertices, mode=setup.cfg.symmetry.symmetry_rule)[0].pairs


SYMMETRY_RUNS = {"with symmetry losses": {"symmetry": True}, "without": {"symmetry": False}}
"""The two runs of 05: panel values for :func:`~geostyle_lab.widgets.config_from_values`."""


def symmetry_runs(setup: DemoSetup, *, progress=True) -> dict[str, RunOutput]:
    """The stylization of ``setup`` with and without the symmetry losses (λ2, λ5), same seed and views."""
    return run_ablations(setup, SYMMETRY_RUNS, progress=progress)


def asymmetry_items(setup: DemoSetup, runs: Mapping[str, RunOutput], pairs=None) -> list[MeshItem]:
    """The 3D-view items of 05: the references' shape (grey), then each run's result coloured by
    :func:`vertex_asymmetry` (pale = mirror-symmetric, red = ``ASYMMETRY_CLIM[1]`` or more)."""
    pairs = source_pairs(setup) if pairs is None else pairs
    faces = np.asarray(setup.source.mesh.faces)
    items = [MeshItem(setup.style.mesh.vertices, faces, title="references' shape")]
    for name, r in runs.items():
        a = mirror_asymmetry(r.vertices, pairs)
        items.append(
            MeshItem(r.vertices, faces, scalars=vertex_asymmetry(r.vertices, pairs), cmap="YlOrRd",
                     clim=ASYMMETRY_CLIM, title=f"{name}: mean {a['mean']:.4f}")
        )
    return items


def symmetry_run_panel(setup: DemoSetup, *, window_size=(300, 300)) -> Panel:
    """A toggle for the symmetry losses, a slider for λ5 and Run: stylizes ``setup``
    (:func:`run_stylizer`); the picture is the references' shape beside the result coloured by its
    mirror asymmetry, the status the mean and max mirror-pair distance and the Chamfer ratio to
    the target."""
    pairs = source_pairs(setup)
    toggles = {"symmetry": toggle(setup.cfg.symmetry.mode != "off", "symmetry losses (λ2, λ5)")}
    label, lo, hi = LAMBDAS["lambda_sym"]
    sliders = {"lambda_sym": slider(setup.cfg.get("lambda_sym"), lo, hi, log=True, description=label)}
    panel: Panel

    def action(values):
        return run_stylizer(setup.with_config(config_from_values(setup.cfg, values)), progress=panel.progress)

    def show(result: RunOutput) -> str:
        a = mirror_asymmetry(result.vertices, pairs)
        m = target_measures(setup, result)
        on = result.stylizer.cfg.symmetry.mode != "off"
        return (
            f"symmetry losses {'on' if on else 'off'}: mirror-pair distance mean {a['mean']:.4f}, "
            f"max {a['max']:.3f} (bounding-box diagonals); Chamfer ratio to the references' shape "
            f"{m['chamfer_ratio']:.2f}"
        )

    def picture(result: RunOutput) -> np.ndarray:
        on = result.stylizer.cfg.symmetry.mode != "off"
        name = "with symmetry losses" if on else "without"
        items = asymmetry_items(setup, {name: result}, pairs)
        return show_mesh(*items, window_size=window_size, display=False)

    panel = Panel(
        "Stylization and symmetry", action, sliders=sliders, toggles=toggles, show=show, picture=picture
    )
    return panel

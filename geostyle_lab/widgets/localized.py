"""Localized deformation in a notebook: the part picker, and how far the mesh moved outside the
picked parts with and without localization (notebooks/08_localized_and_text.ipynb)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from geostyle_lab.geometry.parts import face_to_vertex_labels
from geostyle_lab.widgets.panels import Panel, import_ipywidgets
from geostyle_lab.widgets.stylize import DemoSetup, RunOutput, config_from_values, run_ablations, run_stylizer
from geostyle_lab.widgets.views import MeshItem, show_mesh

DISPLACEMENT_CLIM = (0.0, 0.1)
"""Colour range of the displacement heat maps (bounding-box diagonals of the source)."""


def vertex_displacement(result: RunOutput) -> np.ndarray:
    """``(V,)``: how far each vertex of the result lies from the source, in units of the source's
    bounding-box diagonal (the run's frame is the source's: ``RunOutput.vertices``)."""
    v0 = np.asarray(result.stylizer.mesh.vertices, np.float64)
    diag = max(float(np.linalg.norm(v0.max(0) - v0.min(0))), 1e-12)
    return np.linalg.norm(np.asarray(result.vertices, np.float64) - v0, axis=1) / diag


def outside_mask(setup: DemoSetup, parts: Sequence[int]) -> np.ndarray:
    """``(V,)`` bool: the source's vertices outside the picked ``parts`` (each vertex takes the
    majority part of its faces)."""
    faces = np.asarray(setup.source.mesh.faces)
    num_vertices = len(setup.source.mesh.vertices)
    labels = face_to_vertex_labels(faces, np.asarray(setup.source.face_labels), num_vertices)
    return ~np.isin(labels, list(parts))


def outside_displacement(setup: DemoSetup, result: RunOutput, parts: Sequence[int]) -> dict[str, float]:
    """Mean and max of :func:`vertex_displacement` over the vertices outside ``parts``, and the
    mean inside them (bounding-box diagonals)."""
    d = vertex_displacement(result)
    out = outside_mask(setup, parts)
    return {
        "outside_mean": float(d[out].mean()),
        "outside_max": float(d[out].max()),
        "inside_mean": float(d[~out].mean()) if (~out).any() else 0.0,
    }


def localized_runs(setup: DemoSetup, parts: Sequence[int], *, progress=True) -> dict[str, RunOutput]:
    """The stylization of ``setup`` localized to ``parts`` and not localized, same seed and views."""
    variants = {"localized": {"local_parts": tuple(parts)}, "not localized": {"local_parts": ()}}
    return run_ablations(setup, variants, progress=progress)


def displacement_items(
    setup: DemoSetup, runs: Mapping[str, RunOutput], parts: Sequence[int]
) -> list[MeshItem]:
    """The 3D-view items of 08: the source with the picked parts marked (dark), then each run's
    result coloured by :func:`vertex_displacement` (pale = not moved, red = ``DISPLACEMENT_CLIM[1]``
    or more); each title gives the mean displacement outside the picked parts."""
    faces = np.asarray(setup.source.mesh.faces)
    picked = np.isin(np.asarray(setup.source.face_labels), list(parts)).astype(float)
    names = [setup.source.part_names[p] for p in parts]
    items = [MeshItem(setup.source.mesh.vertices, faces, scalars=picked, cmap="Greys", clim=(-0.5, 1.5),
                      title=f"picked: {', '.join(names) or 'none'}")]
    for name, r in runs.items():
        outside = outside_displacement(setup, r, parts)["outside_mean"]
        items.append(MeshItem(r.vertices, faces, scalars=vertex_displacement(r), cmap="YlOrRd",
                              clim=DISPLACEMENT_CLIM, title=f"{name}: outside {outside:.4f}"))
    return items


def part_picker_panel(setup: DemoSetup, *, window_size=(300, 300)) -> Panel:
    """Pick the parts that may move (localized deformation) and a text condition; Run stylizes.

    The picture: the source with the picked parts marked, beside the result coloured by how far
    each vertex moved (:func:`displacement_items`); the status gives the prompt, the parts that
    changed shape (:func:`moved_parts`) and the displacement outside the picked parts. No part
    picked: the whole mesh may move.
    """
    w = import_ipywidgets()

    names = setup.source.part_names
    controls = {
        "local_parts": w.SelectMultiple(
            options=[(n, i) for i, n in enumerate(names)],
            value=(),
            rows=min(len(names), 8),
            description="parts",
        ),
        "text": w.Text(value="", placeholder="e.g. giraffe", description="text"),
    }
    panel: Panel

    def action(values):
        run_setup = setup.with_config(config_from_values(setup.cfg, values))
        return run_stylizer(run_setup, progress=panel.progress)

    def chosen(result: RunOutput) -> list[int]:
        return list(result.stylizer.cfg.cages.local_parts or [])

    def show(result: RunOutput) -> str:
        cfg = result.stylizer.cfg
        moved = moved_parts(result, names)
        d = outside_displacement(setup, result, chosen(result))
        return (
            f"prompt: {cfg.guidance.full_prompt!r}; local parts {cfg.cages.local_parts}; parts that moved: "
            f"{moved}; displacement outside the picked parts mean {d['outside_mean']:.4f}, "
            f"max {d['outside_max']:.3f} (bounding-box diagonals)"
        )

    def picture(result: RunOutput) -> np.ndarray:
        name = "localized" if chosen(result) else "not localized"
        items = displacement_items(setup, {name: result}, chosen(result))
        return show_mesh(*items, window_size=window_size, display=False)

    panel = Panel("Localized deformation and text", action, controls=controls, show=show, picture=picture)
    return panel
def edge_change_by_part(result: RunOutput, part_names: Sequence[str] | None = None) -> dict[str, float]:
    """Mean relative change of the edge vectors of each part's faces, ``|e' - e| / |e|`` (0 = rigidly kept).

    Faces outside the picked parts of a localized run keep ``J = I``; the Poisson solve still
    spreads a little of the picked parts' change over them (a least-squares fit), so their value
    is small but not exactly 0.
    """
    st = result.stylizer
    v0, v1, f = np.asarray(st.mesh.vertices), result.vertices, np.asarray(st.mesh.faces)
    e0 = v0[f[:, [1, 2, 0]]] - v0[f]
    e1 = v1[f[:, [1, 2, 0]]] - v1[f]
    rel = np.linalg.norm(e1 - e0, axis=2).sum(1) / np.maximum(np.linalg.norm(e0, axis=2).sum(1), 1e-12)
    labels = np.asarray(st.face_labels)
    out = {}
    for p in sorted(set(labels.tolist())):
        out[part_names[p] if part_names is not None else str(p)] = float(rel[labels == p].mean())
    return out


def moved_parts(result: RunOutput, part_names: Sequence[str] | None = None, tol: float = 0.02) -> list[str]:
    """The parts whose edges changed by more than ``tol`` on average (see :func:`edge_change_by_part`)."""
    return [name for name, change in edge_change_by_part(result, part_names).items() if change > tol]

"""Parts and cages moved by hand (notebooks/04_parts_and_cages.ipynb)."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import torch

from geostyle_lab.errors import ConfigError
from geostyle_lab.geometry.cage import Cages, build_aux_mesh, cage_loss, rotation_6d_to_matrix
from geostyle_lab.geometry.deform import JacobianField
from geostyle_lab.geometry.parts import face_to_vertex_labels
from geostyle_lab.widgets.panels import Panel, import_ipywidgets, slider
from geostyle_lab.widgets.views import MeshItem, show_mesh


def box_lines(box) -> tuple[np.ndarray, np.ndarray]:
    """The 8 corners ``(8, 3)`` and 12 edges ``(12, 2)`` of one
    :class:`~geostyle_lab.geometry.cage.OrientedBox`."""
    corners = box.corners().detach().double().cpu().numpy().reshape(8, 3)
    # corner k has bits (k & 1, k >> 1 & 1, k >> 2 & 1) along the box axes: edges flip one bit
    edges = np.array([(k, k | 1 << a) for k in range(8) for a in range(3) if not k >> a & 1], dtype=np.int64)
    return corners, edges


def rotation_y(degrees: float) -> torch.Tensor:
    """(3, 3) rotation about +Y (counter-clockwise seen from +Y)."""
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float64)


def matrix_to_6d(rot: torch.Tensor) -> torch.Tensor:
    """The 6D parameters of ``rot: (3, 3)`` in the layout the kit's :class:`CageTransform` uses."""

    for candidate in (rot[:, :2].T.reshape(6), rot[:2, :].reshape(6)):
        if torch.allclose(rotation_6d_to_matrix(candidate[None].double())[0], rot.double(), atol=1e-9):
            return candidate
    raise ConfigError("cannot express the rotation in the 6D parametrization")


class CageEditor:
    """Auxiliary mesh and part cages of a sample, moved by hand (one part at a time).

    ``move(part, scale, angle, translation)`` sets that part's
    :class:`~geostyle_lab.geometry.cage.CageTransform`
    (uniform scale, rotation about +Y in degrees, translation) and returns the moved sphere
    centres ``(S, 3)``, the transformed boxes and the cage loss of the *source* vertices against
    the moved cages: what the Jacobian step has to pay before it follows the cage.
    """

    def __init__(self, sample, *, num_samples: int = 256, radius: float = 0.03, seed: int = 0):
        self.sample = sample
        self.vertices = torch.as_tensor(sample.mesh.vertices, dtype=torch.float64)
        self.faces = np.asarray(sample.mesh.faces, np.int64)
        self.vertex_labels = torch.as_tensor(
            face_to_vertex_labels(self.faces, sample.face_labels, len(self.vertices)), dtype=torch.long
        )
        self.aux = build_aux_mesh(
            self.vertices, self.vertex_labels, num_samples=num_samples, radius=radius, seed=seed
        )
        self.cages = Cages.fit(self.vertices, self.vertex_labels, sample.num_parts)

    @torch.no_grad()
    def move(self, part: str, scale: float = 1.0, angle: float = 0.0, translation=(0.0, 0.0, 0.0)) -> dict:
        if part not in self.sample.part_names:
            raise ConfigError(f"unknown part {part!r}; expected one of {', '.join(self.sample.part_names)}")
        k = self.sample.part_names.index(part)
        t = self.cages.transform
        t.reset_parameters()
        if t.rotation_kind != "6d":
            raise ConfigError("CageEditor needs the 6D rotation parametrization")
        t.scale[k] = float(scale)
        t.rotation[k] = matrix_to_6d(rotation_y(angle)).to(t.rotation)
        t.translation[k] = torch.as_tensor(translation, dtype=t.translation.dtype)
        centres = self.cages.transform_points(self.aux.centres, self.aux.labels)
        loss = cage_loss(self.vertices, self.vertex_labels, self.cages)
        return {
            "part": part,
            "index": k,
            "centres": centres,
            "boxes": self.cages.transformed_boxes(),
            "cage_loss": float(loss),
        }

    def follow_cage(self, *, steps: int = 30, lr: float = 0.02) -> tuple[np.ndarray, list[float]]:
        """Adam on the Jacobians of a fresh :class:`~geostyle_lab.geometry.deform.JacobianField` minimizing
        L_cage alone against the cages as last moved; returns ``(vertices (V, 3), losses)``."""

        field = JacobianField((self.vertices.numpy(), self.faces), dtype=torch.float64)
        opt = torch.optim.Adam(field.parameters(), lr=lr)
        losses = []
        for _ in range(steps):
            loss = cage_loss(field.vertices(), self.vertex_labels, self.cages)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        with torch.no_grad():
            return field.vertices().numpy(), losses

    def picture(self, result: Mapping, *, window_size=(360, 300)) -> np.ndarray:
        """Source mesh with the edited box (left), moved auxiliary spheres with all boxes (right)."""
        k = result["index"]
        labels = np.asarray(self.sample.face_labels)
        box = box_lines(result["boxes"][k])
        left = MeshItem(
            self.vertices.numpy(),
            self.faces,
            scalars=(labels == k).astype(float),
            cmap="coolwarm",
            clim=(0.0, 1.0),
            lines=[(*box, "black")],
            title="mesh + cage",
        )
        aux_v = self.aux.mesh_vertices(result["centres"]).numpy()
        sphere_labels = np.repeat(self.aux.labels.numpy(), self.aux.template_vertices.shape[0])
        right = MeshItem(
            aux_v,
            self.aux.faces.numpy(),
            scalars=sphere_labels,
            title="aux mesh",
            lines=[(*box_lines(result["boxes"][i]), "gray") for i in range(self.cages.num_parts)],
        )
        return show_mesh(left, right, window_size=window_size, display=False)


def cage_panel(editor: CageEditor, *, auto: bool = True) -> Panel:
    """Part picker, scale, rotation about +Y and translation sliders for one part's cage.

    Each change moves the cage and redraws (``auto``; a move is a few milliseconds plus the picture).
    """
    w = import_ipywidgets()

    controls = {"part": w.Dropdown(options=list(editor.sample.part_names), description="part")}
    sliders = {
        "scale": slider(1.0, 0.5, 2.0, step=0.05, description="scale s"),
        "angle": slider(0.0, -90.0, 90.0, step=5.0, description="rotation about y (deg)"),
        "tx": slider(0.0, -0.5, 0.5, step=0.02, description="T x"),
        "ty": slider(0.0, -0.5, 0.5, step=0.02, description="T y"),
        "tz": slider(0.0, -0.5, 0.5, step=0.02, description="T z"),
    }

    def action(values):
        return editor.move(
            values["part"], values["scale"], values["angle"], (values["tx"], values["ty"], values["tz"])
        )

    return Panel(
        "Cage of one part",
        action,
        sliders=sliders,
        controls=controls,
        show=lambda r: f"cage loss of the source vertices: {r['cage_loss']:.4g}",
        picture=editor.picture,
        auto=auto,
    )

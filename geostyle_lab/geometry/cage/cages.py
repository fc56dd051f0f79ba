"""The cages of a mesh (source boxes, coefficients, transform), the cage loss (docs/method.md §6) and
the attachment loss at part junctions."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from geostyle_lab.errors import ConfigError, PartsError, ShapeError
from geostyle_lab.geometry.cage.boxes import (
    OrientedBox,
    box_coordinates,
    fit_obb,
    fit_part_boxes,
    weights_from_local,
)
from geostyle_lab.geometry.cage.inputs import as_labels, as_points
from geostyle_lab.geometry.cage.transform import CageTransform

__all__ = ["Cages", "attachment_loss", "cage_loss", "part_junctions"]


class Cages(nn.Module):
    """Source part boxes, the source cage coefficients of every vertex, and the part transforms.

    Build with :meth:`fit` (fits the boxes) or from given boxes. Buffers: ``center``,
    ``axes``, ``extents`` (the source boxes), ``labels`` (V,), ``source_local`` (V, 3) (box coordinates
    of the source vertices in their source boxes), ``source_coefficients`` (V, 8) = W^aux (their
    trilinear weights), ``vertex_weights`` (V,) = 1 / (L |C_l|) with L the
    number of non-empty parts. ``transform`` is the :class:`CageTransform` whose parameters the
    coarse step optimizes. See notebooks/04_parts_and_cages.ipynb.
    """

    def __init__(self, boxes: OrientedBox, source_vertices: torch.Tensor, vertex_labels,
                 transform: CageTransform | None = None, *, per_axis_scale: bool = False,
                 rotation: str = "6d", min_extent: float = 0.01,
                 bounds: tuple[float, float, float] | None = None):
        super().__init__()
        verts = as_points(source_vertices).detach()
        self.min_extent = float(min_extent)
        if boxes.center.ndim != 2:
            raise PartsError("Cages need a stack of boxes (L, ...), e.g. from fit_part_boxes")
        num_parts = boxes.center.shape[0]
        labels = as_labels(vertex_labels, verts.shape[0], verts.device)
        if verts.shape[0] and int(labels.max()) >= num_parts:
            raise PartsError(f"vertex_labels go up to {int(labels.max())} but there are {num_parts} boxes")
        boxes = boxes.detach().to(verts.device, verts.dtype)
        gram = boxes.axes @ boxes.axes.transpose(-1, -2)
        if not torch.allclose(gram, torch.eye(3, dtype=gram.dtype, device=gram.device).expand_as(gram),
                              atol=1e-5):
            raise PartsError("cage boxes need orthonormal axes (rows)")
        self.register_buffer("center", boxes.center.clone())
        self.register_buffer("axes", boxes.axes.clone())
        self.register_buffer("extents", boxes.extents.clone())
        self.register_buffer("labels", labels.clone())
        self._source_vertices = verts
        self.register_buffer("source_local", box_coordinates(verts, boxes, labels))
        self.register_buffer("source_coefficients", weights_from_local(self.source_local))
        counts = torch.bincount(labels, minlength=num_parts).to(verts.dtype)
        nonempty = int((counts > 0).sum())
        weight_per_part = torch.where(counts > 0, 1.0 / (max(nonempty, 1) * counts.clamp_min(1)),
                                      torch.zeros_like(counts))
        self.register_buffer("vertex_weights", weight_per_part[labels])
        if transform is None:
            transform = CageTransform(num_parts, per_axis_scale, rotation, bounds=bounds, device=verts.device,
                                      dtype=verts.dtype)
        elif transform.num_parts != num_parts:
            raise PartsError(f"transform has {transform.num_parts} parts, boxes {num_parts}")
        self.transform = transform
        self.root = None  # optional whole-shape cage (see add_root)

    def add_root(self) -> Cages:
        """Add a whole-shape cage: one more bounded transform on the box of all vertices, whose
        linear map multiplies every part's in :meth:`linear_maps` (a kit option: a whole shape
        stretched is one parameter, not the same stretch found separately for every part).
        Uses the options and bounds of the part transforms. Returns ``self``."""
        verts = self._source_vertices
        box = fit_obb(verts, min_extent=self.min_extent)
        self.register_buffer("root_axes", box.axes[None].clone())
        t = self.transform
        self.root = CageTransform(1, True, t.rotation_kind, bounds=t.bounds, device=verts.device,
                                  dtype=verts.dtype)
        return self

    def linear_maps(self) -> torch.Tensor:
        """(L, 3, 3) the linear map of every part's cage, times the whole-shape cage's when there
        is one (:meth:`add_root`); differentiable in the cage parameters."""
        maps = self.transform.linear_maps(self.boxes)
        if self.root is None:
            return maps
        axes = self.root_axes
        root_box = OrientedBox(torch.zeros_like(axes[:, 0]), axes, torch.ones_like(axes[:, 0]))
        return self.root.linear_maps(root_box) @ maps

    @classmethod
    def fit(cls, vertices, vertex_labels, num_parts: int | None = None, *, min_extent: float = 0.01,
            per_axis_scale: bool = False, rotation: str = "6d",
            bounds: tuple[float, float, float] | None = None, device=None, dtype=None) -> Cages:
        """Fit one box per part (:func:`fit_part_boxes`) and build the cages of ``vertices: (V, 3)``
        with identity transforms. Tensors follow ``vertices`` unless ``device`` / ``dtype`` are given
        (numpy in: float64). ``bounds``: see :class:`CageTransform`."""
        verts = as_points(vertices).detach()
        verts = verts.to(device=device or verts.device, dtype=dtype or verts.dtype)
        boxes = fit_part_boxes(verts, vertex_labels, num_parts, min_extent=min_extent)
        return cls(boxes, verts, vertex_labels, per_axis_scale=per_axis_scale, rotation=rotation,
                   min_extent=min_extent, bounds=bounds)

    @classmethod
    def from_config(cls, vertices, vertex_labels, cages, *, device=None, dtype=None) -> Cages:
        """The cages of ``vertices: (V, 3)`` that the config's ``cages`` section
        (:class:`geostyle_lab.config.CageConfig`) describes: ``per_axis_scale``, ``cage_rotation``,
        ``cage_bounds``, and the root cage (``root_cage``, which acts through the glued render or
        the Jacobian-space cage loss only)."""
        fitted = cls.fit(vertices, vertex_labels, per_axis_scale=cages.per_axis_scale,
                         rotation=cages.cage_rotation, bounds=cages.cage_bounds, device=device, dtype=dtype)
        if cages.root_cage:
            if cages.aux_render != "glued" and cages.cage_loss_kind != "jacobian":
                raise ConfigError("root_cage acts through the glued render and the jacobian cage loss "
                                  "(aux_render=glued or cage_loss_kind=jacobian)")
            fitted.add_root()
        return fitted

    def refit(self, vertices, vertex_labels=None) -> Cages:
        """New cages fitted to ``vertices: (V, 3)`` (e.g. the current deformed mesh) with fresh,
        identity transforms, the same options, device and dtype (the official per-iteration refit).
        ``vertex_labels`` default to :attr:`labels`."""
        labels = self.labels if vertex_labels is None else vertex_labels
        verts = as_points(vertices).detach().to(self.center)
        return Cages.fit(verts, labels, self.num_parts, min_extent=self.min_extent,
                         per_axis_scale=self.transform.per_axis_scale, rotation=self.transform.rotation_kind,
                         bounds=self.transform.bounds)

    @property
    def num_parts(self) -> int:
        return int(self.center.shape[0])

    @property
    def boxes(self) -> OrientedBox:
        """The source boxes (stack of L)."""
        return OrientedBox(self.center, self.axes, self.extents)

    def transformed_boxes(self) -> OrientedBox:
        """The boxes after the current part transforms; differentiable in the cage parameters."""
        return self.transform.transform_boxes(self.boxes)

    def transform_points(self, points: torch.Tensor, labels) -> torch.Tensor:
        """Points of parts ``labels`` moved by their cage transforms (e.g. aux sphere centres)."""
        return self.transform.transform_points(points, labels, self.boxes)

    def reset_parameters(self) -> None:
        self.transform.reset_parameters()

    def target_local(self, vertices: torch.Tensor, detach_cage: bool = True) -> torch.Tensor:
        """Box coordinates (V, 3) of ``vertices: (V, 3)`` (in the cages' vertex order) in their parts'
        transformed boxes: 0..1 inside a box, :func:`trilinear_coordinates` are their trilinear weights.

        Uses the closed-form inverse of a box, ``E^-1 = axes^T diag(1 / extents)`` (the axes stay
        orthonormal under the rotations): ``u = p @ E_l^-1 + (1/2 - c_l @ E_l^-1)``, the products with
        all L parts in one (V, 3) x (3, 3L) matmul, each vertex's own part picked by ``gather``.
        """
        boxes = self.transformed_boxes()
        if detach_cage:
            boxes = boxes.detach()
        boxes = boxes.to(vertices.device, vertices.dtype)
        num_parts = boxes.center.shape[0]
        inv = boxes.axes.transpose(-1, -2) / boxes.extents[:, None, :]  # (L, 3, 3)
        offset = 0.5 - (boxes.center[:, None, :] @ inv)[:, 0, :]  # (L, 3)
        proj = (vertices @ inv.permute(1, 0, 2).reshape(3, 3 * num_parts)).view(-1, num_parts, 3)
        index = self.labels[:, None, None].expand(-1, 1, 3)
        return proj.gather(1, index)[:, 0, :] + offset[self.labels]

    def target_coefficients(self, vertices: torch.Tensor, detach_cage: bool = True) -> torch.Tensor:
        """W^tgt: (V, 8) trilinear coordinates of ``vertices`` in their parts' transformed boxes."""
        return weights_from_local(self.target_local(vertices, detach_cage))


def _trilinear_sq_distance(u: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """``||W(u) - W(s)||^2`` per row for box coordinates ``u, s: (N, 3)``, without forming W.

    W is a tensor product of per-axis pairs f(x) = (1 - x, x), so inner products factor per axis:
    ``W(u).W(s) = prod_a B_a`` with ``B_a = (1-u_a)(1-s_a) + u_a s_a``. Writing
    ``W(u).W(u) = prod_a (B_a + alpha_a)`` and ``W(s).W(s) = prod_a (B_a - beta_a)`` with
    ``alpha = d (2u - 1)``, ``beta = d (2s - 1)``, ``d = u - s`` (so ``alpha - beta = 2 d^2``), the
    ``prod B`` terms cancel analytically, leaving only terms of order d^2:
    ``sum_a 2 d_a^2 B_b B_c + sum_c (alpha_a alpha_b + beta_a beta_b) B_c + prod alpha - prod beta``.
    Float32-accurate near zero (the naive ``||W(u)||^2 - 2 W(u).W(s) + ||W(s)||^2`` is not), and about
    half the cost of building the (N, 8) coefficients.
    """
    d = u - s
    b = 1.0 - u - s + 2.0 * u * s
    al = d * (2.0 * u - 1.0)
    be = d * (2.0 * s - 1.0)
    b0, b1, b2 = b.unbind(-1)
    a0, a1, a2 = al.unbind(-1)
    c0, c1, c2 = be.unbind(-1)
    e0, e1, e2 = (2.0 * d.square()).unbind(-1)
    return (e0 * b1 * b2 + e1 * b0 * b2 + e2 * b0 * b1
            + (a0 * a1 + c0 * c1) * b2 + (a0 * a2 + c0 * c2) * b1 + (a1 * a2 + c1 * c2) * b0
            + a0 * a1 * a2 - c0 * c1 * c2)


def cage_loss(vertices: torch.Tensor, parts, cages: Cages, *, detach_cage: bool = True) -> torch.Tensor:
    """Cage loss of docs/method.md §6 for the deformed ``vertices: (V, 3)`` with part labels ``parts: (V,)``.

    ``L = (1/L) sum_l (1/|C_l|) sum_{i in C_l} ||W_i^aux - W_i^tgt||^2`` with W^aux =
    ``cages.source_coefficients`` and W^tgt the trilinear coordinates of the deformed vertex in its
    part's transformed box. Zero when every vertex follows its part's cage transform; gradients reach
    the vertices, and the cage parameters unless ``detach_cage`` (default True: the paper's Jacobian
    step treats the cages as fixed). ``parts`` must be the labels the cages were built with (``None``:
    use ``cages.labels``). See notebooks/04_parts_and_cages.ipynb.
    """
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ShapeError(f"vertices must be (V, 3), got {tuple(vertices.shape)}")
    if vertices.shape[0] != cages.labels.shape[0]:
        raise ShapeError(f"vertices have {vertices.shape[0]} rows but the cages {cages.labels.shape[0]}")
    if parts is not None and parts is not cages.labels:
        labels = as_labels(parts, vertices.shape[0], cages.labels.device, "parts")
        if not torch.equal(labels, cages.labels):
            raise PartsError("parts differ from the labels the cages were built with")
    local = cages.target_local(vertices, detach_cage)
    per_vertex = _trilinear_sq_distance(local, cages.source_local.to(local))  # ||W^tgt - W^aux||^2
    return (per_vertex * cages.vertex_weights.to(local)).sum()


def part_junctions(vertices, faces, vertex_labels) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where adjacent parts meet: the midpoints of the mesh edges whose two vertices have different
    part labels.

    ``vertices: (V, 3)``, ``faces: (F, 3)``, ``vertex_labels: (V,)``. Returns ``points: (J, 3)`` (same
    dtype and device as ``vertices`` when a tensor, else float64), and the two parts ``a, b: (J,)``
    long of each junction edge (``a < b``), each undirected edge once. Empty when the parts never
    touch (e.g. one part per connected component).
    """
    verts = as_points(vertices).detach()
    f = torch.as_tensor(np.asarray(faces if not torch.is_tensor(faces) else faces.cpu()), dtype=torch.long)
    labels = as_labels(vertex_labels, verts.shape[0], torch.device("cpu"))
    edges = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).sort(dim=1).values.unique(dim=0)
    la, lb = labels[edges[:, 0]], labels[edges[:, 1]]
    cut = (la != lb) & (la >= 0) & (lb >= 0)
    edges, la, lb = edges[cut].to(verts.device), la[cut].to(verts.device), lb[cut].to(verts.device)
    points = 0.5 * (verts[edges[:, 0]] + verts[edges[:, 1]])
    return points, torch.minimum(la, lb), torch.maximum(la, lb)


def attachment_loss(
    cages: Cages, points: torch.Tensor, part_a: torch.Tensor, part_b: torch.Tensor
) -> torch.Tensor:
    """How far adjacent part cages pull apart where their parts meet (a kit term, not the paper's).

    ``L_attach = mean_j ||A_a(p_j) - A_b(p_j)||^2 / d^2`` over the junction points ``p_j`` of
    :func:`part_junctions`, with ``A_l`` the cage transform of part ``l`` and ``d`` the cages' mean box
    diagonal, so the term is scale-free. Zero when the two transforms agree on every junction (the
    parts stay attached: a leg may stretch, but its top stays under the table top). Differentiable
    in the cage parameters; 0 (still in the graph) without junctions.
    """
    if points.shape[0] == 0:
        return cages.transform.translation.sum() * 0.0
    a = cages.transform_points(points, part_a)
    b = cages.transform_points(points, part_b)
    diag2 = cages.extents.square().sum(-1).mean().clamp_min(1e-12)
    return (a - b).square().sum(-1).mean() / diag2

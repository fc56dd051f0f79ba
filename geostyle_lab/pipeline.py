"""The coarse-to-fine stylization loop (docs/method.md §8) and its outputs.

:class:`Stylizer` holds the state of one run — the Jacobian field, the auxiliary sphere mesh and
its part cages, the optimizers, the random generator — and advances it one iteration at a time
with :meth:`Stylizer.step`, so that notebooks can step through the stages. :func:`stylize` runs a
whole job into an output folder (checkpoints, resume, pictures, metrics), as ``geostyle stylize``.

One iteration, with 4 random views (the paper's schedule; the official one differs only in
which iterations run the coarse terms, see :class:`geostyle_lab.config.StylizeConfig`)::

    coarse:  cages  <- Adam(  λ1 SDS(render(aux mesh))  + λ2 L_sym(sphere centres) )
             J      <- Adam(  λ3 SDS(render(mesh)) + λ4 L_reg + λ5 L_sym + λ6(t) L_cage )
    fine:    J      <- Adam(  λ3 SDS(render(mesh)) + λ4 L_reg + λ5 L_sym )

A non-finite loss or gradient skips the optimizer step and is logged. See
notebooks/06_coarse_to_fine.ipynb.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import json
import math
import os
import re
import shutil
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from geostyle_lab import objective, viz
from geostyle_lab.config import RenderConfig, StylizeConfig
from geostyle_lab.errors import (
    ConfigError,
    GeoStyleError,
    OutputError,
    PartsError,
    ShapeError,
    describe_write_error,
    write_guard,
)
from geostyle_lab.geometry.cage import Cages, build_aux_mesh, part_junctions
from geostyle_lab.geometry.deform import make_deformer
from geostyle_lab.geometry.deform.smoothing import FaceSmoother
from geostyle_lab.geometry.io import load_mesh, save_mesh
from geostyle_lab.geometry.mesh import Mesh, Normalization, normalize
from geostyle_lab.geometry.obb_refit import RefitBoxes, box_weights, refit_boxes, refit_cage_loss
from geostyle_lab.geometry.parts import (
    auto_parts,
    face_to_vertex_labels,
    load_part_labels,
    local_part_mask,
    save_parts_png,
    segment_parts,
)
from geostyle_lab.geometry.preprocess import official_cleanup
from geostyle_lab.geometry.symmetry import detect_symmetry, reference_mirror_agreement
from geostyle_lab.guidance.encoder import LinearEncoder, fit_linear_encoder
from geostyle_lab.guidance.reference import ReferenceGuidance
from geostyle_lab.guidance.references_io import load_references
from geostyle_lab.guidance.sds import SDSConfig
from geostyle_lab.guidance.sdxl import SDXLGuidance
from geostyle_lab.guidance.sdxl_models import load_sdxl_components
from geostyle_lab.metrics import evaluate
from geostyle_lab.optim import SpikeClip, make_optimizer
from geostyle_lab.render import Renderer, sample_views
from geostyle_lab.viz import render_turntable_strip

Callback = Callable[["Stylizer", dict], None]

__all__ = ["OutputLock", "StylizeConfig", "Stylizer", "StylizeResult", "bounding_box", "build_guidance",
           "prepare_output_dir", "stylize"]


# --------------------------------------------------------------------------------------------
# guidance
# --------------------------------------------------------------------------------------------
#: The config fields :func:`build_guidance` reads: a guidance built for one config serves another
#: only when these agree (``widgets.DemoSetup.with_config`` rebuilds it otherwise).
GUIDANCE_FIELDS = (
    *(f"guidance.{k}" for k in (
        "backend", "model", "lora", "lora_scale", "encoder", "encoder_mode", "encoder_views",
        "encoder_view_sampling", "encoder_resize",
        "prompt", "text_condition", "cfg_scale", "cfg_form",
        "t_min", "t_max", "weighting", "grad_clamp", "sds_reduction",
        "style", "reference_space", "reference_resolution", "reference_augment", "view_window",
    )),
    "render.background", "render.frame", "run.seed", "run.device",
)  # fmt: skip


def make_renderer(render: RenderConfig) -> Renderer:
    """The soft renderer of the optimization that ``render`` describes."""
    return Renderer(resolution=render.resolution, sigma=render.sigma, background=render.background,
                    normal_floor=render.normal_floor)


def build_guidance(cfg: StylizeConfig, mesh: Mesh | None = None, references=None):
    """The guidance the config asks for: SDXL (model set) or the offline reference prior.

    ``mesh`` (normalized) is needed by SDXL to fit the approximate encoder when
    ``cfg.guidance.encoder`` is unset; ``references`` (loaded) overrides ``cfg.guidance.style`` for the prior.
    """
    sds = SDSConfig(
        t_min=cfg.guidance.t_min,
        t_max=cfg.guidance.t_max,
        weighting=cfg.guidance.weighting,
        grad_clamp=cfg.guidance.grad_clamp,
        reduction=cfg.guidance.sds_reduction,
    )
    kind = cfg.guidance.backend
    if cfg.guidance.lora and not cfg.guidance.model:
        raise ConfigError(
            f"--lora {cfg.guidance.lora}: SDXL guidance needs the model it was trained on (--model PATH)"
        )
    if kind == "auto":
        kind = "sdxl" if cfg.guidance.model else "reference"
    if kind == "sdxl":
        if not cfg.guidance.model:
            raise ConfigError("guidance=sdxl needs a model folder (--model PATH)")
        components = load_sdxl_components(cfg.guidance.model, device=cfg.run.device)
        encoder: object = cfg.guidance.encoder_mode
        if cfg.guidance.encoder_mode == "approx":
            if cfg.guidance.encoder:
                encoder = LinearEncoder.load(cfg.guidance.encoder, mesh=mesh, model=cfg.guidance.model)
                fitted = {"frame": encoder.metadata.get("frame", "diagonal"), "resize": encoder.resize}
                wanted = {"frame": cfg.render.frame, "resize": cfg.guidance.encoder_resize}
                if fitted != wanted:
                    warnings.warn(f"{cfg.guidance.encoder}: fitted with {fitted}, this run uses {wanted} "
                                  "(geostyle fit-encoder --frame/--resize)", stacklevel=2)
            else:
                if mesh is None:
                    raise ConfigError("fitting the approximate encoder needs the mesh")
                encoder = fit_linear_encoder(
                    mesh,
                    components.vae,
                    n_views=cfg.guidance.encoder_views,
                    model=cfg.guidance.model,
                    generator=torch.Generator().manual_seed(cfg.run.seed),
                    device=cfg.run.device,
                    frame=cfg.render.frame,
                    view_distribution=cfg.guidance.encoder_view_sampling,
                    resize=cfg.guidance.encoder_resize,
                )
            encoder.resize = cfg.guidance.encoder_resize
        return SDXLGuidance(
            components,
            lora=cfg.guidance.lora,
            lora_scale=cfg.guidance.lora_scale,
            prompt=cfg.guidance.full_prompt,
            encoder=encoder,
            cfg_scale=cfg.guidance.cfg_scale,
            cfg_form=cfg.guidance.cfg_form,
            sds=sds,
            device=cfg.run.device,
        )
    if references is None:
        if not cfg.guidance.style:
            raise ConfigError(
                "the reference prior needs a style folder (--style DIR) or a model (--model PATH)"
            )
        references = load_references(cfg.guidance.style)
    return ReferenceGuidance(
        references,
        space=cfg.guidance.reference_space,
        resolution=cfg.guidance.reference_resolution,
        augment=cfg.guidance.reference_augment,
        background=cfg.render.background,
        view_window=cfg.guidance.view_window,
        sds=sds,
        seed=cfg.run.seed,
    ).to(cfg.run.device)


# --------------------------------------------------------------------------------------------
# the run state
# --------------------------------------------------------------------------------------------
def bounding_box(points: torch.Tensor, softness: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lo, hi)``, each ``(3,)``: the bounding box of ``points (N, 3)``, with a hard or a shared
    gradient.

    The values are ``points.min(0)`` and ``points.max(0)`` either way. ``softness = 0``: their
    gradient reaches one extreme vertex per side (among tied extremes, whichever float rounding
    puts first: of four table legs of one length, one gets it all). ``softness > 0``: with the
    detached weights ``w = softmax(∓(p − extreme) / τ)``, ``τ = softness × extent`` per axis,
    ``L = Σ_i w_lo,i p_i`` and ``H = Σ_i w_hi,i p_i`` (weighted means of the vertices within a
    few τ of each extreme), the box is ``lo = L + a (H − L)``, ``hi = H − b (H − L)``, with the
    detached ``a, b`` that make the values exact. Each side is then an affine combination of the
    points (weights summing to 1), so the box moves and scales with them exactly
    (``bounding_box(c p + d) = c box + d`` for ``c > 0``, gradient included: a loss of the
    re-framed points has no gradient along a global move or scale), and tied extremes share the
    gradient equally.
    """
    lo, hi = points.min(0).values, points.max(0).values
    if softness <= 0:
        return lo, hi
    with torch.no_grad():
        extent = (hi - lo).clamp_min(1e-12)
        tau = softness * extent
        w_lo = torch.softmax(-(points - lo) / tau, dim=0)
        w_hi = torch.softmax((points - hi) / tau, dim=0)
        soft_lo, soft_hi = (w_lo * points).sum(0), (w_hi * points).sum(0)
        span = (soft_hi - soft_lo).clamp_min(1e-12)
        a, b = (lo - soft_lo) / span, (soft_hi - hi) / span
    low, high = (w_lo * points).sum(0), (w_hi * points).sum(0)
    return low + a * (high - low), high - b * (high - low)


@dataclass
class StylizeResult:
    """What a run returns: the stylized mesh at the user's scale, its metrics and history."""

    mesh: Mesh
    metrics: dict
    history: list[dict]
    out_dir: Path | None = None
    interrupted: bool = False


@dataclass
class _Losses:
    values: dict[str, float] = field(default_factory=dict)

    def add(self, name: str, value: torch.Tensor | float) -> None:
        self.values[name] = float(value.detach()) if torch.is_tensor(value) else float(value)


class Stylizer:
    """State of one stylization run, advanced by :meth:`step`.

    Args:
        cfg: the run's hyperparameters.
        mesh: the source mesh at the user's scale (it is normalized internally).
        guidance: a guidance backend (see :mod:`geostyle_lab.guidance`), e.g. from
            :func:`build_guidance`.
        face_labels: ``(F,)`` part label per face; None uses ``cfg.cages.parts`` (a .npy file), or the
            built-in segmentation into ``cfg.cages.num_parts`` parts (one part when 1). With
            ``cfg.cages.preprocess="official"`` the labels may also count the cleaned mesh's faces.
        references: the loaded references: the silhouette metrics, the reference cameras of
            ``view_sampling="references"`` and the symmetry check of ``symmetry_reference_iou``.
    """

    def __init__(self, cfg: StylizeConfig, mesh: Mesh, guidance, *, face_labels=None, references=None):
        self.cfg = cfg
        self.device = torch.device(cfg.run.device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError("device=cuda but torch sees no CUDA device")
        # the official clean-up (preprocess=official): the run works on the cleaned mesh and
        # result_mesh() maps it back to the user's
        self.user_mesh, self.cleanup = mesh, None
        if cfg.cages.preprocess == "official":
            self.cleanup = official_cleanup(mesh)
            mesh = self.cleanup.mesh
            if self.cleanup.changed:
                warnings.warn(
                    f"preprocess=official: {self.user_mesh.num_faces - mesh.num_faces} of "
                    f"{self.user_mesh.num_faces} faces and {self.user_mesh.num_vertices - mesh.num_vertices} "
                    f"of {self.user_mesh.num_vertices} vertices removed (duplicates, unused vertices, "
                    "components under 80 % of the diagonal); they keep their places in the result",
                    stacklevel=2)
            if face_labels is not None:
                face_labels = self.cleanup.face_labels(face_labels, source="face_labels")
        self.source = mesh
        # vertices no face uses take no part in the run and stay where they are (result_vertices)
        used = np.unique(mesh.faces)
        self._used = None if len(used) == mesh.num_vertices else used
        if self._used is None:
            verts_n, self.normalization = normalize(mesh.vertices, frame=cfg.render.frame)
            self.mesh = mesh.with_vertices(verts_n)
        else:
            remap = np.full(mesh.num_vertices, -1, dtype=np.int64)
            remap[used] = np.arange(len(used))
            verts_n, self.normalization = normalize(mesh.vertices[used], frame=cfg.render.frame)
            self.mesh = Mesh(vertices=verts_n, faces=remap[mesh.faces])
        self.references = references
        self.guidance = guidance

        # parts
        part_ids = None  # the user's id of each part when labels were renumbered
        self.parts_note = "part labels given"
        if face_labels is None:
            if cfg.cages.parts:
                face_labels, part_ids = self._load_parts(cfg.cages.parts)
                self.parts_note = f"part labels from {cfg.cages.parts}"
            elif cfg.cages.num_parts == "auto":
                chosen = auto_parts(self.mesh, seed=cfg.run.seed)
                face_labels, self.parts_note = chosen.labels, f"parts: auto, {chosen.reason}"
            elif cfg.cages.num_parts > 1:
                face_labels = segment_parts(self.mesh, cfg.cages.num_parts, seed=cfg.run.seed)
                self.parts_note = f"parts: {cfg.cages.num_parts} from the built-in segmentation"
            else:
                face_labels = np.zeros(mesh.num_faces, dtype=np.int64)
                self.parts_note = "parts: 1 (the whole mesh)"
        face_labels = np.asarray(face_labels, dtype=np.int64)
        if face_labels.shape != (mesh.num_faces,):
            raise ShapeError(f"face labels must be ({mesh.num_faces},), got {face_labels.shape}")
        self.face_labels = face_labels
        self.vertex_labels = face_to_vertex_labels(self.mesh.faces, face_labels, self.mesh.num_vertices)

        # symmetry
        self.planes = self._detect_symmetry()
        # one (P, 2) pair list per plane: symmetry_loss fits one plane to each and sums
        self.pairs = [torch.as_tensor(p.pairs, device=self.device) for p in self.planes] or None

        # localized deformation
        face_mask = None
        self._pinned = None  # (V,) bool, the source's vertices a localized edit keeps exactly
        if cfg.cages.local_parts:  # ids as in the user's labels (the --parts file's own numbering)
            face_mask = torch.as_tensor(local_part_mask(face_labels, cfg.cages.local_parts, part_ids))
            self._pinned = np.zeros(mesh.num_vertices, dtype=bool)
            self._pinned[mesh.faces[~face_mask.numpy()].reshape(-1)] = True

        self.field = make_deformer(cfg.optim.deformer, self.mesh, face_mask=face_mask, device=self.device,
                                   seed=cfg.run.seed, filter_strength=cfg.optim.displacement_filter,
                                   contact=cfg.cages.component_contact)
        self.faces = torch.as_tensor(self.mesh.faces, dtype=torch.long, device=self.device)
        self.source_vertices = torch.as_tensor(verts_n, dtype=torch.float32, device=self.device)
        self._anchor_base = self.source_vertices  # what the cages move: the source, or the last refit

        # auxiliary mesh and cages
        planes = self.planes if self.planes else None
        self.aux = build_aux_mesh(
            verts_n,
            self.vertex_labels,
            num_samples=self._aux_count(),
            # build_aux_mesh scales the radius by the half-diagonal (1 in the diagonal frame); the
            # official radius is in normalized units of its largest_side frame
            radius=cfg.cages.aux_radius / (0.5 * self._diagonal()),
            subdivisions=cfg.cages.aux_subdivisions,
            planes=planes,
            seed=cfg.run.seed,
            device=self.device,
            dtype=torch.float32,
        )
        self.cages = Cages.fit(
            verts_n,
            self.vertex_labels,
            per_axis_scale=cfg.cages.per_axis_scale,
            rotation=cfg.cages.cage_rotation,
            bounds=cfg.cages.cage_bounds,
            device=self.device,
            dtype=torch.float32,
        )
        if cfg.cages.root_cage:
            if cfg.cages.aux_render != "glued" and cfg.cages.cage_loss_kind != "jacobian":
                raise ConfigError("root_cage acts through the glued render and the jacobian cage loss "
                                  "(aux_render=glued or cage_loss_kind=jacobian)")
            self.cages.add_root()
        self.aux_pairs = self.aux.symmetric_pairs(self.device) if planes else None
        self.junctions = part_junctions(self.source_vertices, self.mesh.faces, self.vertex_labels)
        face_graph = self.field.index[self.field.faces].cpu().numpy()
        self.smoother = FaceSmoother(face_graph, cfg.optim.jacobian_smoothing)

        self.renderer = make_renderer(cfg.render)
        self.opt_jacobians = make_optimizer(
            cfg.optim.optimizer, self.field.parameters(), cfg.optim.lr_jacobians
        )
        # the official coarse stage (cage_stage="official"): boxes refitted every iteration
        self.refit_boxes: RefitBoxes | None = None
        self._refit_axes: torch.Tensor | None = None
        if cfg.cages.cage_stage == "official":
            c = cfg.cages
            if c.aux_render != "spheres" or c.cage_loss_kind != "trilinear" or c.root_cage or c.cage_refit:
                raise ConfigError("cage_stage=official is the official sphere render and trilinear cage "
                                  "loss: it needs aux_render=spheres, cage_loss_kind=trilinear, "
                                  "root_cage=false and cage_refit=false")
        self.opt_cage = self._cage_optimizer()
        self._clips = {"cage": SpikeClip(cfg.optim.spike_clip), "jacobian": SpikeClip(cfg.optim.spike_clip)}
        self.generator = torch.Generator(device=self.device).manual_seed(cfg.run.seed)
        self.view_generator = torch.Generator().manual_seed(cfg.run.seed + 1)
        self.iteration = 0
        self.history: list[dict] = []
        self.skipped = 0  # optimizer steps skipped (cage and Jacobian steps)
        self.skipped_mesh = 0  # of them, Jacobian steps: the mesh did not move in that iteration
        self._cfg_distance = cfg.render.distance * (self._diagonal() if cfg.render.distance_relative else 1.0)
        self._reference_views = self._views_of_references()

    def _load_parts(self, path) -> tuple[np.ndarray, np.ndarray]:
        """Part labels of the run's mesh from ``path``; with the official clean-up, a file that
        counts the user's faces (or vertices) is mapped to the cleaned faces, and one that counts
        the cleaned faces (as the official code's PartField files do) is taken as it is."""
        if self.cleanup is None:  # per-vertex labels count the source's vertices, unused ones included
            labelled = self.mesh if self._used is None else Mesh(vertices=self.source.vertices,
                                                                  faces=self.source.faces)
            return load_part_labels(path, labelled, return_ids=True)
        try:
            labels, ids = load_part_labels(path, self.user_mesh, return_ids=True)
        except PartsError as exc:
            if "match neither" not in str(exc):
                raise
            labels, ids = load_part_labels(path, self.mesh, return_ids=True)
            if self.cleanup.changed:
                warnings.warn(f"{path}: {len(labels)} labels count the faces left by the official "
                              "clean-up (preprocess=official), as the official code's files do; "
                              "used as they are", stacklevel=3)
            return labels, ids
        return self.cleanup.face_labels(labels, source=str(path)), ids

    def _aux_count(self) -> int:
        """Spheres of the auxiliary mesh: ``aux_samples``, or ``int(aux_sampling_ratio × V)``."""
        v = self.mesh.num_vertices
        ratio = self.cfg.cages.aux_sampling_ratio
        return min(self.cfg.cages.aux_samples, v) if ratio is None else min(max(int(v * ratio), 1), v)

    def _diagonal(self) -> float:
        """Bounding-box diagonal of the normalized source: 2 in the ``diagonal`` frame."""
        if self.cfg.render.frame == "diagonal":
            return 2.0
        return _diagonal(self.mesh.vertices)

    def _views_of_references(self):
        if self.cfg.render.view_sampling != "references":
            return None
        views = getattr(self.references, "views", None)
        if views is None or len(views) == 0:
            warnings.warn("view_sampling=references: the references carry no views (views.json), "
                          "so the views are sampled at random", stacklevel=3)
            return None
        return views

    # ----------------------------------------------------------------------------------------
    def _detect_symmetry(self):
        if self.cfg.symmetry.mode == "off":
            return []
        planes = detect_symmetry(self.mesh.vertices, mode=self.cfg.symmetry.symmetry_rule,
                                 max_planes=self.cfg.symmetry.max_symmetry_planes)
        sym = self.cfg.symmetry
        if sym.mode == "auto" and sym.symmetry_reference_iou is not None and planes:
            planes = self._planes_the_references_keep(planes)
        if sym.mode == "on" and not planes:
            raise GeoStyleError("symmetry=on but no reflective symmetry plane was found in the mesh")
        return planes

    def _planes_the_references_keep(self, planes):
        """The source's planes that the references do not contradict (``symmetry_reference_iou``);
        a dropped plane is reported with a warning. Planes no pair of reference views can check
        are kept."""
        if getattr(self.references, "views", None) is None:
            return planes
        keep = []
        for plane, iou in zip(planes, reference_mirror_agreement(planes, self.references)):
            if iou is not None and iou < self.cfg.symmetry.symmetry_reference_iou:
                warnings.warn(
                    f"symmetry plane with normal {np.round(plane.normal, 3).tolist()} dropped: "
                    f"the references "
                    f"are not mirror-symmetric about it (silhouette IoU {iou:.2f} < "
                    f"symmetry_reference_iou={self.cfg.symmetry.symmetry_reference_iou})",
                    stacklevel=3,
                )
                continue
            keep.append(plane)
        return keep

    @property
    def stage(self) -> str:
        return self.cfg.schedule.stage(self.iteration)

    def sample_views(self, count: int | None = None):
        """``count`` (default ``cfg.schedule.views_per_iter``) views drawn from the view generator: random
        in the config's ranges, or (``view_sampling="references"``) among the references' cameras."""
        cfg = self.cfg
        count = cfg.schedule.views_per_iter if count is None else count
        if self._reference_views is not None:
            views = self._reference_views
            if cfg.render.reference_view_draw == "permutation":  # each view at most once per draw
                n = len(views)
                perms = [torch.randperm(n, generator=self.view_generator) for _ in range(-(-count // n))]
                pick = torch.cat(perms)[:count]
            else:
                pick = torch.randint(len(views), (count,), generator=self.view_generator)
            return views[pick].to(self.device)
        return sample_views(
            count,
            generator=self.view_generator,
            fov=cfg.render.fov,
            distance=self._cfg_distance,
            elevation=cfg.render.elevation,
            azimuth=cfg.render.azimuth,
        ).to(self.device)

    def framed(self, points: torch.Tensor) -> torch.Tensor:
        """``points (N, 3)`` as rendered: unchanged, or (``cfg.render.render_normalized``) moved to their
        bounding-box centre and scaled to a diagonal of 2. The factors are differentiated through
        when ``cfg.render.frame_gradient`` (the loss then has no gradient along a global move or scale,
        which the re-framing undoes), detached otherwise. A localized edit (``local_parts``) is never
        re-framed: its pinned vertices already fix the position and the size, and re-framing would
        move them whenever the edited part changes the bounding box."""
        if not self.reframes:
            return points
        with torch.set_grad_enabled(torch.is_grad_enabled() and self.cfg.render.frame_gradient):
            lo, hi = bounding_box(points, self.cfg.render.frame_softness)
            scale = 2.0 / (hi - lo).norm().clamp_min(1e-12)
        return (points - 0.5 * (lo + hi)) * scale

    @property
    def reframes(self) -> bool:
        """Whether renders and the result are re-framed to their bounding box (:meth:`framed`)."""
        return bool(self.cfg.render.render_normalized) and self._pinned is None

    def vertices(self) -> torch.Tensor:
        """Current deformed vertices ``(V, 3)`` in the normalized frame; on a mesh of several
        components each is translated after its cages (held fixed here)."""
        anchors = self.anchors(detach=True)
        return self.field.vertices() if anchors is None else self.field.vertices(anchors=anchors)

    def anchors(self, detach: bool = False) -> torch.Tensor | None:
        """``(V, 3)`` where the cages take each vertex, the target of each component's
        translation (``cages.component_contact``); None when the components do not move."""
        if getattr(self.field, "motion", None) is None:
            return None
        with torch.set_grad_enabled(torch.is_grad_enabled() and not detach):
            return self.cages.transform_points(self._anchor_base, self.vertex_labels_tensor)

    def aux_centres(self) -> torch.Tensor:
        """Current sphere centres ``(S, 3)`` moved by the cages (``cage_stage="official"``, once
        refitted: the sampled vertices' weights in the refitted boxes times the boxes' corners now)."""
        if self.refit_boxes is not None:
            idx = self.aux.indices
            corners = self.refit_boxes.corners()[self.vertex_labels_tensor[idx]]  # (S, 8, 3)
            return torch.einsum("sk,skc->sc", self._w_base[idx], corners)
        return self.cages.transform_points(
            self.aux.centres_tensor(self.device), self.aux.labels_tensor(self.device)
        )

    # ----------------------------------------------------------------------------------------
    def _finite_step(self, loss: torch.Tensor, params: Sequence[torch.nn.Parameter], opt, name: str) -> bool:
        if not torch.isfinite(loss):
            opt.zero_grad(set_to_none=True)
            self._count_skip(name, "loss")
            return False
        for p in params:
            if p.grad is not None and not torch.isfinite(p.grad).all():
                opt.zero_grad(set_to_none=True)
                self._count_skip(name, "gradient")
                return False
        self._clips[name](params)
        opt.step()
        opt.zero_grad(set_to_none=True)
        if not all(bool(torch.isfinite(p).all()) for p in params):
            lr = "lr_jacobians" if name == "jacobian" else "lr_cage"
            raise GeoStyleError(
                f"iteration {self.iteration}: the {name} step made its parameters non-finite (the "
                f"optimization diverged); lower {lr} (now {getattr(self.cfg.optim, lr):g}) or the loss "
                "weights"
            )
        return True

    def _count_skip(self, name: str, what: str) -> None:
        self.skipped += 1
        if name == "jacobian":
            self.skipped_mesh += 1
        self._log_skip(name, what)

    def _log_skip(self, name: str, what: str) -> None:
        warnings.warn(
            f"iteration {self.iteration}: non-finite {what} in the {name} step, step skipped", stacklevel=3
        )

    def step(self) -> dict[str, float]:
        """One iteration (with ``cfg.schedule.grad_accum`` accumulated micro-batches); returns its losses.

        The terms and their weights come from :mod:`geostyle_lab.objective`.
        """
        cfg = self.cfg
        losses = _Losses()
        coarse = self.stage == "coarse"
        accum = cfg.schedule.grad_accum
        t0 = time.perf_counter()
        self.guidance.blur = cfg.blur(self.iteration)
        if coarse:
            if cfg.cages.cage_stage == "official":
                self._refit_official()
            elif cfg.cages.cage_refit:
                self._refit_cages()
            weights = objective.aux_weights(cfg)
            for _ in range(accum):
                views = self.sample_views(cfg.schedule.aux_views_per_iter or None)
                terms, _ = objective.aux_terms(self, views)
                loss_aux = objective.weighted_sum(terms, weights)
                for name, value in terms.items():
                    losses.add(name, value)
                (loss_aux / accum).backward()
            self._finite_step(loss_aux, self._cage_parameters(), self.opt_cage, "cage")

        weights = objective.mesh_weights(cfg, self.iteration)
        for _ in range(accum):
            views = self.sample_views()
            terms, g = objective.mesh_terms(self, views, self.iteration)
            loss = objective.weighted_sum(terms, weights)
            for name, value in terms.items():
                losses.add(name, value)
            losses.add("grad_norm", g.get("grad_norm", float("nan")))
            (loss / accum).backward()
        losses.add("total", loss)
        params = getattr(self.field, "jacobians", None)  # the offsets baseline has none
        if params is not None and params.grad is not None and self.smoother.strength > 0:
            params.grad = self.smoother(params.grad)
        if self._finite_step(loss, list(self.field.parameters()), self.opt_jacobians, "jacobian"):
            after = getattr(self.field, "after_step", None)  # a baseline's per-step filter
            if after is not None:
                after()
        losses.add("lambda_cage", weights["cage"])
        losses.add("seconds", time.perf_counter() - t0)
        record = {"iteration": self.iteration, "stage": "coarse" if coarse else "fine", **losses.values}
        self.history.append(record)
        self.iteration += 1
        return record

    @property
    def face_labels_tensor(self) -> torch.Tensor:
        if not hasattr(self, "_flabels"):
            self._flabels = torch.as_tensor(self.face_labels, dtype=torch.long, device=self.device)
        return self._flabels

    @property
    def vertex_labels_tensor(self) -> torch.Tensor:
        if not hasattr(self, "_vlabels"):
            self._vlabels = torch.as_tensor(self.vertex_labels, dtype=torch.long, device=self.device)
        return self._vlabels

    def _refit_cages(self) -> None:
        """Official variant: commit the current cage motion, refit the boxes, fresh parameters."""
        with torch.no_grad():
            centres = self.aux_centres().detach()
            verts = self.vertices().detach()
        self.aux.set_centres(centres)
        self._anchor_base = verts
        self.cages = self.cages.refit(verts.cpu().numpy(), self.vertex_labels).to(self.device)
        if self.cfg.cages.root_cage:
            self.cages.add_root()
        self.opt_cage = self._cage_optimizer()

    def _refit_official(self) -> None:
        """The official coarse iteration's start: boxes refitted on the current mesh (axes matched
        to the last ones), every vertex's weights in its part's box (``_w_base``), fresh box
        parameters and optimizer (:mod:`geostyle_lab.geometry.obb_refit`)."""
        with torch.no_grad():
            verts = self.field.vertices().detach()
        labels = self.vertex_labels_tensor
        center, axes, size, self._refit_fitted = refit_boxes(verts, labels, self.cages.num_parts,
                                                             self._refit_axes)
        self._refit_axes = axes
        self._w_base = box_weights(verts, center[labels], axes[labels], size[labels]).detach()
        self.refit_boxes = RefitBoxes(center, axes, size)
        self.opt_cage = self._cage_optimizer()

    def official_cage_term(self, verts: torch.Tensor) -> torch.Tensor:
        """The official cage loss of ``verts (V, 3)``: their weights in the stepped boxes (boxes
        detached) against their weights in this iteration's refitted boxes."""
        center, axes, size = (t.detach() for t in self.refit_boxes.frames())
        labels = self.vertex_labels_tensor
        weights = box_weights(verts, center[labels], axes[labels], size[labels])
        return refit_cage_loss(weights, self._w_base, labels, self._refit_fitted)

    def _cage_parameters(self) -> list[torch.nn.Parameter]:
        return list((self.refit_boxes if self.refit_boxes is not None else self.cages).parameters())

    def _cage_optimizer(self) -> torch.optim.Optimizer:
        """A fresh optimizer of the cage parameters (made again when the cages are refitted)."""
        return make_optimizer(self.cfg.optim.cage_optimizer, self._cage_parameters(), self.cfg.optim.lr_cage)

    # ----------------------------------------------------------------------------------------
    def result_vertices(self) -> np.ndarray:
        """The deformed vertices at the user's scale and position, ``(V, 3)`` float64, in the
        source's layout. Vertices that cannot move are the source's own, bit for bit: those of
        the faces a localized edit leaves alone (the Poisson solve pins them, and the round trip
        through the normalized frame would otherwise round them) and those no face uses."""
        moved = self.normalization.invert(self.normalized_result())
        if self._used is None:
            out = np.array(moved, dtype=np.float64)
        else:
            out = np.array(self.source.vertices, dtype=np.float64)
            out[self._used] = moved
        if self._pinned is not None:
            out[self._pinned] = self.source.vertices[self._pinned]
        return out

    def normalized_result(self) -> np.ndarray:
        """The deformed vertices ``(V_used, 3)`` float64 in the source's normalized frame (re-framed
        to the source's centre and size when :attr:`reframes`); ``V_used`` leaves out the vertices
        no face uses."""
        with torch.no_grad():
            v = self.vertices().double()
            return (self.framed(v) if self.reframes else v).cpu().numpy()

    def result_mesh(self) -> Mesh:
        """The stylized mesh: source layout, faces and UVs; stored normals dropped (stale). With
        the official clean-up, the user's mesh: cleaned vertices moved, removed ones in place."""
        if self.cleanup is not None:
            mesh = self.cleanup.restore(self.user_mesh, self.result_vertices())
        else:
            mesh = self.source.with_vertices(self.result_vertices())
        mesh.normals = None
        mesh.face_normals = None
        return mesh

    def metrics(self) -> dict:
        v = self.normalized_result()
        return {"num_parts": int(self.cages.num_parts), "parts": self.parts_note} | evaluate(
            self.mesh.vertices,
            self.mesh.faces,
            v,
            self.mesh.faces,
            self.references,
            jacobians=self.field.effective_jacobians().detach(),
        )

    # --- checkpoints ------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "iteration": self.iteration,
            "field": self.field.state_dict(),
            "cages": self.cages.state_dict(),
            "aux_centres": self.aux.centres_tensor(torch.device("cpu")).clone(),
            "opt_jacobians": self.opt_jacobians.state_dict(),
            "opt_cage": self.opt_cage.state_dict(),
            "refit_axes": None if self._refit_axes is None else self._refit_axes.cpu().clone(),
            "generator": self.generator.get_state(),
            "view_generator": self.view_generator.get_state(),
            "history": self.history,
            "skipped": self.skipped,
            "skipped_mesh": self.skipped_mesh,
            "spike_clip": {k: c.state_dict() for k, c in self._clips.items()},
            "config": self.cfg.to_dict(),
            "identity": run_identity(self.cfg, self.source, self.face_labels),
        }

    def load_state_dict(self, state: dict, *, source: str = "checkpoint") -> None:
        """Restore a :meth:`state_dict`; refuses (ConfigError naming ``source``) a state of
        another run: another mesh, seed or trajectory setting (see :func:`run_identity`)."""
        check_identity(state, run_identity(self.cfg, self.source, self.face_labels), source=source)
        mine = self.field.state_dict()
        if set(state["field"]) != set(mine):
            raise ConfigError(
                f"{source}: made for another deformer (parameters {sorted(state['field'])}, "
                f"this run's {sorted(mine)}: see the config's 'deformer')"
            )
        for key, value in state["field"].items():
            if tuple(value.shape) != tuple(mine[key].shape):
                what = "faces" if key == "jacobians" else "welded vertices"
                raise ConfigError(
                    f"{source}: made for a mesh with {value.shape[0]} {what}, "
                    f"this mesh has {mine[key].shape[0]}"
                )
        self.iteration = int(state["iteration"])
        self.field.load_state_dict(state["field"])
        self.aux.set_centres(state["aux_centres"])
        self.cages.load_state_dict(state["cages"])
        self.opt_jacobians.load_state_dict(state["opt_jacobians"])
        if state.get("refit_axes") is not None:  # the official stage refits from these next
            self._refit_axes = state["refit_axes"].to(self.device)
        else:
            self.opt_cage = self._cage_optimizer()
            self.opt_cage.load_state_dict(state["opt_cage"])
        self.generator.set_state(state["generator"])
        self.view_generator.set_state(state["view_generator"])
        self.history = list(state["history"])
        self.skipped = int(state.get("skipped", 0))
        self.skipped_mesh = int(state.get("skipped_mesh", 0))
        for key, clip_state in state.get("spike_clip", {}).items():
            if key in self._clips:
                self._clips[key].load_state_dict(clip_state)

    def save_checkpoint(self, folder: Path) -> Path:
        """Write ``ckpt_NNNNNN.pt`` and ``latest.pt`` atomically (temp file, fsync, ``os.replace``):
        a kill or a full disk during the write leaves the previous files intact. A failed write
        raises :class:`~geostyle_lab.errors.OutputError` naming the file."""
        folder = Path(folder)
        path = folder / f"ckpt_{self.iteration:06d}.pt"
        buffer = io.BytesIO()
        torch.save(self.state_dict(), buffer)  # in memory: a full disk cannot tear it
        data = buffer.getvalue()
        with write_guard(folder):
            folder.mkdir(parents=True, exist_ok=True)
        for target in (path, folder / "latest.pt"):
            _atomic_write_bytes(target, data)
        return path


# --------------------------------------------------------------------------------------------
# run identity (what a checkpoint must match to be resumed)
# --------------------------------------------------------------------------------------------
#: Config keys (short names, so that checkpoints written before the config had sections still
#: match) that do not change the trajectory of the iterations a checkpoint holds: the
#: run length (its effect on the schedule is covered by ``cage_end``) and output-only settings.
NON_TRAJECTORY_FIELDS = ("iters", "checkpoint_every", "preview_every", "turntable_frames", "extra")


#: Config keys added after checkpoints were first written, with their defaults: left out of the
#: run identity while at the default, so a checkpoint from before the key existed still resumes.
ADDED_FIELDS = {"normal_floor": 0.0, "component_contact": 0.02, "frame": "diagonal",
                "symmetry_rule": "tolerant", "aux_sampling_ratio": None, "cage_stage": "kit",
                "encoder_view_sampling": "kit", "encoder_resize": "area", "preprocess": "none",
                "displacement_filter": 1.0}


def _sha256(*parts: bytes) -> str:
    h = hashlib.sha256()
    for part in parts:
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    return h.hexdigest()


def run_identity(cfg: StylizeConfig, mesh: Mesh, face_labels=None) -> dict:
    """What makes two runs' checkpoints interchangeable: ``{"config_hash", "seed", "mesh_hash",
    "config"}``.

    ``config`` holds the fields that change the trajectory (every field but
    :data:`NON_TRAJECTORY_FIELDS` and the :data:`ADDED_FIELDS` at their defaults, plus the
    effective ``cage_end``); ``mesh_hash`` covers the
    source vertices ``(V, 3)``, faces ``(F, 3)`` and the part labels ``(F,)``.
    """
    traj = {k: v for k, v in cfg.flat_dict().items() if k not in NON_TRAJECTORY_FIELDS
            and not (k in ADDED_FIELDS and v == ADDED_FIELDS[k])}
    traj["cage_end"] = cfg.schedule.cage_end
    labels = b"" if face_labels is None else np.ascontiguousarray(face_labels, dtype=np.int64).tobytes()
    return {
        "config_hash": _sha256(json.dumps(_json_safe(traj), sort_keys=True, default=str).encode()),
        "seed": int(cfg.run.seed),
        "mesh_hash": _sha256(
            np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes(),
            np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes(),
            labels,
        ),
        "config": traj,
    }


def check_identity(state: dict, identity: dict, *, source: str = "checkpoint") -> None:
    """Raise :class:`ConfigError` naming ``source`` when ``state`` was written by another run."""
    what = "resume with the run's own settings, use another --out, or pass --overwrite to start over"
    saved = state.get("identity") if isinstance(state, dict) else None
    if not isinstance(saved, dict):
        raise ConfigError(f"{source}: checkpoint carries no run identity (older version); {what}")
    diffs = []
    if saved.get("seed") != identity["seed"]:
        diffs.append(f"seed {saved.get('seed')} vs {identity['seed']}")
    if saved.get("config_hash") != identity["config_hash"]:
        old, new = saved.get("config") or {}, identity["config"]
        keys = [k for k in sorted(set(old) | set(new)) if k != "seed" and old.get(k) != new.get(k)]
        diffs.extend(f"{k} {_short_value(old.get(k))} vs {_short_value(new.get(k))}" for k in keys[:3])
        if len(keys) > 3:
            diffs.append(f"{len(keys) - 3} more settings")
        if not keys and saved.get("seed") == identity["seed"]:
            diffs.append("settings differ")
    if saved.get("mesh_hash") != identity["mesh_hash"]:
        diffs.append("another mesh or part labels")
    if diffs:
        raise ConfigError(f"{source}: checkpoint belongs to another run ({'; '.join(diffs)}); {what}")


def _short_value(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


# --------------------------------------------------------------------------------------------
# files: atomic writes, checkpoints, the output folder
# --------------------------------------------------------------------------------------------
#: What a run writes into its output folder (``stylized.*`` besides); ``--overwrite`` removes these
#: and nothing else, so a user's own files in the folder survive.
OUTPUT_NAMES = (
    "config.yaml",
    "before.png",
    "parts.png",
    "metrics.json",
    "history.json",
    "loss_curves.png",
    "turntable.gif",
    "comparison.png",
    "previews",
    "checkpoints",
    ".staging",
)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to a temp file beside ``path``, fsync it and ``os.replace`` it onto ``path``;
    on any failure the temp file is removed, ``path`` is untouched and OSError becomes
    :class:`~geostyle_lab.errors.OutputError`."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with write_guard(path):
            try:
                with open(tmp, "wb") as f:
                    f.write(data)
                    f.flush()
                    os.fsync(f.fileno())
                os.replace(tmp, path)
            except OSError as exc:  # name the file being written, not its temporary twin
                raise OSError(exc.errno, exc.strerror, str(path)) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _checkpoint_files(folder: Path) -> list[Path]:
    """``latest.pt``, then ``ckpt_NNNNNN.pt`` newest first (those present)."""
    files = sorted(folder.glob("ckpt_*.pt"), key=lambda p: p.name, reverse=True)
    latest = folder / "latest.pt"
    return ([latest] if latest.is_file() else []) + [p for p in files if p.is_file()]


def load_checkpoint(folder: str | Path) -> tuple[dict, Path] | None:
    """The newest readable checkpoint of ``folder`` and its path, or None when it holds none.

    A torn or truncated file (a kill or a full disk during an older, non-atomic write) is
    skipped with a warning naming it and the checkpoint used instead; when every file is
    unreadable, :class:`ConfigError` says so.
    """
    folder = Path(folder)
    files = _checkpoint_files(folder) if folder.is_dir() else []
    if not files:
        return None
    bad: list[Path] = []
    for path in files:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)  # tensors and plain data only
        except Exception:  # noqa: BLE001 - any unreadable file is skipped
            bad.append(path)
            continue
        if not isinstance(state, dict) or "iteration" not in state or "field" not in state:
            bad.append(path)
            continue
        if bad:
            warnings.warn(
                f"{bad[0]}: unreadable checkpoint (torn write?); resuming from {path.name} "
                f"(iteration {int(state['iteration'])})",
                stacklevel=2,
            )
        return state, path
    raise ConfigError(
        f"{folder}: no readable checkpoint ({', '.join(p.name for p in bad)} are torn or not checkpoints); "
        "pass --overwrite to start over"
    )


def prepare_output_dir(out_dir: str | Path, *, overwrite: bool = False, resume: bool = False) -> Path:
    """Create ``out_dir``; an existing non-empty folder needs ``overwrite`` or ``resume``.

    Nothing is removed here: with ``overwrite``, :func:`stylize` moves the previous run's outputs
    aside only once the new run's inputs are validated (see :class:`OutputLock` for the lock that
    keeps a second run out). Failures to create the folder raise
    :class:`~geostyle_lab.errors.OutputError` naming the path.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(p.name != LOCK_NAME for p in out.iterdir()) and not (overwrite or resume):
        raise ConfigError(f"{out}: output folder exists and is not empty (use --overwrite or --resume)")
    with write_guard(out):
        out.mkdir(parents=True, exist_ok=True)
    return out


#: The lock file of an output folder in use (it holds the running process's pid).
LOCK_NAME = ".lock"
#: Where ``--overwrite`` keeps the previous run's outputs until the new run has committed its own.
ASIDE_NAME = ".previous"


class OutputLock:
    """An exclusive lock on an output folder: ``flock`` on ``FOLDER/.lock``, which holds the pid.

    :meth:`acquire` fails at once (:class:`~geostyle_lab.errors.OutputError` naming the other
    process) while another process holds it. The kernel drops the lock of a process that dies,
    however it dies, so a lock file left by a killed run is taken over, not obeyed. :meth:`release`
    removes the file; a process that opened it just before is caught by the inode check.
    """

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.fd: int | None = None

    def acquire(self) -> OutputLock:
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                bare = OSError(exc.errno, exc.strerror)  # named as the folder, not its lock file
                raise OutputError(describe_write_error(bare, self.folder)) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                other = _read_pid(fd)
                os.close(fd)
                who = f"pid {other}" if other else "another process"
                raise OutputError(
                    f"{self.folder}: in use by another run ({who}); wait for it to finish or choose "
                    "another --out"
                ) from None
            except OSError:  # a file system without locks: run unlocked, as before
                os.close(fd)
                warnings.warn(f"{self.folder}: cannot lock the output folder (the file system has no locks)",
                              stacklevel=2)
                return self
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # released and removed between our open and our lock: take the new file
                os.close(fd)
                continue
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            self.fd = fd
            return self

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            self.path.unlink()
        os.close(self.fd)
        self.fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
        return False


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
        return int(text) if text.isdigit() else None
    except OSError:
        return None


def _our_outputs(out: Path) -> list[Path]:
    """The run outputs present in ``out`` (:data:`OUTPUT_NAMES`, ``stylized.*``)."""
    return [p for p in [*(out / n for n in OUTPUT_NAMES), *sorted(out.glob("stylized.*"))]
            if p.exists() or p.is_symlink()]


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


class _OutputFolder:
    """One run's hold on its output folder: the lock, whether the run created the folder, and the
    previous outputs that ``--overwrite`` moved aside (put back if the run fails, removed once it
    has committed its own)."""

    def __init__(self, out: Path, *, overwrite: bool, resume: bool):
        self.out = out
        self.created = not out.exists()
        self.aside: Path | None = None
        self.committed = False
        if out.exists() and not out.is_dir():
            raise ConfigError(f"{out}: exists and is not a folder")
        with write_guard(out):
            out.mkdir(parents=True, exist_ok=True)
        self.lock = OutputLock(out).acquire()  # refused: the folder is the other run's, left alone
        try:
            prepare_output_dir(out, overwrite=overwrite, resume=resume)
        except BaseException:
            self.lock.release()
            raise
        self._remove_stale_temporaries()

    def _remove_stale_temporaries(self) -> None:
        """Temporary files of atomic writes a killed run left (``.NAME.tmpPID``): with the lock
        held no other run writes here, so each is stale."""
        for folder in (self.out, self.out / "checkpoints"):
            if folder.is_dir():
                for path in folder.glob(".*.tmp[0-9]*"):
                    if path.is_file() and re.fullmatch(r"\..+\.tmp\d+", path.name):
                        with contextlib.suppress(OSError):
                            path.unlink()

    def move_aside(self) -> None:
        """Move the previous run's outputs into ``.previous`` (renames within the folder). A
        ``.previous`` left by a run killed during an earlier ``--overwrite`` is kept when the
        folder holds no finished result, else replaced by that result."""
        out, prev = self.out, self.out / ASIDE_NAME
        present = _our_outputs(out)
        if not present:
            return
        with write_guard(out):
            if prev.is_dir() and not (out / "metrics.json").is_file():
                for path in present:
                    _remove(path)
            else:
                _remove(prev)
                prev.mkdir()
                for path in present:
                    os.replace(path, prev / path.name)
        self.aside = prev

    def done(self) -> None:
        """The new outputs are committed: the previous ones go."""
        self.committed = True
        if self.aside is not None:
            shutil.rmtree(self.aside, ignore_errors=True)
            self.aside = None

    def failed(self) -> None:
        """The run failed: put the previous outputs back, or remove a folder this run created (see
        :func:`_remove_failed_output`)."""
        if self.aside is not None and self.aside.is_dir():
            for path in _our_outputs(self.out):
                with contextlib.suppress(OSError):
                    _remove(path)
            for path in self.aside.iterdir():
                with contextlib.suppress(OSError):
                    os.replace(path, self.out / path.name)
            with contextlib.suppress(OSError):
                self.aside.rmdir()
            self.aside = None
            return
        _remove_failed_output(self.out, self.created)

    def close(self) -> None:
        self.lock.release()


class _SigintGuard:
    """Defers Ctrl-C (SIGINT) and SIGTERM so that the run's state is only ever saved between
    iterations.

    While installed, a first SIGINT or SIGTERM (what schedulers, ``timeout``, ``kill`` and docker
    send) sets :attr:`pending` (the driver stops after the current iteration, saves a checkpoint
    and the partial outputs); a second one raises KeyboardInterrupt at once, except inside
    :meth:`masked` sections (the final renames), where it is only recorded. Only the main thread
    can install signal handlers; elsewhere the guard does nothing.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.pending = False
        self.aborted = False  # a second signal: stop at once, save nothing
        self.masked_depth = 0
        self.previous: dict = {}
        self.installed = False

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            try:
                for signum in self.SIGNALS:
                    self.previous[signum] = signal.signal(signum, self._handle)
                self.installed = True
            except (ValueError, OSError):  # pragma: no cover - embedded interpreters
                self.installed = False
        return self

    def __exit__(self, *exc):
        if self.installed:
            for signum, handler in self.previous.items():
                signal.signal(signum, handler)
            self.previous = {}
            self.installed = False
        return False

    def _handle(self, signum, frame):
        if self.pending and self.masked_depth == 0:
            self.aborted = True
            raise KeyboardInterrupt
        if not self.pending:
            name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
            print(
                f"\n{name}: stopping after this iteration and saving (Ctrl-C again to abort)",
                file=sys.stderr,
                flush=True,
            )
        self.pending = True

    def masked(self):
        @contextlib.contextmanager
        def section():
            self.masked_depth += 1
            try:
                yield
            finally:
                self.masked_depth -= 1

        return section()


def _commit_staged(stage: Path, out: Path) -> None:
    """Move every file of ``stage`` to the same place under ``out`` (``os.replace``), metrics.json
    last, then remove ``stage``. A file that is not a run output (the copied material library)
    never replaces an existing file of the same name."""
    files = sorted((p for p in stage.rglob("*") if p.is_file()), key=lambda p: p.name == "metrics.json")
    with write_guard(out):
        for path in files:
            rel = path.relative_to(stage)
            target = out / rel
            ours = rel.parts[0] in OUTPUT_NAMES or rel.parts[0].startswith("stylized.")
            if not ours and (target.exists() or target.is_symlink()):
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)
        shutil.rmtree(stage, ignore_errors=True)


def _remove_failed_output(out: Path | None, created: bool) -> None:
    """After a failed run: remove the output folder this run created, unless it holds a checkpoint
    (the user's computing time) or a file this run did not write."""
    if out is None or not created or not out.is_dir():
        return
    if (out / "checkpoints").is_dir() and any((out / "checkpoints").glob("*.pt")):
        shutil.rmtree(out / ".staging", ignore_errors=True)
        return
    names = {p.name for p in out.iterdir()}
    if names <= {"config.yaml", "before.png", "parts.png", "previews", "checkpoints", ".staging", LOCK_NAME}:
        shutil.rmtree(out, ignore_errors=True)


def _check_device(cfg: StylizeConfig) -> None:
    if cfg.run.device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"device={cfg.run.device}: torch sees no CUDA device (use --device cpu)")
        try:
            torch.empty(0, device=cfg.run.device)
        except (RuntimeError, AssertionError) as exc:
            first = str(exc).splitlines()[0]
            raise ConfigError(f"device={cfg.run.device} is not available: {first}") from None


def stylize(
    cfg: StylizeConfig,
    mesh: Mesh | str | Path,
    *,
    guidance=None,
    references=None,
    face_labels=None,
    out_dir: str | Path | None = None,
    overwrite: bool = False,
    resume: bool = False,
    callbacks: Sequence[Callback] = (),
    progress: bool = True,
) -> StylizeResult:
    """Run a whole stylization; with ``out_dir``, write the outputs described in the README.

    Ctrl-C stops the loop after the current iteration, saves that state (checkpoint and outputs,
    so resuming gives the uninterrupted result) and returns with ``interrupted=True``; a second
    Ctrl-C aborts at once, without saving a half-done iteration. The outputs are written into a
    staging folder and moved into place together, so an aborted write leaves the previous
    outputs. ``resume`` continues from the newest readable checkpoint of the same run (same
    mesh, seed and trajectory settings, else :class:`ConfigError`); ``overwrite`` replaces the
    previous run's outputs (see below). A run whose every Jacobian step was skipped (non-finite
    losses), or that diverges, raises :class:`GeoStyleError`. Write failures raise
    :class:`~geostyle_lab.errors.OutputError`.

    The output folder is locked for the run (:class:`OutputLock`): a second run into it fails at
    once. ``overwrite`` touches nothing before the inputs (mesh, style, parts, checkpoint) are
    validated; it then moves the previous outputs aside and removes them only once the new ones
    are in place (a failed run puts them back). SIGTERM is handled as Ctrl-C.
    """
    cfg.validate()
    _check_device(cfg)
    if out_dir is None:
        return _stylize(cfg, mesh, guidance=guidance, references=references, face_labels=face_labels,
                        folder=None, overwrite=overwrite, resume=resume, callbacks=callbacks,
                        progress=progress)
    folder = _OutputFolder(Path(out_dir), overwrite=overwrite, resume=resume)
    try:
        return _stylize(cfg, mesh, guidance=guidance, references=references, face_labels=face_labels,
                        folder=folder, overwrite=overwrite, resume=resume, callbacks=callbacks,
                        progress=progress)
    except BaseException:
        if not folder.committed:
            folder.failed()
        raise
    finally:
        folder.close()


def _stylize(cfg, mesh, *, guidance, references, face_labels, folder, overwrite, resume, callbacks,
             progress) -> StylizeResult:
    if not isinstance(mesh, Mesh):
        mesh = load_mesh(mesh)
    out = folder.out if folder is not None else None
    g = cfg.guidance
    if references is None and g.style and (g.backend == "reference" or not g.model):
        references = load_references(g.style)
    if guidance is None:
        run_mesh = official_cleanup(mesh).mesh if cfg.cages.preprocess == "official" else mesh
        verts_n, _ = normalize(run_mesh.vertices, frame=cfg.render.frame)
        guidance = build_guidance(cfg, run_mesh.with_vertices(verts_n), references)
    st = Stylizer(cfg, mesh, guidance, face_labels=face_labels, references=references)
    if progress:
        tqdm.write(st.parts_note, file=sys.stderr)
    ckpt_dir = out / "checkpoints" if out is not None else None
    if resume and ckpt_dir is not None:
        found = load_checkpoint(ckpt_dir)
        if found is not None:
            state, path = found
            done = int(state["iteration"])
            saved = state.get("identity") if isinstance(state.get("identity"), dict) else {}
            mine = run_identity(cfg, st.source, st.face_labels)
            if done > cfg.schedule.iters and (saved.get("mesh_hash"), saved.get("seed")) != (
                    mine["mesh_hash"], mine["seed"]):
                check_identity(state, mine, source=str(path))  # another run: say so, not "more --iters"
            if done > cfg.schedule.iters:
                raise ConfigError(
                    f"{path}: checkpoint is at iteration {done}, past iters={cfg.schedule.iters}; "
                    f"resume with --iters {done} or more, or pass --overwrite to start over"
                )
            st.load_state_dict(state, source=str(path))
    if out is not None:
        if overwrite and not resume:  # the inputs are valid: only now do the old results step aside
            folder.move_aside()
        with write_guard(out / "config.yaml"):
            _atomic_write_bytes(out / "config.yaml", (cfg.to_yaml() + f"# {st.parts_note}\n").encode())
            _write_before(out, st)

    interrupted = False
    bar = _progress(cfg.schedule.iters, st.iteration, progress)
    guard = _SigintGuard()
    in_step = False
    with guard:
        try:
            while st.iteration < cfg.schedule.iters:
                if guard.pending:
                    raise KeyboardInterrupt
                in_step = True
                try:
                    record = st.step()  # an interrupt inside leaves a half-done state: never saved
                except torch.linalg.LinAlgError as exc:  # e.g. eigh of exploded vertices
                    raise GeoStyleError(
                        f"iteration {st.iteration}: the optimization diverged ({str(exc).splitlines()[0]}); "
                        "lower the learning rates (lr_jacobians, lr_cage) or the loss weights"
                    ) from None
                in_step = False
                for cb in callbacks:
                    cb(st, record)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(_postfix(record), refresh=False)
                if out is not None:
                    if cfg.run.preview_every and st.iteration % cfg.run.preview_every == 0:
                        with write_guard(out / "previews"):
                            _write_preview(out, st)
                    if cfg.run.checkpoint_every and st.iteration % cfg.run.checkpoint_every == 0:
                        st.save_checkpoint(ckpt_dir)
            if guard.pending:
                raise KeyboardInterrupt
        except KeyboardInterrupt:
            if guard.aborted or in_step:
                raise
            interrupted = True
        finally:
            if bar is not None:
                bar.close()

        if not interrupted and st.iteration > 0 and st.skipped_mesh >= st.iteration:
            raise GeoStyleError(
                f"every one of the {st.iteration} iterations had a non-finite loss or gradient in its mesh "
                "(Jacobian) step, so the mesh never moved; lower the loss weights or learning rates "
                "(e.g. lambda_sds, lr_jacobians)"
            )
        result = StylizeResult(
            mesh=st.result_mesh(),
            metrics=st.metrics(),
            history=st.history,
            out_dir=out,
            interrupted=interrupted,
        )
        result.metrics["iterations"] = st.iteration
        result.metrics["skipped_steps"] = st.skipped
        result.metrics["interrupted"] = interrupted
        if out is not None:
            stage = out / ".staging"
            try:
                with write_guard(stage):
                    shutil.rmtree(stage, ignore_errors=True)
                    stage.mkdir()
                    write_outputs(stage, st, result)
                st.save_checkpoint(stage / "checkpoints")
                with guard.masked():
                    _commit_staged(stage, out)
                    folder.done()
            except GeoStyleError as exc:  # name the final path, not the staging folder
                shutil.rmtree(stage, ignore_errors=True)
                message = str(exc).replace(f"{stage}{os.sep}", f"{out}{os.sep}").replace(str(stage), str(out))
                raise type(exc)(message) from None
            except BaseException:
                shutil.rmtree(stage, ignore_errors=True)
                raise
    return result


def _progress(total: int, start: int, enabled: bool):
    if not enabled:
        return None
    return tqdm(total=total, initial=start, desc="stylize", unit="it", dynamic_ncols=True)


def _postfix(record: dict) -> dict[str, str]:
    keys = ("stage", "sds", "reg", "sym", "cage", "aux_sds")
    return {
        k: (f"{record[k]:.3g}" if isinstance(record[k], float) else str(record[k]))
        for k in keys
        if k in record
    }


def _json_safe(obj):
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _write_before(out: Path, st: Stylizer) -> None:
    render_turntable_strip(st.source_vertices, st.faces, out / "before.png")
    if st.cages.num_parts > 1:  # the parts the cages were fitted to
        save_parts_png(out / "parts.png", st.mesh.vertices, st.mesh.faces, st.face_labels)


def _write_preview(out: Path, st: Stylizer) -> None:
    with torch.no_grad():
        v = st.vertices()
    (out / "previews").mkdir(exist_ok=True)
    render_turntable_strip(v, st.faces, out / "previews" / f"iter_{st.iteration:06d}.png")


def write_outputs(out: Path, st: Stylizer, result: StylizeResult) -> None:
    """The mesh (input format and OBJ), metrics.json, history, loss curves, GIF and grid."""
    ext = (st.source.source.suffix.lower() if st.source.source is not None else ".obj") or ".obj"
    if ext in (".gltf",):
        ext = ".glb"
    if ext not in (".obj", ".ply", ".glb", ".off", ".stl"):
        ext = ".obj"
    with write_guard(out / f"stylized{ext}"):
        save_mesh(out / f"stylized{ext}", result.mesh)
    _copy_material(st.source, out)
    if ext != ".obj":
        with write_guard(out / "stylized.obj"):
            save_mesh(out / "stylized.obj", result.mesh)
    (out / "metrics.json").write_text(json.dumps(_json_safe(result.metrics), indent=2))
    (out / "history.json").write_text(json.dumps(_json_safe(result.history)))
    viz.plot_loss_curves(result.history, out / "loss_curves.png", cage_end=st.cfg.schedule.cage_end)
    v = torch.as_tensor(st.normalized_result(), dtype=torch.float32)
    viz.save_turntable_gif(v, st.faces, out / "turntable.gif", frames=st.cfg.run.turntable_frames)
    viz.save_comparison_grid(
        st.source_vertices, v, st.faces, out / "comparison.png", references=st.references
    )


def _copy_material(source: Mesh, out: Path) -> None:
    """Copy the OBJ's material library beside the output so that ``mtllib`` resolves."""
    if source.mtllib and source.source is not None:
        mtl = source.source.parent / source.mtllib
        target = out / source.mtllib
        if mtl.is_file() and not target.exists() and target.resolve().is_relative_to(out.resolve()):
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(mtl, target)


def normalization_of(mesh: Mesh, frame: str = "diagonal") -> Normalization:
    """The normalization the pipeline applies to ``mesh`` (``cfg.render.frame``)."""
    return normalize(mesh.vertices, frame=frame)[1]


def _diagonal(vertices: np.ndarray) -> float:
    """Bounding-box diagonal of ``vertices (V, 3)``."""
    v = np.asarray(vertices, dtype=np.float64)
    return float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))

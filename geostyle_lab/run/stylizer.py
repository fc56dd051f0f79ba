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

import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np
import torch

from geostyle_lab.config import StylizeConfig
from geostyle_lab.errors import ConfigError, GeoStyleError, PartsError, ShapeError
from geostyle_lab.geometry.cage import Cages, aux_mesh_from_config, part_junctions
from geostyle_lab.geometry.deform import make_deformer
from geostyle_lab.geometry.deform.smoothing import FaceSmoother
from geostyle_lab.geometry.mesh import Mesh
from geostyle_lab.geometry.obb_refit import RefitBoxes, box_weights, refit_boxes
from geostyle_lab.geometry.parts import (
    SEGMENTATION_SEED,
    auto_parts,
    face_to_vertex_labels,
    load_part_labels,
    local_part_mask,
    segment_parts,
)
from geostyle_lab.geometry.symmetry import symmetry_planes
from geostyle_lab.method import objective, schedule
from geostyle_lab.method.optim import SpikeClip, cage_optimizer, jacobian_optimizer
from geostyle_lab.metrics import evaluate
from geostyle_lab.render import Renderer, sample_views
from geostyle_lab.render.framing import reframe
from geostyle_lab.run.checkpoints import check_identity, run_identity, save_checkpoint
from geostyle_lab.run.source import RunMesh, prepare_mesh

__all__ = ["StylizeResult", "Stylizer"]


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
    """The values an iteration logs: each the mean over the micro-batches that added it."""

    sums: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    def add(self, name: str, value: torch.Tensor | float) -> None:
        v = float(value.detach()) if torch.is_tensor(value) else float(value)
        if name in self.sums:
            self.sums[name] += v
            self.counts[name] += 1
        else:
            self.sums[name], self.counts[name] = v, 1

    @property
    def values(self) -> dict[str, float]:
        return {k: s / self.counts[k] if self.counts[k] > 1 else s for k, s in self.sums.items()}


class Stylizer:
    """State of one stylization run, advanced by :meth:`step`.

    Args:
        cfg: the run's hyperparameters.
        mesh: the source mesh at the user's scale (normalized here), or the :class:`RunMesh` that
            :func:`~geostyle_lab.run.source.prepare_mesh` made of it (``face_labels`` then go there).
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
        # result_mesh() maps it back to the user's; the mesh is normalized here, once
        if not isinstance(mesh, RunMesh):
            mesh = prepare_mesh(mesh, frame=cfg.render.frame, preprocess=cfg.cages.preprocess,
                                face_labels=face_labels)
        elif face_labels is not None:
            raise ConfigError("give the face labels to prepare_mesh, not beside a prepared mesh")
        self.user_mesh, self.cleanup, self.source = mesh.user_mesh, mesh.cleanup, mesh.source
        self._used, self.normalization, face_labels = mesh.used, mesh.normalization, mesh.face_labels
        self.mesh = mesh.mesh
        mesh = self.source
        verts_n = self.mesh.vertices
        self.references = references
        self.guidance = guidance

        # parts
        face_labels, part_ids = self._part_labels(face_labels)
        if face_labels.shape != (mesh.num_faces,):
            raise ShapeError(f"face labels must be ({mesh.num_faces},), got {face_labels.shape}")
        self.face_labels = face_labels
        self.vertex_labels = face_to_vertex_labels(self.mesh.faces, face_labels, self.mesh.num_vertices)

        # symmetry
        self.planes = symmetry_planes(self.mesh.vertices, cfg.symmetry, references)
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

        # auxiliary mesh and cages
        planes = self.planes if self.planes else None
        self.aux = aux_mesh_from_config(verts_n, self.vertex_labels, cfg.cages, diagonal=self._diagonal(),
                                        planes=planes, seed=cfg.run.seed, device=self.device,
                                        dtype=torch.float32)
        cages = Cages.from_config(verts_n, self.vertex_labels, cfg.cages, device=self.device,
                                  dtype=torch.float32)
        self.aux_pairs = self.aux.symmetric_pairs(self.device) if planes else None
        self.junctions = part_junctions(self.source_vertices, self.mesh.faces, self.vertex_labels)
        face_graph = self.field.index[self.field.faces].cpu().numpy()
        self.smoother = FaceSmoother(face_graph, cfg.optim.jacobian_smoothing)

        self.renderer = Renderer.from_config(cfg.render)
        self.opt_jacobians = jacobian_optimizer(cfg.optim, self.field.parameters())
        self.generator = torch.Generator(device=self.device).manual_seed(cfg.run.seed)
        # the re-framing of each stage (frame_softness_fine: the fine stage's own box gradient)
        fine_softness = cfg.render.frame_softness_fine
        self._frames = {
            stage: (partial(reframe, softness=soft, gradient=cfg.render.frame_gradient) if self.reframes
                    else _unchanged)
            for stage, soft in (("coarse", cfg.render.frame_softness),
                                ("fine", cfg.render.frame_softness if fine_softness is None
                                 else fine_softness))
        }
        frame = self._frames[cfg.schedule.stage(0)]
        # what the objective reads; replaced when the cages are refitted (anchor_base: what the
        # cages move, the source or the last refit; refit: the official stage's boxes)
        self.state = objective.StepState(
            cfg=cfg, device=self.device, faces=self.faces, field=self.field, cages=cages, aux=self.aux,
            source_vertices=self.source_vertices, anchor_base=self.source_vertices,
            face_labels=self.face_labels_tensor, vertex_labels=self.vertex_labels_tensor, pairs=self.pairs,
            aux_pairs=self.aux_pairs, junctions=self.junctions, renderer=self.renderer,
            guidance=self.guidance, generator=self.generator, frame=frame,
        )
        # the official coarse stage (cage_stage="official"): boxes refitted every iteration
        self._refit_axes: torch.Tensor | None = None
        if cfg.cages.cage_stage == "official":
            c = cfg.cages
            if c.aux_render != "spheres" or c.cage_loss_kind != "trilinear" or c.root_cage or c.cage_refit:
                raise ConfigError("cage_stage=official is the official sphere render and trilinear cage "
                                  "loss: it needs aux_render=spheres, cage_loss_kind=trilinear, "
                                  "root_cage=false and cage_refit=false")
        self.opt_cage = self._cage_optimizer()
        self._clips = {"cage": SpikeClip(cfg.optim.spike_clip), "jacobian": SpikeClip(cfg.optim.spike_clip)}
        self.view_generator = torch.Generator().manual_seed(cfg.run.seed + 1)
        self.iteration = 0
        self.history: list[dict] = []
        self.skipped = 0  # optimizer steps skipped (cage and Jacobian steps)
        self.skipped_mesh = 0  # of them, Jacobian steps: the mesh did not move in that iteration
        self._cfg_distance = cfg.render.distance * (self._diagonal() if cfg.render.distance_relative else 1.0)
        self._reference_views = self._views_of_references()

    def _part_labels(self, face_labels) -> tuple[np.ndarray, np.ndarray | None]:
        """``(F,)`` int64 part labels of the run's mesh and the user's id of each part when labels
        were renumbered (None otherwise): ``face_labels`` when given, else ``cages.parts``, the
        automatic choice or the built-in segmentation (:attr:`parts_note` says which)."""
        cfg, part_ids = self.cfg, None
        self.parts_note = "part labels given"
        if face_labels is None:
            if cfg.cages.parts:
                face_labels, part_ids = self._load_parts(cfg.cages.parts)
                self.parts_note = f"part labels from {cfg.cages.parts}"
            elif cfg.cages.num_parts == "auto":
                chosen = auto_parts(self.mesh, seed=SEGMENTATION_SEED)
                face_labels, self.parts_note = chosen.labels, f"parts: auto, {chosen.reason}"
            elif cfg.cages.num_parts > 1:
                face_labels = segment_parts(self.mesh, cfg.cages.num_parts, seed=SEGMENTATION_SEED)
                self.parts_note = f"parts: {cfg.cages.num_parts} from the built-in segmentation"
            else:
                face_labels = np.zeros(self.source.num_faces, dtype=np.int64)
                self.parts_note = "parts: 1 (the whole mesh)"
        return np.asarray(face_labels, dtype=np.int64), part_ids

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
        return self._frames[self.stage](points)

    @property
    def reframes(self) -> bool:
        """Whether renders and the result are re-framed to their bounding box (:meth:`framed`)."""
        return bool(self.cfg.render.render_normalized) and self._pinned is None

    @property
    def cages(self):
        """The part cages (:class:`~geostyle_lab.geometry.cage.Cages`), new after each refit."""
        return self.state.cages

    @property
    def refit_boxes(self) -> RefitBoxes | None:
        """The official stage's boxes of this iteration (``cage_stage="official"``), else None."""
        return None if self.state.refit is None else self.state.refit.boxes

    def vertices(self) -> torch.Tensor:
        """Current deformed vertices ``(V, 3)`` in the normalized frame; on a mesh of several
        components each is translated after its cages (held fixed here)."""
        return objective.deformed_vertices(self.state)

    def anchors(self, detach: bool = False) -> torch.Tensor | None:
        """``(V, 3)`` where the cages take each vertex (:func:`geostyle_lab.method.objective.anchors`)."""
        return objective.anchors(self.state, detach)

    def aux_centres(self) -> torch.Tensor:
        """Current sphere centres ``(S, 3)`` moved by the cages
        (:func:`geostyle_lab.method.objective.aux_centres`)."""
        return objective.aux_centres(self.state)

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
        """One iteration (with ``cfg.schedule.grad_accum`` accumulated micro-batches); returns its
        losses, each the mean over the micro-batches (``total``: of the weighted sum).

        The terms and their weights come from :mod:`geostyle_lab.method.objective`; the weights are
        evaluated once per iteration. A step is skipped when the mean loss or a gradient is not
        finite.
        """
        cfg = self.cfg
        losses = _Losses()
        coarse = self.stage == "coarse"
        if self.iteration == cfg.schedule.cage_end and cfg.optim.lr_jacobians_fine is not None:
            # the fine stage's own optimizer (the coarse stage's moments are the cage loss's)
            self.opt_jacobians = jacobian_optimizer(cfg.optim, self.field.parameters(), fine=True)
        frame = self._frames[self.stage]
        if self.state.frame is not frame:  # the stage changed (or a run resumed in the fine stage)
            self.state = replace(self.state, frame=frame)
        rate = schedule.fine_rate(cfg, self.iteration)
        if rate is not None:  # the fine stage's own rate, decayed (lr_jacobians_fine_decay)
            for group in self.opt_jacobians.param_groups:
                group["lr"] = rate
        t0 = time.perf_counter()
        self.guidance.blur = schedule.sds_blur(cfg, self.iteration)
        weights = objective.weights(cfg, self.iteration)
        if coarse:
            if cfg.cages.cage_stage == "official":
                self._refit_official()
            elif cfg.cages.cage_refit:
                self._refit_cages()
            loss_aux = self._accumulate("cage", weights, losses)
            self._finite_step(loss_aux, self._cage_parameters(), self.opt_cage, "cage")

        loss = self._accumulate("mesh", weights, losses)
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

    def _accumulate(self, step: str, weights: dict[str, float], losses: _Losses) -> torch.Tensor:
        """The ``grad_accum`` micro-batches of the ``"cage"`` or ``"mesh"`` step: each micro-batch's
        weighted sum backpropagated divided by their count, its terms logged; returns the mean
        weighted sum (detached)."""
        accum = self.cfg.schedule.grad_accum
        total = None
        for _ in range(accum):
            if step == "cage":
                views = self.sample_views(self.cfg.schedule.aux_views_per_iter or None)
                terms, g = objective.cage_step_terms(self.state, views, weights)
            else:
                views = self.sample_views()
                terms, g = objective.mesh_step_terms(self.state, views, weights)
            loss = objective.weighted_sum(terms, weights)
            for name, value in terms.items():
                losses.add(name, value)
            if step == "mesh":
                losses.add("grad_norm", g.get("grad_norm", float("nan")))
            (loss / accum).backward()
            total = loss.detach() if total is None else total + loss.detach()
        return total / accum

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
        cages = self.cages.refit(verts.cpu().numpy(), self.vertex_labels).to(self.device)
        if self.cfg.cages.root_cage:
            cages.add_root()
        self.state = replace(self.state, cages=cages, anchor_base=verts)
        self.opt_cage = self._cage_optimizer()

    def _refit_official(self) -> None:
        """The official coarse iteration's start: boxes refitted on the current mesh (axes matched
        to the last ones), every vertex's weights in its part's box (``state.refit``), fresh box
        parameters and optimizer (:mod:`geostyle_lab.geometry.obb_refit`)."""
        with torch.no_grad():
            verts = self.field.vertices().detach()
        labels = self.vertex_labels_tensor
        center, axes, size, fitted = refit_boxes(verts, labels, self.cages.num_parts, self._refit_axes)
        self._refit_axes = axes
        w_base = box_weights(verts, center[labels], axes[labels], size[labels]).detach()
        refit = objective.OfficialRefit(RefitBoxes(center, axes, size), w_base, fitted)
        self.state = replace(self.state, refit=refit)
        self.opt_cage = self._cage_optimizer()

    def _cage_parameters(self) -> list[torch.nn.Parameter]:
        return list((self.refit_boxes if self.refit_boxes is not None else self.cages).parameters())

    def _cage_optimizer(self) -> torch.optim.Optimizer:
        """A fresh optimizer of the cage parameters (made again when the cages are refitted)."""
        return cage_optimizer(self.cfg.optim, self._cage_parameters())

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
        """Write :meth:`state_dict` to ``folder`` (:func:`geostyle_lab.run.checkpoints.save_checkpoint`)."""
        return save_checkpoint(self.state_dict(), folder, self.iteration)



def _diagonal(vertices: np.ndarray) -> float:
    """Bounding-box diagonal of ``vertices (V, 3)``."""
    v = np.asarray(vertices, dtype=np.float64)
    return float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))


def _unchanged(points: torch.Tensor) -> torch.Tensor:
    return points

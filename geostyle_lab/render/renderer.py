"""The differentiable mesh renderer: cameras + soft rasterizer + clay / normal shading.

``Renderer(resolution=128)(vertices, faces, views)`` returns, for ``B = len(views)`` views:

* ``rgb (B, 3, H, W)`` in [0, 1]: the shaded surface composited over the background with ``alpha``;
* ``alpha (B, 1, H, W)``: the SoftRas silhouette ``1 - prod(1 - D_k)`` (0/1 when hard);
* ``normals (B, 3, H, W)``: world-space unit normals of the visible side, mapped to [0, 1] as
  ``0.5 + 0.5 * alpha * n`` -- so ``2 * normals - 1 = alpha * n`` and the background decodes to
  the zero vector (0.5, 0.5, 0.5);
* ``depth (B, 1, H, W)``: camera-frame depth (vertex units) of the visible surface, blended with
  the depth weights; 0 where no face lies within the blur radius.

Two aggregation modes:

* ``"opaque"`` (default): surfaces are opaque and edges soft only *outward*. A pixel whose centre
  some face covers is shaded from the faces covering it (the nearest, blended with those within
  ``20 gamma`` in depth, as the depth softmax would anyway): the interior renders as a hard
  rasterizer (nvdiffrast) does, with no see-through seams along interior edges. Other pixels blend
  the K nearest faces within the blur radius with the one-sided coverage of
  :func:`~geostyle_lab.render.shading.coverage`, so alpha and colour are continuous across
  the silhouette and its gradients reach the silhouette vertices. The soft work scales with the
  silhouette length, not the surface.
* ``"softras"``: SoftRas: every face within the blur radius, two-sided ``sigmoid(-d / sigma)``.

``sigma`` and ``blur_radius`` are in *output* pixels (the supersampled render scales them), so
the look does not change with ``supersample``; the default ``sigma = 0.2`` gives a soft band of
about one pixel outside the silhouette, like nvdiffrast's antialiasing. ``gamma`` is in depth
units (those of the vertices).

Same code on CPU and CUDA, float32 or float64 (device and dtype follow ``vertices``), batched over
views. The forward pass is deterministic on every device (sorts, segment sums and max-scatters
only); on CUDA the backward's scatter-adds into the vertices use atomics unless
``torch.use_deterministic_algorithms(True)``. Faces are two-sided (normals are flipped towards
the camera); faces with a vertex closer than ``near`` to the camera plane are dropped whole (no
partial clipping, so a camera inside a mesh sees it with holes, never NaNs).
See notebooks/00_quickstart.ipynb.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from geostyle_lab.errors import ConfigError, MeshError, ShapeError
from geostyle_lab.render.cameras import Views
from geostyle_lab.render.environment import EnvironmentMaterial
from geostyle_lab.render.rasterizer import Fragments, SearchTuning, _rasterize, check_faces
from geostyle_lab.render.shading import (
    ClayMaterial,
    blend_weights,
    clay_shading,
    coverage,
    interpolate,
    normal_shading,
    segment_sum,
    silhouette_alpha,
    vertex_normals,
)

__all__ = ["Renderer", "COVERAGE_CUTOFF", "SHADINGS", "pixel_normal"]

#: the renderer's shadings (the config's ``render.shading`` offers the first two)
SHADINGS = ("clay", "environment", "normal")

#: Default blur radius: faces farther than this contribute less than this coverage.
COVERAGE_CUTOFF = 1e-2


def pixel_normal(blend: torch.Tensor, floor: float = 0.0) -> torch.Tensor:
    """The shading normal ``n / max(|n|, floor)`` of blended normals ``blend (P, 3)``.

    ``floor = 0``: the unit normal (``1e-12`` guards a zero blend). Its Jacobian has norm
    ``1 / |n|``: where a pixel's faces point in nearly opposite directions (the blend of unit
    normals weighted by coverage and depth nearly cancels), a tiny move of the mesh swings the
    shading normal, and the render's gradient spikes by orders of magnitude (BENCHMARKS.md,
    Quality). ``floor > 0`` bounds the Jacobian by ``1 / floor``: such pixels get a shorter normal
    (shaded toward the ambient colour) instead; pixels with ``|n| >= floor`` are unchanged.
    """
    return F.normalize(blend, dim=-1, eps=max(float(floor), 1e-12))


class Renderer:
    """Render meshes from batches of :class:`~geostyle_lab.render.Views`.

    Args:
        resolution: output image side (square images; 128 = SDXL's latent size).
        sigma: edge softness in output pixels (see ``mode``); 0 = hard render.
        blur_radius: faces farther than this (output pixels) from a pixel centre are ignored;
            default: where the coverage falls below ``COVERAGE_CUTOFF`` (1%), i.e.
            ``sigma * log(2 / 0.01 - 1)`` = 5.3 sigma (opaque) or ``sigma * log(1 / 0.01 - 1)``
            (softras). 0 = hard render: the nearest face covering the pixel centre, alpha 0/1.
        mode: ``"opaque"`` (default) or ``"softras"``, see the module docstring.
        gamma: depth softness of the colour blend, in the units of depth (vertex units).
        faces_per_pixel: K, the nearest faces kept per pixel (1 when hard).
        background: RGB in [0, 1] or ``"random"`` (one colour per view from ``generator``).
        shading: ``"clay"`` (matte ivory, see :class:`ClayMaterial`), ``"environment"`` (diffuse
            ivory under an environment light, sRGB, see
            :class:`~geostyle_lab.render.environment.EnvironmentMaterial`) or ``"normal"`` (normal map).
        material: a :class:`ClayMaterial` (albedo, ambient, lights) for ``"clay"``.
        environment: an :class:`~geostyle_lab.render.environment.EnvironmentMaterial` for
            ``"environment"`` (default: the built-in studio light, 32 rotations).
        supersample: render ``supersample`` times larger and average-pool back.
        near: faces with a vertex at depth ``<= near`` are dropped (no partial clipping).
        max_slots: bound on the (face, pixel) slots the rasterizer evaluates at once.
        tuning: how the rasterizer splits its work (:class:`SearchTuning`, speed only; its
            ``cpu_fast_paths`` applies to the shading too).
        normal_floor: the pixel's shading normal is the blend ``n`` of its faces' (camera-facing)
            normals divided by ``max(|n|, normal_floor)`` (see :func:`pixel_normal`). 0 (default):
            a unit normal everywhere, whose derivative ``1 / |n|`` is unbounded where the blended
            normals nearly cancel (at silhouettes and creases); a floor bounds it by
            ``1 / normal_floor`` and leaves every pixel with ``|n| >= normal_floor`` as it was.
    """

    def __init__(
        self,
        resolution: int = 128,
        *,
        sigma: float = 0.2,
        blur_radius: float | None = None,
        mode: str = "opaque",
        gamma: float = 1e-2,
        faces_per_pixel: int = 8,
        background: Sequence[float] | str = (1.0, 1.0, 1.0),
        shading: str = "clay",
        material: ClayMaterial | None = None,
        environment: EnvironmentMaterial | None = None,
        supersample: int = 1,
        near: float = 1e-2,
        max_slots: int = 1 << 22,
        tuning: SearchTuning | None = None,
        normal_floor: float = 0.0,
    ) -> None:
        if blur_radius is not None and blur_radius < 0:
            raise ConfigError(f"blur_radius must be >= 0, got {blur_radius}")
        if gamma <= 0:
            raise ConfigError(f"gamma must be > 0, got {gamma}")
        if int(faces_per_pixel) < 1:
            raise ConfigError(f"faces_per_pixel must be >= 1, got {faces_per_pixel}")
        if mode not in ("opaque", "softras"):
            raise ConfigError(f"mode must be 'opaque' or 'softras', got {mode!r}")
        if shading not in SHADINGS:
            raise ConfigError(f"shading must be one of {', '.join(SHADINGS)}, got {shading!r}")
        if int(supersample) < 1:
            raise ConfigError(f"supersample must be >= 1, got {supersample}")
        if isinstance(background, str):
            if background != "random":
                raise ConfigError(f"background must be an RGB triple or 'random', got {background!r}")
        elif len(tuple(background)) != 3:
            raise ConfigError(f"background must be an RGB triple or 'random', got {background!r}")
        self.resolution = int(resolution)
        self.mode = mode
        if blur_radius is None:
            tail = 2.0 if mode == "opaque" else 1.0
            blur_radius = sigma * math.log(tail / COVERAGE_CUTOFF - 1.0)
        self.hard = sigma == 0 or blur_radius == 0
        self.sigma = 0.0 if self.hard else float(sigma)
        self.blur_radius = 0.0 if self.hard else float(blur_radius)
        self.gamma = float(gamma)
        self.faces_per_pixel = 1 if self.hard else int(faces_per_pixel)
        self.background = background if isinstance(background, str) else tuple(float(c) for c in background)
        self.shading = shading
        self.material = material or ClayMaterial()
        if shading == "environment" and environment is None:
            environment = EnvironmentMaterial.from_environment()
        self.environment = environment
        self.supersample = int(supersample)
        self.near = float(near)
        self.max_slots = int(max_slots)
        self.tuning = SearchTuning() if tuning is None else tuning
        self.normal_floor = float(normal_floor)

    @classmethod
    def from_config(cls, render) -> Renderer:
        """The renderer of the optimization that the config's ``render`` section
        (:class:`geostyle_lab.config.RenderConfig`) describes: its resolution, soft-edge width
        ``sigma``, background and ``normal_floor``; the other fields are the cameras' and the
        framing's."""
        environment = None
        if render.shading == "environment":
            environment = EnvironmentMaterial.from_environment(render.environment, render.light_rotations)
        return cls(resolution=render.resolution, sigma=render.sigma, background=render.background,
                   normal_floor=render.normal_floor, shading=render.shading, environment=environment)

    def __repr__(self) -> str:
        return (
            f"Renderer(resolution={self.resolution}, sigma={self.sigma}, blur_radius={self.blur_radius:.3g}, "
            f"mode={self.mode!r}, gamma={self.gamma}, faces_per_pixel={self.faces_per_pixel}, "
            f"shading={self.shading!r}, supersample={self.supersample})"
        )

    @property
    def size(self) -> int:
        """Internal (supersampled) image side."""
        return self.resolution * self.supersample

    # ------------------------------------------------------------------------------------------
    def _prepare(self, vertices: torch.Tensor, faces: torch.Tensor, views: Views):
        if not isinstance(views, Views):
            raise ConfigError(f"views must be a Views, got {type(views).__name__}")
        if not isinstance(vertices, torch.Tensor) or vertices.dim() not in (2, 3) or vertices.shape[-1] != 3:
            shape = tuple(vertices.shape) if isinstance(vertices, torch.Tensor) else type(vertices).__name__
            raise ShapeError(f"vertices must be (V, 3) or (B, V, 3), got {shape}")
        if not vertices.is_floating_point():
            raise MeshError(f"vertices must be floating point, got {vertices.dtype}")
        nb = len(views)
        if vertices.dim() == 3:
            if vertices.shape[0] == 1:
                vertices = vertices[0]
            elif vertices.shape[0] != nb:
                raise ShapeError(
                    f"vertices must be (V, 3) or ({nb}, V, 3) for {nb} views, got {tuple(vertices.shape)}"
                )
        faces = check_faces(faces, vertices.shape[-2]).to(vertices.device)
        views = views.to(device=vertices.device, dtype=vertices.dtype)
        return vertices, faces, views

    def rasterize(self, vertices: torch.Tensor, faces: torch.Tensor, views: Views) -> Fragments:
        """Fragments of ``vertices (V, 3) | (B, V, 3)`` at the internal resolution :attr:`size`."""
        vertices, faces, views = self._prepare(vertices, faces, views)
        return self._rasterize(vertices, faces, views)

    def _rasterize(self, vertices, faces, views) -> Fragments:
        s = self.supersample
        screen = views.project(vertices, self.size, self.size)
        return _rasterize(  # faces were checked by _prepare
            screen,
            faces,
            self.size,
            self.size,
            blur_radius=self.blur_radius * s,
            faces_per_pixel=self.faces_per_pixel,
            opaque=self.mode == "opaque",
            depth_tolerance=20.0 * self.gamma,
            near=self.near,
            inside_grad=self.mode == "softras",  # one-sided coverage is flat inside a face
            max_slots=self.max_slots,
            max_candidates=1 << 24,  # rasterize()'s default
            tuning=self.tuning,
        )

    def _background(self, nb: int, like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        if self.background == "random":
            device = generator.device if generator is not None else torch.device("cpu")
            colours = torch.rand(nb, 3, generator=generator, device=device, dtype=torch.float64)
            return colours.to(device=like.device, dtype=like.dtype)
        return like.new_tensor(self.background).expand(nb, 3)

    def __call__(
        self,
        vertices: torch.Tensor,
        faces: torch.Tensor,
        views: Views,
        generator: torch.Generator | None = None,
        *,
        vertex_colors: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Render ``vertices (V, 3)`` (or ``(B, V, 3)``, one mesh per view) with ``faces (F, 3)``.

        ``vertex_colors (V, 3) | (B, V, 3)`` replaces the material's albedo in clay and environment shading.
        ``generator`` drives ``background="random"``. Returns the dict described in the module
        docstring.
        """
        vertices, faces, views = self._prepare(vertices, faces, views)
        if vertex_colors is not None and (
            vertex_colors.dim() not in (2, 3) or vertex_colors.shape[-2:] != (vertices.shape[-2], 3)
        ):
            raise ShapeError(f"vertex_colors must be (V, 3) or (B, V, 3), got {tuple(vertex_colors.shape)}")
        frags = self._rasterize(vertices, faces, views)
        return self._shade(frags, vertices, faces, views, generator, vertex_colors)

    def shade(
        self,
        frags: Fragments,
        vertices: torch.Tensor,
        faces: torch.Tensor,
        views: Views,
        generator: torch.Generator | None = None,
        *,
        vertex_colors: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Aggregate and shade ``frags`` (from :meth:`rasterize`, or any rasterizer producing
        :class:`Fragments` at :attr:`size`) into the output images."""
        vertices, faces, views = self._prepare(vertices, faces, views)
        return self._shade(frags, vertices, faces, views, generator, vertex_colors)

    def _shade(self, frags, vertices, faces, views, generator, vertex_colors) -> dict[str, torch.Tensor]:
        nb, size = len(views), self.size
        lengths, pixel = frags.lengths, frags.pixel
        sigma = self.sigma * self.supersample
        one_sided = self.mode == "opaque"
        fast = self.tuning.cpu_fast_paths
        cover = coverage(frags.dist, sigma, one_sided)
        alpha = silhouette_alpha(frags.dist, lengths, sigma, one_sided, pixel, cpu_fast_paths=fast)[
            :, None
        ]  # (P, 1)
        weights = blend_weights(
            frags.depth, cover, lengths, pixel, self.gamma, hard=self.hard, cpu_fast_paths=fast
        )[:, None]  # (N, 1)
        vnormals = vertex_normals(vertices, faces, cpu_fast_paths=fast)
        normals = interpolate(vnormals, faces, frags)  # (N, 3), flipped below
        facing_weights = weights * frags.facing[:, None]  # normals towards the camera
        normal = pixel_normal(
            segment_sum(facing_weights * normals, lengths, pixel, cpu_fast_paths=fast), self.normal_floor
        )  # (P, 3)
        depth = segment_sum(weights * frags.depth[:, None], lengths, pixel, cpu_fast_paths=fast)  # (P, 1)
        b_pix = frags.batch_index
        if self.shading == "clay":
            dirs, power = self.material.light_directions(views.rotation())
            if vertex_colors is not None:
                albedo = segment_sum(
                    weights * interpolate(vertex_colors.to(vertices), faces, frags),
                    lengths,
                    pixel,
                    cpu_fast_paths=fast,
                )
            else:
                albedo = vertices.new_tensor(self.material.albedo)
            colour = clay_shading(normal, b_pix, dirs, power, albedo, self.material.ambient)
        elif self.shading == "environment":
            albedo = None
            if vertex_colors is not None:
                albedo = segment_sum(
                    weights * interpolate(vertex_colors.to(vertices), faces, frags), lengths, pixel,
                    cpu_fast_paths=fast,
                )
            colour = self.environment.shade(normal, b_pix, self.environment.rotations(views), albedo)
        else:
            colour = normal_shading(normal)
        background = self._background(nb, vertices, generator)
        rgb = alpha * colour + (1 - alpha) * background[b_pix]
        out = {
            "rgb": _scatter(frags, rgb, background[:, None, :].expand(nb, size * size, 3)),
            "alpha": frags.dense(alpha, 0.0),
            "normals": frags.dense(0.5 + 0.5 * alpha * normal, 0.5),
            "depth": frags.dense(depth, 0.0),
        }
        out = {k: v.permute(0, 3, 1, 2).contiguous() for k, v in out.items()}
        if self.supersample > 1:
            out = {k: F.avg_pool2d(v, self.supersample) for k, v in out.items()}
        return out


def _scatter(frags: Fragments, values: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
    """Packed ``(P, C)`` values over per-view ``base (B, H*W, C)`` -> ``(B, H, W, C)``."""
    nb, h, w = frags.batch_size, frags.height, frags.width
    flat = base.reshape(nb * h * w, base.shape[-1]).index_copy(0, frags.pixels, values)
    return flat.view(nb, h, w, base.shape[-1])

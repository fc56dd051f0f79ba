"""The offline reference prior: the closed-form denoiser of an augmented reference image set.

**What it is.** For a finite set of clean images {x_i} (the style references, augmented), the
optimal denoiser of the forward process ``x_t = α_t x0 + σ_t ε`` (α_t = sqrt(ᾱ_t), σ_t =
sqrt(1 − ᾱ_t) of the shared SDXL schedule) is the posterior mean

    E[x0 | x_t] = Σ_i softmax_i(−‖x_t − α_t x_i‖² / 2σ_t²) x_i,      ε̂ = (x_t − α_t x̂0) / σ_t,

and ε̂ goes through the same SDS code as the SDXL backend (timestep sampling, w(t), clamp;
:mod:`geostyle_lab.guidance.sds`). It needs no weights, is exact and deterministic, and runs at
dozens of evaluations per second on a CPU, so the whole pipeline runs on a laptop.

**What it is not.** It *memorizes* the references: it is the memorizing limit of DreamBooth
(a model fitted to the references until it reproduces only them), not the paper's prior, which
generalizes the style to new shapes and views through SDXL. With it, SDS pulls each render
toward a posterior-weighted blend of reference images (SDS gradient ∝ z − x̂0); it cannot
invent how an unseen view should look.

**View conditioning.** When the references carry the views they show (rendered from a style
mesh with :func:`geostyle_lab.guidance.references_io.render_references`, or a ``views.json``),
each rendered view's posterior uses only the references within ``view_window`` degrees
(great-circle angle between viewing directions) of that view, at every noise level; when none
is inside the window, the nearest one(s) are used. Without views (photos) the posterior is
view-agnostic: at low noise it selects whichever reference the render already resembles and
attracts that view toward it, whatever the view is (BENCHMARKS.md, Reference prior, compares
the two on a stretched ellipsoid).

**Augmentation.** A fixed bank is built once from a seed (deterministic): each reference plus
``num_augment`` copies with a random shift, scale and small rotation (and, for view-agnostic
banks, a horizontal flip). A flipped image of the view at azimuth a shows the *mirrored* object
from −a, which equals the object only when it is mirror-symmetric across x = 0; flips are
therefore off by default for view-conditioned banks, and when enabled the flipped copies carry
azimuth −a.

**Spaces.** ``space="pixel"``: the render (resized, antialiased, to ``resolution``) mapped to
[−1, 1]. ``space="latent"``: a linear map z = A·[r, g, b, 1] per pixel, as in the paper's
approximate encoder (default A: the minimum-norm inverse of the widely used linear latent→RGB
preview map of SDXL, see :func:`approximate_sdxl_encoder`; an approximation, not a fitted
encoder: it amplifies chroma, so colour differences weigh more than in pixel space; pass a
fitted one as ``encoder``).

Cost: one matmul ``(B, D) @ (D, M)`` for the logits and one for x̂0 (D = C·r², M = bank size);
the ``B × M × D`` difference tensor is never formed, memory is O(M·D + B·M). Trade-off: a larger
r sharpens the posterior (distances grow with D) and resolves thinner features; a larger bank
tolerates misalignment; both cost r²·M (benchmarks/bench_guidance.py). The logits use the expansion
−(α²‖x_i‖² − 2α x_t·x_i)/2σ² (‖x_t‖² cancels in the softmax) and a logsumexp normalization.

See notebooks/01_style_extraction.ipynb.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from geostyle_lab.config import REFERENCE_SPACES
from geostyle_lab.errors import ConfigError, GuidanceError, ShapeError
from geostyle_lab.guidance.base import Guidance, check_images
from geostyle_lab.guidance.edges import renderer_edges
from geostyle_lab.guidance.references_io import References, load_references, square_resize
from geostyle_lab.guidance.sds import (
    SDSConfig,
    add_noise,
    ddpm_alphas_cumprod,
    sample_noise,
    sample_timesteps,
    sds_from_noise_pred,
)

SPACES = REFERENCE_SPACES

# ComfyUI's linear latent -> RGB preview factors for SDXL (comfy/latent_formats.py, class SDXL):
# rgb in [-1, 1] ~= z @ _SDXL_RGB_FACTORS + _SDXL_RGB_BIAS for a scaled SDXL latent z (4,).
_SDXL_RGB_FACTORS = (
    (0.3651, 0.4232, 0.4341),
    (-0.2533, -0.0042, 0.1068),
    (0.1076, 0.1111, -0.0362),
    (-0.3165, -0.2492, -0.2188),
)
_SDXL_RGB_BIAS = (0.1084, -0.0175, -0.0011)


def approximate_sdxl_encoder(dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """A fixed 4×4 map ``A`` with z ≈ A·[r, g, b, 1] (rgb in [0, 1]) resembling SDXL's scaled latents.

    It is the minimum-norm inverse of the linear latent→RGB preview map used by ComfyUI for
    SDXL (rgb_[−1,1] = Fᵀ z + b): ``A = [2P | −P(1 + b)]`` with ``P = pinv(Fᵀ)``. Rank 3: the
    fourth latent direction carries no colour. An approximation for the offline prior; the SDXL
    backend fits its own (:func:`geostyle_lab.guidance.fit_linear_encoder`).
    """
    f = torch.tensor(_SDXL_RGB_FACTORS, dtype=torch.float64)  # (4, 3)
    b = torch.tensor(_SDXL_RGB_BIAS, dtype=torch.float64)  # (3,)
    p = torch.linalg.pinv(f.T)  # (4, 3)
    return torch.cat([2 * p, -(p @ (1 + b))[:, None]], dim=1).to(dtype)


# --------------------------------------------------------------------------------------------
# the posterior (plain functions)


def posterior_weights(
    x_t: torch.Tensor,
    bank: torch.Tensor,
    alpha: torch.Tensor,
    sigma: torch.Tensor,
    mask: torch.Tensor | None = None,
    bank_sqnorm: torch.Tensor | None = None,
) -> torch.Tensor:
    """Posterior weights softmax_i(−‖x_t − α x_i‖² / 2σ²), ``(B, M)``.

    ``x_t: (B, D)``, ``bank: (M, D)``, ``alpha, sigma: (B,)``, ``mask: (B, M)`` bool (False
    entries get weight 0; every row needs one True), ``bank_sqnorm: (M,)`` = ‖x_i‖² if cached.
    """
    if bank_sqnorm is None:
        bank_sqnorm = bank.square().sum(1)
    a, s2 = alpha[:, None].to(x_t), sigma[:, None].to(x_t).square()
    logits = (a * (x_t @ bank.T) - 0.5 * a.square() * bank_sqnorm[None]) / s2
    if mask is not None:
        logits = logits.masked_fill(~mask, float("-inf"))
    return torch.exp(logits - torch.logsumexp(logits, dim=1, keepdim=True))


def posterior_mean(
    x_t: torch.Tensor,
    bank: torch.Tensor,
    alpha: torch.Tensor,
    sigma: torch.Tensor,
    mask: torch.Tensor | None = None,
    bank_sqnorm: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """E[x0 | x_t] over the empirical distribution of ``bank``: ``(x0_hat (B, D), weights (B, M))``."""
    w = posterior_weights(x_t, bank, alpha, sigma, mask, bank_sqnorm)
    return w @ bank, w


def view_directions(azimuth: torch.Tensor, elevation: torch.Tensor) -> torch.Tensor:
    """Unit vectors from the origin to cameras at ``azimuth, elevation`` (degrees), ``(..., 3)``."""
    az, el = torch.deg2rad(azimuth), torch.deg2rad(elevation)
    return torch.stack([el.cos() * az.sin(), el.sin(), el.cos() * az.cos()], dim=-1)


def view_window_mask(
    azimuth: torch.Tensor,
    elevation: torch.Tensor,
    bank_azimuth: torch.Tensor,
    bank_elevation: torch.Tensor,
    window: float,
) -> torch.Tensor:
    """``(B, M)`` bool: bank views within ``window`` degrees of each query view (great-circle angle).

    Rows with no bank view inside the window keep their nearest bank view(s) (ties within
    1e-3 degrees, e.g. the augmented copies of one reference).
    """
    q = view_directions(azimuth.double(), elevation.double())  # (B, 3)
    r = view_directions(bank_azimuth.double().to(q.device), bank_elevation.double().to(q.device))  # (M, 3)
    angle = torch.rad2deg(torch.acos((q @ r.T).clamp(-1.0, 1.0)))  # (B, M)
    inside = angle <= window
    nearest = angle <= angle.min(dim=1, keepdim=True).values + 1e-3
    return inside | (nearest & ~inside.any(dim=1, keepdim=True))


def augment_references(
    rgba: torch.Tensor,
    num_augment: int,
    generator: torch.Generator | None = None,
    max_shift: float = 0.05,
    scale_range: tuple[float, float] = (0.9, 1.1),
    max_rotation: float = 8.0,
    flip: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The augmented bank of straight RGBA references ``(N, 4, S, S)``.

    Returns ``(images (N·(1+K), 4, S, S), source (N·(1+K),) long, flipped (N·(1+K),) bool)``:
    each reference, then its K = ``num_augment`` copies, each with a shift up to ``max_shift``
    of the image size per axis, a zoom in ``scale_range`` (> 1: the object looks larger), a
    rotation up to ``max_rotation`` degrees and (when ``flip``) a horizontal flip with
    probability 1/2. Uncovered pixels are transparent.
    """
    n, c, s, _ = rgba.shape
    k = int(num_augment)
    src = torch.arange(n).repeat_interleave(k + 1)
    if k == 0:
        return rgba.clone(), src, torch.zeros(n, dtype=torch.bool)
    m = n * k

    def uniform(lo, hi):
        return lo + (hi - lo) * torch.rand(m, generator=generator, dtype=torch.float64)

    shift = uniform(-max_shift, max_shift), uniform(-max_shift, max_shift)
    zoom = torch.exp(uniform(math.log(scale_range[0]), math.log(scale_range[1])))
    rot = torch.deg2rad(uniform(-max_rotation, max_rotation))
    flipped = torch.rand(m, generator=generator) < 0.5 if flip else torch.zeros(m, dtype=torch.bool)
    # Output pixel p (normalized coords) samples the input at R(-rot)(p - shift) / zoom,
    # with x -> -x when flipped.
    cos, sin = rot.cos() / zoom, rot.sin() / zoom
    sx = torch.where(flipped, -1.0, 1.0).double()
    tx, ty = 2 * shift[0], 2 * shift[1]
    theta = torch.stack(
        [
            torch.stack([sx * cos, sx * sin, -sx * (cos * tx + sin * ty)], dim=1),
            torch.stack([-sin, cos, sin * tx - cos * ty], dim=1),
        ],
        dim=1,
    ).to(rgba.dtype)  # (m, 2, 3)
    prem = torch.cat([rgba[:, :3] * rgba[:, 3:], rgba[:, 3:]], dim=1).repeat_interleave(k, dim=0)
    grid = F.affine_grid(theta, [m, c, s, s], align_corners=False)
    out = F.grid_sample(prem, grid, mode="bilinear", padding_mode="zeros", align_corners=False).clamp(0, 1)
    a = out[:, 3:]
    rgb = torch.where(a > 1e-6, out[:, :3] / a.clamp_min(1e-6), torch.zeros_like(out[:, :3])).clamp(0, 1)
    aug = torch.cat([rgb, a], dim=1).reshape(n, k, c, s, s)
    images = torch.cat([rgba[:, None], aug], dim=1).reshape(n * (k + 1), c, s, s)
    flags = torch.cat([torch.zeros(n, 1, dtype=torch.bool), flipped.reshape(n, k)], dim=1).reshape(-1)
    return images, src, flags


def composite(rgba: torch.Tensor, background) -> torch.Tensor:
    """Straight RGBA ``(N, 4, H, W)`` over a constant background colour -> RGB ``(N, 3, H, W)``."""
    bg = torch.as_tensor(background, dtype=rgba.dtype, device=rgba.device).reshape(1, 3, 1, 1)
    a = rgba[:, 3:]
    return rgba[:, :3] * a + bg * (1 - a)


# --------------------------------------------------------------------------------------------
# the guidance module


class ReferenceGuidance(Guidance):
    """SDS guidance from the closed-form denoiser of an augmented reference set (offline default).

    It memorizes the references: the memorizing limit of DreamBooth, not the paper's SDXL prior
    (module docstring). Called as ``guidance(images (B, 3, H, W) in [0, 1], views=None,
    generator=None)``; returns ``{"sds", "t", "grad_norm", "x0", "reference", "candidates"}``
    where ``x0: (B, 3, r, r)`` is the posterior-mean image in [0, 1] (diagnostic),
    ``reference: (B,)`` the index of the reference with the largest posterior weight and
    ``candidates: (B,)`` the number of bank entries the view window admitted.

    Args:
        references: a :class:`References`, a folder, a list of images or a tensor
            ``(N, 3|4, H, W)`` (see :func:`load_references`).
        views: the views the references show (``.azimuth`` / ``.elevation`` ``(N,)`` degrees);
            defaults to ``references.views``.
        space: "pixel" (render in [−1, 1]) or "latent" (linear encoder, see ``encoder``).
        resolution: side r of the square images the posterior works at; renders are padded to a
            square with ``background`` and resized (antialiased) to it. Cost grows with r²·M.
        augment, num_augment: build the bank from each reference plus ``num_augment`` augmented
            copies (shift ``max_shift``, zoom ``scale_range``, rotation ``max_rotation`` degrees).
        flip: horizontal flips in the bank; None = on for view-agnostic banks, off when
            view-conditioned (see the module docstring).
        view_window: half-angle (degrees) of the view window.
        view_conditioned: None = when views are known; False forces the view-agnostic posterior.
        sds: the :class:`SDSConfig` (t range, weighting, clamp, reduction).
        background: render background colour the references are composited on.
        encoder: for ``space="latent"``: None (:func:`approximate_sdxl_encoder`), a ``(C, 4)``
            matrix applied to [r, g, b, 1] (or ``(C, 3)`` applied to [r, g, b]), or a module /
            callable mapping images ``(B, 3, r, r)`` in [0, 1] to latents (e.g. a fitted
            ``LinearEncoder``).
        seed: seed of the augmentation (the bank is fixed at construction).
        edge_sigma: None: the references' silhouettes as they are (hard); a width in pixels of
            the posterior's resolution: their edges redrawn as the soft renderer draws a
            silhouette of that ``sigma`` (:func:`geostyle_lab.guidance.edges.renderer_edges`), so
            that a render matches its reference without shrinking.
    """

    def __init__(
        self,
        references,
        views=None,
        *,
        space: str = "pixel",
        resolution: int = 64,
        augment: bool = True,
        num_augment: int = 8,
        flip: bool | None = None,
        max_shift: float = 0.05,
        scale_range: tuple[float, float] = (0.9, 1.1),
        max_rotation: float = 8.0,
        view_window: float = 30.0,
        view_conditioned: bool | None = None,
        sds: SDSConfig | None = None,
        background=(1.0, 1.0, 1.0),
        encoder=None,
        seed: int = 0,
        edge_sigma: float | None = None,
    ) -> None:
        super().__init__()
        if space not in SPACES:
            raise ConfigError(f"space must be one of {SPACES}, got {space!r}")
        if int(resolution) < 4:
            raise ConfigError(f"resolution must be >= 4, got {resolution}")
        if num_augment < 0:
            raise ConfigError(f"num_augment must be >= 0, got {num_augment}")
        if not view_window >= 0:
            raise ConfigError(f"view_window must be >= 0 degrees, got {view_window}")
        self.space = space
        self.resolution = int(resolution)
        self.view_window = float(view_window)
        self.sds_config = sds if sds is not None else SDSConfig()
        refs = references if isinstance(references, References) else load_references(references)
        views = views if views is not None else refs.views
        if views is not None and len(views.azimuth) != len(refs):
            raise GuidanceError(f"{len(views.azimuth)} reference views for {len(refs)} reference images")
        self.view_conditioned = views is not None if view_conditioned is None else bool(view_conditioned)
        if self.view_conditioned and views is None:
            raise ConfigError("view_conditioned=True needs the views of the references (views.json)")
        self.flip = (not self.view_conditioned) if flip is None else bool(flip)
        self.files = list(refs.files)

        # The bank: square references, augmented at twice the posterior resolution, composited,
        # then resized (antialiased) to r.
        work = min(refs.images.shape[-1], 2 * self.resolution)
        rgba = torch.stack([square_resize(im, work) for im in refs.images.float()])
        gen = torch.Generator().manual_seed(int(seed))
        k = int(num_augment) if augment else 0
        rgba, source, flipped = augment_references(
            rgba, k, gen, max_shift, scale_range, max_rotation, flip=self.flip
        )
        self.edge_sigma = None if edge_sigma is None else float(edge_sigma)
        if self.edge_sigma is not None:
            rgb = composite(renderer_edges(rgba, self.resolution, self.edge_sigma), background)
        else:
            rgb = composite(rgba, background)
            if work != self.resolution:
                rgb = F.interpolate(rgb, size=(self.resolution,) * 2, mode="bilinear", antialias=True)
        rgb = rgb.clamp(0, 1)

        self.register_buffer("background", torch.as_tensor(background, dtype=torch.float32).reshape(3))
        self.register_buffer("alphas_cumprod", ddpm_alphas_cumprod().float())
        self.register_buffer("bank_rgb", rgb)  # (M, 3, r, r) in [0, 1]
        self.register_buffer("bank_source", source)  # (M,) reference index of each bank entry
        self.register_buffer("bank_flipped", flipped)  # (M,)
        if views is not None:
            az = torch.as_tensor(views.azimuth, dtype=torch.float32).reshape(-1).cpu()[source]
            el = torch.as_tensor(views.elevation, dtype=torch.float32).reshape(-1).cpu()[source]
        else:
            az = el = None
        self.register_buffer("bank_azimuth", None if az is None else torch.where(flipped, -az, az))
        self.register_buffer("bank_elevation", el)

        self.encoder_module = None  # a module encoder (its parameters follow .to())
        self._encoder_fn = None  # a plain callable encoder
        matrix = None
        if space == "latent":
            if encoder is None:
                encoder = approximate_sdxl_encoder(torch.float32)
            if isinstance(encoder, torch.Tensor):
                if encoder.dim() != 2 or encoder.shape[1] not in (3, 4):
                    raise ShapeError(
                        f"encoder matrix must be (C, 4) on [r, g, b, 1] or (C, 3), got {tuple(encoder.shape)}"
                    )
                matrix = encoder.detach().float().clone()
                if matrix.shape[1] == 3:
                    matrix = torch.cat([matrix, matrix.new_zeros(matrix.shape[0], 1)], dim=1)
            elif isinstance(encoder, nn.Module):
                self.encoder_module = encoder
            elif callable(encoder):
                self._encoder_fn = encoder
            else:
                raise ConfigError(
                    f"encoder must be None, a (C, 4) tensor or a callable, got {type(encoder).__name__}"
                )
        elif encoder is not None:
            raise ConfigError('encoder is only used with space="latent"')
        self.register_buffer("encoder_matrix", matrix)
        with torch.no_grad():
            bank = self.encode(rgb)
        self.latent_shape = tuple(bank.shape[1:])
        self.register_buffer("bank", bank.flatten(1))  # (M, D)

    # ---- pieces, public for notebooks and tests ------------------------------------------

    @property
    def num_references(self) -> int:
        return int(self.bank_source.max()) + 1

    def prepare(self, images: torch.Tensor) -> torch.Tensor:
        """Renders ``(B, 3, H, W)`` -> ``(B, 3, r, r)``: padded to a square with the background, resized."""
        _, _, h, w = images.shape
        if h != w:
            bg = self.background.to(images).reshape(1, 3, 1, 1)
            side = max(h, w)
            top, left = (side - h) // 2, (side - w) // 2
            images = F.pad(images - bg, (left, side - w - left, top, side - h - top)) + bg
        if images.shape[-1] != self.resolution:
            images = F.interpolate(
                images, size=(self.resolution,) * 2, mode="bilinear", antialias=True, align_corners=False
            )
        return images

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """Images ``(B, 3, r, r)`` in [0, 1] -> the posterior's space ``(B, C, r, r)`` (differentiable)."""
        if self.space == "pixel":
            return 2 * images - 1
        if self.encoder_matrix is not None:
            a = self.encoder_matrix.to(images)
            return torch.einsum("cd,bdhw->bchw", a[:, :3], images) + a[:, 3].reshape(1, -1, 1, 1)
        enc = self.encoder_module if self.encoder_module is not None else self._encoder_fn
        return enc(images)

    def view_mask(self, views, batch: int) -> torch.Tensor | None:
        """``(B, M)`` bool window mask for the rendered ``views``, or None (view-agnostic)."""
        if not self.view_conditioned or views is None:
            return None
        az = torch.as_tensor(views.azimuth).reshape(-1)
        el = torch.as_tensor(views.elevation).reshape(-1)
        if az.shape[0] != batch or el.shape[0] != batch:
            raise ValueError(f"views must have one entry per image (B={batch}), got {az.shape[0]}")
        mask = view_window_mask(az, el, self.bank_azimuth, self.bank_elevation, self.view_window)
        return mask.to(self.bank.device)

    def denoise(
        self, z_t: torch.Tensor, t: torch.Tensor, views=None, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean x̂0 = E[x0 | z_t] ``(B, C, r, r)`` and its weights ``(B, M)``.

        ``z_t: (B, C, r, r)`` in the posterior's space, ``t: (B,)`` long; ``mask`` (from
        :meth:`view_mask`) overrides ``views``.
        """
        abar = self.alphas_cumprod.to(z_t)[t]
        if mask is None:
            mask = self.view_mask(views, z_t.shape[0])
        x0, w = posterior_mean(z_t.flatten(1), self.bank.to(z_t), abar.sqrt(), (1 - abar).sqrt(), mask)
        return x0.reshape(z_t.shape), w

    def predict_noise(
        self, z_t: torch.Tensor, t: torch.Tensor, views=None, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """ε̂ = (z_t − α_t x̂0) / σ_t ``(B, C, r, r)`` and the posterior weights ``(B, M)``."""
        x0, w = self.denoise(z_t, t, views, mask)
        abar = self.alphas_cumprod.to(z_t)[t].reshape(-1, 1, 1, 1)
        return (z_t - abar.sqrt() * x0) / (1 - abar).sqrt(), w

    # ---- the guidance call ----------------------------------------------------------------

    def forward(self, images: torch.Tensor, views=None, generator: torch.Generator | None = None) -> dict:
        check_images(images)
        z = self.encode(self.prepare(images))
        b = z.shape[0]
        t = sample_timesteps(b, self.sds_config, generator, z.device, self.alphas_cumprod.shape[0])
        eps = sample_noise(z, generator)
        with torch.no_grad():
            mask = self.view_mask(views, b)
            z_t = add_noise(z.detach(), eps, t, self.alphas_cumprod)
            eps_hat, w = self.predict_noise(z_t, t, mask=mask)
        loss, g = sds_from_noise_pred(z, eps, eps_hat, t, self.alphas_cumprod, self.sds_config,
                                      blur=self.blur)
        with torch.no_grad():
            x0 = (w @ self.bank_rgb.flatten(1).to(w)).reshape(b, 3, self.resolution, self.resolution)
        return {
            "sds": loss,
            "t": t,
            "grad_norm": float(g.norm()),
            "x0": x0,
            "reference": self.bank_source.to(w.device)[w.argmax(dim=1)],
            "candidates": mask.sum(dim=1) if mask is not None else torch.full_like(t, w.shape[1]),
        }

    def extra_repr(self) -> str:
        return (
            f"references={self.num_references}, bank={self.bank.shape[0]}, space={self.space!r}, "
            f"resolution={self.resolution}, view_conditioned={self.view_conditioned}, "
            f"view_window={self.view_window}, flip={self.flip}"
        )

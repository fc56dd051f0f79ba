"""The approximate VAE encoder: a per-pixel affine map from RGB to SDXL latents.

The paper (docs/method.md §3) replaces SDXL's VAE encoder during optimization by a 4×4 matrix ``A``
fitted by least squares on renders of the source mesh::

    z[c, y, x] ≈ Σ_j A[c, j] · [r, g, b, 1][j]        (render downsampled to the latent size)

with ``z = VAE.encode(2·render - 1).sample() × scaling_factor`` of 1024² renders (128² latents).
:func:`fit_linear_map` is the least-squares solve on pixel/latent pairs;
:func:`fit_linear_encoder` renders random views, encodes them with the real VAE and fits;
:class:`LinearEncoder` applies the map and saves / loads it with metadata that ties it to its mesh
and model: loading a fit for another mesh or another VAE raises :class:`GuidanceError` (TextDeformer
silently reuses its cached matrices). Both maps are fitted: the affine one ``(C, 4)`` on
``[r, g, b, 1]`` and the linear one ``(C, 3)`` without the constant.

No fitted matrix ships with the kit: there are no SDXL weights here to fit one against, and a
matrix is specific to a mesh's renders anyway. Run ``geostyle fit-encoder`` once per mesh and model.

See notebooks/02_approximate_encoder.ipynb.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import save_file
from torch import nn
from tqdm.auto import tqdm

from geostyle_lab.errors import ConfigError, GuidanceError, ShapeError
from geostyle_lab.geometry.io import load_mesh
from geostyle_lab.geometry.mesh import FRAMES
from geostyle_lab.guidance import hf
from geostyle_lab.guidance.sdxl_models import SDXLComponents, model_config_hash, resolve_model_folder
from geostyle_lab.render import Renderer, encoder_fit_views

__all__ = [
    "LinearEncoder",
    "LinearFit",
    "NormalEquations",
    "downsample",
    "fit_linear_encoder",
    "fit_linear_map",
    "mesh_fingerprint",
    "vae_fingerprint",
]

FORMAT_VERSION = "1"


#: Filters of :func:`downsample`: ``area`` (kit) and ``bilinear_aa`` (the official code's).
RESIZE_FILTERS = ("area", "bilinear_aa")


def downsample(images: torch.Tensor, size: int | tuple[int, int], filter: str = "area") -> torch.Tensor:
    """Antialiased resize of ``images (B, C, H, W)`` to ``size``.

    Shrinking: ``filter="area"`` (kit default) is the mean over each block (exact for integer
    factors); ``"bilinear_aa"`` is antialiased bilinear (the official code's resize of its 1024²
    renders to 128²: a triangle filter as wide as the factor). Enlarging: bilinear. The same filter
    is used when fitting and when applying the map, so the fit sees the pixels the optimization
    feeds it.
    """
    if filter not in RESIZE_FILTERS:
        raise ConfigError(f"resize filter must be one of {RESIZE_FILTERS}, got {filter!r}")
    size = (size, size) if isinstance(size, int) else tuple(size)
    if tuple(images.shape[-2:]) == size:
        return images
    if images.shape[-2] >= size[0] and images.shape[-1] >= size[1] and filter == "area":
        return F.interpolate(images, size=size, mode="area")
    return F.interpolate(images, size=size, mode="bilinear", align_corners=False, antialias=True)


# ----------------------------------------------------------------------------------------------
# Least squares
# ----------------------------------------------------------------------------------------------


@dataclass
class LinearFit:
    """A least-squares map ``latents ≈ [pixels, 1] @ matrix.T`` and its goodness of fit."""

    matrix: torch.Tensor
    """(C, 4) with the constant column last, or (C, 3) without it; float64."""
    r2: torch.Tensor
    """(C,) coefficient of determination per latent channel, 1 - SS_res / SS_tot."""
    rank: int
    """Rank of the design matrix (< columns when the pixels are degenerate, e.g. grey renders)."""
    num_samples: int


class NormalEquations:
    """Streaming accumulator of XᵀX, XᵀY and the moments of Y for a least-squares fit (float64).

    ``update(pixels (N, 3), latents (N, C))`` any number of times, then ``solve(constant)``;
    memory stays O(C) however many pixels are seen (500 views × 128² ≈ 8M pixels in the paper).
    """

    def __init__(self) -> None:
        self.xtx = None
        self.xty = None
        self.y_sum = None
        self.yy_sum = None
        self.n = 0

    def update(self, pixels: torch.Tensor, latents: torch.Tensor) -> None:
        if pixels.dim() != 2 or pixels.shape[1] != 3:
            raise ShapeError(f"pixels must be (N, 3), got {tuple(pixels.shape)}")
        if latents.dim() != 2 or latents.shape[0] != pixels.shape[0]:
            raise ShapeError(f"latents must be (N, C) with N={pixels.shape[0]}, got {tuple(latents.shape)}")
        x = torch.cat([pixels, torch.ones_like(pixels[:, :1])], dim=1).double()
        y = latents.double()
        xtx, xty = x.T @ x, x.T @ y
        ys, yys = y.sum(0), (y * y).sum(0)
        if self.xtx is None:
            self.xtx, self.xty, self.y_sum, self.yy_sum = xtx, xty, ys, yys
        else:
            self.xtx, self.xty = self.xtx + xtx, self.xty + xty
            self.y_sum, self.yy_sum = self.y_sum + ys, self.yy_sum + yys
        self.n += pixels.shape[0]

    def solve(self, constant: bool = True) -> LinearFit:
        """Minimum-norm least squares on ``[r, g, b, 1]`` (or ``[r, g, b]`` without ``constant``)."""
        if self.n == 0:
            raise GuidanceError("no samples to fit the linear encoder on")
        k = 4 if constant else 3
        xtx = self.xtx[:k, :k].cpu()
        xty = self.xty[:k].cpu()
        sol = torch.linalg.lstsq(xtx, xty, driver="gelsd")  # (k, C); handles rank-deficient XᵀX
        a = sol.solution
        # SS_res = yᵀy - 2 aᵀXᵀy + aᵀXᵀXa (per channel); SS_tot = yᵀy - n ȳ²
        yy, ys = self.yy_sum.cpu(), self.y_sum.cpu()
        ss_res = yy - 2 * (a * xty).sum(0) + (a * (xtx @ a)).sum(0)
        ss_tot = yy - ys * ys / self.n
        r2 = 1.0 - ss_res.clamp_min(0) / ss_tot.clamp_min(1e-300)
        rank = int(torch.linalg.matrix_rank(xtx, hermitian=True))
        return LinearFit(matrix=a.T.contiguous(), r2=r2, rank=rank, num_samples=self.n)


def fit_linear_map(pixels: torch.Tensor, latents: torch.Tensor, constant: bool = True) -> LinearFit:
    """Least squares ``latents (N, C) ≈ [pixels (N, 3), 1] @ A.T``; A (C, 4), or (C, 3) without constant."""
    acc = NormalEquations()
    acc.update(pixels, latents)
    return acc.solve(constant)


# ----------------------------------------------------------------------------------------------
# Fingerprints tying a fit to its mesh and model
# ----------------------------------------------------------------------------------------------


def _mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, faces (F, 3) int64) of a Mesh, a mesh file or a (vertices, faces) pair."""
    if isinstance(mesh, (str, Path)):

        mesh = load_mesh(mesh)
    if isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        vertices, faces = mesh
    else:
        vertices, faces = mesh.vertices, mesh.faces
    if isinstance(vertices, torch.Tensor):
        vertices = vertices.detach().cpu().numpy()
    if isinstance(faces, torch.Tensor):
        faces = faces.detach().cpu().numpy()
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ShapeError(f"vertices must be (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ShapeError(f"faces must be (F, 3) int64, got {faces.shape}")
    return vertices, faces


def _normalized(vertices: np.ndarray, frame: str = "diagonal") -> np.ndarray:
    """Bbox centre at the origin, bbox diagonal (``frame="largest_side"``: largest side) 2, the
    normalized coordinates of :func:`geostyle_lab.geometry.mesh.normalize`."""
    lo, hi = vertices.min(0), vertices.max(0)
    size = float(np.linalg.norm(hi - lo)) if frame == "diagonal" else float((hi - lo).max())
    return (vertices - (lo + hi) / 2) * (2.0 / size if size > 0 else 1.0)


def mesh_fingerprint(mesh) -> str:
    """SHA-256 (16 hex digits) of a mesh's faces and normalized vertices (rounded to 1e-6).

    Invariant to the normalization the kit applies (a raw mesh and its normalized copy match),
    so a fit made by ``geostyle fit-encoder`` on the file matches the pipeline's normalized mesh.
    """
    vertices, faces = _mesh_arrays(mesh)
    q = np.round(_normalized(vertices) * 1e6).astype(np.int64)
    digest = hashlib.sha256()
    digest.update(np.asarray(q.shape, dtype=np.int64).tobytes())
    digest.update(np.ascontiguousarray(q).tobytes())
    digest.update(np.ascontiguousarray(faces).tobytes())
    return digest.hexdigest()[:16]


def vae_fingerprint(vae: nn.Module) -> str:
    """SHA-256 (16 hex digits) of a VAE's config and weights, cast to fp16 (so fp16 and fp32 copies match)."""
    digest = hashlib.sha256()
    config = {k: v for k, v in dict(vae.config).items() if not k.startswith("_")}
    digest.update(json.dumps(config, sort_keys=True, default=str).encode())
    with torch.no_grad():
        for name, tensor in sorted(vae.state_dict().items()):
            digest.update(name.encode())
            digest.update(
                tensor.detach().to("cpu", torch.float16).contiguous().view(torch.int16).numpy().tobytes()
            )
    return digest.hexdigest()[:16]


def _model_identity(model, vae: nn.Module | None = None) -> dict[str, str]:
    """``{"model", "model_config_hash", "vae_fingerprint"}`` of a model path / id, SDXLComponents or a VAE."""
    info = {"model": "", "model_config_hash": ""}
    if isinstance(model, SDXLComponents):
        info.update(model=str(model.folder), model_config_hash=model.config_hash)
        vae = vae if vae is not None else model.vae
    elif isinstance(model, (str, Path)):
        folder = resolve_model_folder(model)
        info.update(model=str(folder.resolve()), model_config_hash=model_config_hash(folder))
        if vae is None:
            vae = _load_vae(folder)
    elif isinstance(model, nn.Module):
        vae = model
        info["model"] = str(getattr(model.config, "_name_or_path", "") or "")
    elif model is not None:
        raise ConfigError(
            f"model must be a model folder, SDXLComponents or a VAE, got {type(model).__name__}"
        )
    if vae is None:
        raise ConfigError("need a VAE or a model to identify the fit")
    info["vae_fingerprint"] = vae_fingerprint(vae)
    return info


def _load_vae(folder: Path) -> nn.Module:
    AutoencoderKL = hf.diffusers().AutoencoderKL

    try:
        return AutoencoderKL.from_pretrained(folder, subfolder="vae", local_files_only=True)
    except (OSError, ValueError) as exc:
        raise GuidanceError(f"{folder / 'vae'}: cannot load the VAE ({exc})") from None


# ----------------------------------------------------------------------------------------------
# The encoder
# ----------------------------------------------------------------------------------------------


class LinearEncoder(nn.Module):
    """Per-pixel affine map RGB → latents: ``z = A[:, :3] · rgb + A[:, 3]`` (``A · rgb`` for a (C, 3) ``A``).

    ``matrix`` is a buffer (it follows ``.to()``); nothing is trained here. ``metadata`` records
    where the fit came from (mesh and model fingerprints, views, R² per channel).
    See notebooks/02_approximate_encoder.ipynb.
    """

    def __init__(
        self,
        matrix: torch.Tensor,
        metadata: dict | None = None,
        matrix_no_constant: torch.Tensor | None = None,
    ):
        super().__init__()
        matrix = torch.as_tensor(matrix)
        if matrix.dim() != 2 or matrix.shape[1] not in (3, 4):
            raise ShapeError(f"matrix must be (C, 4) or (C, 3), got {tuple(matrix.shape)}")
        if matrix_no_constant is not None:
            matrix_no_constant = torch.as_tensor(matrix_no_constant).float().clone()
            if matrix_no_constant.shape != (matrix.shape[0], 3):
                shape = tuple(matrix_no_constant.shape)
                raise ShapeError(f"matrix_no_constant must be ({matrix.shape[0]}, 3), got {shape}")
        self.register_buffer("matrix", matrix.float().clone())
        #: the companion fit without the constant column (C, 3), saved alongside; None if unknown
        self.register_buffer("matrix_no_constant", matrix_no_constant)
        self.metadata: dict = dict(metadata or {})
        #: the filter that brings a render to the latent size (:func:`downsample`), as fitted
        self.resize: str = str(self.metadata.get("resize", "area"))

    @property
    def latent_channels(self) -> int:
        return self.matrix.shape[0]

    @property
    def has_constant(self) -> bool:
        return self.matrix.shape[1] == 4

    def forward(self, images: torch.Tensor, latent_size: int | tuple[int, int] | None = None) -> torch.Tensor:
        """Latents ``(B, C, h, w)`` of ``images (B, 3, H, W)`` (first resized to ``latent_size``)."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ShapeError(f"images must be (B, 3, H, W), got {tuple(images.shape)}")
        if latent_size is not None:
            images = downsample(images, latent_size, self.resize)
        a = self.matrix.to(images.dtype)
        z = torch.einsum("cj,bjhw->bchw", a[:, :3], images)
        if self.has_constant:
            z = z + a[:, 3].view(1, -1, 1, 1)
        return z

    def extra_repr(self) -> str:
        return f"latent_channels={self.latent_channels}, constant={self.has_constant}"

    # -- persistence ----------------------------------------------------------------------------

    def save(self, path: str | Path, overwrite: bool = True, extra: dict | None = None) -> Path:
        """Write a safetensors file: ``matrix`` (and ``matrix_no_constant`` when known) and the metadata."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise ConfigError(f"{path}: exists (pass overwrite=True to replace it)")
        tensors = {"matrix": self.matrix.detach().cpu().double().contiguous()}
        if self.matrix_no_constant is not None:
            tensors["matrix_no_constant"] = self.matrix_no_constant.detach().cpu().double().contiguous()
        record = {**self.metadata, **(extra or {})}
        meta = {
            "format": "geostyle_lab.linear_encoder",
            "format_version": FORMAT_VERSION,
            "metadata": json.dumps(record, indent=1, default=str),
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        save_file(tensors, str(path), metadata=meta)
        return path

    @classmethod
    def load(cls, path: str | Path, mesh=None, model=None, constant: bool = True) -> LinearEncoder:
        """Load a fit saved by :meth:`save`, refusing it for another mesh or model.

        ``mesh`` (Mesh, mesh file or (vertices, faces)) and ``model`` (model folder / id,
        SDXLComponents, or the VAE) are checked against the fingerprints stored at fitting time;
        a mismatch raises :class:`GuidanceError`. Pass None to skip a check. ``constant=False``
        loads the map without the constant column.
        """
        path = Path(path)
        if not path.is_file():
            raise GuidanceError(f"{path}: encoder fit file not found")
        try:
            with safe_open(str(path), framework="pt") as f:
                meta = dict(f.metadata() or {})
                tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - safe_open has no iteration
        except Exception as exc:  # noqa: BLE001 - any unreadable file gets one message
            raise GuidanceError(f"{path}: not a readable safetensors file ({exc})") from None
        if meta.get("format") != "geostyle_lab.linear_encoder" or "matrix" not in tensors:
            raise GuidanceError(f"{path}: not a linear-encoder fit (written by `geostyle fit-encoder`)")
        try:
            metadata = json.loads(meta.get("metadata", "{}"))
        except json.JSONDecodeError:
            raise GuidanceError(f"{path}: corrupt metadata") from None
        if mesh is not None:
            expected = metadata.get("mesh_fingerprint")
            actual = mesh_fingerprint(mesh)
            if expected != actual:
                raise GuidanceError(
                    f"{path}: fitted for another mesh (fingerprint {expected}, this mesh {actual}); refit it"
                )
        if model is not None:
            expected = metadata.get("vae_fingerprint")
            actual = _model_identity(model)["vae_fingerprint"]
            if expected != actual:
                raise GuidanceError(
                    f"{path}: fitted for another model ({metadata.get('model', '?')}, VAE {expected}; "
                    f"this VAE {actual}); refit it"
                )
        if constant:
            encoder = cls(tensors["matrix"], metadata, tensors.get("matrix_no_constant"))
        else:
            if "matrix_no_constant" not in tensors:
                raise GuidanceError(f"{path}: holds no map without the constant")
            encoder = cls(tensors["matrix_no_constant"], metadata)
        return encoder


# ----------------------------------------------------------------------------------------------
# Fitting on renders
# ----------------------------------------------------------------------------------------------


def _as_vae(vae) -> tuple[nn.Module, object]:
    if isinstance(vae, SDXLComponents):
        return vae.vae, vae
    if isinstance(vae, (str, Path)):
        return _load_vae(resolve_model_folder(vae)), vae
    if isinstance(vae, nn.Module) and hasattr(vae, "encode"):
        return vae, None
    raise ConfigError(
        f"vae must be an AutoencoderKL, SDXLComponents or a model folder, got {type(vae).__name__}"
    )


@torch.no_grad()
def encode_latents(
    vae: nn.Module, images: torch.Tensor, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Posterior sample of ``VAE.encode(2 images - 1)`` × scaling factor, ``(B, C, h, w)`` float32."""
    dist = vae.encode(
        (2.0 * images - 1.0).to(device=next(vae.parameters()).device, dtype=vae.dtype)
    ).latent_dist
    z = dist.sample(generator=generator)
    shift = getattr(vae.config, "shift_factor", None) or 0.0
    return ((z - shift) * vae.config.scaling_factor).float()


def fit_linear_encoder(
    mesh,
    vae,
    n_views: int = 500,
    renderer=None,
    generator: torch.Generator | None = None,
    batch_size: int = 4,
    resolution: int = 1024,
    latent_size: int | None = None,
    model=None,
    views=None,
    device: torch.device | str | None = None,
    progress: bool = False,
    frame: str = "diagonal",
    view_distribution: str = "kit",
    resize: str = "area",
) -> LinearEncoder:
    """Fit the approximate encoder of ``mesh`` against the real VAE (paper: 500 views; official
    code: 1024² renders → 128²).

    Args:
        mesh: :class:`geostyle_lab.geometry.mesh.Mesh`, a mesh file, or ``(vertices (V, 3), faces (F, 3))``;
            rendered in normalized coordinates (normalized here).
        vae: an ``AutoencoderKL``, :class:`SDXLComponents`, or a model folder.
        n_views: random views, drawn by :func:`~geostyle_lab.render.encoder_fit_views` from
            ``view_distribution``: ``kit`` (elevation U[10°, 30°], azimuth U[0°, 360°), the
            optimization's ranges) or ``official`` (elevation 30° Beta(1, 5), azimuth U[0°, 361°)).
        renderer: a :class:`geostyle_lab.render.Renderer` (default: ``Renderer(resolution=resolution)``).
        generator: source of the views and of the VAE posterior samples.
        batch_size: views per VAE call.
        resolution: render size fed to the VAE (official code: 1024; the tiny model: e.g. 64).
        latent_size: fit resolution; None = the VAE's latent size (resolution / 8).
        model: the model folder / components the VAE belongs to (recorded in the metadata and used
            to identify the fit; default: ``vae`` itself).
        views: explicit :class:`Views` instead of random ones (``n_views`` is then ignored).
        device: where to render and encode (default: the VAE's device).
        progress: show a tqdm progress bar.
        resize: the filter from the render to the latent size (:func:`downsample`: ``area`` or the
            official ``bilinear_aa``); recorded, and used by the encoder when it is applied.
        frame: the normalization the mesh is rendered in (``cfg.render.frame``: ``diagonal`` or
            ``largest_side``), so that the fit sees the object at the size the optimization does.

    Returns a :class:`LinearEncoder` with the affine ``(C, 4)`` map; the map without the constant
    is kept as ``encoder.matrix_no_constant`` and both are saved. See notebooks/02_approximate_encoder.ipynb.
    """
    explicit_views = views
    if views is None and n_views < 1:
        raise ConfigError(f"n_views must be >= 1, got {n_views}")
    if batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
    vertices, faces = _mesh_arrays(mesh)
    vae_module, owner = _as_vae(vae)
    device = torch.device(device) if device is not None else next(vae_module.parameters()).device
    if views is None:
        views = encoder_fit_views(n_views, generator=generator, distribution=view_distribution)
    n_views = len(views)
    renderer = renderer if renderer is not None else Renderer(resolution=resolution)
    if frame not in FRAMES:
        raise ConfigError(f"frame must be one of {FRAMES}, got {frame!r}")
    v = torch.as_tensor(_normalized(vertices, frame), dtype=torch.float32, device=device)
    f = torch.as_tensor(faces, dtype=torch.long, device=device)

    affine = NormalEquations()
    bar = tqdm(total=n_views, desc="fit encoder", unit="view", disable=not progress)
    fit_size = None
    for start in range(0, n_views, batch_size):
        batch = views[start : start + batch_size]
        with torch.no_grad():
            rgb = renderer(v, f, batch)["rgb"].float().clamp(0, 1)
            if rgb.shape[-1] != resolution or rgb.shape[-2] != resolution:
                rgb = F.interpolate(rgb, size=(resolution, resolution), mode="bilinear", align_corners=False)
            z = encode_latents(vae_module, rgb, generator=generator)
        fit_size = tuple(z.shape[-2:]) if latent_size is None else (latent_size, latent_size)
        z = downsample(z, fit_size, resize)
        pix = downsample(rgb, fit_size, resize)
        affine.update(pix.permute(0, 2, 3, 1).reshape(-1, 3), z.permute(0, 2, 3, 1).reshape(-1, z.shape[1]))
        bar.update(len(batch))
    bar.close()
    fit, fit_lin = affine.solve(constant=True), affine.solve(constant=False)

    identity = _model_identity(
        model if model is not None else (owner if owner is not None else vae_module), vae_module
    )
    metadata = {
        "mesh_fingerprint": mesh_fingerprint((vertices, faces)),
        **identity,
        "n_views": n_views,
        "resolution": resolution,
        "latent_size": list(fit_size),
        "r2": [round(float(x), 6) for x in fit.r2],
        "r2_no_constant": [round(float(x), 6) for x in fit_lin.r2],
        "rank": fit.rank,
        "num_pixels": fit.num_samples,
        "renderer": _renderer_info(renderer),
        "frame": frame,
        "resize": resize,
        "view_distribution": view_distribution if explicit_views is None else "given",
    }
    return LinearEncoder(fit.matrix, metadata, matrix_no_constant=fit_lin.matrix)


def _renderer_info(renderer) -> dict:
    info = {"class": type(renderer).__name__}
    for key in ("resolution", "shading", "background"):
        value = getattr(renderer, key, None)
        if value is not None:
            info[key] = value if isinstance(value, (int, float, str)) else str(value)
    return info

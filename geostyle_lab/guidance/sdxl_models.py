"""Loading SDXL from a local model folder: the components, their identity, prompts' embeddings.

Shared by the guidance (``sdxl.py``) and the approximate encoder (``encoder.py``), which both need
a model's components and identity; neither imports the other for it. Nothing is downloaded
(``local_files_only=True``). See ``sdxl.py`` for the layout of a model folder.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import huggingface_hub
import torch

from geostyle_lab.errors import GuidanceError
from geostyle_lab.guidance import hf
from geostyle_lab.guidance.sds import ddpm_alphas_cumprod

__all__ = [
    "SDXLComponents",
    "SDXL_LAYOUT",
    "SDXL_TIME_IDS",
    "alphas_cumprod_of",
    "as_components",
    "default_device",
    "default_dtype",
    "encode_prompt",
    "load_sdxl_components",
    "model_config_hash",
    "resolve_model_folder",
    "time_ids",
]

#: Sub-folders of a diffusers SDXL model folder.
SDXL_LAYOUT = ("unet", "vae", "text_encoder", "text_encoder_2", "tokenizer", "tokenizer_2", "scheduler")
#: SDXL micro-conditioning (original h, w, crop top, left, target h, w), as in the official code.
SDXL_TIME_IDS = (1024, 1024, 0, 0, 1024, 1024)


def default_device() -> torch.device:
    """CUDA when available, else CPU (used only when the caller names no device)."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def default_dtype(device: torch.device) -> torch.dtype:
    """fp16 on CUDA (official code: UNet in fp16), fp32 on CPU."""
    return torch.float16 if torch.device(device).type == "cuda" else torch.float32


# ----------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------


def _layout_message() -> str:
    return "expected a diffusers SDXL folder with " + ", ".join(f"{d}/" for d in SDXL_LAYOUT)


def resolve_model_folder(model: str | Path) -> Path:
    """The local folder of ``model``: a path in diffusers layout, or a model id in the local HF cache.

    Raises :class:`GuidanceError` naming the expected layout when neither is found. Never downloads.
    """
    path = Path(model).expanduser()
    if path.exists():
        if not path.is_dir():
            raise GuidanceError(f"{path}: not a folder ({_layout_message()})")
        missing = [d for d in SDXL_LAYOUT if not (path / d).is_dir()]
        if missing:
            raise GuidanceError(
                f"{path}: not an SDXL model folder, missing {', '.join(m + '/' for m in missing)} "
                f"({_layout_message()})"
            )
        return path
    model_id = str(model)
    if model_id.count("/") == 1 and not model_id.startswith((".", "/", "~")):
        try:
            folder = Path(huggingface_hub.snapshot_download(model_id, local_files_only=True))
        except Exception:  # noqa: BLE001 - any failure means "not in the local cache"
            folder = None
        if folder is not None:
            return resolve_model_folder(folder)
    raise GuidanceError(
        f"{model}: model folder not found ({_layout_message()}, "
        "or a model id in the local Hugging Face cache)"
    )


def model_config_hash(folder: str | Path) -> str:
    """SHA-256 (16 hex digits) of the JSON configs of a model folder (model_index.json, */*config*.json)."""
    folder = Path(folder)
    digest = hashlib.sha256()
    files = sorted([*folder.glob("model_index.json"), *folder.glob("*/*config*.json")])
    for f in files:
        digest.update(f.relative_to(folder).as_posix().encode())
        digest.update(f.read_bytes())
    return digest.hexdigest()[:16]


@dataclass
class SDXLComponents:
    """The loaded parts of an SDXL model (all frozen, ``requires_grad=False``)."""

    unet: torch.nn.Module
    vae: torch.nn.Module
    text_encoder: torch.nn.Module
    text_encoder_2: torch.nn.Module
    tokenizer: object
    tokenizer_2: object
    scheduler: object
    """A ``DDPMScheduler`` built from the model's scheduler config (as diffusers' training scripts do)."""
    folder: Path
    config_hash: str
    _pipeline: object = field(default=None, repr=False)
    _lora_state: tuple | None = field(default=None, repr=False)
    """(adapter name or None, scale) currently applied; None = unknown (re-apply before use)."""

    @property
    def identifier(self) -> str:
        """``"<folder>#<config hash>"``: the model as recorded in encoder-fit metadata."""
        return f"{self.folder}#{self.config_hash}"

    @property
    def device(self) -> torch.device:
        return next(self.unet.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        return next(self.unet.parameters()).dtype

    def pipeline(self):
        """A ``StableDiffusionXLPipeline`` sharing these modules (no copy): for LoRA loading and sampling."""
        if self._pipeline is None:
            StableDiffusionXLPipeline = hf.diffusers().StableDiffusionXLPipeline

            self._pipeline = StableDiffusionXLPipeline(
                vae=self.vae,
                text_encoder=self.text_encoder,
                text_encoder_2=self.text_encoder_2,
                tokenizer=self.tokenizer,
                tokenizer_2=self.tokenizer_2,
                unet=self.unet,
                scheduler=self.scheduler,
            )
        return self._pipeline


@contextlib.contextmanager
def _quiet_loading():
    """Hide transformers' "Loading weights" bars and diffusers' LoRA-loading log lines (restored after).

    A failed LoRA load is reported once, as a :class:`GuidanceError`; diffusers would also log it.
    """
    df_logging = hf.diffusers().utils.logging
    hf_logging = hf.transformers().utils.logging

    enabled = hf_logging.is_progress_bar_enabled()
    verbosity = df_logging.get_verbosity()
    hf_logging.disable_progress_bar()
    df_logging.set_verbosity(df_logging.CRITICAL)
    try:
        yield
    finally:
        df_logging.set_verbosity(verbosity)
        if enabled:
            hf_logging.enable_progress_bar()


def _from_pretrained(cls, folder: Path, subfolder: str, **kwargs):
    """``cls.from_pretrained`` offline; falls back to the fp16 variant when only that is present."""
    try:
        return cls.from_pretrained(folder, subfolder=subfolder, local_files_only=True, **kwargs)
    except Exception as exc:  # noqa: BLE001 - missing, corrupt or mismatched files: one message
        error = exc
    if "variant" not in kwargs and any((folder / subfolder).glob("*.fp16.*")):
        try:
            return cls.from_pretrained(
                folder, subfolder=subfolder, local_files_only=True, variant="fp16", **kwargs
            )
        except Exception as exc:  # noqa: BLE001
            error = exc
    raise GuidanceError(f"{folder / subfolder}: cannot load {cls.__name__} ({_short(error)})")


def load_sdxl_components(
    model: str | Path,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
    vae_dtype: torch.dtype | None = None,
) -> SDXLComponents:
    """Load the SDXL components of ``model`` (folder in diffusers layout, or id in the local HF cache).

    ``dtype`` (UNet and text encoders) defaults to fp16 on CUDA, fp32 on CPU. ``vae_dtype``
    defaults to fp32 when the VAE config says ``force_upcast`` (SDXL's VAE overflows in fp16, as
    diffusers' pipelines assume), else ``dtype``. Everything is frozen and in eval mode.
    """
    diffusers = hf.diffusers()
    AutoencoderKL, DDPMScheduler, UNet2DConditionModel = (
        diffusers.AutoencoderKL,
        diffusers.DDPMScheduler,
        diffusers.UNet2DConditionModel,
    )
    transformers = hf.transformers()
    CLIPTextModel, CLIPTextModelWithProjection, CLIPTokenizer = (
        transformers.CLIPTextModel,
        transformers.CLIPTextModelWithProjection,
        transformers.CLIPTokenizer,
    )

    folder = resolve_model_folder(model)
    device = torch.device(device) if device is not None else default_device()
    dtype = dtype or default_dtype(device)
    try:
        tokenizer = CLIPTokenizer.from_pretrained(folder / "tokenizer", local_files_only=True)
        tokenizer_2 = CLIPTokenizer.from_pretrained(folder / "tokenizer_2", local_files_only=True)
        scheduler = DDPMScheduler.from_pretrained(folder, subfolder="scheduler", local_files_only=True)
    except Exception as exc:  # noqa: BLE001
        raise GuidanceError(f"{folder}: cannot load the tokenizers / scheduler ({_short(exc)})") from None
    try:
        vae_config = json.loads((folder / "vae" / "config.json").read_text())
    except (OSError, ValueError) as exc:
        raise GuidanceError(f"{folder / 'vae'}: cannot read config.json ({exc})") from None
    if vae_dtype is None:
        vae_dtype = torch.float32 if vae_config.get("force_upcast", False) else dtype
    with _quiet_loading():
        unet = _from_pretrained(UNet2DConditionModel, folder, "unet", dtype=dtype)
        vae = _from_pretrained(AutoencoderKL, folder, "vae", dtype=vae_dtype)
        text_encoder = _from_pretrained(CLIPTextModel, folder, "text_encoder", dtype=dtype)
        text_encoder_2 = _from_pretrained(CLIPTextModelWithProjection, folder, "text_encoder_2", dtype=dtype)
    if getattr(unet.config, "addition_embed_type", None) != "text_time":
        raise GuidanceError(f"{folder / 'unet'}: not an SDXL UNet (addition_embed_type must be 'text_time')")
    for module in (unet, vae, text_encoder, text_encoder_2):
        module.to(device).eval().requires_grad_(False)
    return SDXLComponents(
        unet=unet,
        vae=vae,
        text_encoder=text_encoder,
        text_encoder_2=text_encoder_2,
        tokenizer=tokenizer,
        tokenizer_2=tokenizer_2,
        scheduler=scheduler,
        folder=folder.resolve(),
        config_hash=model_config_hash(folder),
    )


def as_components(model, device=None, dtype=None) -> SDXLComponents:
    """``model`` if it is already an :class:`SDXLComponents`, else :func:`load_sdxl_components` of it."""
    if isinstance(model, SDXLComponents):
        return model
    return load_sdxl_components(model, device=device, dtype=dtype)


def alphas_cumprod_of(scheduler) -> torch.Tensor:
    """ᾱ_t of a diffusers scheduler, ``(T,)`` float64 (recomputed in float64 from its config)."""
    cfg = scheduler.config
    if cfg.get("trained_betas") is None and cfg.get("beta_schedule") in ("scaled_linear", "linear"):
        return ddpm_alphas_cumprod(
            cfg["num_train_timesteps"], cfg["beta_start"], cfg["beta_end"], cfg["beta_schedule"]
        )
    return torch.as_tensor(scheduler.alphas_cumprod, dtype=torch.float64)


def encode_prompt(
    tokenizers, text_encoders, prompts: list[str], device: torch.device | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """SDXL text conditioning of ``prompts`` (N strings).

    Returns ``(embeds (N, L, D1 + D2), pooled (N, P))``: the penultimate hidden states of both
    CLIP encoders concatenated along features, and the projected pooled output of encoder 2 —
    what ``StableDiffusionXLPipeline.encode_prompt`` computes. Gradients flow when enabled (for
    text-encoder LoRA training).
    """
    hidden, pooled = [], None
    for tokenizer, encoder in zip(tokenizers, text_encoders):
        ids = tokenizer(
            prompts,
            padding="max_length",
            max_length=tokenizer.model_max_length,
            truncation=True,
            return_tensors="pt",
        ).input_ids
        out = encoder(ids.to(device or encoder.device), output_hidden_states=True)
        hidden.append(out.hidden_states[-2])
        pooled = getattr(out, "text_embeds", None)
        if pooled is None:
            pooled = out.pooler_output
    return torch.cat(hidden, dim=-1), pooled


def time_ids(batch: int, values=SDXL_TIME_IDS, device=None, dtype=None) -> torch.Tensor:
    """SDXL ``add_time_ids`` repeated over the batch, ``(B, 6)``."""
    return torch.tensor([list(values)], device=device, dtype=dtype).repeat(batch, 1)


def _short(exc: Exception, n: int = 300) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= n else text[:n] + "..."

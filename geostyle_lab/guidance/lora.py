"""Style extraction: DreamBooth LoRA training on SDXL (docs/method.md §2).

The paper fine-tunes rank-16 LoRA adapters on the SDXL UNet with the DreamBooth objective on the
reference images, prompt "A photo of TOK sculpture", no prior-preservation loss, lr 1e-4, 800
steps. :func:`train_style_lora` follows diffusers' ``train_dreambooth_lora_sdxl.py``:

- LoRA (peft ``LoraConfig``, ``lora_alpha = rank``, gaussian init) on the UNet attention
  projections ``to_q, to_k, to_v, to_out.0``; optionally on both text encoders
  (``q_proj, k_proj, v_proj, out_proj``);
- images resized (shorter side) to ``resolution``, centre- or random-cropped, randomly flipped;
  SDXL time ids ``(original size, crop top-left, target size)`` per image;
- ``z = VAE.encode(x).sample() × scaling``, ``t ~ U{0..T-1}``, ``z_t`` by the model's DDPM schedule,
  loss ``MSE(UNet(z_t, t, text), target)`` with target ``eps`` (``prediction_type="epsilon"``)
  or ``v = sqrt(ᾱ) eps - sqrt(1 - ᾱ) z`` ("v_prediction");
- AdamW (β 0.9/0.999, weight decay 1e-4, eps 1e-8), gradient clipping at 1.0, constant lr;
- output ``pytorch_lora_weights.safetensors`` in diffusers format (``get_peft_model_state_dict`` +
  ``convert_state_dict_to_diffusers`` + ``StableDiffusionXLPipeline.save_lora_weights``), which
  ``StableDiffusionXLPipeline.load_lora_weights`` and :class:`SDXLGuidance` load.

Differences from the script: flips are drawn per step (the script flips each image once, at load
time); transparent images are composited on white (the script drops alpha). All randomness comes
from ``seed``. See notebooks/01_style_extraction.ipynb.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from geostyle_lab.errors import ConfigError, GuidanceError, ShapeError
from geostyle_lab.guidance import hf
from geostyle_lab.guidance.references_io import read_image
from geostyle_lab.guidance.sdxl_lora import _loaded_adapters
from geostyle_lab.guidance.sdxl_models import (
    SDXLComponents,
    alphas_cumprod_of,
    default_device,
    encode_prompt,
    load_sdxl_components,
)

__all__ = [
    "DREAMBOOTH_PROMPT",
    "IMAGE_EXTENSIONS",
    "LORA_WEIGHT_NAME",
    "StyleLoRA",
    "load_style_images",
    "prepare_image",
    "train_style_lora",
]

#: DreamBooth instance prompt of the paper.
DREAMBOOTH_PROMPT = "A photo of TOK sculpture"
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")
LORA_WEIGHT_NAME = "pytorch_lora_weights.safetensors"
UNET_TARGETS = ("to_k", "to_q", "to_v", "to_out.0")
TEXT_TARGETS = ("q_proj", "k_proj", "v_proj", "out_proj")
ADAPTER = "geostyle_train"


@dataclass
class StyleLoRA:
    """Result of :func:`train_style_lora`."""

    state_dict: dict[str, torch.Tensor]
    """Diffusers-format LoRA weights (keys ``unet.…``, ``text_encoder.…``), CPU, as saved;
    ``SDXLGuidance(lora=state_dict)`` and ``load_lora_weights`` accept it."""
    path: Path | None
    """The written ``pytorch_lora_weights.safetensors`` (None without ``out_dir``)."""
    losses: list[float] = field(default_factory=list)
    """Training loss per step."""
    config: dict = field(default_factory=dict)
    """The training settings (also written to ``train_config.json``)."""


# ----------------------------------------------------------------------------------------------
# Images
# ----------------------------------------------------------------------------------------------


def load_style_images(images) -> list[torch.Tensor]:
    """The training images as a list of ``(3, H, W)`` tensors in [0, 1].

    ``images``: a folder (every png/jpg/webp/bmp/tif file in it, sorted), a list of image files,
    a list of ``(3, H, W)`` tensors, or a ``(N, 3, H, W)`` tensor. An empty folder, a missing
    path or an unreadable file raises :class:`GuidanceError`.
    """
    if isinstance(images, torch.Tensor):
        if images.dim() != 4 or images.shape[1] != 3:
            raise ShapeError(f"images must be (N, 3, H, W), got {tuple(images.shape)}")
        out = list(images.float().clamp(0, 1))
    elif isinstance(images, (str, Path)):
        folder = Path(images).expanduser()
        if not folder.is_dir():
            raise GuidanceError(f"{folder}: image folder not found")
        files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
        if not files:
            raise GuidanceError(f"{folder}: no images ({', '.join(IMAGE_EXTENSIONS)}) in the folder")
        out = [read_image(p, alpha=False) for p in files]
    else:
        out = []
        for item in images:
            if isinstance(item, torch.Tensor):
                if item.dim() != 3 or item.shape[0] != 3:
                    raise ShapeError(f"each image must be (3, H, W), got {tuple(item.shape)}")
                out.append(item.float().clamp(0, 1))
            else:
                path = Path(item)
                if not path.is_file():
                    raise GuidanceError(f"{path}: image file not found")
                out.append(read_image(path, alpha=False))
    if not out:
        raise GuidanceError("no training images")
    return out


def prepare_image(image: torch.Tensor, resolution: int) -> tuple[torch.Tensor, tuple[int, int]]:
    """Resize ``image (3, H, W)`` so its shorter side is ``resolution`` (antialiased bilinear).

    Returns the resized image and the original size ``(H, W)`` (SDXL's first time ids).
    """
    h, w = image.shape[-2:]
    scale = resolution / min(h, w)
    size = (max(resolution, round(h * scale)), max(resolution, round(w * scale)))
    resized = F.interpolate(image[None], size=size, mode="bilinear", align_corners=False, antialias=True)[0]
    return resized.clamp(0, 1), (int(h), int(w))


def _crop(image: torch.Tensor, resolution: int, center: bool, generator: torch.Generator):
    """(3, r, r) crop and its top-left corner (top, left)."""
    h, w = image.shape[-2:]
    if center:
        top, left = (h - resolution) // 2, (w - resolution) // 2
    else:
        top = int(torch.randint(0, h - resolution + 1, (1,), generator=generator))
        left = int(torch.randint(0, w - resolution + 1, (1,), generator=generator))
    return image[:, top : top + resolution, left : left + resolution], (top, left)


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


def _lora_state_dicts(components, train_text_encoder: bool) -> dict[str, dict]:
    """Diffusers-format LoRA layers per component (what ``save_lora_weights`` takes)."""
    convert_state_dict_to_diffusers = hf.diffusers().utils.convert_state_dict_to_diffusers
    get_peft_model_state_dict = hf.peft().utils.get_peft_model_state_dict

    def grab(module, prefix=""):
        sd = get_peft_model_state_dict(module, adapter_name=ADAPTER, save_embedding_layers=False)
        sd = convert_state_dict_to_diffusers(sd)
        return {prefix + k: v.detach().to("cpu", torch.float32).contiguous() for k, v in sd.items()}

    layers = {"unet_lora_layers": grab(components.unet)}
    if train_text_encoder:
        # transformers 5 dropped CLIPTextModel's "text_model." level; write it back so that files
        # load with transformers 4 stacks too (diffusers strips it again for transformers 5).
        te_prefix = "" if hasattr(components.text_encoder, "text_model") else "text_model."
        layers["text_encoder_lora_layers"] = grab(components.text_encoder, te_prefix)
        layers["text_encoder_2_lora_layers"] = grab(components.text_encoder_2)
    return layers


def _adapter_metadata(components, train_text_encoder: bool) -> dict:
    meta = {"unet_lora_adapter_metadata": components.unet.peft_config[ADAPTER].to_dict()}
    if train_text_encoder:
        meta["text_encoder_lora_adapter_metadata"] = components.text_encoder.peft_config[ADAPTER].to_dict()
        meta["text_encoder_2_lora_adapter_metadata"] = components.text_encoder_2.peft_config[
            ADAPTER
        ].to_dict()
    return meta


def _save(folder: Path, components, train_text_encoder: bool) -> Path:
    StableDiffusionXLPipeline = hf.diffusers().StableDiffusionXLPipeline

    folder.mkdir(parents=True, exist_ok=True)
    StableDiffusionXLPipeline.save_lora_weights(
        save_directory=str(folder),
        weight_name=LORA_WEIGHT_NAME,
        safe_serialization=True,
        **_lora_state_dicts(components, train_text_encoder),
        **_adapter_metadata(components, train_text_encoder),
    )
    return folder / LORA_WEIGHT_NAME


def _packed(layers: dict[str, dict]) -> dict[str, torch.Tensor]:
    prefixes = {"unet_lora_layers": "unet", "text_encoder_lora_layers": "text_encoder",
                "text_encoder_2_lora_layers": "text_encoder_2"}  # fmt: skip
    return {f"{prefixes[name]}.{k}": v for name, sd in layers.items() for k, v in sd.items()}


def _check_out_dir(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"{out_dir}: exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise ConfigError(f"{out_dir}: output folder exists and is not empty (use --overwrite to replace it)")


def train_style_lora(
    images,
    model,
    rank: int = 16,
    steps: int = 800,
    lr: float = 1e-4,
    prompt: str = DREAMBOOTH_PROMPT,
    resolution: int = 1024,
    batch_size: int = 1,
    train_text_encoder: bool = False,
    mixed_precision: str | None = None,
    gradient_checkpointing: bool = False,
    center_crop: bool = True,
    random_flip: bool = True,
    checkpoint_every: int | None = None,
    out_dir: str | Path | None = None,
    seed: int = 0,
    device: torch.device | str | None = None,
    overwrite: bool = False,
    progress: bool = False,
    max_grad_norm: float = 1.0,
    weight_decay: float = 1e-4,
    text_encoder_lr: float | None = None,
    text_encoder_weight_decay: float | None = None,
) -> StyleLoRA:
    """DreamBooth LoRA on SDXL from style ``images`` (no prior preservation). See the module docstring.

    Args:
        images: folder, list of files, list of ``(3, H, W)`` tensors or ``(N, 3, H, W)`` in [0, 1].
        model: model folder in diffusers layout / local HF id, or loaded :class:`SDXLComponents`
            (trained in place: the adapter is removed again at the end, the weights are unchanged).
        rank: LoRA rank (paper: 16; ``lora_alpha = rank``).
        steps, lr: optimizer steps and AdamW learning rate (paper: 800, 1e-4).
        prompt: instance prompt (paper: "A photo of TOK sculpture").
        resolution: training resolution (SDXL: 1024; the tiny model: 32 or 64).
        batch_size: images per step.
        train_text_encoder: also train LoRA on both text encoders (the official ``train.sh`` does).
        weight_decay: AdamW weight decay of the UNet LoRA (diffusers' default 1e-4).
        text_encoder_lr, text_encoder_weight_decay: the text encoders' AdamW group (None: ``lr``
            and ``weight_decay``, one group; official ``train.sh``: 5e-6 and 1e-3).
        mixed_precision: None (fp32), "fp16" or "bf16": frozen weights in that dtype, LoRA in fp32,
            autocast (CUDA only; fp16 uses a gradient scaler).
        gradient_checkpointing: trade compute for memory in the UNet (and text encoders).
        center_crop: centre crop (else random crop); random_flip: horizontal flip with p = 0.5.
        checkpoint_every: also save ``out_dir/checkpoint-<step>/`` every that many steps.
        out_dir: folder of ``pytorch_lora_weights.safetensors`` and ``train_config.json`` (None: no files).
        seed: seeds the LoRA init, flips, crops, timesteps, noise and VAE samples.
        overwrite: allow a non-empty ``out_dir``.
        progress: show a tqdm progress bar.
    """
    LoraConfig = hf.peft().LoraConfig  # noqa: N806 (a class)
    mixed_precision = _check_training_args(rank, steps, batch_size, resolution, lr, text_encoder_lr,
                                           weight_decay, text_encoder_weight_decay, mixed_precision,
                                           checkpoint_every, out_dir)
    out_dir = Path(out_dir) if out_dir is not None else None
    if out_dir is not None:
        _check_out_dir(out_dir, overwrite)
    pictures = load_style_images(images)
    components, device = _training_components(model, device, mixed_precision)
    unet, vae = components.unet, components.vae
    weight_dtype = components.dtype
    autocast_dtype = weight_dtype if weight_dtype != torch.float32 and device.type == "cuda" else None
    text_encoders = (components.text_encoder, components.text_encoder_2)
    tokenizers = (components.tokenizer, components.tokenizer_2)

    prediction_type = components.scheduler.config.get("prediction_type", "epsilon")
    if prediction_type not in ("epsilon", "v_prediction"):
        raise GuidanceError(f"unsupported scheduler prediction_type {prediction_type!r}")
    _add_adapters(LoraConfig, unet, text_encoders, rank, seed, train_text_encoder, device)
    trained = [unet, *text_encoders] if train_text_encoder else [unet]
    was_checkpointing = getattr(unet, "is_gradient_checkpointing", False)
    try:
        params, groups = _lora_parameters(trained, unet, lr, weight_decay, text_encoder_lr,
                                          text_encoder_weight_decay)
        _train_mode(trained, unet, gradient_checkpointing)

        alphas_cumprod = alphas_cumprod_of(components.scheduler).to(device)
        generator = torch.Generator().manual_seed(seed)
        prepared = [prepare_image(p, resolution) for p in pictures]
        optimizer = torch.optim.AdamW(groups, lr=lr, betas=(0.9, 0.999), weight_decay=weight_decay, eps=1e-8)
        scaler = torch.amp.GradScaler("cuda") if autocast_dtype == torch.float16 else None
        config = dict(
            prompt=prompt, rank=rank, steps=steps, lr=lr, resolution=resolution, batch_size=batch_size,
            train_text_encoder=train_text_encoder, mixed_precision=mixed_precision,
            gradient_checkpointing=gradient_checkpointing, center_crop=center_crop, random_flip=random_flip,
            weight_decay=weight_decay, text_encoder_lr=text_encoder_lr,
            text_encoder_weight_decay=text_encoder_weight_decay,
            seed=seed, num_images=len(pictures), model=str(components.folder),
            model_config_hash=components.config_hash, prediction_type=prediction_type,
        )  # fmt: skip

        prompt_inputs = (tokenizers, text_encoders, [prompt], device)
        with torch.no_grad():  # the prompt's embeddings, once, when the text encoders stay frozen
            frozen_text = None if train_text_encoder else encode_prompt(*prompt_inputs)

        losses: list[float] = []
        bar = tqdm(range(steps), desc="train LoRA", unit="step", disable=not progress)
        for step in bar:
            x, time_ids = _training_batch(prepared, batch_size, resolution, random_flip, center_crop,
                                          generator, device)
            z_t, t, target = _noised_latents(vae, x, alphas_cumprod, prediction_type, generator, device)
            pred = _predict(unet, z_t, t, time_ids, frozen_text, prompt_inputs, weight_dtype, autocast_dtype)
            loss = F.mse_loss(pred.float(), target.float(), reduction="mean")
            if not math.isfinite(float(loss.detach())):
                raise GuidanceError(f"LoRA training diverged at step {step} (loss {float(loss)})")
            _optimizer_step(loss, optimizer, scaler, params, max_grad_norm)
            losses.append(float(loss.detach()))
            bar.set_postfix(loss=f"{losses[-1]:.4f}")
            if checkpoint_every and (step + 1) % checkpoint_every == 0 and step + 1 < steps:
                _save(out_dir / f"checkpoint-{step + 1}", components, train_text_encoder)
        bar.close()
        layers = _lora_state_dicts(components, train_text_encoder)
        path = None
        if out_dir is not None:
            path = _save(out_dir, components, train_text_encoder)
            (out_dir / "train_config.json").write_text(json.dumps({**config, "losses": losses}, indent=2))
    finally:
        _remove_adapters(components, trained, was_checkpointing, gradient_checkpointing)
    return StyleLoRA(state_dict=_packed(layers), path=path, losses=losses, config=config)


def _check_training_args(rank, steps, batch_size, resolution, lr, text_encoder_lr, weight_decay,
                         text_encoder_weight_decay, mixed_precision, checkpoint_every, out_dir) -> str | None:
    """Refuse impossible training settings (one-line ConfigError); the mixed precision, ``"no"`` as None."""
    if rank < 1 or steps < 1 or batch_size < 1 or resolution < 8:
        raise ConfigError(f"need rank, steps, batch_size >= 1 and resolution >= 8, got {rank}, {steps}, "
                          f"{batch_size}, {resolution}")  # fmt: skip
    if not lr > 0 or (text_encoder_lr is not None and not text_encoder_lr > 0):
        raise ConfigError(f"lr and text_encoder_lr must be positive, got {lr}, {text_encoder_lr}")
    if weight_decay < 0 or (text_encoder_weight_decay is not None and text_encoder_weight_decay < 0):
        raise ConfigError(f"weight decays must be >= 0, got {weight_decay}, {text_encoder_weight_decay}")
    if mixed_precision not in (None, "no", "fp16", "bf16"):
        raise ConfigError(f"mixed_precision must be None, 'fp16' or 'bf16', got {mixed_precision!r}")
    if checkpoint_every is not None and (checkpoint_every < 1 or out_dir is None):
        raise ConfigError("checkpoint_every needs out_dir and a positive number of steps")
    return None if mixed_precision == "no" else mixed_precision


def _training_components(model, device, mixed_precision) -> tuple[SDXLComponents, torch.device]:
    """The components to train (given ones must carry no LoRA) and their device."""
    if isinstance(model, SDXLComponents):
        if _loaded_adapters(model):
            raise ConfigError("train_style_lora needs components without a loaded LoRA (load fresh ones)")
        return model, model.device
    device = torch.device(device) if device is not None else default_device()
    if mixed_precision is not None and device.type != "cuda":
        raise ConfigError(f"mixed_precision={mixed_precision!r} needs a CUDA device, got {device}")
    weight_dtype = {None: torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}[mixed_precision]
    return load_sdxl_components(model, device=device, dtype=weight_dtype, vae_dtype=torch.float32), device


def _add_adapters(LoraConfig, unet, text_encoders, rank: int, seed: int, train_text_encoder: bool,  # noqa: N803
                  device) -> None:
    """The LoRA adapters (peft's ``LoraConfig``) initialized from ``seed``, the global RNG state kept;
    their parameters train in fp32 whatever the frozen weights are."""
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        unet.add_adapter(
            LoraConfig(
                r=rank, lora_alpha=rank, init_lora_weights="gaussian", target_modules=list(UNET_TARGETS)
            ),
            adapter_name=ADAPTER,
        )
        if train_text_encoder:
            for encoder in text_encoders:
                encoder.add_adapter(
                    LoraConfig(r=rank, lora_alpha=rank, init_lora_weights="gaussian",
                               target_modules=list(TEXT_TARGETS)),
                    adapter_name=ADAPTER,
                )  # fmt: skip


def _lora_parameters(trained, unet, lr, weight_decay, text_encoder_lr, text_encoder_weight_decay):
    """The LoRA parameters of the ``trained`` modules (made fp32, trainable) and their AdamW groups."""
    params, groups = [], []
    for module in trained:
        own = []
        for name, p in module.named_parameters():
            if "lora_" in name and ADAPTER in name:
                p.data = p.data.float()
                p.requires_grad_(True)
                own.append(p)
        params.extend(own)
        if module is unet:
            groups.append({"params": own, "lr": lr, "weight_decay": weight_decay})
        else:
            groups.append({"params": own,
                           "lr": lr if text_encoder_lr is None else text_encoder_lr,
                           "weight_decay": weight_decay if text_encoder_weight_decay is None
                           else text_encoder_weight_decay})
    # one group when every LoRA shares the UNet's settings (the kit default)
    if all(g["lr"] == lr and g["weight_decay"] == weight_decay for g in groups):
        groups = [{"params": params, "lr": lr, "weight_decay": weight_decay}]
    return params, groups


def _train_mode(trained, unet, gradient_checkpointing: bool) -> None:
    """The ``trained`` modules in training mode, with gradient checkpointing if asked for."""
    if gradient_checkpointing:
        unet.enable_gradient_checkpointing()
        for encoder in trained:
            if encoder is not unet:
                _checkpointing(encoder, True)
    for module in trained:
        module.train()


def _predict(unet, z_t, t, time_ids, frozen_text, prompt_inputs, weight_dtype, autocast_dtype):
    """The UNet's prediction for the noised latents ``z_t`` at ``t``, conditioned on the prompt's
    ``(embeds, pooled)``: ``frozen_text``, or encoded now from ``prompt_inputs`` (the arguments of
    :func:`encode_prompt`); under autocast (the text encoders too) when ``autocast_dtype`` is set."""
    batch_size = z_t.shape[0]
    with torch.autocast(t.device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
        embeds, pooled = frozen_text if frozen_text is not None else encode_prompt(*prompt_inputs)
        embeds = embeds.expand(batch_size, -1, -1)
        pooled = pooled.expand(batch_size, -1)
        return unet(
            z_t.to(weight_dtype) if autocast_dtype is None else z_t,
            t,
            encoder_hidden_states=embeds.to(weight_dtype) if autocast_dtype is None else embeds,
            added_cond_kwargs={"text_embeds": pooled, "time_ids": time_ids.to(pooled.dtype)},
        ).sample


def _training_batch(prepared, batch_size, resolution, random_flip, center_crop, generator, device):
    """A batch of (flipped, cropped) images ``(B, 3, R, R)`` and their SDXL time ids ``(B, 6)``."""
    idx = torch.randint(0, len(prepared), (batch_size,), generator=generator).tolist()
    pixels, ids = [], []
    for i in idx:
        image, original = prepared[i]
        if random_flip and float(torch.rand((), generator=generator)) < 0.5:
            image = image.flip(-1)
        crop, corner = _crop(image, resolution, center_crop, generator)
        pixels.append(crop)
        ids.append([*original, *corner, resolution, resolution])
    x = torch.stack(pixels).to(device)
    return x, torch.tensor(ids, dtype=torch.float32, device=device)


def _noised_latents(vae, x, alphas_cumprod, prediction_type, generator, device):
    """The VAE latents of ``x`` noised at random timesteps: ``(z_t, t, target)`` of the denoising loss."""
    num_t = alphas_cumprod.shape[0]
    batch_size = x.shape[0]
    with torch.no_grad():
        dist = vae.encode((2 * x - 1).to(vae.dtype)).latent_dist
        z = dist.mean + dist.std * torch.randn(dist.mean.shape, generator=generator).to(
            device, dist.mean.dtype
        )
        shift = getattr(vae.config, "shift_factor", None) or 0.0
        z = ((z - shift) * vae.config.scaling_factor).float()
    noise = torch.randn(z.shape, generator=generator).to(device)
    t = torch.randint(0, num_t, (batch_size,), generator=generator).to(device)
    abar = alphas_cumprod[t].float().view(-1, 1, 1, 1)
    z_t = abar.sqrt() * z + (1 - abar).sqrt() * noise
    target = noise if prediction_type == "epsilon" else abar.sqrt() * noise - (1 - abar).sqrt() * z
    return z_t, t, target


def _optimizer_step(loss, optimizer, scaler, params, max_grad_norm: float) -> None:
    """Backward, clip the gradient norm of ``params``, step (through the fp16 gradient scaler if any)."""
    optimizer.zero_grad(set_to_none=True)
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.unscale_(optimizer)
        torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
        scaler.step(optimizer)
        scaler.update()
    else:
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
        optimizer.step()


def _remove_adapters(components, trained, was_checkpointing: bool, gradient_checkpointing: bool) -> None:
    """Leave ``components`` as they came: adapters deleted, frozen, eval mode."""
    unet = components.unet
    if ADAPTER in (getattr(unet, "peft_config", None) or {}):
        unet.delete_adapters(ADAPTER)
    for encoder in (components.text_encoder, components.text_encoder_2):
        if ADAPTER in (getattr(encoder, "peft_config", None) or {}):
            encoder.delete_adapter(ADAPTER)
    if gradient_checkpointing and not was_checkpointing:
        unet.disable_gradient_checkpointing()
        for encoder in trained[1:]:
            _checkpointing(encoder, False)
    for module in trained:
        module.eval().requires_grad_(False)
    components._lora_state = None


def _checkpointing(encoder, enable: bool) -> None:
    """Gradient checkpointing of a transformers model (``activation_checkpointing_*`` since v5)."""
    verb = "enable" if enable else "disable"
    method = getattr(encoder, f"activation_checkpointing_{verb}", None) or getattr(
        encoder, f"gradient_checkpointing_{verb}"
    )
    method()

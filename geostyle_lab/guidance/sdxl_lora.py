"""LoRA adapters on SDXL components: load a style LoRA under its own adapter name, activate one.

Several guidances may share one set of components with different LoRAs (the notebooks do); each
loads its LoRA under a fresh adapter name (:func:`load_lora`) and makes it the only active one
before it predicts noise (:func:`activate_lora`). Loading goes through diffusers'
``StableDiffusionXLPipeline.load_lora_weights``, so any format it reads works; a file that does not
fit the model raises :class:`~geostyle_lab.errors.GuidanceError` and leaves the components as they
were. Training a LoRA is :mod:`geostyle_lab.guidance.lora`.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch

from geostyle_lab.errors import GuidanceError
from geostyle_lab.guidance import hf
from geostyle_lab.guidance.sdxl_models import SDXLComponents, _quiet_loading, _short

__all__ = ["LORA_ADAPTER", "activate_lora", "load_lora"]

#: The adapter name of a loaded style LoRA ("style", then "style_1", ... when taken).
LORA_ADAPTER = "style"


def _lora_source(lora) -> tuple[object, dict]:
    """``(argument, kwargs)`` for ``load_lora_weights`` from a file, a folder or a state dict."""
    if isinstance(lora, dict):
        return lora, {}
    path = Path(lora).expanduser()
    if path.is_file():
        return str(path.parent), {"weight_name": path.name}
    if path.is_dir():
        for name in ("pytorch_lora_weights.safetensors", "pytorch_lora_weights.bin"):
            if (path / name).is_file():
                return str(path), {"weight_name": name}
        candidates = sorted(path.glob("*.safetensors")) or sorted(path.glob("*.bin"))
        if len(candidates) == 1:
            return str(path), {"weight_name": candidates[0].name}
        what = "no" if not candidates else "several"
        raise GuidanceError(f"{path}: {what} LoRA weight files (*.safetensors / *.bin) in the folder")
    raise GuidanceError(f"{lora}: LoRA file or folder not found")


def _count_adapted(module: torch.nn.Module, adapter: str) -> int:
    base = hf.peft().tuners.tuners_utils.BaseTunerLayer
    return sum(
        1 for m in module.modules() if isinstance(m, base) and adapter in getattr(m, "lora_A", {})
    )


def _loaded_adapters(components: SDXLComponents) -> set[str]:
    names: set[str] = set()
    for module in (components.unet, components.text_encoder, components.text_encoder_2):
        names.update(getattr(module, "peft_config", None) or {})
    return names


def load_lora(components: SDXLComponents, lora, adapter_name: str | None = None) -> tuple[str, int]:
    """Load a LoRA (file, folder, or state dict; any format ``load_lora_weights`` accepts).

    Goes through ``StableDiffusionXLPipeline.load_lora_weights`` on a pipeline assembled from
    ``components``, under a fresh adapter name ("style", "style_1", ...). Returns
    ``(adapter name, number of adapted layers)``; activate it with :func:`activate_lora`. A file
    that does not fit the model (unknown layers, wrong shapes, not a LoRA) raises
    :class:`GuidanceError` and leaves the components as they were.
    """
    source, kwargs = _lora_source(lora)
    name = lora if not isinstance(lora, dict) else "LoRA state dict"
    pipe = components.pipeline()
    modules = (components.unet, components.text_encoder, components.text_encoder_2)
    taken = _loaded_adapters(components)
    if adapter_name is None:
        adapter_name = LORA_ADAPTER
        k = 0
        while adapter_name in taken:
            k += 1
            adapter_name = f"{LORA_ADAPTER}_{k}"
    elif adapter_name in taken:
        raise GuidanceError(f"{name}: a LoRA named {adapter_name!r} is already loaded into this model")
    components._lora_state = None
    try:
        state_dict, _ = pipe.lora_state_dict(
            source, local_files_only=True, unet_config=pipe.unet.config, **kwargs
        )
    except Exception as exc:  # noqa: BLE001 - unreadable or foreign files surface as one message
        raise GuidanceError(f"{name}: cannot read LoRA weights ({type(exc).__name__}: {exc})") from None
    if not state_dict or not any("lora" in k for k in state_dict):
        raise GuidanceError(f"{name}: no LoRA weights in the file")
    n_down = sum(1 for k in state_dict if _is_down_key(k))
    try:
        with warnings.catch_warnings(), _quiet_loading():
            warnings.simplefilter("ignore")
            pipe.load_lora_weights(source, adapter_name=adapter_name, local_files_only=True, **kwargs)
    except Exception as exc:  # noqa: BLE001
        _unload(components, adapter_name)
        raise GuidanceError(
            f"{name}: LoRA does not fit the model ({type(exc).__name__}: {_short(exc)})"
        ) from None
    adapted = sum(_count_adapted(m, adapter_name) for m in modules)
    if adapted == 0 or (n_down and adapted != n_down):
        _unload(components, adapter_name)
        raise GuidanceError(
            f"{name}: LoRA does not fit the model "
            f"({n_down} LoRA layers in the file, {adapted} matched the model)"
        )
    return adapter_name, adapted


def _is_down_key(key: str) -> bool:
    """A LoRA "down" (A) weight in diffusers, peft or kohya naming: one per adapted layer."""
    return key.endswith("weight") and any(
        s in key for s in ("lora_A.", "lora.down.", "lora_down.", "lora_linear_layer.down.")
    )


def _unload(components: SDXLComponents, adapter_name: str) -> None:
    """Delete ``adapter_name`` wherever it was (partly) loaded."""
    for module in (components.unet, components.text_encoder, components.text_encoder_2):
        if adapter_name in (getattr(module, "peft_config", None) or {}):
            delete = (
                getattr(module, "delete_adapters", None) or module.delete_adapter
            )  # diffusers / transformers
            try:
                delete(adapter_name)
            except Exception:  # noqa: BLE001 - best effort cleanup after a failed load
                pass
    components._lora_state = None


def activate_lora(components: SDXLComponents, adapter_name: str | None, scale: float = 1.0) -> None:
    """Make ``adapter_name`` (None: no LoRA) the only active LoRA, with ``scale``, on all components.

    Components can be shared by several guidances with different LoRAs; each call applies its own
    (a no-op when it is already applied).
    """
    state = (adapter_name, float(scale))
    if components._lora_state == state:
        return
    if _loaded_adapters(components):
        pipe = components.pipeline()
        if adapter_name is None:
            pipe.disable_lora()
        else:
            pipe.enable_lora()
            pipe.set_adapters([adapter_name], adapter_weights=[float(scale)])
    components._lora_state = state

"""Guidance backends: score distillation (SDS) from a diffusion prior.

A guidance is called on rendered images and the views they were rendered from::

    out = guidance(images, views=None, generator=None)   # images: (B, 3, H, W) in [0, 1], with grad
    out["sds"]        # scalar loss; its gradient reaches ``images``
    out["t"]          # (B,) long, the sampled timesteps
    out["grad_norm"]  # float, norm of the SDS gradient g on the latents (diagnostic)

Backends are interchangeable in the pipeline:

- :class:`ReferenceGuidance` (offline default): the closed-form denoiser of an augmented
  reference image set. It memorizes the references; it is not the paper's prior.
- :class:`OracleGuidance` (benchmarks, tests): the L2 to a known target mesh rendered from the
  same views; the ceiling the priors are measured against.
- :class:`SDXLGuidance`: the paper's SDXL UNet with a DreamBooth LoRA and the approximate
  linear encoder (:func:`fit_linear_encoder`, :class:`LinearEncoder`, :func:`train_style_lora`;
  :func:`build_tiny_sdxl` builds random-weight SDXL-shaped components for offline tests).

The SDS math both use is in :mod:`geostyle_lab.guidance.sds`. See notebooks/01_style_extraction.ipynb.
"""

from __future__ import annotations

import importlib

from geostyle_lab.guidance.base import Guidance
from geostyle_lab.guidance.sds import SDSConfig

# Backends load on first access: ``import geostyle_lab.guidance.sds`` stays light, and the
# diffusers / transformers imports of the SDXL backend happen only when it is used.
_LAZY = {
    "ReferenceGuidance": "geostyle_lab.guidance.reference",
    "OracleGuidance": "geostyle_lab.guidance.oracle",
    "References": "geostyle_lab.guidance.references_io",
    "load_references": "geostyle_lab.guidance.references_io",
    "render_references": "geostyle_lab.guidance.references_io",
    "SDXLGuidance": "geostyle_lab.guidance.sdxl",
    "fit_linear_encoder": "geostyle_lab.guidance.encoder",
    "LinearEncoder": "geostyle_lab.guidance.encoder",
    "train_style_lora": "geostyle_lab.guidance.lora",
    "build_tiny_sdxl": "geostyle_lab.guidance.tiny",
}

__all__ = [
    "Guidance",
    "LinearEncoder",
    "OracleGuidance",
    "ReferenceGuidance",
    "References",
    "SDSConfig",
    "SDXLGuidance",
    "build_tiny_sdxl",
    "fit_linear_encoder",
    "load_references",
    "render_references",
    "train_style_lora",
]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'geostyle_lab.guidance' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))

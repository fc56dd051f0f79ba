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

The SDS math both use is in :mod:`geostyle_lab.guidance.sds`; diffusers, transformers and peft are
imported on first use, by :mod:`geostyle_lab.guidance.hf` only. See notebooks/01_style_extraction.ipynb.
"""

from __future__ import annotations

from geostyle_lab.guidance.base import Guidance
from geostyle_lab.guidance.encoder import LinearEncoder, fit_linear_encoder
from geostyle_lab.guidance.lora import train_style_lora
from geostyle_lab.guidance.oracle import OracleGuidance
from geostyle_lab.guidance.reference import ReferenceGuidance
from geostyle_lab.guidance.references_io import References, load_references, render_references
from geostyle_lab.guidance.sds import SDSConfig
from geostyle_lab.guidance.sdxl import SDXLGuidance
from geostyle_lab.guidance.tiny import build_tiny_sdxl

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

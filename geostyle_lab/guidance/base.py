"""The guidance interface shared by all backends.

A guidance turns rendered images into an SDS loss::

    out = guidance(images, views=None, generator=None)

- ``images: (B, 3, H, W)`` in [0, 1], carrying gradients (the renderer's output, composited on
  its background colour);
- ``views``: the :class:`geostyle_lab.render.Views` the images were rendered from (or any object
  with ``.azimuth`` / ``.elevation`` ``(B,)`` tensors in degrees), or None; backends that do not
  condition on the view ignore it;
- ``generator``: the source of the timesteps and noise (a ``torch.Generator`` on any device;
  draws happen on its device and move to the images'), or None for torch's global generator.

It returns a dict with at least ``"sds"`` (scalar tensor whose gradient reaches ``images``),
``"t"`` (``(B,)`` long timesteps) and ``"grad_norm"`` (float, norm of the SDS gradient g).
The pipeline multiplies ``out["sds"]`` by its own weight. See notebooks/01_style_extraction.ipynb.
"""

from __future__ import annotations

import abc

import torch
from torch import nn

from geostyle_lab.errors import ShapeError


def check_images(images: torch.Tensor) -> None:
    """Raise :class:`ShapeError` unless ``images`` is a ``(B, 3, H, W)`` tensor, ``ValueError``
    unless it is floating point."""
    if not isinstance(images, torch.Tensor):
        raise TypeError(f"images must be a torch.Tensor (B, 3, H, W), got {type(images).__name__}")
    if images.dim() != 4 or images.shape[1] != 3:
        raise ShapeError(f"images must be (B, 3, H, W), got {tuple(images.shape)}")
    if not images.is_floating_point():
        raise ValueError(f"images must be floating point in [0, 1], got {images.dtype}")


class Guidance(nn.Module, abc.ABC):
    """Abstract base class of guidance backends (see the module docstring for the contract).

    ``blur`` (float, fraction of the image side, default 0) is the std of the Gaussian blur the
    backend applies to its SDS gradient (:func:`geostyle_lab.guidance.sds.blur_gradient`); the
    pipeline sets it every iteration from ``StylizeConfig.sds_blur`` (coarse to fine).
    """

    blur: float = 0.0

    @abc.abstractmethod
    def forward(
        self,
        images: torch.Tensor,
        views=None,
        generator: torch.Generator | None = None,
    ) -> dict:
        """SDS loss terms and diagnostics for rendered ``images: (B, 3, H, W)`` in [0, 1]."""

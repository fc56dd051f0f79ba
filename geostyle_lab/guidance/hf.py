"""The Hugging Face libraries of the SDXL backend (diffusers, transformers, peft), imported here only.

They take seconds to import and only the SDXL backend, its encoder fitting and LoRA training use
them, so each is imported on first use, by one function of this module; every other module asks
here (``diffusers().AutoencoderKL``), so that ``import geostyle_lab.guidance`` stays light and the
offline reference prior never loads them.
"""

from __future__ import annotations


def diffusers():
    """The ``diffusers`` package, with ``diffusers.utils`` (logging, state-dict conversion)."""
    import diffusers
    import diffusers.utils

    return diffusers


def transformers():
    """The ``transformers`` package, with ``transformers.utils.logging``."""
    import transformers
    import transformers.utils.logging

    return transformers


def peft():
    """The ``peft`` package, with ``peft.utils`` and ``peft.tuners.tuners_utils``."""
    import peft
    import peft.tuners.tuners_utils
    import peft.utils

    return peft

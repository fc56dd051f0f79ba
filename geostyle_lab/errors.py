"""Exception types shared by the whole kit.

Every error a user can cause with bad input derives from :class:`GeoStyleError`. The
``geostyle`` command catches these and prints one line on stderr with exit code 2, no
traceback. Messages name the file (when there is one) and the problem.
"""

from __future__ import annotations


class GeoStyleError(Exception):
    """Base class of user-facing errors (bad input, missing files, inconsistent options)."""


class MeshError(GeoStyleError):
    """A mesh file is missing, unreadable or unusable."""


class ConfigError(GeoStyleError):
    """A configuration value or command-line option is invalid."""


class PartsError(GeoStyleError):
    """Part labels are missing, malformed or inconsistent with the mesh."""


class GuidanceError(GeoStyleError):
    """A guidance backend cannot be built (missing model folder, bad images, bad LoRA...)."""

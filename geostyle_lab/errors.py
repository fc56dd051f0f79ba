"""Exception types shared by the whole kit.

Every error a user can cause with bad input derives from :class:`GeoStyleError`. The
``geostyle`` command catches these and prints one line on stderr with exit code 2, no
traceback. Messages name the file (when there is one) and the problem.
"""

from __future__ import annotations

import errno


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


class ShapeError(GeoStyleError, ValueError):
    """An array or tensor argument has the wrong shape (or dtype); the message names the expected
    dimensions, e.g. ``faces must be (F, 3) int64, got (F, 4)``. Raised by every shape check; a
    :class:`ValueError` too, so ``except ValueError`` keeps catching it."""


class OutputError(GeoStyleError):
    """An output file or folder cannot be written (read-only, full disk, a file in the way...)."""


def describe_write_error(exc: BaseException, path=None) -> str:
    """One line for a failed write: ``PATH: cannot write (reason); what to do``.

    ``exc`` is the OSError (or torch's RuntimeError for a failed ``torch.save``); ``path`` the
    file or folder being written (the exception's own ``filename`` wins when it has one).
    """
    target = getattr(exc, "filename", None) or path
    code = getattr(exc, "errno", None)
    text = str(exc)
    if code in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT) or "enforce fail" in text or (
        isinstance(exc, RuntimeError) and "file write failed" in text
    ):
        reason, hint = "disk full or file too large", "free some space or choose another --out"
    elif code == errno.EROFS:
        reason, hint = "read-only file system", "choose a writable --out"
    elif code in (errno.EACCES, errno.EPERM):
        reason, hint = "permission denied", "choose a writable --out or fix the permissions"
    elif code == errno.ENOTDIR or isinstance(exc, NotADirectoryError):
        reason, hint = "a parent of it is a file, not a folder", "choose another --out"
    elif code == errno.EISDIR or isinstance(exc, IsADirectoryError):
        reason, hint = "it is a folder", "choose a file name for --out"
    else:
        strerror = getattr(exc, "strerror", None) or (text.splitlines()[0] if text.strip() else "")
        reason, hint = strerror or type(exc).__name__, "check the output path"
    return f"{target}: cannot write ({reason}); {hint}"


class write_guard:  # noqa: N801 - used as a context manager, like contextlib's
    """``with write_guard(path): ...`` turns OSError (and torch's write RuntimeError) into
    :class:`OutputError` with the one-line message of :func:`describe_write_error`."""

    def __init__(self, path=None, *, runtime: bool = False):
        self.path = path
        self.runtime = runtime

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, tb):
        if exc is None:
            return False
        if isinstance(exc, GeoStyleError):  # e.g. save_mesh's own "cannot write file" over an OSError
            cause = exc.__cause__ or exc.__context__
            if not isinstance(exc, OutputError) and isinstance(cause, OSError) and "cannot write" in str(exc):
                raise OutputError(describe_write_error(cause, self.path)) from None
            return False
        if isinstance(exc, OSError) or (self.runtime and isinstance(exc, RuntimeError)):
            raise OutputError(describe_write_error(exc, self.path)) from None
        return False

"""Ctrl-C and SIGTERM deferred to the end of an iteration (:class:`SigintGuard`)."""

from __future__ import annotations

import contextlib
import signal
import sys
import threading

__all__ = ["SigintGuard"]


class SigintGuard:
    """Defers Ctrl-C (SIGINT) and SIGTERM so that the run's state is only ever saved between
    iterations.

    While installed, a first SIGINT or SIGTERM (what schedulers, ``timeout``, ``kill`` and docker
    send) sets :attr:`pending` (the driver stops after the current iteration, saves a checkpoint
    and the partial outputs); a second one raises KeyboardInterrupt at once, except inside
    :meth:`masked` sections (the final renames), where it is only recorded. Only the main thread
    can install signal handlers; elsewhere the guard does nothing.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.pending = False
        self.aborted = False  # a second signal: stop at once, save nothing
        self.masked_depth = 0
        self.previous: dict = {}
        self.installed = False

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            try:
                for signum in self.SIGNALS:
                    self.previous[signum] = signal.signal(signum, self._handle)
                self.installed = True
            except (ValueError, OSError):  # pragma: no cover - embedded interpreters
                self.installed = False
        return self

    def __exit__(self, *exc):
        if self.installed:
            for signum, handler in self.previous.items():
                signal.signal(signum, handler)
            self.previous = {}
            self.installed = False
        return False

    def _handle(self, signum, frame):
        if self.pending and self.masked_depth == 0:
            self.aborted = True
            raise KeyboardInterrupt
        if not self.pending:
            name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
            print(
                f"\n{name}: stopping after this iteration and saving (Ctrl-C again to abort)",
                file=sys.stderr,
                flush=True,
            )
        self.pending = True

    def masked(self):
        @contextlib.contextmanager
        def section():
            self.masked_depth += 1
            try:
                yield
            finally:
                self.masked_depth -= 1

        return section()


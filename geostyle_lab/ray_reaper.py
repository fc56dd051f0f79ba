"""A watchdog that ends the local Ray instance of a batch driver when the driver ends, even by kill -9.

``ray.init()`` in the driver starts the GCS, the raylet and their helpers as the driver's
descendants; a driver killed with SIGKILL cannot run ``ray.shutdown()``, and the raylet's agents
(``ray::DashboardAgent``, ``ray::RuntimeEnvAgent``) outlive it. :func:`start` launches this file
as a separate small process (standard library only, no import of the package) before
``ray.init()``. It holds the read end of a pipe whose write end only the driver holds, so the end
of the driver, however it comes, reads as end-of-file. Meanwhile it polls the driver's
descendants every ``POLL_S`` seconds and records the Ray ones (command line under the ray package
folder, or retitled ``ray::...``) with their start times. At end-of-file it sends SIGTERM to the
recorded processes still alive (the same pid with the same start time), then SIGKILL to those left
after ``GRACE_S`` seconds. A normal end (``ray.shutdown()``, then :meth:`Reaper.close`) sweeps the
same way, which also ends agents that ``ray.shutdown()`` leaves behind.

Linux only (it reads ``/proc``); elsewhere :func:`start` returns None and nothing is started.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time

POLL_S = 0.5
GRACE_S = 3.0


class Reaper:
    """The driver's handle on the watchdog: :meth:`close` after ``ray.shutdown()``."""

    def __init__(self, process: subprocess.Popen, write_fd: int):
        self.process = process
        self._fd = write_fd

    def close(self, timeout: float = 10.0) -> None:
        """Tell the watchdog the driver is done (it sweeps what is left of Ray) and wait for it."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        try:
            self.process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:  # pragma: no cover - it exits within GRACE_S of a sweep
            pass


def start(ray_dir: str) -> Reaper | None:
    """Launch the watchdog for this process's Ray descendants (``ray_dir``: the ray package folder)."""
    if not sys.platform.startswith("linux") or not os.path.isdir("/proc/self"):
        return None
    read_fd, write_fd = os.pipe()  # not inheritable (PEP 446): Ray's processes never hold the write end
    process = subprocess.Popen(
        [sys.executable, os.path.abspath(__file__), str(os.getpid()), str(read_fd), ray_dir],
        pass_fds=(read_fd,),
        stdin=subprocess.DEVNULL,
        start_new_session=True,  # not in the terminal's process group: Ctrl-C reaches the driver only
    )
    os.close(read_fd)
    return Reaper(process, write_fd)


# --------------------------------------------------------------------------------------------
# the watchdog process
# --------------------------------------------------------------------------------------------
def _stat(pid: int) -> tuple[int, int] | None:
    """``(ppid, start time)`` of ``pid`` from /proc, or None when it is gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            data = f.read()
    except OSError:
        return None
    fields = data[data.rindex(b")") + 2 :].split()  # after "pid (comm) ", which may hold spaces
    return int(fields[1]), int(fields[19])


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _descendants(root: int) -> dict[int, int]:
    """Every live descendant of ``root``: pid -> start time."""
    parent: dict[int, tuple[int, int]] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            info = _stat(int(name))
            if info is not None:
                parent[int(name)] = info
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in parent.items():
        children.setdefault(ppid, []).append(pid)
    out, todo = {}, [root]
    while todo:
        for child in children.get(todo.pop(), []):
            out[child] = parent[child][1]
            todo.append(child)
    return out


def _is_ray(pid: int, ray_dir: str) -> bool:
    cmd = _cmdline(pid)
    return cmd.startswith("ray::") or ray_dir in cmd


def _alive(tracked: dict[int, int]) -> dict[int, int]:
    return {pid: t for pid, t in tracked.items() if (_stat(pid) or (0, -1))[1] == t}


def _signal(tracked: dict[int, int], sig: int) -> None:
    for pid in tracked:
        try:
            os.kill(pid, sig)
        except OSError:
            pass


def sweep(tracked: dict[int, int], grace: float = GRACE_S) -> None:
    """SIGTERM the ``tracked`` processes (pid -> start time) still alive, SIGKILL them after ``grace`` s."""
    left = _alive(tracked)
    _signal(left, signal.SIGTERM)
    deadline = time.monotonic() + grace
    while left and time.monotonic() < deadline:
        time.sleep(0.05)
        left = _alive(left)
    _signal(left, signal.SIGKILL)


def watch(driver: int, fd: int, ray_dir: str) -> None:
    """Record the Ray descendants of ``driver`` until ``fd`` reads end-of-file, then sweep them."""
    tracked: dict[int, int] = {}
    me = os.getpid()  # a descendant of the driver too, with the ray folder in its command line
    done = False
    while not done:
        done = bool(select.select([fd], [], [], POLL_S)[0]) and not os.read(fd, 1)
        if _stat(driver) is None:
            done = True
        if not done:
            for pid, started in _descendants(driver).items():
                if pid != me and pid not in tracked and _is_ray(pid, ray_dir):
                    tracked[pid] = started
    sweep(tracked)


if __name__ == "__main__":
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    watch(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3])

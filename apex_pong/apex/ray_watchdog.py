"""A local Ray dies with the process that started it.

``ray.init()`` without an address starts the GCS server, the raylet and their helpers as
children of the driver, and the raylet starts the workers and the dashboard and runtime-env
agents. A driver that ends normally stops them (``ray.shutdown``); a driver killed with SIGKILL
cannot, and its agents were seen running for about a minute afterwards, holding ports and
memory.

:func:`guard_local_ray` (called right after a local ``ray.init``) starts a small watchdog
process holding the read end of a pipe whose write end only the driver holds. The watchdog
blocks on that pipe; it ends when the pipe closes: the driver died (any signal, any cause) or
called :func:`release_guard` after ``ray.shutdown``. Either way it then kills what is left of
the process trees of the Ray processes the driver started (first stopped with SIGSTOP, so none
can start another, then SIGKILL). While it waits it notes every descendant of those processes
once a second: the GCS and the raylet share the driver's fate and die with it at once, and the
agents they started are re-parented to init, where only that list still finds them. Every
process is named by pid and start time, so a pid reused by an unrelated process is never
touched. (Measured on this 2-core machine: without the watchdog the two agents ran for ~68 s
after a SIGKILL of the driver; with it everything was gone within ~1 s.)

The watchdog is this file run as a script (no import of the package: it starts in tens of
milliseconds), in its own session, so a Ctrl-C at the terminal reaches only the driver.
Linux only (``/proc``); elsewhere :func:`guard_local_ray` does nothing.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from typing import Any

__all__ = ["guard_local_ray", "kill_trees", "release_guard"]

_guard: subprocess.Popen | None = None


def _stat(pid: int) -> tuple[str, int, int] | None:
    """(state, ppid, start time) of process ``pid`` from /proc, None when it is gone.

    Read here rather than with psutil (the run's other process figures are psutil's): the
    watchdog runs as ``python -S`` (no site-packages, so no psutil: it starts in tens of ms,
    importing psutil alone takes longer here), and the driver and the watchdog name a process
    by its start time in clock ticks, an integer both read from this same field; psutil's
    ``create_time()`` is a float derived from the boot time."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            text = fh.read()
    except OSError:
        return None
    rest = text[text.rindex(")") + 2 :].split()
    return rest[0], int(rest[1]), int(rest[19])


def _tree(roots: dict[int, int]) -> set[int]:
    """Pids of the live roots (pid -> start time, checked) and of all their descendants."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            st = _stat(int(entry))
            if st is not None:
                children.setdefault(st[1], []).append(int(entry))
    todo = [pid for pid, start in roots.items() if _alive(pid, start)]
    found: set[int] = set()
    while todo:
        pid = todo.pop()
        if pid not in found and pid != os.getpid():
            found.add(pid)
            todo.extend(children.get(pid, ()))
    return found


def kill_trees(roots: dict[int, int]) -> int:
    """SIGSTOP then SIGKILL every process of the roots' trees; returns how many were signalled."""
    stopped: set[int] = set()
    for _ in range(3):  # a process may have started a child before it was stopped
        new = _tree(roots) - stopped
        if not new:
            break
        for pid in new:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGSTOP)
        stopped |= new
        time.sleep(0.05)
    for pid in stopped:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    return len(stopped)


def _ray_roots() -> dict[int, int]:
    """pid -> start time of the processes this driver's local Ray node started."""
    from apex_pong.apex.ray_private import local_node_processes

    roots: dict[int, int] = {}
    for pid in local_node_processes():
        st = _stat(pid)
        if st is not None:
            roots[pid] = st[2]
    return roots


def guard_local_ray() -> bool:
    """Start the watchdog for the local Ray this process just started; True if one runs."""
    global _guard
    if not sys.platform.startswith("linux"):
        return False
    release_guard()
    roots = _ray_roots()
    if not roots:
        return False
    _guard = subprocess.Popen(
        [sys.executable, "-S", os.path.abspath(__file__)],
        stdin=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        close_fds=True,
    )
    assert _guard.stdin is not None
    _guard.stdin.write("".join(f"{pid} {start}\n" for pid, start in roots.items()).encode())
    _guard.stdin.flush()
    return True


def release_guard(wait_s: float = 10.0) -> None:
    """After ``ray.shutdown``: close the pipe, so the watchdog kills any straggler and ends."""
    global _guard
    guard, _guard = _guard, None
    if guard is None:
        return
    try:
        if guard.stdin is not None:
            guard.stdin.close()
        guard.wait(wait_s)
    except (OSError, subprocess.TimeoutExpired):
        pass


def _known(roots: dict[int, int]) -> dict[int, int]:
    """``roots`` plus every live descendant of theirs (pid -> start time)."""
    out = dict(roots)
    for pid in _tree(roots):
        st = _stat(pid)
        if st is not None:
            out[pid] = st[2]
    return out


def _main(stream: Any, refresh_s: float = 1.0) -> int:
    import select

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    roots: dict[int, int] = {}
    buf = b""
    fd = stream.fileno()
    while True:
        ready, _, _ = select.select([fd], [], [], refresh_s)
        if ready:
            chunk = os.read(fd, 4096)
            if not chunk:  # EOF: the driver closed the pipe or died
                break
            buf += chunk
            *lines, buf = buf.split(b"\n")
            for line in lines:
                parts = line.split()
                if len(parts) == 2 and parts[0].isdigit() and parts[1].isdigit():
                    roots[int(parts[0])] = int(parts[1])
        # Ray's GCS and raylet die with the driver (they share its fate) and their children,
        # the agents among them, are re-parented at once: remember every descendant seen, so
        # they can still be found by pid and start time after the driver is gone.
        roots = {pid: start for pid, start in _known(roots).items() if _alive(pid, start)}
    kill_trees(roots)
    return 0


def _alive(pid: int, start: int) -> bool:
    st = _stat(pid)
    return st is not None and st[2] == start and st[0] not in ("Z", "X")


if __name__ == "__main__":
    sys.exit(_main(sys.stdin.buffer))

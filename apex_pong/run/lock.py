"""One process per run directory: an exclusive lock on ``RUN_DIR/.lock``.

``fcntl.flock`` ties the lock to an open file description, so the kernel releases it when the
process ends in any way (a SIGKILL included): a killed run never blocks its own ``--resume``.
The file holds the holder's pid, host and command line, so a refused command can say who holds
the run. Only the commands that write a run take it (``train``, ``--resume``, an experiment's
runs); ``eval``, ``export`` and ``plot`` read a locked run as it is.
"""

from __future__ import annotations

import errno
import json
import os
import socket
import sys
from pathlib import Path
from typing import Any

__all__ = ["LOCK_NAME", "RunLock", "lock_holder", "shown_command"]

LOCK_NAME = ".lock"


def lock_holder(path: Path) -> dict[str, Any] | None:
    """What a run's lock file says about the process that took it last (None: unreadable)."""
    try:
        with open(Path(path) / LOCK_NAME, "rb") as fh:
            return json.loads(fh.read(4096) or b"null")
    except (OSError, ValueError):
        return None


def shown_command(argv: list[str]) -> list[str]:
    """``argv`` as the lock file shows it: every URL without its password (a ``--redis-url``
    carries one), so that no file of the run holds a secret."""
    from apex_pong.config.urls import redact_url

    out = []
    for arg in argv:
        flag, eq, value = arg.partition("=") if arg.startswith("--") else ("", "", arg)
        if "://" in value:
            value = redact_url(value)
        out.append(f"{flag}{eq}{value}" if eq else value)
    return out


def _describe(holder: dict[str, Any] | None) -> str:
    if not holder:
        return "another process"
    cmd = str(holder.get("command", ""))[:120]
    return f"process {holder.get('pid')} on {holder.get('host')} ({cmd})"


class RunLock:
    """The exclusive lock of one run directory, held from :meth:`acquire` to :meth:`release`."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.file = self.path / LOCK_NAME
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> None:
        """Take the lock (the folder must exist); ValueError naming the holder when it is taken."""
        import fcntl

        if self._fd is not None:
            return
        try:
            fd = os.open(self.file, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise OSError(exc.errno, exc.strerror, str(self.file)) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise OSError(exc.errno, exc.strerror, str(self.file)) from None
            raise ValueError(
                f"run directory {str(self.path)!r} is in use by {_describe(lock_holder(self.path))}; "
                "allowed: one process per run directory (wait for it to end, or stop it, then --resume)"
            ) from None
        record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": " ".join(shown_command(sys.argv))[:500],
        }
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(record).encode(), 0)
        except OSError:
            pass  # the lock holds without the note (a full disk): only the message is poorer
        self._fd = fd

    def release(self) -> None:
        """Give the lock up (closing the file releases it); the file stays for the next holder."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()

"""Reading a small text file that a user names: a settings file, a run's ``config.toml``, an
experiment's ``experiment.json`` or a run's ``summary.json``.

The operating system's refusals are bad input too: a folder, a device (``/dev/zero`` never ends),
a FIFO (opening one for reading waits for a writer, forever), a file larger than the cap, a file
that is not UTF-8, or one that cannot be read is a ValueError of one line naming the file and
why, raised within milliseconds. The file's kind is checked before it is opened and again on the
open descriptor (opened without blocking, so a FIFO swapped in between cannot hang the reader),
and at most ``cap + 1`` bytes are read whatever the file says its size is (``/proc`` files say 0).

Standard library only: the command line reads settings before it imports anything heavy.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

__all__ = ["MAX_TEXT_BYTES", "read_small_text"]

#: The most bytes a settings or record file may hold (the largest written by a run is a few KiB).
MAX_TEXT_BYTES = 1 << 20

_KINDS = (
    (stat.S_ISDIR, "is a folder"),
    (stat.S_ISCHR, "is a character device"),
    (stat.S_ISBLK, "is a block device"),
    (stat.S_ISFIFO, "is a FIFO (named pipe)"),
    (stat.S_ISSOCK, "is a socket"),
)


def _size_text(n: int) -> str:
    return f"{n >> 20} MiB" if n >= 1 << 20 and n % (1 << 20) == 0 else f"{n} bytes"


def _check_kind(mode: int, name: str) -> None:
    if stat.S_ISREG(mode):
        return
    what = next((text for test, text in _KINDS if test(mode)), "is not a regular file")
    raise ValueError(f"{name} {what}; allowed: a regular file")


def _reason(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def read_small_text(path: str | Path, what: str = "file", cap: int = MAX_TEXT_BYTES) -> str:
    """The UTF-8 text of the regular file ``path`` of at most ``cap`` bytes; anything else is a
    ValueError ``"<what> '<path>' <why>"`` (missing, a folder, a device, a FIFO, a socket, too
    large, unreadable, not UTF-8)."""
    path = os.fspath(path)  # a str or a Path (an int would name a file descriptor)
    name = f"{what} {path!r}"
    try:
        before = os.stat(path)  # follows links: a link to /dev/zero is a device
    except FileNotFoundError:
        raise ValueError(f"{name} does not exist") from None
    except OSError as exc:  # a path through a file, too long, a loop of links, no permission
        raise ValueError(f"{name} cannot be read ({_reason(exc)})") from None
    _check_kind(before.st_mode, name)
    if before.st_size > cap:
        raise ValueError(f"{name} is {before.st_size} bytes; allowed: at most {_size_text(cap)}")
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(path, flags | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise ValueError(f"{name} does not exist") from None
    except OSError as exc:
        raise ValueError(f"{name} cannot be read ({_reason(exc)})") from None
    chunks: list[bytes] = []
    got = 0
    try:
        _check_kind(os.fstat(fd).st_mode, name)  # what was opened, if it changed since the stat
        while got <= cap:
            chunk = os.read(fd, cap + 1 - got)
            if not chunk:
                break
            chunks.append(chunk)
            got += len(chunk)
    except OSError as exc:
        raise ValueError(f"{name} cannot be read ({_reason(exc)})") from None
    finally:
        os.close(fd)
    if got > cap:
        raise ValueError(f"{name} is larger than {_size_text(cap)}; allowed: at most {_size_text(cap)}")
    data = b"".join(chunks)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"{name} is not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}); "
            "allowed: a UTF-8 text file"
        ) from None

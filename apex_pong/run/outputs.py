"""Files a command writes for its user (a video, a figure, an export and its contract, an
experiment's tables): an output that exists is kept unless the command is given ``--force``, and
an output is written whole or not at all.

:func:`check_writable_output` is the check, made before any work (before a game is played or a
run trained): a ValueError of one line for an existing file without ``force``, a folder, a device
or FIFO (never replaced, not even with ``force``: a rename would put a file in place of
``/dev/null``), or a path below a file. :func:`atomic_output` is the write: the writer fills a
temporary file in the same folder (same suffix, so writers that choose a format by it work), which
is renamed to the output's name once complete; without ``force`` the rename refuses a file that
appeared in the meantime. Standard library only.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_output", "check_writable_output"]


def _label(path: Path, flag_name: str | None) -> str:
    return f"{flag_name}={str(path)!r}" if flag_name else repr(str(path))


def check_writable_output(
    path: str | Path, force: bool, flag_name: str | None = None, *, what: str | None = None
) -> Path:
    """``path`` as a Path if a command may write it now; else ValueError (one line).

    Refused: an existing file (or link) without ``force``; a folder, a device, a FIFO or a socket
    (with or without ``force``); a path whose nearest existing parent is not a folder, or a folder
    that cannot be written. Missing folders above ``path`` are allowed (the writer makes them).
    ``flag_name`` (``--out``) and ``what`` (``"the experiment's figure"``) go into the message.
    Writes nothing."""
    path = Path(path)
    label = _label(path, flag_name) + (f" ({what})" if what else "")
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        if exc.errno == errno.ENOTDIR:
            st = None  # a parent is a file: named below
        else:
            raise ValueError(f"{label} cannot be checked ({exc.strerror or exc})") from None
    if st is not None:
        if stat.S_ISLNK(st.st_mode):
            with contextlib.suppress(OSError):
                st = os.stat(path)  # what the link names, when it names something
        if stat.S_ISDIR(st.st_mode):
            raise ValueError(f"{label} is a folder; allowed: a file name")
        if not stat.S_ISREG(st.st_mode) and not stat.S_ISLNK(st.st_mode):
            raise ValueError(
                f"{label} is not a regular file (a device, FIFO or socket); allowed: a new file name"
            )
        if not force:
            raise ValueError(f"{label} already exists; pass --force to replace it")
    above = next((p for p in path.parents if os.path.lexists(p)), None)
    if above is not None:
        if not above.is_dir():
            raise ValueError(f"{label}: {str(above)!r} is a file, not a folder")
        if not os.access(above, os.W_OK | os.X_OK):
            raise ValueError(f"{label}: folder {str(above)!r} cannot be written (permission denied)")
    return path


@contextlib.contextmanager
def atomic_output(path: str | Path, force: bool = True, flag_name: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix) for the writer to fill; when the
    block ends without an exception it becomes ``path`` (a rename), otherwise it is removed and
    ``path`` is left as it was. Missing folders above ``path`` are made first.

    ``force=False`` never replaces a file that exists at the rename (one that appeared while the
    output was written): ValueError, the other file kept, the temporary one removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix or ".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb") as fh:  # on the disk before it has the output's name
            os.fsync(fh.fileno())
        if force:
            os.replace(tmp, path)
        else:
            _publish_new(tmp, path, flag_name)
    finally:
        tmp.unlink(missing_ok=True)


def _publish_new(tmp: Path, path: Path, flag_name: str | None) -> None:
    """Give ``tmp`` the name ``path`` only if nothing has it (a hard link fails on an existing
    name, atomically); where links are not supported, check and rename."""
    appeared = ValueError(
        f"{_label(path, flag_name)} appeared while it was written; it is kept (pass --force to replace it)"
    )
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise appeared from None
    except OSError:  # a file system without hard links
        if os.path.lexists(path):
            raise appeared from None
        os.replace(tmp, path)

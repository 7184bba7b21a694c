"""Errors as the user reads them: one informative line of an exception."""

from __future__ import annotations

__all__ = ["one_line"]


def one_line(exc: BaseException) -> str:
    """The informative line of an exception's text: a Ray error's starts with a header and
    carries the remote traceback, so the last line that is not traceback is the one."""
    text = str(exc).strip()
    if isinstance(exc, OSError) and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}" if exc.filename else exc.strerror
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    for line in reversed(lines):
        if not line.startswith(("File ", "Traceback", "^", "~")):
            return line[:300]
    return type(exc).__name__

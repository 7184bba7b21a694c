"""Errors as the user reads them: the one informative line of an exception.

Every place that reports an error in one line uses :func:`one_line` (the CLI, the experiment
executor, the Ape-X runner and its supervision, the run's summary), so the same error reads the
same everywhere.
"""

from __future__ import annotations

__all__ = ["one_line"]

_TRACEBACK_LINES = ("File ", "Traceback", "^", "~")


def one_line(exc: BaseException) -> str:
    """The informative line of ``exc``'s text: its first line; for an error that carries a
    remote traceback (a Ray task's: a header naming ``ray::...``, then the traceback) the last line that
    is not traceback, which names the cause; an OSError as its reason and file; the type's name
    when the text is empty (a remote error's line at most 300 characters)."""
    text = str(exc).strip()
    if isinstance(exc, OSError) and exc.strerror:
        text = f"{exc.strerror}: {exc.filename}" if exc.filename else exc.strerror
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines:
        return type(exc).__name__
    remote = "ray::" in lines[0] or any(ln.startswith("Traceback") for ln in lines)
    if remote:
        for line in reversed(lines):
            if not line.startswith(_TRACEBACK_LINES):
                return line[:300]
    return lines[0]

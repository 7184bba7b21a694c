"""Restore support for buffers and storages: array sources read in place, and the checks of a snapshot.

A snapshot (``ReplayBuffer.snapshot``; ``snapshot.py`` writes it to a file) comes back as JSON counters
and named arrays. :class:`ArraySource` is what an array may be (a numpy array, or ``snapshot.py``'s file
member that reads itself into its destination); :func:`check_source`, :func:`state_int` and
:func:`layout_differences` check a snapshot against the buffer before anything changes, and
:func:`fill_array` copies a checked source into place.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

__all__ = ["ArraySource", "check_source", "fill_array", "layout_differences", "state_int"]


class ArraySource(Protocol):
    """An array to restore from that is read straight into its destination (``snapshot.py``'s
    file members): no full-size temporary while a snapshot loads. A numpy array is one too."""

    @property
    def shape(self) -> tuple[int, ...]: ...

    @property
    def dtype(self) -> np.dtype: ...

    def read_into(self, out: np.ndarray) -> None: ...


def fill_array(out: np.ndarray, src: ArraySource | np.ndarray) -> None:
    """Copy ``src`` (checked by :func:`check_source` before) into ``out``."""
    if isinstance(src, np.ndarray):
        out[...] = src
    else:
        src.read_into(out)


def check_source(arrays: Mapping[str, Any], name: str, shape: tuple[int, ...], dtype: Any) -> Any:
    """``arrays[name]`` if it has ``shape`` and ``dtype`` exactly, else ``ValueError``."""
    if name not in arrays:
        raise ValueError(f"the snapshot lacks array {name!r}; allowed: every array snapshot() wrote")
    src = arrays[name]
    got_shape, got_dtype = tuple(int(d) for d in src.shape), np.dtype(src.dtype)
    if got_shape != tuple(shape) or got_dtype != np.dtype(dtype):
        raise ValueError(
            f"the snapshot's array {name!r} is {got_dtype} {got_shape}"
            f"; allowed: {np.dtype(dtype)} {tuple(shape)} (what its counters imply)"
        )
    return src


def state_int(state: Mapping[str, Any], key: str, low: int = 0) -> int:
    """``state[key]`` as an int >= ``low`` (a snapshot's counters), else ``ValueError``."""
    value = state.get(key) if isinstance(state, Mapping) else None
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"the snapshot's {key}={value!r} is invalid; allowed: an integer >= {low}")
    return value


def layout_differences(got: object, want: Mapping[str, Any]) -> str:
    """``key: snapshot X, this buffer Y`` for every setting that differs ('' when none)."""
    if not isinstance(got, Mapping):
        return f"layout: snapshot {got!r}, this buffer {dict(want)}"
    keys = sorted(set(got) | set(want))
    return "; ".join(
        f"{k}: snapshot {got.get(k, '(none)')!r}, this buffer {want.get(k, '(none)')!r}"
        for k in keys
        if got.get(k) != want.get(k)
    )

"""Transition storage, the part every layout shares: the protocol the buffers use and the scalar columns.

This module owns the memory layout's common part, not the sampling distribution (``uniform.py``,
``prioritized.py``) or the FIFO order (``buffer.py``: it hands out the slots).
:class:`TransitionStorage` holds ``action``, ``reward`` and ``discount``; its subclasses add the
observations: :class:`~apex_pong.replay.state_storage.StateStorage` (state vectors) and
:class:`~apex_pong.replay.pixel_storage.PixelStorage` (each pixel frame once).

Snapshots (``snapshot.py`` writes them to a file): :meth:`TransitionStorage.layout` names the
settings a snapshot must match, :meth:`~TransitionStorage.snapshot` hands out the filled part of
each array (views, no copy) plus the counters, :meth:`~TransitionStorage.restore_plan` checks them
and says what to copy back (``restore.py`` holds the checks) and :meth:`~TransitionStorage.clear`
forgets everything.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from apex_pong.replay.restore import check_source

__all__ = ["TransitionStorage", "positive_int"]

_SCALARS = {"action": np.int64, "reward": np.float32, "discount": np.float32}


def positive_int(name: str, value: object) -> int:
    """``value`` as an int >= 1 (a size setting), else ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}={value!r} is invalid; allowed: an integer >= 1")
    return int(value)


def _column(batch: Mapping[str, np.ndarray], key: str, size: int) -> np.ndarray:
    if key not in batch:
        raise ValueError(f"batch lacks key {key!r}; allowed keys: see docs/internals.md (transition batches)")
    arr = np.asarray(batch[key])
    if arr.shape != (size,):
        raise ValueError(f"batch[{key!r}] has shape {arr.shape}; allowed: ({size},)")
    return arr


class TransitionStorage:
    """The columns every layout shares: ``action``, ``reward``, ``discount``."""

    obs_shape: tuple[int, ...]
    obs_dtype: type = np.float32

    def __init__(self, capacity: int) -> None:
        self.capacity = positive_int("capacity", capacity)
        self.action = np.zeros(self.capacity, dtype=np.int64)
        self.reward = np.zeros(self.capacity, dtype=np.float32)
        self.discount = np.zeros(self.capacity, dtype=np.float32)

    def check(self, batch: Mapping[str, np.ndarray]) -> int:
        """Validate ``batch`` against this layout (raises ``ValueError``); its number of transitions."""
        if not isinstance(batch, Mapping):
            raise ValueError(f"batch is a {type(batch).__name__}; allowed: a dict of numpy arrays")
        if "action" not in batch:
            raise ValueError(
                "batch lacks key 'action'; allowed keys: see docs/internals.md (transition batches)"
            )
        size = int(np.shape(batch["action"])[0]) if np.ndim(batch["action"]) else -1
        if size < 0:
            raise ValueError("batch['action'] is a scalar; allowed: an array with a leading batch axis")
        for key in _SCALARS:
            _column(batch, key, size)
        return size

    def prepare(self, batch: Mapping[str, np.ndarray], size: int) -> tuple[Mapping[str, np.ndarray], int]:
        """The batch (and its size) as it will be stored: rows it cannot store dropped (none here)."""
        return batch, size

    def write(self, slots: np.ndarray, batch: Mapping[str, np.ndarray], rows: slice) -> None:
        """Store rows ``rows`` of a batch that passed :meth:`check` at ``slots``."""
        for key, dtype in _SCALARS.items():
            getattr(self, key)[slots] = np.asarray(batch[key])[rows].astype(dtype, copy=False)

    def out_arrays(self, batch_size: int) -> dict[str, np.ndarray]:
        """Fresh arrays for a sample of ``batch_size`` (the sampled format of docs/internals.md)."""
        return {
            "obs": np.empty((batch_size, *self.obs_shape), dtype=self.obs_dtype),
            "next_obs": np.empty((batch_size, *self.obs_shape), dtype=self.obs_dtype),
            "action": np.empty(batch_size, dtype=np.int64),
            "reward": np.empty(batch_size, dtype=np.float32),
            "discount": np.empty(batch_size, dtype=np.float32),
            "weights": np.empty(batch_size, dtype=np.float32),
            "indices": np.empty(batch_size, dtype=np.int64),
        }

    def expired_slots(self, ids: np.ndarray) -> np.ndarray:
        """Live slots whose transition can no longer be shown (none for this layout)."""
        return np.empty(0, dtype=np.int64)

    def gather(self, slots: np.ndarray, out: dict[str, np.ndarray]) -> None:
        for key in _SCALARS:
            np.take(getattr(self, key), slots, out=out[key], mode="clip")

    @property
    def nbytes(self) -> int:
        """Bytes of every array this storage holds."""
        return sum(int(a.nbytes) for a in vars(self).values() if isinstance(a, np.ndarray))

    # ------------------------------------------------------------------------------ snapshots
    def layout(self) -> dict[str, Any]:
        """The settings the arrays' meaning depends on (JSON): a snapshot restores only into equal ones."""
        return {
            "capacity": self.capacity,
            "obs_shape": list(self.obs_shape),
            "obs_dtype": np.dtype(self.obs_dtype).name,
        }

    def snapshot(self, filled: int) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Counters (JSON) and the arrays' first ``filled`` slots (views: nothing is copied)."""
        return {}, {key: getattr(self, key)[:filled] for key in _SCALARS}

    def restore_plan(
        self, state: Mapping[str, Any], arrays: Mapping[str, Any], filled: int
    ) -> tuple[list[tuple[np.ndarray, Any]], Callable[[], None]]:
        """Check a snapshot (``state`` and ``arrays`` from :meth:`snapshot`) against this storage,
        touching nothing. Returns the ``(destination, source)`` pairs to fill and a function that
        sets the counters once they are filled."""
        plan = [
            (getattr(self, key)[:filled], check_source(arrays, key, (filled,), dtype))
            for key, dtype in _SCALARS.items()
        ]
        return plan, lambda: None

    def clear(self) -> None:
        """Forget every transition (the arrays keep their contents; nothing refers to them)."""

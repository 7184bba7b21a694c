"""State-vector storage: float32 ``obs`` / ``next_obs`` arrays of shape ``(capacity, D)``, stored directly."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from apex_pong.replay.restore import check_source
from apex_pong.replay.storage import TransitionStorage

__all__ = ["StateStorage"]


class StateStorage(TransitionStorage):
    """State observations: float32 ``obs`` and ``next_obs`` of shape ``(capacity, *obs_shape)``."""

    obs_dtype = np.float32

    def __init__(self, capacity: int, obs_shape: tuple[int, ...]) -> None:
        super().__init__(capacity)
        self.obs_shape = tuple(int(d) for d in obs_shape)
        if not self.obs_shape or any(d < 1 for d in self.obs_shape):
            raise ValueError(f"obs_shape={obs_shape!r} is invalid; allowed: positive dimensions, e.g. (6,)")
        self.obs = np.zeros((self.capacity, *self.obs_shape), dtype=np.float32)
        self.next_obs = np.zeros((self.capacity, *self.obs_shape), dtype=np.float32)

    def check(self, batch: Mapping[str, np.ndarray]) -> int:
        size = super().check(batch)
        for key in ("obs", "next_obs"):
            if key not in batch:
                raise ValueError(
                    f"batch lacks key {key!r}; allowed: state batches carry 'obs' and 'next_obs'"
                )
            arr = np.asarray(batch[key])
            if arr.shape != (size, *self.obs_shape):
                raise ValueError(f"batch[{key!r}] has shape {arr.shape}; allowed: ({size}, {self.obs_shape})")
        return size

    def write(self, slots: np.ndarray, batch: Mapping[str, np.ndarray], rows: slice) -> None:
        for key in ("obs", "next_obs"):
            getattr(self, key)[slots] = np.asarray(batch[key])[rows]
        super().write(slots, batch, rows)

    def gather(self, slots: np.ndarray, out: dict[str, np.ndarray]) -> None:
        np.take(self.obs, slots, axis=0, out=out["obs"], mode="clip")
        np.take(self.next_obs, slots, axis=0, out=out["next_obs"], mode="clip")
        super().gather(slots, out)

    def layout(self) -> dict[str, Any]:
        return {"storage": "state", **super().layout()}

    def snapshot(self, filled: int) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        state, arrays = super().snapshot(filled)
        arrays.update(obs=self.obs[:filled], next_obs=self.next_obs[:filled])
        return state, arrays

    def restore_plan(
        self, state: Mapping[str, Any], arrays: Mapping[str, Any], filled: int
    ) -> tuple[list[tuple[np.ndarray, Any]], Callable[[], None]]:
        plan, commit = super().restore_plan(state, arrays, filled)
        for key in ("obs", "next_obs"):
            src = check_source(arrays, key, (filled, *self.obs_shape), np.float32)
            plan.append((getattr(self, key)[:filled], src))
        return plan, commit

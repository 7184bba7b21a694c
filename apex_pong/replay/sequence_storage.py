"""Sequence storage: one replay slot per R2D2 sequence, under the same buffers as transitions.

:class:`SequenceStorage` is a :class:`~apex_pong.replay.storage.TransitionStorage` whose slots hold
the sequences of :class:`~apex_pong.replay.sequence.SequenceAdder` (its keys, one row each), so
:class:`~apex_pong.replay.prioritized.PrioritizedReplay` and
:class:`~apex_pong.replay.uniform.UniformReplay` sample, reprioritise (one priority per sequence,
R2D2's max/mean mix from the learner), evict and snapshot them unchanged: ``add`` takes an adder's
batch (``priority`` optional, as for transitions), ``sample`` returns the same keys ``(B, ...)`` plus
``weights`` and ``indices``.

Departure (memory): each sequence is stored whole, so overlapping sequences hold their shared
steps once each (about ``sequence_length / period`` times the steps played: 3x with the adder's
defaults). For state vectors that is a few kB a sequence; for pixels ``L + S`` frames (about
450 kB at 84x84 with the defaults), where a frame-once layout like
:class:`~apex_pong.replay.pixel_storage.PixelStorage`'s would save that factor.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from apex_pong.replay.restore import check_source
from apex_pong.replay.storage import TransitionStorage, positive_int

__all__ = ["SequenceStorage"]


class SequenceStorage(TransitionStorage):
    """Sequences of ``sequence_length`` steps (burn-in + unroll) as one slot each.

    Args:
        capacity: sequences held (>= 1).
        sequence_length: L, steps per sequence (the adder's ``sequence_length``, >= 1).
        obs_shape: ``(D,)`` for state, ``(frame_stack, H, W)`` for pixels (the env's).
        state_size: H, the recurrent state's size (>= 1).
        obs_type: ``'state'`` or ``'pixels'``.
    """

    def __init__(
        self,
        capacity: int,
        sequence_length: int,
        obs_shape: tuple[int, ...],
        state_size: int,
        obs_type: str = "state",
    ) -> None:
        super().__init__(capacity)
        length = self.sequence_length = positive_int("sequence_length", sequence_length)
        self.state_size = positive_int("state_size", state_size)
        if obs_type not in ("state", "pixels"):
            raise ValueError(f"obs_type={obs_type!r} is invalid; allowed: 'state', 'pixels'")
        self.obs_type = obs_type
        shape = tuple(int(d) for d in obs_shape)
        if any(d < 1 for d in shape) or len(shape) != (3 if obs_type == "pixels" else 1):
            allowed = "(frame_stack, H, W) for pixels" if obs_type == "pixels" else "(D,) for state"
            raise ValueError(f"obs_shape={shape!r} is invalid for {obs_type}; allowed: {allowed}, sizes >= 1")
        self.obs_shape = shape
        if obs_type == "pixels":
            self.obs_dtype = np.uint8
            obs_key, obs_row = "obs_frames", (length + shape[0], *shape[1:])
        else:
            self.obs_dtype = np.float32
            obs_key, obs_row = "obs", (length + 1, *shape)
        # key -> (row shape, dtype): the adder's sequence keys (apex_pong/replay/sequence.py).
        self._spec: dict[str, tuple[tuple[int, ...], Any]] = {
            obs_key: (obs_row, self.obs_dtype),
            "action": ((length,), np.int64),
            "reward": ((length,), np.float32),
            "terminated": ((length,), np.bool_),
            "mask": ((length,), np.bool_),
            "episode_start": ((length,), np.bool_),
            "state_h": ((self.state_size,), np.float32),
            "state_c": ((self.state_size,), np.float32),
            "start": ((), np.int64),
        }
        # The base class's 1-D transition columns give way to the sequence columns.
        del self.action, self.reward, self.discount
        self._columns = {
            key: np.zeros((self.capacity, *row), dtype=dtype) for key, (row, dtype) in self._spec.items()
        }

    def check(self, batch: Mapping[str, np.ndarray]) -> int:
        if not isinstance(batch, Mapping):
            raise ValueError(f"batch is a {type(batch).__name__}; allowed: a dict of numpy arrays")
        if "action" not in batch or np.ndim(batch["action"]) == 0:
            raise ValueError("batch lacks key 'action' (M, L); allowed: a SequenceAdder batch")
        size = int(np.shape(batch["action"])[0])
        for key, (row, _) in self._spec.items():
            if key not in batch:
                raise ValueError(f"batch lacks key {key!r}; allowed keys: {', '.join(self._spec)}")
            got = tuple(np.shape(batch[key]))
            if got != (size, *row):
                raise ValueError(f"batch[{key!r}] has shape {got}; allowed: {(size, *row)}")
        return size

    def write(self, slots: np.ndarray, batch: Mapping[str, np.ndarray], rows: slice) -> None:
        for key, (_, dtype) in self._spec.items():
            self._columns[key][slots] = np.asarray(batch[key])[rows].astype(dtype, copy=False)

    def out_arrays(self, batch_size: int) -> dict[str, np.ndarray]:
        out = {key: np.empty((batch_size, *row), dtype=dtype) for key, (row, dtype) in self._spec.items()}
        out["weights"] = np.empty(batch_size, dtype=np.float32)
        out["indices"] = np.empty(batch_size, dtype=np.int64)
        return out

    def gather(self, slots: np.ndarray, out: dict[str, np.ndarray]) -> None:
        for key, column in self._columns.items():
            np.take(column, slots, axis=0, out=out[key], mode="clip")

    @property
    def nbytes(self) -> int:
        return sum(int(a.nbytes) for a in self._columns.values())

    # ------------------------------------------------------------------------------ snapshots
    def layout(self) -> dict[str, Any]:
        return {
            "storage": "sequence",
            **super().layout(),
            "sequence_length": self.sequence_length,
            "state_size": self.state_size,
        }

    def snapshot(self, filled: int) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        return {}, {key: column[:filled] for key, column in self._columns.items()}

    def restore_plan(
        self, state: Mapping[str, Any], arrays: Mapping[str, Any], filled: int
    ) -> tuple[list[tuple[np.ndarray, Any]], Callable[[], None]]:
        plan = [
            (self._columns[key][:filled], check_source(arrays, key, (filled, *row), dtype))
            for key, (row, dtype) in self._spec.items()
        ]
        return plan, lambda: None

"""Uniform replay: every live transition equally likely, importance-sampling weights all ones."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from apex_pong.replay.buffer import ReplayBuffer

__all__ = ["UniformReplay"]


class UniformReplay(ReplayBuffer):
    """Every live transition equally likely; ``weights`` are all ones."""

    KIND = "uniform"

    def _choose(self, batch_size: int, weights_out: np.ndarray) -> np.ndarray:
        filled = min(self._inserts, self.capacity)  # the ring fills slots 0.. in order
        weights_out.fill(1.0)
        if self._num_live * 2 < filled:
            # Mostly invalidated (tiny pixel buffers): draw among the live slots directly.
            live = np.flatnonzero(self._ids >= 0)
            return live[self._rng.integers(0, live.size, batch_size)]
        slots = self._rng.integers(0, filled, batch_size)
        if self._num_live < filled:
            bad = np.flatnonzero(self._ids[slots] < 0)
            while bad.size:  # rejection: at most half the slots are dead, so this ends quickly
                slots[bad] = self._rng.integers(0, filled, bad.size)
                bad = bad[self._ids[slots[bad]] < 0]
        return slots

    def update_priorities(self, indices: npt.ArrayLike, priorities: npt.ArrayLike) -> int:
        """Uniform replay has no priorities: nothing is applied (0), at no cost per learner step."""
        return 0

    def set_beta_progress(self, fraction: float) -> None:
        super().set_beta_progress(fraction)  # validated, without effect

    @property
    def beta(self) -> float:
        return 0.0

"""Prioritized replay: proportional sampling over a sum tree, IS weights and the beta schedule.

Prioritized replay follows Schaul et al. (2016) as Ape-X (Horgan et al. 2018) uses it:

- ``P(i) = p_i^alpha / sum_k p_k^alpha`` with ``p_i = |priority_i| + eps``; new transitions without
  a priority get the largest ``p`` seen so far (1.0 at first); Ape-X actors send their own
  initial priorities in the batch's ``priority`` column.
- Sampling is stratified: the total is cut into ``batch_size`` equal segments and one prefix sum
  is drawn uniformly in each (as in the paper's rank-free proportional variant).
- ``w_i = (N * P(i))^-beta``, divided by the largest weight *of the batch* (as Dopamine and most
  Ape-X implementations do; the paper's text divides by the largest weight over the buffer,
  which needs a min-tree and only rescales the loss by a constant per batch).
- ``beta`` goes linearly from ``beta0`` to 1, either over ``beta_steps`` calls of :meth:`sample`
  (learner updates) or as the caller sets it with :meth:`set_beta_progress`; the latter wins once
  called.

``sum_tree.py`` owns the priority sums; ``buffer.py`` the ring, late (stale) priority updates
and the snapshot this class adds its priorities to.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from apex_pong.replay.buffer import ReplayBuffer
from apex_pong.replay.restore import check_source
from apex_pong.replay.storage import TransitionStorage
from apex_pong.replay.sum_tree import SumTree

__all__ = ["PrioritizedReplay"]


class PrioritizedReplay(ReplayBuffer):
    """Proportional prioritized replay over a :class:`SumTree` (see the module docstring)."""

    KIND = "prioritized"

    def __init__(
        self,
        storage: TransitionStorage,
        alpha: float = 0.6,
        beta0: float = 0.4,
        beta_steps: int = 0,
        eps: float = 1e-6,
        seed: int | None = None,
    ) -> None:
        super().__init__(storage, seed)
        self.alpha = float(alpha)
        if not np.isfinite(self.alpha) or self.alpha < 0.0:
            raise ValueError(f"alpha={alpha!r} is invalid; allowed: >= 0 (0 is uniform, Ape-X uses 0.6)")
        self.beta0 = float(beta0)
        if not 0.0 <= self.beta0 <= 1.0:
            raise ValueError(f"beta0={beta0!r} is invalid; allowed: 0 <= beta0 <= 1 (Ape-X uses 0.4)")
        if isinstance(beta_steps, bool) or not isinstance(beta_steps, (int, np.integer)) or beta_steps < 0:
            raise ValueError(
                f"beta_steps={beta_steps!r} is invalid; allowed: an integer >= 0 (0: set_beta_progress only)"
            )
        self.beta_steps = int(beta_steps)
        self.eps = float(eps)
        if not np.isfinite(self.eps) or self.eps <= 0.0:
            raise ValueError(f"eps={eps!r} is invalid; allowed: > 0 (e.g. 1e-6)")
        self.tree = SumTree(self.capacity)
        self._max_priority = 1.0  # largest |p| + eps seen: what new transitions get
        self._u = np.empty(0, dtype=np.float64)

    @property
    def beta(self) -> float:
        """The importance-sampling exponent the next sample uses."""
        if self._beta_progress is not None:
            progress = self._beta_progress
        elif self.beta_steps > 0:
            progress = min(1.0, self._sample_calls / self.beta_steps)
        else:
            progress = 0.0
        return self.beta0 + (1.0 - self.beta0) * progress

    @property
    def max_priority(self) -> float:
        return self._max_priority

    def _on_insert(self, slots: np.ndarray, priorities: np.ndarray | None) -> None:
        if priorities is None:
            self.tree.update(slots, self._max_priority**self.alpha)
            return
        p = np.abs(priorities) + self.eps
        if p.size:
            self._max_priority = max(self._max_priority, float(p.max()))
        self.tree.update(slots, p**self.alpha)

    def _apply_priorities(self, slots: np.ndarray, priorities: np.ndarray) -> int:
        p = np.abs(priorities) + self.eps
        if p.size:
            self._max_priority = max(self._max_priority, float(p.max()))
            self.tree.update(slots, p**self.alpha)
        return int(p.size)

    def _invalidate(self, slots: np.ndarray) -> None:
        super()._invalidate(slots)
        self.tree.update(slots, 0.0)

    def _choose(self, batch_size: int, weights_out: np.ndarray) -> np.ndarray:
        total = self.tree.total
        if self._u.shape[0] != batch_size:
            self._u = np.empty(batch_size, dtype=np.float64)
            self._strata = np.arange(batch_size, dtype=np.float64)
        u = self._rng.random(batch_size, out=self._u)
        u += self._strata
        u *= total / batch_size
        slots = self.tree.find(u)
        prob = self.tree.get(slots) / total
        w = (self._num_live * prob) ** (-self.beta)
        w /= w.max()
        weights_out[:] = w
        return slots

    @property
    def nbytes(self) -> int:
        return super().nbytes + self.tree.nbytes

    def state(self) -> dict[str, Any]:
        st = super().state()
        st.update(beta=self.beta, max_priority=self._max_priority, priority_total=self.tree.total)
        return st

    def layout(self) -> dict[str, Any]:
        return {**super().layout(), "alpha": self.alpha, "eps": self.eps}

    def snapshot(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Adds the sum tree's leaves (``(|p| + eps) ** alpha`` of the filled slots; the inner sums
        are rebuilt on restore) and the max priority; ``beta0`` / ``beta_steps`` are recorded."""
        state, arrays = super().snapshot()
        arrays["priorities"] = self.tree.leaves()[: arrays["ids"].shape[0]]
        state.update(max_priority=self._max_priority, beta0=self.beta0, beta_steps=self.beta_steps)
        return state, arrays

    def _restore_plan(
        self, state: Mapping[str, Any], arrays: Mapping[str, Any], filled: int
    ) -> tuple[list[tuple[np.ndarray, Any]], Callable[[], None]]:
        top = state.get("max_priority")
        if isinstance(top, bool) or not isinstance(top, (int, float)) or not (np.isfinite(top) and top > 0):
            raise ValueError(f"the snapshot's max_priority={top!r} is invalid; allowed: a finite number > 0")
        leaves = np.empty(filled, dtype=np.float64)
        plan = [(leaves, check_source(arrays, "priorities", (filled,), np.float64))]

        def commit() -> None:
            self.tree.set_leaves(leaves)
            self._max_priority = float(top)

        return plan, commit

    def clear(self) -> None:
        super().clear()
        self.tree.set_leaves(np.empty(0))
        self._max_priority = 1.0

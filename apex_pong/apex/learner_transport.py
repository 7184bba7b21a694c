"""The Ape-X learner's side of the wire: its transport protocol and the Ray transport."""

from __future__ import annotations

import collections
import concurrent.futures
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from apex_pong.replay.wire import pack_priorities

__all__ = ["LearnerTransport", "RayLearnerTransport"]


class LearnerTransport(Protocol):
    """What :class:`~apex_pong.apex.learner_loop.LearnerLoop` needs from the wire."""

    num_shards: int

    def sample(
        self,
        shard: int,
        batch_size: int,
        beta_progress: float | None,
        priorities: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> concurrent.futures.Future:
        """A future of a sampled batch (or None when the shard refuses); ``priorities``
        (indices, |TD|) of an earlier batch ride along and are applied first."""

    def update_priorities(self, shard: int, indices: np.ndarray, priorities: np.ndarray) -> None:
        """Send new priorities on their own; must not wait for the shard."""

    def publish(self, version: int, weights: Mapping[str, np.ndarray]) -> None:
        """Make ``weights`` the newest ones actors can pull."""


class RayLearnerTransport:
    """Sample requests, priority updates and weight publication over Ray.

    Sample requests are ``shard.sample.remote(...)`` futures; priority updates are
    fire-and-forget (a bounded number outstanding); the weights go into the object store once
    per published version (``ray.put``).

    Args:
        shards: replay shard actor handles.
        max_updates_in_flight: priority updates outstanding before the oldest is waited for.
    """

    def __init__(self, shards: Sequence[Any], max_updates_in_flight: int = 32) -> None:
        if not shards:
            raise ValueError("shards is empty; allowed: at least one replay shard")
        self.shards = list(shards)
        self.num_shards = len(self.shards)
        self.max_updates_in_flight = max_updates_in_flight
        self._updates: collections.deque[concurrent.futures.Future] = collections.deque()
        self.published: tuple[int, Any] | None = None

    def sample(
        self,
        shard: int,
        batch_size: int,
        beta_progress: float | None,
        priorities: tuple[np.ndarray, np.ndarray] | None = None,
        batches: int | None = None,
    ) -> concurrent.futures.Future:
        # The riding priorities go as one bytes object (replay.wire.pack_priorities): Ray
        # submits that about 0.2 ms faster than two arrays, once per request.
        packed = pack_priorities(*priorities) if priorities is not None else None
        if batches is None:
            return self.shards[shard].sample.remote(batch_size, beta_progress, packed, None).future()
        return self.shards[shard].sample.remote(batch_size, beta_progress, packed, None, batches).future()

    def shard_failed(self, exc: BaseException) -> bool:
        """Is ``exc`` a shard that died (Ray restarts it) rather than a bug?"""
        import ray

        return isinstance(exc, ray.exceptions.RayActorError)

    def _settle(self, fut: concurrent.futures.Future) -> None:
        """Wait for a priority update; one lost with a dead shard is dropped (so is its replay)."""
        try:
            fut.result()
        except Exception as exc:
            if not self.shard_failed(exc):
                raise

    def update_priorities(self, shard: int, indices: np.ndarray, priorities: np.ndarray) -> None:
        while self._updates and self._updates[0].done():
            self._settle(self._updates.popleft())
        if len(self._updates) >= self.max_updates_in_flight:
            self._settle(self._updates.popleft())
        self._updates.append(self.shards[shard].update_priorities.remote(indices, priorities).future())

    def publish(self, version: int, weights: Mapping[str, np.ndarray]) -> None:
        import ray

        ref = ray.put(dict(weights))
        self.published = (int(version), ref)  # one tuple assignment: readers see old or new, whole

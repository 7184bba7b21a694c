"""The Ape-X actor's side of the wire: its transport protocol and the Ray transport (adds, weight pulls)."""

from __future__ import annotations

import concurrent.futures
import time
from collections import deque
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from apex_pong.replay.wire import pack_batch

__all__ = ["ActorTransport", "RayActorTransport"]


class ActorTransport(Protocol):
    """What :class:`~apex_pong.apex.actor_core.ActorCore` needs from the wire (Ray, or a replay
    shard in the same process)."""

    def send(self, batch: dict[str, np.ndarray], progress: dict[str, Any] | None = None) -> None:
        """Hand a batch (and the actor's
        :meth:`~apex_pong.apex.actor_core.ActorCore.progress`) to replay; may block while
        the replay asks the actor to back off."""

    def ready(self) -> bool:
        """Would :meth:`send` go out at once (fewer than the allowed adds outstanding)?"""

    def request_weights(self, version: int) -> None:
        """Ask for weights newer than ``version`` (no-op while a request is outstanding)."""

    def poll_weights(self) -> tuple[Mapping[str, np.ndarray], int, int] | None:
        """``(weights, version, newest_version)`` if a request came back with newer weights."""

    def fetch_weights(self, version: int) -> tuple[Mapping[str, np.ndarray], int, int] | None:
        """Blocking pull: newer weights than ``version`` or None."""

    def flush(self) -> None:
        """Wait until every batch sent so far is stored."""

    def counters(self) -> dict[str, float]:
        """Cumulative ``ray_seconds``, ``throttled_seconds``, ``refused``, ``weight_pulls``."""

    def drain_pull_seconds(self) -> list[float]:
        """Durations (request to weights in hand) of the pulls since the last call."""


class RayActorTransport:
    """The actor's side of the wire over Ray.

    :meth:`send` packs the batch into one bytes object (:mod:`apex_pong.replay.wire`: cheaper for
    Ray than a dict of arrays, and nothing for the shard to unpickle) and submits ``add`` to its
    replay shard with ``.remote()`` without waiting: it reads one answer per half window of adds,
    and when that answer says the shard parked transitions (the rate limiter: actors too far
    ahead of the learner) the actor steps no env until they are stored (that is the throttle).
    Weight pulls are asynchronous: the request names the version the actor holds and the learner
    answers None when it has nothing newer (no transfer), else the ObjectRef of weights it
    ``ray.put`` once for that version. Every Ray call is timed (``ray_seconds``) so the benchmark
    can report the share of an actor's time spent in Ray. (A sender thread was tried: it moves
    the submissions off the acting thread, but they hold the GIL, so env steps/s fell by ~5%
    while the acting thread's "Ray share" looked 4x smaller.)

    Adds are fire-and-forget with a window: at most ``window`` are unanswered; when it is full,
    the answer of the add ``window // 2`` back is read (Ray runs one caller's calls to an actor in
    order, so every earlier add is done too) and the older half is forgotten. An answer is the
    shard's parked transitions (:class:`~apex_pong.apex.replay_actor.ReplayShard`): above 0 the
    actor pauses and polls ``parked()`` until the learner's samples have let them in (the
    throttle), the pause doubling while it lasts and halving after. Fetching every answer cost
    ~0.45 ms of CPU per add in this process and ~0.47 ms in the shard; with most answers never
    fetched, ~0.23 and ~0.25 (Ray 2.60, this 2-core machine).

    Args:
        replay: the actor's replay shard (an actor handle).
        learner: the learner actor's handle (``get_weights(version)``).
        window: unanswered adds at most (>= 2).
        backoff_s: shortest and longest pause while the shard holds parked transitions.
    """

    def __init__(
        self,
        replay: Any,
        learner: Any,
        window: int = 16,
        backoff_s: tuple[float, float] = (0.002, 0.05),
    ) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 2:
            raise ValueError(f"window={window!r} is out of range; allowed: an integer >= 2")
        self.replay = replay
        self.learner = learner
        self.window = window
        self.backoff_s = backoff_s
        self._delay = backoff_s[0]
        self._unanswered: deque[Any] = deque()  # ObjectRefs of adds, oldest first
        self.add_errors = 0  # adds whose answer was an error (the shard died, or add raised)
        self._weights_request: concurrent.futures.Future | None = None
        self._request_t = 0.0
        self.ray_seconds = 0.0
        self.submit_seconds = 0.0  # the part of ray_seconds spent submitting adds
        self.pack_seconds = 0.0  # packing batches (our code, not Ray's; not in ray_seconds)
        self.throttled_seconds = 0.0
        self.refused = 0  # answers that said "parked": times the actor was throttled
        self.weight_pulls = 0
        self._pull_seconds: deque[float] = deque(maxlen=64)

    # ------------------------------------------------------------------ adds
    def _get(self, ref: Any) -> Any:
        import ray

        t = time.perf_counter()
        value = ray.get(ref)
        self.ray_seconds += time.perf_counter() - t
        return value

    def _throttle(self, parked: int) -> None:
        """Pause until the shard has stored every parked transition."""
        import ray

        while parked > 0:
            time.sleep(self._delay)
            self.throttled_seconds += self._delay
            try:
                parked = self._get(self.replay.parked.remote())
            except ray.exceptions.RayActorError:  # the shard died: what it parked is gone
                parked = 0
            if parked > 0:
                self._delay = min(2 * self._delay, self.backoff_s[1])
        # The pause that worked this time may be too long next time.
        self._delay = max(self.backoff_s[0], self._delay / 2)

    def _answer(self, upto: int) -> None:
        """Read the answer of the ``upto``-th oldest add, forget it and the older ones.

        An error answer is counted in ``add_errors`` and the actor goes on: the shard died
        (Ray restarts it, empty; the runner says so) or its ``add`` raised (the shard counts
        those itself and the runner ends the run if they keep coming)."""
        import ray

        ref = self._unanswered[upto - 1]
        for _ in range(upto):
            self._unanswered.popleft()
        try:
            parked = self._get(ref)
        except (ray.exceptions.RayActorError, ray.exceptions.RayTaskError):
            self.add_errors += 1
            return
        if parked > 0:
            self.refused += 1
            self._throttle(parked)

    def ready(self) -> bool:
        return len(self._unanswered) < self.window

    def send(self, batch: dict[str, np.ndarray], progress: dict[str, Any] | None = None) -> None:
        t = time.perf_counter()
        packed = pack_batch(batch)
        t1 = time.perf_counter()
        self.pack_seconds += t1 - t
        self._unanswered.append(self.replay.add.remote(packed, progress))
        dt = time.perf_counter() - t1
        self.ray_seconds += dt
        self.submit_seconds += dt
        if len(self._unanswered) >= self.window:
            self._answer(self.window // 2)

    def flush(self) -> None:
        """Wait until every add sent so far has been answered and nothing is parked."""
        if self._unanswered:
            self._answer(len(self._unanswered))

    # ------------------------------------------------------------------ weights
    def request_weights(self, version: int) -> None:
        if self._weights_request is not None:
            return
        t = time.perf_counter()
        self._request_t = t
        self._weights_request = self.learner.get_weights.remote(int(version)).future()
        self.ray_seconds += time.perf_counter() - t

    def _resolve(self, reply: Any) -> tuple[Mapping[str, np.ndarray], int, int] | None:
        import ray

        if reply is None:
            return None
        version, ref, newest = reply
        t = time.perf_counter()
        weights = ray.get(ref)
        self.ray_seconds += time.perf_counter() - t
        self.weight_pulls += 1
        self._pull_seconds.append(time.perf_counter() - self._request_t)
        return weights, int(version), int(newest)

    def poll_weights(self) -> tuple[Mapping[str, np.ndarray], int, int] | None:
        fut = self._weights_request
        if fut is None or not fut.done():
            return None
        self._weights_request = None
        t = time.perf_counter()
        reply = fut.result()
        self.ray_seconds += time.perf_counter() - t
        return self._resolve(reply)

    def fetch_weights(self, version: int) -> tuple[Mapping[str, np.ndarray], int, int] | None:
        self.request_weights(version)
        fut = self._weights_request
        self._weights_request = None
        t = time.perf_counter()
        reply = fut.result()
        self.ray_seconds += time.perf_counter() - t
        return self._resolve(reply)

    def counters(self) -> dict[str, float]:
        return {
            "ray_seconds": self.ray_seconds,
            "submit_seconds": self.submit_seconds,
            "pack_seconds": self.pack_seconds,
            "throttled_seconds": self.throttled_seconds,
            "refused": self.refused,
            "weight_pulls": self.weight_pulls,
            "add_errors": self.add_errors,
        }

    def drain_pull_seconds(self) -> list[float]:
        recent = list(self._pull_seconds)
        self._pull_seconds.clear()
        return recent

"""The Ape-X learner's loop: DQNLearnerCore fed from the replay shards with requests kept in flight."""

from __future__ import annotations

import collections
import concurrent.futures
import threading
import time
import traceback
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from apex_pong.apex.learner_transport import LearnerTransport

if TYPE_CHECKING:
    from apex_pong.agents import DQNLearnerCore

__all__ = ["LearnerLoop"]


# Doublings of the refusal pause counted at most (2.0 ** 1024 is an OverflowError).
_MAX_DOUBLINGS = 1000


class LearnerLoop:
    """The learner thread's body.

    It keeps ``prefetch`` (>= 2) sample requests outstanding across the shards (round robin), so a
    batch is already on its way while the optimizer runs; it applies
    :meth:`DQNLearnerCore.update` to each batch that arrives, sends the new priorities back to
    that batch's shard without waiting (they ride with the next sample request to that shard:
    one Ray call per update instead of two, packed in one bytes object), and publishes the online
    weights every ``publish_interval`` updates, or, in the Ape-X learner, when someone pulls and
    they are that many updates newer. A shard that answers None (below its minimum size, or the
    learner too far ahead of the ratio) is asked again after a short, growing pause. Everything
    it touches on the core happens under one lock, so ``state_dict`` and ``stats`` may be called
    from other threads.

    Weights versions are the core's update count at publication time, so an actor's lag
    (``apex_actor_weights_lag``) is in learner updates, as in the sequential trainer's summary.

    Args:
        core: the learner core (networks, optimizer, target sync).
        transport: shards and weight publication.
        batch_size: replay items per update (transitions, or r2d2's sequences).
        prefetch: sample requests kept in flight (>= 1; 2 or more hides the round trip).
        publish_interval: updates between weight publications (>= 1).
        idle_s: first and largest pause before asking a refusing shard again.
        batches_per_request: batches one request asks for (``sample_batches``): a Ray call's
            cost on both sides is shared by that many updates. Priorities of every batch learned
            from a shard since its last request go back together with the next one.
        publish_in_loop: True: the loop publishes every ``publish_interval`` updates. False (the
            Ape-X learner): it never does; :meth:`publish_if_due`, called by whoever asks for
            weights, publishes them when they are ``publish_interval`` or more updates newer.
    """

    def __init__(
        self,
        core: DQNLearnerCore,
        transport: LearnerTransport,
        batch_size: int,
        prefetch: int = 2,
        publish_interval: int = 20,
        idle_s: tuple[float, float] = (0.001, 0.02),
        batches_per_request: int = 1,
        publish_in_loop: bool = True,
    ) -> None:
        for name, value in (
            ("batch_size", batch_size),
            ("prefetch", prefetch),
            ("publish_interval", publish_interval),
            ("batches_per_request", batches_per_request),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r} is out of range; allowed: an integer >= 1")
        self.core = core
        self.transport = transport
        self.batch_size = batch_size
        self.prefetch = prefetch
        self.publish_interval = publish_interval
        self.idle_s = idle_s
        self.batches_per_request = batches_per_request
        self.publish_in_loop = bool(publish_in_loop)
        self.lock = threading.Lock()
        self._publish_lock = threading.Lock()  # one publication at a time, in version order
        self.stop_event = threading.Event()
        self.beta_progress: float | None = None
        self.published_version = -1
        self.error: str | None = None
        self.refused_samples = 0
        self._next_shard = 0
        # Priorities computed but not sent yet, by shard, oldest first: they go with the next
        # request there (concatenated: one array pair however many batches were learned).
        self._due: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._refusals_in_a_row = 0
        # Shards whose last call failed (the shard died; Ray restarts it): shard -> when to ask
        # again. The loop samples only the others meanwhile, and pauses if none is left.
        self._down: dict[int, float] = {}
        self._down_delay: dict[int, float] = {}
        self.shard_outages = 0
        self._last: dict[str, float] = {}
        # Cumulative since the loop was made, changed and read under ``self.lock`` (Ray calls
        # stats() from other threads while this one learns): consumers compute the deltas.
        self._updates_total = 0
        self._step_seconds = 0.0
        self._wait_seconds = 0.0
        # The learner's wait for each batch it learned from (apex_replay_sample_seconds): a count
        # of all of them and the newest ones (bounded in case nobody reads them).
        self._sample_waits: collections.deque[float] = collections.deque(maxlen=4096)
        self._sample_waits_total = 0
        self._t_start = time.perf_counter()
        self._t_first_batch: float | None = None  # the first batch learned from: the replay had filled
        self._busy_seconds = 0.0

    # ------------------------------------------------------------------ weights
    def publish(self) -> int:
        """Publish the online weights now; returns their version."""
        with self.lock:
            weights = self.core.get_weights()
            version = self.core.weights_version
        self.transport.publish(version, weights)
        self.published_version = version
        return version

    def publish_if_due(self) -> int:
        """Publish the online weights if they are ``publish_interval`` or more updates newer than
        the published ones; returns the published version. Safe from any thread: the learner
        thread waits only for the snapshot (about 0.2 ms), the caller's thread does the rest."""
        with self._publish_lock:
            if self.core.num_updates - max(self.published_version, 0) >= self.publish_interval:
                self.publish()
            return self.published_version

    # ------------------------------------------------------------------ the loop
    def _request(self, inflight: list[tuple[int, concurrent.futures.Future]]) -> bool:
        """One more sample request, to the next shard in turn (skipping shards that are down; its
        due priorities ride along); False if every shard is down."""
        # Strict turns: choosing a shard because its priorities were due starved the others
        # (once both requests in flight went to one shard, the other was never asked again, and
        # its actor, throttled until the learner sampled it, waited for ever).
        now = time.perf_counter()
        busy = {sh for sh, _ in inflight}
        for _ in range(self.transport.num_shards):
            shard = self._next_shard
            self._next_shard = (shard + 1) % self.transport.num_shards
            if shard not in self._down or (now >= self._down[shard] and shard not in busy):
                break
        else:
            return False
        prios = self._pop_due(shard)
        if self.batches_per_request > 1:
            fut = self.transport.sample(
                shard, self.batch_size, self.beta_progress, prios, batches=self.batches_per_request
            )
        else:
            fut = self.transport.sample(shard, self.batch_size, self.beta_progress, prios)
        inflight.append((shard, fut))
        return True

    def _pop_due(self, shard: int) -> tuple[np.ndarray, np.ndarray] | None:
        due = self._due.pop(shard, None)
        if not due:
            return None
        if len(due) == 1:
            return due[0]
        return np.concatenate([i for i, _ in due]), np.concatenate([p for _, p in due])

    def _shard_lost(self, shard: int) -> None:
        """A call to ``shard`` failed: ask it again after a growing pause (0.1 s to 2 s)."""
        if shard not in self._down:
            self.shard_outages += 1
        delay = min(2.0, 2 * self._down_delay.get(shard, 0.05))
        self._down_delay[shard] = delay
        self._down[shard] = time.perf_counter() + delay
        self._due.pop(shard, None)  # priorities of transitions the shard no longer has

    @property
    def paused_shards(self) -> list[int]:
        """Shards the loop is not sampling now because their last call failed."""
        return sorted(self._down)

    def _flush_priorities(self) -> None:
        for shard in list(self._due):
            due = self._pop_due(shard)
            if due is not None:
                self.transport.update_priorities(shard, *due)

    def run(self, max_updates: int | None = None, timeout_s: float | None = None) -> None:
        """Learn until :attr:`stop_event` is set (or ``max_updates`` updates or ``timeout_s`` seconds)."""
        inflight: list[tuple[int, concurrent.futures.Future]] = []
        start_updates = self.core.num_updates
        deadline = None if timeout_s is None else time.perf_counter() + timeout_s
        while not self.stop_event.is_set():
            if self._done(max_updates, start_updates):
                break
            if deadline is not None and time.perf_counter() > deadline:
                break
            while len(inflight) < self.prefetch and self._request(inflight):
                pass
            if not inflight:  # every shard is down: wait for Ray to restart them
                self.stop_event.wait(0.05)
                continue
            t_wait = time.perf_counter()
            done, _ = concurrent.futures.wait(
                [f for _, f in inflight], timeout=0.5, return_when=concurrent.futures.FIRST_COMPLETED
            )
            with self.lock:
                self._wait_seconds += time.perf_counter() - t_wait
            if not done:
                continue
            # Oldest first among the finished ones: shards are served in turn.
            idx = next(i for i, (_, f) in enumerate(inflight) if f in done)
            shard, fut = inflight.pop(idx)
            try:
                batch = fut.result()
            except Exception as exc:
                if not getattr(self.transport, "shard_failed", lambda e: False)(exc):
                    raise
                self._shard_lost(shard)
                continue
            if shard in self._down:  # it answered: back (empty, after a restart)
                del self._down[shard]
                self._down_delay.pop(shard, None)
            if batch is None:
                self.refused_samples += 1
                self._refusals_in_a_row += 1
                pause = self._refusal_pause(self._refusals_in_a_row)
                if pause > 0:
                    self.stop_event.wait(pause)
                continue
            self._refusals_in_a_row = 0
            batches = batch if isinstance(batch, list) else [batch]
            wait_s: float | None = time.perf_counter() - t_wait
            for i, one in enumerate(batches):
                if i and (self.stop_event.is_set() or self._done(max_updates, start_updates)):
                    # Not learned from: their priorities stay as they are in the shard.
                    break
                self._learn(shard, one, wait_s)
                wait_s = 0.0  # the later batches of one request were already here
        self._flush_priorities()

    def _refusal_pause(self, in_a_row: int) -> float:
        """The pause after ``in_a_row`` refused samples in a row: none while requests are still in
        flight (fewer than ``prefetch``), then ``idle_s[0]`` doubling up to ``idle_s[1]``. The
        doublings are bounded (a float holds 2.0 ** 1023 at most): a learner starved for
        thousands of refusals keeps pausing ``idle_s[1]``, never overflows."""
        doublings = in_a_row - self.prefetch
        if doublings < 0:
            return 0.0
        return min(self.idle_s[1], self.idle_s[0] * 2.0 ** min(doublings, _MAX_DOUBLINGS))

    def _done(self, max_updates: int | None, start_updates: int) -> bool:
        return max_updates is not None and self.core.num_updates - start_updates >= max_updates

    def _learn(self, shard: int, batch: Mapping[str, np.ndarray], sample_wait_s: float | None = None) -> None:
        t0 = time.perf_counter()
        if self._t_first_batch is None:
            self._t_first_batch = t0
        with self.lock:
            stats = self.core.update(batch)
            t1 = time.perf_counter()
            self._step_seconds += t1 - t0
            self._busy_seconds += t1 - t0
            self._updates_total += 1
            if sample_wait_s is not None:
                self._sample_waits.append(sample_wait_s)
                self._sample_waits_total += 1
            self._last = {"loss": stats["loss"], "q_mean": stats["q_mean"], "grad_norm": stats["grad_norm"]}
        self._due.setdefault(shard, []).append((batch["indices"], stats["priorities"]))
        if self.publish_in_loop:
            self.publish_if_due()

    def run_safely(self) -> None:
        """:meth:`run` that records an exception in :attr:`error` instead of losing it in a thread."""
        from apex_pong.agents import flush_denormals

        try:
            flush_denormals()  # per thread: this one trains
            self.run()
        except BaseException as exc:  # the runner reads it from stats() and ends the run
            self.error = f"{type(exc).__name__}: {exc}".splitlines()[0]
            self.traceback = traceback.format_exc()
        finally:
            self.stop_event.set()

    # ------------------------------------------------------------------ reading
    def stats(self) -> dict[str, Any]:
        """Cumulative counters (consumers take the deltas) plus the latest update's figures.

        ``updates_total``, ``step_seconds_total``, ``wait_seconds_total`` and
        ``sample_waits_total`` only grow; ``sample_waits_recent`` holds the newest (up to 4096)
        sample waits, so a reader that saw ``sample_waits_total = c`` before takes the last
        ``total - c`` of them. Nothing is reset, so concurrent readers never count an update twice.
        """
        with self.lock:
            now, first = time.perf_counter(), self._t_first_batch
            out = {
                "num_updates": self.core.num_updates,
                "weights_version": self.published_version,
                "updates_total": self._updates_total,
                "step_seconds_total": self._step_seconds,
                "wait_seconds_total": self._wait_seconds,
                "sample_waits_total": self._sample_waits_total,
                "sample_waits_recent": list(self._sample_waits),
                "refused_samples": self.refused_samples,
                "noisy_sigma": self.core.noisy_sigma_mean(),
                "busy_fraction": self._busy_seconds / max(1e-9, now - self._t_start),
                # Before the replay holds learning_starts transitions there is nothing to learn from:
                # the wait for the fill, and the busy share of the time after it.
                "fill_seconds": (first if first is not None else now) - self._t_start,
                "busy_fraction_after_fill": (
                    self._busy_seconds / max(1e-9, now - first) if first is not None else 0.0
                ),
                "error": self.error,
                "running": not self.stop_event.is_set(),
                "paused_shards": self.paused_shards,
                "shard_outages": self.shard_outages,
                **self._last,
            }
        return out

    def state_dict(self) -> dict[str, Any]:
        with self.lock:
            return self.core.state_dict()

"""A replay shard: one prioritized FIFO buffer behind a samples-per-insert rate limiter.

This module owns :class:`ReplayShard`, the body of the Ape-X replay actor, and
:func:`replay_shard_actor`, its Ray shell (``num_cpus=0``, placed on the learner's node). The
buffer itself is :func:`apex_pong.agents.build.make_run_replay` (the sequential trainer's,
unchanged: transitions, or for r2d2 sequences, one item each); the shard only adds the rate
limiter, beta annealing driven by the learner, and counters. "Transitions" below are the
buffer's items: an r2d2 shard counts, parks and samples sequences.

Calls (all return at once; nothing here blocks):

- ``add(batch) -> int``: a wire-format batch from an actor (with the actor's initial
  priorities), as a dict of arrays or packed by :func:`apex_pong.replay.wire.pack_batch`. It is
  stored at once, or, when the limiter says the actors are too far ahead of the learner,
  *parked*: kept in arrival order and stored as soon as the learner's samples allow (checked at
  every call). The answer is the number of transitions parked after this call: 0 means "go on",
  more means "back off" (the actor pauses and polls ``parked()``). Nothing is refused or resent,
  so an actor need not wait for each answer: it reads one in a while (Ray's per-call cost falls
  by half when the results of most calls are never fetched, measured on this machine).
- ``parked() -> int``: stores what the limiter now allows; returns the transitions still parked.
- ``sample(batch_size, beta_progress, indices, priorities) -> dict | None``: a sampled batch
  (pixels: the sampled frames format, each distinct frame once, as non-zero rows), or None
  while the replay is below its minimum size or the learner is too far ahead (the
  learner asks again); the learner's previous priorities for this shard ride along.
- ``update_priorities(indices, priorities) -> int``: new |TD| of sampled transitions; updates
  for transitions evicted since they were sampled are dropped by the buffer (insert ids).
- ``stats() -> dict``: the buffer's counters plus the limiter's refusals.
- ``save_snapshot(path) -> dict`` / ``load_snapshot(path) -> dict``: the buffer to one file and
  back (:mod:`apex_pong.replay.snapshot`); a shard constructed with ``snapshot=path`` starts
  from that file when it exists, so a shard Ray restarts comes back from its last snapshot.

A state sample's arrays are the buffer's preallocated ones (overwritten by the next sample); Ray
serialises a method's return value before it runs the next call of this (single-threaded)
actor, so no copy is made here.
"""

from __future__ import annotations

import collections
import math
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from apex_pong.agents.build import learner_batch, make_run_replay, replay_units, state_size
from apex_pong.apex.rate_limiter import SampleToInsertRatio, error_buffer_for
from apex_pong.config import TrainConfig
from apex_pong.replay import batch_size as transitions_in
from apex_pong.replay.snapshot import load_replay, save_replay
from apex_pong.replay.wire import unpack_batch, unpack_priorities

__all__ = [
    "ReplayShard",
    "ReplayShardActor",
    "make_shard_limiter",
    "replay_shard_actor",
    "shard_capacity",
    "shard_min_size",
]


def shard_capacity(cfg: TrainConfig) -> int:
    """Each shard's capacity in replay items: the run's (:meth:`TrainConfig.replay_slots`:
    transitions, or r2d2's sequences) split evenly."""
    return max(1, math.ceil(cfg.replay_slots() / cfg.replay_shards))


def shard_min_size(cfg: TrainConfig) -> int:
    """Items a shard holds before its first sample: ``learning_starts`` (r2d2: ``period``
    transitions a sequence) and at least one learner batch, split evenly."""
    per_insert = replay_units(cfg)[1]
    starts = max(-(-cfg.learning_starts // per_insert), learner_batch(cfg))
    return max(1, math.ceil(starts / cfg.replay_shards))


def make_shard_limiter(cfg: TrainConfig) -> SampleToInsertRatio:
    """The rate limiter of one shard from the run's settings, in replay items: for r2d2 the
    ratio ``samples_per_insert`` (transitions) is ``samples_per_insert x period / unroll``
    sequences sampled per sequence inserted (a sampled sequence trains ``unroll`` transitions,
    an inserted one brings ``period`` new ones), its minimum size and buffer in sequences."""
    per_sample, per_insert = replay_units(cfg)
    ratio = cfg.samples_per_insert * per_insert / per_sample
    min_size = shard_min_size(cfg)
    buffer = error_buffer_for(ratio, min_size, cfg.samples_per_insert_tolerance)
    return SampleToInsertRatio(ratio, min_size, buffer, min_buffer=learner_batch(cfg))


class ReplayShard:
    """One shard of the distributed replay (no Ray here; :func:`replay_shard_actor` wraps it).

    Args:
        cfg: the run's settings (replay group, ``batch_size``, ``learning_starts``, limiter).
        obs_shape: the env's single observation shape.
        shard_id: this shard's number (seeds its sampling).
        snapshot: a file of :meth:`save_snapshot` to start from, if it exists (best effort: see
            :meth:`_start_from`).
    """

    def __init__(
        self,
        cfg: TrainConfig | Mapping[str, Any],
        obs_shape: tuple[int, ...],
        shard_id: int = 0,
        snapshot: str | os.PathLike[str] | None = None,
    ) -> None:
        if not isinstance(cfg, TrainConfig):
            from apex_pong.config import config_from_dict

            cfg = config_from_dict(dict(cfg))
        self.shard_id = int(shard_id)
        shape = tuple(obs_shape)
        self.replay = make_run_replay(
            cfg, shape, capacity=shard_capacity(cfg), seed=cfg.seed * 1000 + 17 + self.shard_id,
            state_size=state_size(cfg, shape),
        )  # fmt: skip
        self.limiter = make_shard_limiter(cfg)
        # Pixel transitions go out in the sampled frames format; a sequence carries its frames.
        self._pixels = cfg.obs == "pixels" and not cfg.recurrent
        self.refused_inserts = 0  # adds that had to be parked
        self.refused_samples = 0
        self._parked: collections.deque[Mapping[str, np.ndarray]] = collections.deque()
        self._parked_n = 0
        self.add_errors = 0  # adds that raised (counted, never re-raised: see add)
        self.add_errors_in_a_row = 0
        self.add_error_transitions = 0
        self.add_error: str | None = None
        self._progress: dict[int, dict[str, Any]] = {}  # actor id -> its last progress
        self.snapshot_loaded: dict[str, Any] | None = None  # what load_snapshot last returned
        self.snapshot_error: str | None = None  # why the constructor's snapshot was not loaded
        if snapshot is not None:
            self._start_from(snapshot)

    def _store_parked(self) -> None:
        replay = self.replay
        while self._parked and self.limiter.can_insert(replay.inserts, replay.samples):
            batch = self._parked.popleft()
            self._parked_n -= transitions_in(batch)
            replay.add(batch)

    def add(self, batch: Mapping[str, np.ndarray] | bytes, progress: Mapping[str, Any] | None = None) -> int:
        """Store an actor's batch, or park it behind the limiter; returns the transitions parked.

        ``progress`` (the sending actor's chunk so far, see
        :meth:`apex_pong.apex.actor_core.ActorCore.progress`) is kept per actor until the next one:
        if the actor dies, the runner reads it back with :meth:`actor_progress` and counts the
        env steps and episodes whose transitions are already here.

        An add that fails (a malformed batch, one the buffer refuses) raises nothing: nobody
        reads most answers (fire-and-forget), so the failure is counted in ``add_errors``
        (its transitions, when known, in ``add_error_transitions``), the first message kept
        in ``add_error``, and the runner reports it from :meth:`stats`.
        """
        try:
            if isinstance(batch, (bytes, bytearray, memoryview)):
                batch = unpack_batch(batch)
            n = transitions_in(batch)
        except Exception as exc:
            return self._add_failed(exc, 0)
        try:
            self._store_parked()
            if self._parked or not self.limiter.can_insert(self.replay.inserts, self.replay.samples):
                self.refused_inserts += 1
                self._parked.append(batch)
                self._parked_n += n
            else:
                self.replay.add(batch)
        except Exception as exc:
            return self._add_failed(exc, n)
        self.add_errors_in_a_row = 0
        if progress is not None:
            self._progress[int(progress["actor"])] = dict(progress)
        return self._parked_n

    def _add_failed(self, exc: Exception, transitions: int) -> int:
        self.add_errors += 1
        self.add_errors_in_a_row += 1
        self.add_error_transitions += int(transitions)
        if self.add_error is None:
            self.add_error = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
        return self._parked_n

    def actor_progress(self, actor: int, chunk: int) -> dict[str, Any] | None:
        """The last ``progress`` actor ``actor`` sent during chunk ``chunk`` (None if none came)."""
        progress = self._progress.get(int(actor))
        if progress is None or progress.get("chunk") != chunk:
            return None
        return progress

    def parked(self) -> int:
        """Store what the limiter allows now; returns the transitions still parked."""
        self._store_parked()
        return self._parked_n

    def sample(
        self,
        batch_size: int,
        beta_progress: float | None = None,
        indices: np.ndarray | bytes | None = None,
        priorities: np.ndarray | None = None,
        batches: int | None = None,
    ) -> dict[str, np.ndarray] | list[dict[str, np.ndarray]] | None:
        """A sampled batch, or None when the minimum size or the ratio does not allow it yet.

        ``indices`` and ``priorities`` (from the learner's previous batches of this shard) are
        applied first, whatever the answer: one call instead of two per learner update. They come
        as two arrays, or as ``indices`` alone holding both in the bytes of
        :func:`~apex_pong.replay.wire.pack_priorities` (what the learner sends over Ray).
        ``batches=k``: a list of up to k batches (as many as the ratio allows, at least one), or
        None: one Ray call for k learner updates.
        """
        if isinstance(indices, (bytes, bytearray, memoryview)):
            if priorities is not None:
                raise ValueError(
                    "priorities were given both packed (indices as bytes) and as an array; "
                    "allowed: one of the two"
                )
            indices, priorities = unpack_priorities(indices)
        if indices is not None and priorities is not None:
            self.update_priorities(indices, priorities)
        if batches is None:
            return self._sample_one(batch_size, beta_progress)
        out: list[dict[str, np.ndarray]] = []
        for _ in range(max(1, int(batches))):
            batch = self._sample_one(batch_size, beta_progress, count_refusal=not out)
            if batch is None:
                break
            # The buffer reuses its output arrays from one sample to the next: keep a copy.
            out.append({k: np.array(v) for k, v in batch.items()})
        return out or None

    def _sample_one(
        self, batch_size: int, beta_progress: float | None, count_refusal: bool = True
    ) -> dict[str, np.ndarray] | None:
        if len(self.replay) == 0 or not self.limiter.can_sample(
            self.replay.inserts, self.replay.samples, batch_size
        ):
            if count_refusal:
                self.refused_samples += 1
            return None
        if beta_progress is not None:
            self.replay.set_beta_progress(beta_progress)
        # Pixels go in the frames format (each distinct frame once); the learner rebuilds the stacks.
        out = self.replay.sample_frames(batch_size) if self._pixels else self.replay.sample(batch_size)
        self._store_parked()  # the samples just taken may let parked batches in
        return out

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray) -> int:
        """Apply new priorities; returns how many were fresh (stale ones are dropped)."""
        return self.replay.update_priorities(indices, priorities)

    def stats(self) -> dict[str, Any]:
        """Counters: the buffer's ``state()`` plus ``refused_inserts``, ``refused_samples``."""
        st = self.replay.state()
        st.update(
            shard=self.shard_id,
            pid=os.getpid(),
            refused_inserts=self.refused_inserts,
            parked=self._parked_n,
            refused_samples=self.refused_samples,
            add_errors=self.add_errors,
            add_errors_in_a_row=self.add_errors_in_a_row,
            add_error_transitions=self.add_error_transitions,
            add_error=self.add_error,
            samples_per_insert_target=self.limiter.samples_per_insert,
            min_size=self.limiter.min_size,
            error_buffer=self.limiter.error_buffer,
            snapshot_loaded=self.snapshot_loaded,
            snapshot_error=self.snapshot_error,
        )
        return st

    def ping(self) -> int:
        """This process's pid (truthy): the shard answers."""
        return os.getpid()

    # ---------------------------------------------------------------- snapshots
    def _snapshot_meta(self) -> dict[str, Any]:
        # The buffer's own layout (kind, capacity, shapes, alpha, eps) is checked by the buffer;
        # the shard adds which shard it is, so shard 1 never starts from shard 0's file.
        return {"kind": "replay_shard", "shard_id": self.shard_id}

    def save_snapshot(
        self, path: str | os.PathLike[str], tag: dict[str, Any] | None = None
    ) -> dict[str, Any]:
        """Write the buffer (contents, priorities, counters, RNG) to ``path`` atomically.

        Returns ``{"path", "bytes", "seconds", "size", "inserts", "samples", "parked_not_saved"}``.
        Parked batches are not saved (they never reached the buffer): ``parked_not_saved`` counts
        their transitions, lost like anything else in flight if the shard restarts from the file.
        ``tag``: more of the file's meta (the run's checkpoint writes its run id and env steps).
        """
        info = save_replay(path, self.replay, meta={**(tag or {}), **self._snapshot_meta()})
        info.update(samples=self.replay.samples, parked_not_saved=self._parked_n)
        return info

    def load_snapshot(self, path: str | os.PathLike[str]) -> dict[str, Any]:
        """Replace the buffer by the snapshot at ``path``; returns ``{"path", "bytes", "seconds",
        "size", "inserts", "meta"}``.

        Raises ``FileNotFoundError``, or ``ValueError`` naming the path for another shard's or
        another layout's snapshot (the buffer is then unchanged) or a damaged file (the buffer is
        then empty).

        The rate limiter keeps no state of its own: it reads the buffer's ``inserts`` and
        ``samples``, which come back with the snapshot, so the ratio resumes exactly where it
        stood when the snapshot was written (not reset: a reset would let the actors fill
        ``min_size`` again before the learner may sample, or let the learner run a whole error
        buffer ahead of what it already took). That state was one the live shard was in, and the
        limiter never refuses both sides at once (its error buffer is at least one learner
        batch), so after a restore either the learner may sample or the actors may insert and
        their inserts unblock it. Batches that were parked at the snapshot are not in it; that
        leaves the actors fewer transitions ahead, so the learner is, if anything, freer.
        """
        info = load_replay(path, self.replay, expect_meta=self._snapshot_meta())
        self.snapshot_loaded = {k: info[k] for k in ("path", "bytes", "seconds", "size", "inserts")}
        return info

    def _start_from(self, path: str | os.PathLike[str]) -> None:
        """The constructor's snapshot: loaded when the file exists; a missing file means a fresh
        start (the run's first), and a damaged or foreign one leaves the shard empty with the
        reason in ``stats()["snapshot_error"]`` instead of raising, because a shard that Ray
        restarts must come up (a raising constructor would be restarted forever). Call
        :meth:`load_snapshot` to fail loudly."""
        try:
            self.load_snapshot(path)
        except FileNotFoundError:
            return
        except (ValueError, OSError) as exc:
            self.snapshot_error = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]


class ReplayShardActor(ReplayShard):
    """The Ray actor's body: a :class:`ReplayShard` whose process is pinned to ``cpus`` (or not)."""

    def __init__(
        self,
        cfg: TrainConfig | Mapping[str, Any],
        obs_shape: tuple[int, ...],
        shard_id: int = 0,
        cpus: list[int] | None = None,
        snapshot: str | os.PathLike[str] | None = None,
    ) -> None:
        from apex_pong.apex.placement import pin_this_process

        pin_this_process(cpus)
        super().__init__(cfg, obs_shape, shard_id, snapshot=snapshot)

    def placement(self) -> dict[str, Any]:
        """This process's pid and the CPUs it may run on (what pinning did)."""
        from apex_pong.apex.placement import process_placement

        return process_placement()


def replay_shard_actor(node_id: str | None = None) -> Any:
    """The Ray actor class of a shard: no CPU reserved, pinned to ``node_id`` (the learner's node).

    No task events for its calls: the actors' ``add`` and the learner's ``sample`` are hundreds
    of calls a second, each one a task whose events Ray's GCS would keep (see
    :func:`apex_pong.apex.actor.apex_actor_class`)."""
    import ray

    # Ray restarts a shard that dies with the same arguments: it comes back empty, or from its
    # ``snapshot`` file when it was created with one; the learner pauses on it meanwhile.
    options: dict[str, Any] = {
        "num_cpus": 0,
        "max_restarts": -1,
        "max_task_retries": 0,
        "enable_task_events": False,
    }
    if node_id is not None:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        options["scheduling_strategy"] = NodeAffinitySchedulingStrategy(node_id=node_id, soft=False)
    return ray.remote(**options)(ReplayShardActor)

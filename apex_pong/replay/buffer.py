"""The replay buffer's ring: FIFO insertion, sampling into pooled arrays, counters and snapshots.

This module owns the insertion order (a ring: the oldest transition is overwritten first), the
counters, the output arrays of a sample and the buffer's snapshot; subclasses choose the sampling
distribution and the importance-sampling weights (``uniform.py``, ``prioritized.py``; both
satisfy the :class:`Replay` protocol and come from ``factory.py``'s ``make_replay``). The storages
(``storage.py`` and its subclasses) own the arrays.

Late priority updates: ``sample`` returns ``indices`` that are *insert ids* (int64, the
transition's number among all inserts of this buffer; slot = id % capacity). Ape-X priorities
come back several updates later, when the slot may hold a newer transition;
:meth:`ReplayBuffer.update_priorities` compares the id with the one stored in the slot and drops
stale ones.

Snapshots: :meth:`ReplayBuffer.snapshot` returns the buffer's whole state as JSON-able counters
(the ring position follows from ``inserts``; the RNG's ``bit_generator.state``; beta; max
priority) and the filled part of every array (views: nothing copied), and
:meth:`ReplayBuffer.restore` puts them back into a buffer of the same :meth:`~ReplayBuffer.layout`,
which then samples exactly what the original would have sampled next. ``restore.py`` holds the
checks, ``snapshot.py`` writes snapshots to a file.
"""

from __future__ import annotations

import abc
import sys
from collections.abc import Callable, Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from apex_pong.replay.pixel_storage import PixelStorage
from apex_pong.replay.restore import check_source, fill_array, layout_differences, state_int
from apex_pong.replay.storage import TransitionStorage

__all__ = ["Replay", "ReplayBuffer"]


@runtime_checkable
class Replay(Protocol):
    """What trainers and the replay actor use; see ``docs/internals.md`` (Replay)."""

    def add(self, batch: Mapping[str, np.ndarray]) -> int: ...

    def sample(self, batch_size: int, out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]: ...

    def update_priorities(self, indices: npt.ArrayLike, priorities: npt.ArrayLike) -> int: ...

    def set_beta_progress(self, fraction: float) -> None: ...

    def state(self) -> dict[str, Any]: ...

    def __len__(self) -> int: ...

    @property
    def inserts(self) -> int: ...

    @property
    def samples(self) -> int: ...


def _refcounts(arrays: tuple[np.ndarray, ...]) -> list[int]:
    return [sys.getrefcount(a) for a in arrays]


def _check_batch_size(batch_size: object) -> int:
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ValueError(f"batch_size={batch_size!r} is invalid; allowed: an integer >= 1")
    return int(batch_size)


class ReplayBuffer(abc.ABC):
    """FIFO ring over a :class:`TransitionStorage`; subclasses choose which slots to sample.

    ``sample`` gathers with vectorised ``np.take`` into preallocated output arrays. The buffer
    keeps a few sets per batch size and refills a set only when nothing outside the buffer still
    references its arrays (CPython reference counts: a kept batch, a queued prefetch, a
    ``torch.from_numpy`` view all count), so a returned batch is never overwritten behind the
    caller's back, and a loop that drops each batch before the next-but-one sample reuses two
    sets without allocating (fresh 30 MB pixel arrays cost page faults: about 2.5x slower).
    ``out`` (from :meth:`sample_buffers`) makes the caller manage one set itself.
    """

    _POOL_SETS = 8  # output sets kept per batch size; more batches held at once get fresh arrays
    KIND = ""  # "uniform" or "prioritized": part of the layout a snapshot must match

    def __init__(self, storage: TransitionStorage, seed: int | None = None) -> None:
        self.storage = storage
        self.capacity = storage.capacity
        self._rng = np.random.default_rng(seed)
        # Insert id held by each slot; -1: empty, or invalidated (its frames were evicted).
        self._ids = np.full(self.capacity, -1, dtype=np.int64)
        self._num_live = 0
        self._inserts = 0
        self._samples = 0
        self._sample_calls = 0
        self._invalidated = 0
        self._stale_updates = 0
        self._beta_progress: float | None = None
        # batch size -> [(arrays, their reference counts when only the pool holds them)]
        self._out_pool: dict[int, list[tuple[tuple[np.ndarray, ...], list[int]]]] = {}
        self._out_keys: tuple[str, ...] = ()

    # ---------------------------------------------------------------- insertion
    def add(self, batch: Mapping[str, np.ndarray]) -> int:
        """Insert a transition batch (wire format); returns how many transitions were stored.

        At capacity the oldest transitions are overwritten. A batch larger than the capacity
        keeps only its last ``capacity`` rows (the others would be evicted at once).
        """
        size = self.storage.check(batch)
        batch, size = self.storage.prepare(batch, size)
        priorities = None
        if "priority" in batch:
            priorities = np.asarray(batch["priority"], dtype=np.float64)
            if priorities.shape != (size,):
                raise ValueError(f"batch['priority'] has shape {priorities.shape}; allowed: ({size},)")
            if not np.all(np.isfinite(priorities)):
                raise ValueError("batch['priority'] holds a non-finite value; allowed: finite numbers")
        if size == 0:
            return 0
        keep = min(size, self.capacity)
        rows = slice(size - keep, size)
        ids = np.arange(self._inserts + size - keep, self._inserts + size, dtype=np.int64)
        slots = ids % self.capacity
        overwritten = int(np.count_nonzero(self._ids[slots] >= 0))
        self.storage.write(slots, batch, rows)
        self._ids[slots] = ids
        self._num_live += keep - overwritten
        self._inserts += size
        self._on_insert(slots, None if priorities is None else priorities[rows])
        dead = self.storage.expired_slots(self._ids)
        if dead.size:
            self._invalidate(dead)
        return keep

    def _invalidate(self, slots: np.ndarray) -> None:
        self._ids[slots] = -1
        self._num_live -= int(slots.size)
        self._invalidated += int(slots.size)

    def _on_insert(self, slots: np.ndarray, priorities: np.ndarray | None) -> None:  # noqa: B027
        """Hook: new transitions at ``slots`` (priorities given by the producer, or None)."""

    # ---------------------------------------------------------------- sampling
    def sample_buffers(self, batch_size: int) -> dict[str, np.ndarray]:
        """A set of output arrays for ``sample(batch_size, out=...)``."""
        return self.storage.out_arrays(_check_batch_size(batch_size))

    def sample(self, batch_size: int, out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """``batch_size`` transitions (with replacement) in the sampled format of docs/internals.md.

        Keys: ``obs``, ``next_obs``, ``action``, ``reward``, ``discount``, ``weights``, ``indices``.
        With ``out`` (see :meth:`sample_buffers`) the arrays are written in place and ``out`` is
        returned; the previous contents are then gone.
        """
        batch_size = _check_batch_size(batch_size)
        if self._num_live == 0:
            raise ValueError("cannot sample from an empty replay; allowed: after add() stored transitions")
        if out is None:
            out = self._pooled_out(batch_size)
        elif out["indices"].shape != (batch_size,):
            raise ValueError(
                f"out holds arrays for {out['indices'].shape[0]} transitions"
                f"; allowed: batch_size={batch_size}"
            )
        slots = self._choose(batch_size, out["weights"])
        self.storage.gather(slots, out)
        np.take(self._ids, slots, out=out["indices"], mode="clip")
        self._samples += batch_size
        self._sample_calls += 1
        return out

    def sample_frames(self, batch_size: int) -> dict[str, np.ndarray]:
        """Like :meth:`sample`, pixels only, in the sampled *frames* format of docs/internals.md:
        each distinct frame once (``frame_rows``, ``row_mask``, ``obs_idx``, ``next_obs_idx``)
        instead of full ``obs`` / ``next_obs`` stacks; fresh arrays every call. What a replay shard
        sends the Ape-X learner (about a quarter of the bytes of two stacks for Pong frames)."""
        batch_size = _check_batch_size(batch_size)
        if not isinstance(self.storage, PixelStorage):
            raise ValueError(
                "sample_frames() needs a pixel replay; allowed: obs_type='pixels' (else sample())"
            )
        if self._num_live == 0:
            raise ValueError("cannot sample from an empty replay; allowed: after add() stored transitions")
        out: dict[str, np.ndarray] = {
            "action": np.empty(batch_size, dtype=np.int64),
            "reward": np.empty(batch_size, dtype=np.float32),
            "discount": np.empty(batch_size, dtype=np.float32),
            "weights": np.empty(batch_size, dtype=np.float32),
            "indices": np.empty(batch_size, dtype=np.int64),
        }
        slots = self._choose(batch_size, out["weights"])
        self.storage.gather_frames(slots, out)
        np.take(self._ids, slots, out=out["indices"], mode="clip")
        self._samples += batch_size
        self._sample_calls += 1
        return out

    def _pooled_out(self, batch_size: int) -> dict[str, np.ndarray]:
        """Output arrays nobody else references (reused), or a new set."""
        pool = self._out_pool.get(batch_size)
        if pool is None:
            if len(self._out_pool) >= 2:  # a trainer uses one or two batch sizes
                self._out_pool.pop(next(iter(self._out_pool)))
            pool = self._out_pool[batch_size] = []
        for arrays, baseline in pool:
            if _refcounts(arrays) == baseline:
                return dict(zip(self._out_keys, arrays))
        fresh = self.storage.out_arrays(batch_size)
        if len(pool) < self._POOL_SETS:
            self._out_keys = tuple(fresh)
            arrays = tuple(fresh.values())
            del fresh
            pool.append((arrays, _refcounts(arrays)))
            return dict(zip(self._out_keys, arrays))
        return fresh

    @abc.abstractmethod
    def _choose(self, batch_size: int, weights_out: np.ndarray) -> np.ndarray:
        """Slots to sample (int64) among live ones; write the IS weights into ``weights_out``."""

    def update_priorities(self, indices: npt.ArrayLike, priorities: npt.ArrayLike) -> int:
        """Set new priorities of sampled transitions; returns how many were applied.

        ``indices`` are the ``indices`` of a sample (insert ids); an update for a transition that
        has been overwritten or invalidated since is dropped. Uniform replay ignores updates.
        """
        ids = np.asarray(indices, dtype=np.int64).reshape(-1)
        prios = np.asarray(priorities, dtype=np.float64).reshape(-1)
        if ids.shape != prios.shape:
            raise ValueError(f"priorities has {prios.size} entries for {ids.size} indices; allowed: equal")
        if not np.all(np.isfinite(prios)):
            raise ValueError("priorities hold a non-finite value; allowed: finite numbers")
        if ids.size and ids.min() < 0:
            raise ValueError(
                f"index {int(ids.min())} is invalid; allowed: indices returned by sample() (>= 0)"
            )
        fresh = self._ids[ids % self.capacity] == ids
        self._stale_updates += int(ids.size - np.count_nonzero(fresh))
        return self._apply_priorities(ids[fresh] % self.capacity, prios[fresh])

    def _apply_priorities(self, slots: np.ndarray, priorities: np.ndarray) -> int:
        return 0

    def set_beta_progress(self, fraction: float) -> None:
        """Where the importance-sampling exponent is between ``beta0`` (0.0) and 1 (1.0)."""
        fraction = float(fraction)
        if not np.isfinite(fraction) or fraction < 0.0:
            raise ValueError(f"fraction={fraction!r} is invalid; allowed: >= 0 (values above 1 count as 1)")
        self._beta_progress = min(fraction, 1.0)

    # ---------------------------------------------------------------- counters
    def __len__(self) -> int:
        """Transitions that can be sampled now."""
        return self._num_live

    @property
    def inserts(self) -> int:
        """Transitions inserted over the buffer's life (evicted ones included)."""
        return self._inserts

    @property
    def samples(self) -> int:
        """Transitions sampled over the buffer's life (batch sizes summed)."""
        return self._samples

    @property
    def nbytes(self) -> int:
        return int(self.storage.nbytes + self._ids.nbytes)

    def state(self) -> dict[str, Any]:
        """Counters for metrics and logs: ``size``, ``capacity``, ``inserts``, ``samples``, ..."""
        st: dict[str, Any] = {
            "size": len(self),
            "capacity": self.capacity,
            "inserts": self._inserts,
            "samples": self._samples,
            "sample_calls": self._sample_calls,
            "invalidated": self._invalidated,
            "stale_priority_updates": self._stale_updates,
            "nbytes": self.nbytes,
        }
        if isinstance(self.storage, PixelStorage):
            st["frame_capacity"] = self.storage.frame_capacity
            st["frames_written"] = self.storage.frames_written
            st["frames_reused"] = self.storage.frames_reused
            st["transitions_dropped"] = self.storage.transitions_dropped
        return st

    def __repr__(self) -> str:
        return f"{type(self).__name__}(size={len(self)}, capacity={self.capacity}, inserts={self._inserts})"

    # ---------------------------------------------------------------- snapshots
    def layout(self) -> dict[str, Any]:
        """The settings a snapshot must match to be restored here (JSON): buffer kind, storage
        layout (capacity, observation shape and dtype, pixel frame settings) and, prioritized,
        ``alpha`` and ``eps`` (the stored priorities are ``(|p| + eps) ** alpha``)."""
        return {"kind": self.KIND, **self.storage.layout()}

    def snapshot(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """``(state, arrays)``: the counters, RNG state and layout as JSON-able values, and the
        filled part of every array (views of the buffer's own: nothing is copied; write them out
        before the buffer changes). :meth:`restore` takes both back."""
        filled = min(self._inserts, self.capacity)  # the ring fills slots 0.. in order
        storage_state, arrays = self.storage.snapshot(filled)
        arrays["ids"] = self._ids[:filled]
        state: dict[str, Any] = {
            "layout": self.layout(),
            "inserts": self._inserts,
            "samples": self._samples,
            "sample_calls": self._sample_calls,
            "invalidated": self._invalidated,
            "stale_updates": self._stale_updates,
            "num_live": self._num_live,
            "beta_progress": self._beta_progress,
            "rng": self._rng.bit_generator.state,
            "storage": storage_state,
        }
        return state, arrays

    def restore(self, state: Mapping[str, Any], arrays: Mapping[str, Any]) -> None:
        """Become the buffer :meth:`snapshot` saw: same contents, counters, priorities, beta state
        and RNG state, so the next samples are the ones the original would have drawn.

        ``arrays`` maps names to numpy arrays, or to sources that read themselves into the
        buffer's arrays (``restore.ArraySource``: how a file loads without a full-size copy).
        Everything is checked before anything changes: another layout, or arrays whose shapes do
        not match the counters, raise ``ValueError`` and leave the buffer as it was. If filling
        fails later (a damaged source), the buffer is left empty (:meth:`clear`) and the error
        raised. ``beta0`` and ``beta_steps`` stay this buffer's own (not part of the layout).
        """
        if not isinstance(state, Mapping):
            raise ValueError(f"state is a {type(state).__name__}; allowed: the dict snapshot() returned")
        diff = layout_differences(state.get("layout"), self.layout())
        if diff:
            raise ValueError(f"the snapshot is of another replay ({diff}); allowed: the same settings")
        inserts = state_int(state, "inserts")
        counters = {
            key: state_int(state, key)
            for key in ("samples", "sample_calls", "invalidated", "stale_updates", "num_live")
        }
        progress = state.get("beta_progress")
        if progress is not None and (
            isinstance(progress, bool) or not isinstance(progress, (int, float)) or not 0.0 <= progress <= 1.0
        ):
            raise ValueError(f"the snapshot's beta_progress={progress!r} is invalid; allowed: null or 0..1")
        rng = np.random.default_rng()
        try:
            rng.bit_generator.state = state.get("rng")
        except (TypeError, ValueError, KeyError) as exc:
            raise ValueError(f"the snapshot's rng state is invalid ({exc}); allowed: a PCG64 state") from None
        storage_state = state.get("storage")
        if not isinstance(storage_state, Mapping):
            raise ValueError("the snapshot lacks its storage state; allowed: the dict snapshot() returned")
        filled = min(inserts, self.capacity)
        plan, commit_storage = self.storage.restore_plan(storage_state, arrays, filled)
        ids = np.empty(filled, dtype=np.int64)
        plan.append((ids, check_source(arrays, "ids", (filled,), np.int64)))
        extra, commit_own = self._restore_plan(state, arrays, filled)
        plan += extra
        try:
            # Storage arrays are filled in place, ids and priorities into temporaries, and the
            # counters set last: until then the old ids would show the new rows, hence the
            # clear() if anything fails. (A buffer may also restore its own snapshot.)
            for dst, src in plan:
                fill_array(dst, src)
            live = ids >= 0
            slots = np.arange(filled)
            if int(np.count_nonzero(live)) != counters["num_live"] or np.any(
                (ids[live] % self.capacity != slots[live]) | (ids[live] >= inserts)
            ):
                raise ValueError(
                    "the snapshot's insert ids do not match its counters; allowed: a snapshot() of one buffer"
                )
            self._ids[:filled] = ids
            self._ids[filled:] = -1
            commit_storage()
            commit_own()
            self._inserts = inserts
            self._samples = counters["samples"]
            self._sample_calls = counters["sample_calls"]
            self._invalidated = counters["invalidated"]
            self._stale_updates = counters["stale_updates"]
            self._num_live = counters["num_live"]
            self._beta_progress = None if progress is None else float(progress)
            self._rng = rng
        except BaseException:
            self.clear()
            raise

    def _restore_plan(
        self, state: Mapping[str, Any], arrays: Mapping[str, Any], filled: int
    ) -> tuple[list[tuple[np.ndarray, Any]], Callable[[], None]]:
        """Hook: a subclass's own arrays to fill and its counters to set (see :meth:`restore`)."""
        return [], lambda: None

    def clear(self) -> None:
        """Empty the buffer, as constructed (the RNG goes on where it was)."""
        self._ids.fill(-1)
        self._num_live = self._inserts = self._samples = self._sample_calls = 0
        self._invalidated = self._stale_updates = 0
        self._beta_progress = None
        self.storage.clear()

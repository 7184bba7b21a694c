"""Pixel-frame storage: each 84x84 frame once in a frame ring, transitions as frame numbers.

A transition holds the ring sequence numbers of its ``2 * S`` frames. 100,000 transitions with
``S = 4`` take about 0.9 GB instead of the 5.6 GB of stored stacks.

Pixel batches arrive in the wire format of ``docs/internals.md``: ``frames`` ``(F, H, W)`` plus
``obs_idx`` / ``next_obs_idx`` ``(B, S)`` rows into ``frames``. A batch is self-contained (any
consumer can decode it with ``frames[obs_idx]``), so a frame that several consecutive batches need
travels in each of them; the optional keys ``stream`` (int64 ``(1,)``, one id per producer) and
``frame_ids`` (int64 ``(F,)``, the producer's frame counter) let the storage recognise a frame it
already holds and keep it once. Without them every frame of the batch is appended.

Frame eviction: the frame ring is larger than the transition ring (``frame_capacity``, default
1.25 x capacity + 1024), so with episodes longer than ``4 * S`` steps a transition leaves the
transition ring before its frames leave the frame ring. With shorter episodes (or batches without
frame ids) frames can run out first; :meth:`PixelStorage.expired_slots` then names the stored
transitions whose oldest frame was overwritten and the buffer invalidates them, so a sample never
shows a frame of another transition.

Snapshots carry each stored frame once, the transitions' frame numbers and the producers' frame
tables (:meth:`PixelStorage.snapshot`).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from apex_pong.replay.restore import check_source, state_int
from apex_pong.replay.storage import TransitionStorage, positive_int

__all__ = ["PixelStorage"]


class PixelStorage(TransitionStorage):
    """Stacks of ``frame_stack`` uint8 frames, each frame kept once in a frame ring.

    ``frame_capacity`` frames are allocated (default ``capacity + capacity // 4 + 1024``).
    ``stream_window`` is how far back (in a producer's frame counter) a frame can be recognised
    as already stored; ``max_streams`` how many producers are tracked at once (the least recently
    seen one is forgotten first).
    """

    obs_dtype = np.uint8

    def __init__(
        self,
        capacity: int,
        frame_stack: int = 4,
        frame_shape: tuple[int, int] = (84, 84),
        frame_capacity: int | None = None,
        stream_window: int = 16384,
        max_streams: int = 64,
    ) -> None:
        super().__init__(capacity)
        self.frame_stack = positive_int("frame_stack", frame_stack)
        self.frame_shape = tuple(int(d) for d in frame_shape)
        if len(self.frame_shape) != 2 or any(d < 1 for d in self.frame_shape):
            raise ValueError(
                f"frame_shape={frame_shape!r} is invalid; allowed: (height, width), e.g. (84, 84)"
            )
        self.obs_shape = (self.frame_stack, *self.frame_shape)
        if frame_capacity is None:
            # 25% for episode starts (S frames each) plus room for the frames that the newest
            # transitions' successors and the oldest ones' predecessors occupy (~(n + S) x K).
            frame_capacity = self.capacity + self.capacity // 4 + 1024
        self.frame_capacity = positive_int("frame_capacity", frame_capacity)
        self.stream_window = positive_int("stream_window", stream_window)
        self.max_streams = positive_int("max_streams", max_streams)
        self.frames = np.zeros((self.frame_capacity, *self.frame_shape), dtype=np.uint8)
        # Which rows of each stored frame hold a non-zero pixel: a learner batch of frames
        # (gather_frames) carries only those rows (Pong frames are mostly black).
        self.row_nz = np.zeros((self.frame_capacity, self.frame_shape[0]), dtype=bool)
        self.transitions_dropped = 0  # rows of batches whose referenced frames were gone
        # Frame sequence numbers (monotone over the buffer's life); slot = seq % frame_capacity.
        self.obs_seq = np.zeros((self.capacity, self.frame_stack), dtype=np.int64)
        self.next_seq = np.zeros((self.capacity, self.frame_stack), dtype=np.int64)
        self.min_seq = np.zeros(self.capacity, dtype=np.int64)
        self.frames_written = 0
        self.frames_reused = 0
        # stream id -> (producer frame id, our seq) per id % stream_window.
        self._streams: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        # A lower bound of min_seq over the live transitions (see expired_slots).
        self._lowest_live_seq: float = np.inf
        self._seq_buf = np.empty((0, self.frame_stack), dtype=np.int64)

    @property
    def oldest_live_seq(self) -> int:
        """Frames with a sequence number below this have been overwritten."""
        return max(0, self.frames_written - self.frame_capacity)

    def _stream_table(self, stream: int) -> tuple[np.ndarray, np.ndarray]:
        table = self._streams.get(stream)
        if table is None:
            if len(self._streams) >= self.max_streams:
                self._streams.popitem(last=False)
            window = self.stream_window
            table = (np.full(window, -1, dtype=np.int64), np.zeros(window, dtype=np.int64))
            self._streams[stream] = table
        else:
            self._streams.move_to_end(stream)
        return table

    def check(self, batch: Mapping[str, np.ndarray]) -> int:
        size = super().check(batch)
        if "frames" not in batch:
            raise ValueError(
                "batch lacks key 'frames'; allowed: pixel batches carry 'frames', 'obs_idx', 'next_obs_idx'"
            )
        frames = np.asarray(batch["frames"])
        if frames.ndim != 3 or frames.shape[1:] != self.frame_shape or frames.dtype != np.uint8:
            raise ValueError(
                f"batch['frames'] is {frames.dtype} {frames.shape}"
                f"; allowed: uint8 (F, {self.frame_shape[0]}, "
                f"{self.frame_shape[1]})"
            )
        num = frames.shape[0]
        if num > self.frame_capacity:
            raise ValueError(f"batch has {num} frames; allowed: at most frame_capacity={self.frame_capacity}")
        # With references (frame_ids longer than frames) rows may name frames sent earlier.
        total = num
        if "frame_ids" in batch:
            total = int(np.shape(batch["frame_ids"])[0]) if np.ndim(batch["frame_ids"]) == 1 else -1
            if total < num:
                ids = np.asarray(batch["frame_ids"])
                raise ValueError(
                    f"batch['frame_ids'] is {ids.dtype} {ids.shape}; allowed: integer (F,) with F >= {num}"
                )
        for key in ("obs_idx", "next_obs_idx"):
            if key not in batch:
                raise ValueError(
                    f"batch lacks key {key!r}; allowed: pixel batches carry 'obs_idx' and 'next_obs_idx'"
                )
            idx = np.asarray(batch[key])
            if idx.shape != (size, self.frame_stack) or not np.issubdtype(idx.dtype, np.integer):
                raise ValueError(
                    f"batch[{key!r}] is {idx.dtype} {idx.shape}"
                    f"; allowed: integer ({size}, {self.frame_stack})"
                )
            if idx.size and (idx.min() < 0 or idx.max() >= total):
                raise ValueError(
                    f"batch[{key!r}] holds rows outside the batch's frames; allowed: 0..{total - 1}"
                )
        if "frame_ids" in batch:
            ids = np.asarray(batch["frame_ids"])
            if ids.shape != (total,) or not np.issubdtype(ids.dtype, np.integer):
                raise ValueError(
                    f"batch['frame_ids'] is {ids.dtype} {ids.shape}; allowed: integer (F,) with F >= {num}"
                )
            if ids.size and ids.min() < 0:
                raise ValueError(f"batch['frame_ids'] holds {int(ids.min())}; allowed: ids >= 0")
        return size

    def _known(self, batch: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, tuple] | None:
        """For a batch with frame ids: (ids, seq of each id this storage holds (-1: not held), table).

        A held frame counts only if it survives this batch's own appends (at most its carried frames).
        """
        if "frame_ids" not in batch:
            return None
        ids = np.asarray(batch["frame_ids"], dtype=np.int64)
        stream = int(np.asarray(batch.get("stream", 0)).reshape(-1)[0])
        table = self._stream_table(stream)
        known_id, known_seq = table
        pos = ids % self.stream_window
        cand = known_seq[pos]
        carried = int(np.shape(batch["frames"])[0])
        held = (known_id[pos] == ids) & (cand >= self.frames_written + carried - self.frame_capacity)
        return ids, np.where(held, cand, -1), table

    def prepare(self, batch: Mapping[str, np.ndarray], size: int) -> tuple[Mapping[str, np.ndarray], int]:
        """Drop the rows of a batch with references that name frames this storage no longer holds
        (an evicted stream table or frame); counted in ``transitions_dropped``."""
        num = int(np.shape(batch["frames"])[0])
        if "frame_ids" not in batch or np.shape(batch["frame_ids"])[0] == num:
            return batch, size
        ids, seq, _ = self._known(batch)
        missing = np.zeros(ids.shape[0], dtype=bool)
        missing[num:] = seq[num:] < 0
        if not missing.any():
            return batch, size
        obs_idx, next_idx = np.asarray(batch["obs_idx"]), np.asarray(batch["next_obs_idx"])
        keep = ~(missing[obs_idx].any(axis=1) | missing[next_idx].any(axis=1))
        self.transitions_dropped += int(size - keep.sum())
        out = dict(batch)
        for key, value in batch.items():
            if np.ndim(value) and np.shape(value)[0] == size and key not in ("frames", "frame_ids", "stream"):
                out[key] = np.asarray(value)[keep]
        return out, int(keep.sum())

    def _store_frames(self, batch: Mapping[str, np.ndarray]) -> np.ndarray:
        """Put the batch's frames into the ring (skipping known ones); the seq numbers ``(F,)`` of
        every frame its rows name (carried ones, then references)."""
        frames = np.asarray(batch["frames"])
        num = frames.shape[0]
        seq = np.empty(num, dtype=np.int64)
        new = np.ones(num, dtype=bool)
        table = None
        known = self._known(batch)
        ref_seq = None
        if known is not None:
            all_ids, held_seq, table = known
            ids = all_ids[:num]
            ref_seq = held_seq[num:]  # prepare() dropped the rows of references not held
            cand = held_seq[:num]
            new = cand < 0
            seq[~new] = cand[~new]
        num_new = int(new.sum())
        start = self.frames_written
        seq[new] = np.arange(start, start + num_new, dtype=np.int64)
        ring = seq[new] % self.frame_capacity
        first = min(num_new, self.frame_capacity - start % self.frame_capacity)
        # Contiguous copies (at most two, at the wrap) beat a fancy-index scatter.
        src = frames if num_new == num else frames[new]
        if num_new:
            self.frames[ring[0] : ring[0] + first] = src[:first]
            if num_new > first:
                self.frames[: num_new - first] = src[first:]
            self.row_nz[ring] = src.any(axis=2)
        self.frames_written += num_new
        self.frames_reused += num - num_new
        if table is not None:
            known_id, known_seq = table
            pos = ids[new] % self.stream_window
            known_id[pos] = ids[new]
            known_seq[pos] = seq[new]
        if ref_seq is not None and ref_seq.size:
            self.frames_reused += int(ref_seq.size)
            seq = np.concatenate([seq, ref_seq])
        return seq

    def write(self, slots: np.ndarray, batch: Mapping[str, np.ndarray], rows: slice) -> None:
        seq = self._store_frames(batch)
        for key, target in (("obs_idx", self.obs_seq), ("next_obs_idx", self.next_seq)):
            target[slots] = seq[np.asarray(batch[key])[rows]]
        low = np.minimum(self.obs_seq[slots].min(axis=1), self.next_seq[slots].min(axis=1))
        self.min_seq[slots] = low
        if low.size:
            self._lowest_live_seq = min(self._lowest_live_seq, int(low.min()))
        super().write(slots, batch, rows)

    def expired_slots(self, ids: np.ndarray) -> np.ndarray:
        """Live slots (``ids >= 0``) whose transition references an overwritten frame.

        Cheap in the common case: a full scan runs only when the frame ring's low-water mark has
        passed the remembered lower bound of the live transitions' oldest frames.
        """
        limit = self.oldest_live_seq
        if limit <= self._lowest_live_seq:
            return np.empty(0, dtype=np.int64)
        live = ids >= 0
        dead = live & (self.min_seq < limit)
        still = live & ~dead
        self._lowest_live_seq = int(self.min_seq[still].min()) if still.any() else np.inf
        return np.flatnonzero(dead)

    def gather_frames(self, slots: np.ndarray, out: dict[str, np.ndarray]) -> None:
        """The sampled *frames* format (docs/internals.md): each distinct frame of the transitions at
        ``slots`` once, as its non-zero rows: ``frame_rows`` uint8 ``(R, W)``, ``row_mask`` bool
        ``(F, H)`` (which rows of each frame ``frame_rows`` holds, in order; the others are zero),
        ``obs_idx`` / ``next_obs_idx`` int32 ``(B, S)`` (frame numbers). :func:`decode_frames`
        rebuilds the frames."""
        s = self.frame_stack
        keys = np.empty((slots.shape[0], 2 * s), dtype=np.int64)
        np.take(self.obs_seq, slots, axis=0, out=keys[:, :s], mode="clip")
        np.take(self.next_seq, slots, axis=0, out=keys[:, s:], mode="clip")
        uniq, inverse = np.unique(keys, return_inverse=True)
        inverse = inverse.reshape(keys.shape).astype(np.int32)
        ring = uniq % self.frame_capacity
        mask = self.row_nz[ring]
        h, w = self.frame_shape
        rows = (ring[:, None] * h + np.arange(h))[mask]
        out["frame_rows"] = self.frames.reshape(-1, w)[rows]
        out["row_mask"] = mask
        out["obs_idx"] = np.ascontiguousarray(inverse[:, :s])
        out["next_obs_idx"] = np.ascontiguousarray(inverse[:, s:])
        TransitionStorage.gather(self, slots, out)

    def gather(self, slots: np.ndarray, out: dict[str, np.ndarray]) -> None:
        if self._seq_buf.shape[0] != slots.shape[0]:
            self._seq_buf = np.empty((slots.shape[0], self.frame_stack), dtype=np.int64)
        buf = self._seq_buf
        for src, key in ((self.obs_seq, "obs"), (self.next_seq, "next_obs")):
            np.take(src, slots, axis=0, out=buf, mode="clip")
            np.remainder(buf, self.frame_capacity, out=buf)
            np.take(self.frames, buf, axis=0, out=out[key], mode="clip")
        super().gather(slots, out)

    @property
    def nbytes(self) -> int:
        """Bytes of every array this storage holds, the producers' frame tables included."""
        tables = sum(int(a.nbytes) for table in self._streams.values() for a in table)
        return super().nbytes + tables

    # ------------------------------------------------------------------------------ snapshots
    def layout(self) -> dict[str, Any]:
        return {
            "storage": "pixels",
            **super().layout(),
            "frame_stack": self.frame_stack,
            "frame_shape": list(self.frame_shape),
            "frame_capacity": self.frame_capacity,
            "stream_window": self.stream_window,
            "max_streams": self.max_streams,
        }

    def snapshot(self, filled: int) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Each stored frame once (the ring's written part), the transitions' frame numbers, and
        the producers' frame tables (so batches naming frames sent before the snapshot resolve)."""
        state, arrays = super().snapshot(filled)
        frames = min(self.frames_written, self.frame_capacity)
        lowest = self._lowest_live_seq
        state.update(
            frames_written=self.frames_written,
            frames_reused=self.frames_reused,
            transitions_dropped=self.transitions_dropped,
            lowest_live_seq=None if lowest == np.inf else int(lowest),
            streams=[int(k) for k in self._streams],  # least recently seen first
        )
        arrays.update(
            frames=self.frames[:frames],
            row_nz=self.row_nz[:frames],
            obs_seq=self.obs_seq[:filled],
            next_seq=self.next_seq[:filled],
            min_seq=self.min_seq[:filled],
        )
        # The producers' frame tables, only their entries for frames still held (the others can
        # never match again): entry e says stream streams[stream_index[e]] sent frame
        # stream_frame_id[e], stored as seq stream_seq[e].
        index, frame_id, seq = [], [], []
        oldest = self.oldest_live_seq
        for i, (known_id, known_seq) in enumerate(self._streams.values()):
            keep = np.flatnonzero((known_id >= 0) & (known_seq >= oldest))
            index.append(np.full(keep.size, i, dtype=np.int64))
            frame_id.append(known_id[keep])
            seq.append(known_seq[keep])
        empty = np.empty(0, dtype=np.int64)
        arrays["stream_index"] = np.concatenate(index) if index else empty
        arrays["stream_frame_id"] = np.concatenate(frame_id) if frame_id else empty
        arrays["stream_seq"] = np.concatenate(seq) if seq else empty
        state["stream_entries"] = int(arrays["stream_index"].size)
        return state, arrays

    def restore_plan(
        self, state: Mapping[str, Any], arrays: Mapping[str, Any], filled: int
    ) -> tuple[list[tuple[np.ndarray, Any]], Callable[[], None]]:
        plan, _ = super().restore_plan(state, arrays, filled)
        written = state_int(state, "frames_written")
        reused = state_int(state, "frames_reused")
        dropped = state_int(state, "transitions_dropped")
        lowest = state.get("lowest_live_seq")
        if lowest is not None and (isinstance(lowest, bool) or not isinstance(lowest, int) or lowest < 0):
            raise ValueError(f"the snapshot's lowest_live_seq={lowest!r} is invalid; allowed: null or >= 0")
        streams = state.get("streams")
        if (
            not isinstance(streams, list)
            or len(streams) > self.max_streams
            or any(isinstance(k, bool) or not isinstance(k, int) for k in streams)
            or len(set(streams)) != len(streams)
        ):
            raise ValueError(
                f"the snapshot's streams={streams!r} is invalid"
                f"; allowed: at most {self.max_streams} distinct integers"
            )
        frames = min(written, self.frame_capacity)
        s, (h, w), window = self.frame_stack, self.frame_shape, self.stream_window
        plan += [
            (self.frames[:frames], check_source(arrays, "frames", (frames, h, w), np.uint8)),
            (self.row_nz[:frames], check_source(arrays, "row_nz", (frames, h), np.bool_)),
            (self.obs_seq[:filled], check_source(arrays, "obs_seq", (filled, s), np.int64)),
            (self.next_seq[:filled], check_source(arrays, "next_seq", (filled, s), np.int64)),
            (self.min_seq[:filled], check_source(arrays, "min_seq", (filled,), np.int64)),
        ]
        entries = state_int(state, "stream_entries")
        index, frame_id, seq = (np.empty(entries, dtype=np.int64) for _ in range(3))
        plan += [
            (index, check_source(arrays, "stream_index", (entries,), np.int64)),
            (frame_id, check_source(arrays, "stream_frame_id", (entries,), np.int64)),
            (seq, check_source(arrays, "stream_seq", (entries,), np.int64)),
        ]

        def commit() -> None:
            if entries and (index.min() < 0 or index.max() >= len(streams) or frame_id.min() < 0):
                raise ValueError("the snapshot's stream tables name unknown streams or negative frame ids")
            tables: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
            for i, stream in enumerate(streams):
                known_id = np.full(window, -1, dtype=np.int64)
                known_seq = np.zeros(window, dtype=np.int64)
                mine = index == i
                pos = frame_id[mine] % window
                known_id[pos] = frame_id[mine]
                known_seq[pos] = seq[mine]
                tables[int(stream)] = (known_id, known_seq)
            self.frames_written, self.frames_reused, self.transitions_dropped = written, reused, dropped
            self._lowest_live_seq = np.inf if lowest is None else lowest
            self._streams = tables

        return plan, commit

    def clear(self) -> None:
        super().clear()
        self.frames_written = self.frames_reused = self.transitions_dropped = 0
        self._streams.clear()
        self._lowest_live_seq = np.inf

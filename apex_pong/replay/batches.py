"""Helpers for transition batches in the replay wire format (``docs/internals.md``).

This module owns operations on batches outside a buffer: merging the per-step batches of an
:class:`~apex_pong.replay.NStepAdder` into one call's worth (Ape-X actors send ~50 transitions
at a time), decoding pixel batches into full stacks, and :class:`FrameSender`, which lets an
actor send each new frame once (later batches name the frames it sent before by id).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["FrameSender", "batch_size", "concat_batches", "decode_frames", "decode_pixels"]


def batch_size(batch: Mapping[str, np.ndarray]) -> int:
    """Number of transitions in ``batch``."""
    return int(np.shape(batch["action"])[0])


def concat_batches(batches: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One batch holding all transitions of ``batches`` in order.

    Pixel batches: frames are concatenated and the rows re-based; where every batch carries
    ``frame_ids`` of one ``stream``, a frame present in several batches is kept once.
    """
    batches = [b for b in batches if b is not None]
    if not batches:
        raise ValueError("batches is empty; allowed: at least one batch")
    keys = set(batches[0])
    for b in batches[1:]:
        if set(b) != keys:
            raise ValueError(
                f"batches have different keys {sorted(keys)} and {sorted(b)}; allowed: the same keys"
            )
    if "frames" not in keys:
        return {key: np.concatenate([np.asarray(b[key]) for b in batches]) for key in keys}
    per_row = {"frames", "frame_ids", "stream", "obs_idx", "next_obs_idx"}
    out = {key: np.concatenate([np.asarray(b[key]) for b in batches]) for key in keys - per_row}
    frames = np.concatenate([np.asarray(b["frames"]) for b in batches])
    offsets = np.cumsum([0] + [np.shape(b["frames"])[0] for b in batches[:-1]])
    obs_idx, next_idx = (
        np.concatenate([np.asarray(b[key], dtype=np.int64) + o for b, o in zip(batches, offsets)])
        for key in ("obs_idx", "next_obs_idx")
    )
    if "frame_ids" in keys:
        streams = {int(np.asarray(b["stream"]).reshape(-1)[0]) for b in batches} if "stream" in keys else {0}
        if len(streams) != 1:
            raise ValueError(
                f"batches come from streams {sorted(streams)}; allowed: one stream per merged batch"
            )
        ids = np.concatenate([np.asarray(b["frame_ids"], dtype=np.int64) for b in batches])
        uniq, first, inverse = np.unique(ids, return_index=True, return_inverse=True)
        frames, ids = frames[first], uniq
        obs_idx, next_idx = inverse.reshape(-1)[obs_idx], inverse.reshape(-1)[next_idx]
        out["frame_ids"] = ids
        if "stream" in keys:
            out["stream"] = np.asarray(batches[0]["stream"], dtype=np.int64).reshape(1)
    out["frames"] = frames
    out["obs_idx"] = obs_idx.astype(np.int32)
    out["next_obs_idx"] = next_idx.astype(np.int32)
    return out


def decode_frames(batch: Mapping[str, np.ndarray]) -> np.ndarray:
    """The frames ``(F, H, W)`` uint8 of a pixel batch: ``frames`` of the wire format, or the rows
    of the sampled frames format (``frame_rows`` + ``row_mask``) put back in place."""
    if "row_mask" in batch:
        mask = np.asarray(batch["row_mask"], dtype=bool)
        rows = np.asarray(batch["frame_rows"])
        if rows.ndim != 2 or rows.shape[0] != int(mask.sum()):
            raise ValueError(
                f"batch['frame_rows'] has shape {rows.shape}; allowed: ({int(mask.sum())}, W), one row per "
                "True of row_mask"
            )
        frames = np.zeros((mask.size, rows.shape[1]), dtype=np.uint8)
        frames[mask.reshape(-1)] = rows
        return frames.reshape(*mask.shape, rows.shape[1])
    frames = np.asarray(batch["frames"])
    if "frame_ids" in batch and np.shape(batch["frame_ids"])[0] != frames.shape[0]:
        raise ValueError(
            "the batch names frames sent in earlier batches (frame_ids longer than frames)"
            "; allowed: a self-contained batch (only a replay storage holding its stream decodes it)"
        )
    return frames


def decode_pixels(batch: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Full ``(obs, next_obs)`` stacks ``(B, S, H, W)`` of a pixel batch (wire or sampled frames format)."""
    frames = decode_frames(batch)
    return frames[np.asarray(batch["obs_idx"])], frames[np.asarray(batch["next_obs_idx"])]


class FrameSender:
    """Strips from a producer's pixel batches the frames it already sent (one replay, in order).

    ``strip(batch)`` keeps the frames whose ``frame_ids`` were not sent before in ``frames`` (first)
    and lists the others after them in ``frame_ids`` only (references); ``obs_idx`` /
    ``next_obs_idx`` are renumbered to match. The receiving storage looks references up in its
    table of the stream (:class:`~apex_pong.replay.pixel_storage.PixelStorage`) and drops a transition
    whose referenced frame it no longer holds (counted in ``transitions_dropped``), so a wrong
    guess here costs data, never correctness. A new ``stream`` forgets what was sent.

    ``window`` must not exceed the storage's ``stream_window`` (both 16384 by default).
    """

    def __init__(self, window: int = 16384) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window={window!r} is out of range; allowed: an integer >= 1")
        self.window = window
        self._sent = np.full(window, -1, dtype=np.int64)
        self._stream: int | None = None
        self.frames_carried = 0
        self.frames_referenced = 0

    def strip(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if "frames" not in batch or "frame_ids" not in batch or "stream" not in batch:
            return batch
        ids = np.asarray(batch["frame_ids"], dtype=np.int64)
        frames = np.asarray(batch["frames"])
        if ids.shape[0] != frames.shape[0]:
            return batch  # already stripped
        stream = int(np.asarray(batch["stream"]).reshape(-1)[0])
        if stream != self._stream:
            self._sent.fill(-1)
            self._stream = stream
        pos = ids % self.window
        known = self._sent[pos] == ids
        self._sent[pos] = ids
        n_new = int(ids.size - known.sum())
        self.frames_carried += n_new
        self.frames_referenced += int(ids.size) - n_new
        if n_new == ids.size:
            return batch
        order = np.concatenate([np.flatnonzero(~known), np.flatnonzero(known)])
        rank = np.empty_like(order)
        rank[order] = np.arange(order.size)
        out = dict(batch)
        out["frames"] = frames[order[:n_new]]
        out["frame_ids"] = ids[order]
        out["obs_idx"] = rank[np.asarray(batch["obs_idx"])].astype(np.int32)
        out["next_obs_idx"] = rank[np.asarray(batch["next_obs_idx"])].astype(np.int32)
        return out

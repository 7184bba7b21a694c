"""Helpers for transition batches in the replay wire format (``docs/internals.md``).

This module owns operations on batches outside a buffer: merging the per-step batches of an
:class:`~apex_pong.replay.NStepAdder` into one call's worth (Ape-X actors send ~50 transitions
at a time), and decoding pixel batches into full stacks.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["batch_size", "concat_batches", "decode_pixels"]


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


def decode_pixels(batch: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Full ``(obs, next_obs)`` stacks ``(B, S, H, W)`` of a pixel wire batch."""
    frames = np.asarray(batch["frames"])
    return frames[np.asarray(batch["obs_idx"])], frames[np.asarray(batch["next_obs_idx"])]

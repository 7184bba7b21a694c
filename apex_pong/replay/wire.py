"""One bytes object per transition batch: the Ape-X actors' wire format to a replay shard.

This module owns :func:`pack_batch` and :func:`unpack_batch`. A batch (a dict of numpy arrays,
the format :class:`~apex_pong.replay.NStepAdder` builds) becomes a msgpack document holding, per
array, its name, dtype, shape and raw bytes. Why not hand Ray the dict: Ray 2.60 pickles a dict of
arrays with out-of-band buffers, which costs about 0.1 ms more per call than one ``bytes``
argument (measured on this 2-core machine: 265 against 142 us to submit a 50-transition batch),
and an actor sends a few hundred batches a second. Nothing here unpickles: a shard decodes only
plain numeric arrays (bool, integer, float), checked against their declared size, so a batch from
the network cannot run code.

Decoded arrays are read-only views of the received bytes (no copy); the buffers copy rows into
their own storage on ``add``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

__all__ = [
    "MAX_PACKED_BYTES",
    "WIRE_VERSION",
    "pack_batch",
    "pack_priorities",
    "unpack_batch",
    "unpack_priorities",
]

WIRE_VERSION = 1
# Largest packed batch (or weights document) accepted: far above any real one (a 50-transition
# pixel batch is about 1 MB; the CNN's weights about 7 MB), far below what would exhaust memory.
MAX_PACKED_BYTES = 256 << 20
MAX_ARRAYS = 64
MAX_DIMS = 8
_KINDS = frozenset("biuf")  # bool, signed, unsigned, float: nothing that needs pickle


def _check_dtype(name: str, dtype: np.dtype) -> None:
    if dtype.kind not in _KINDS or dtype.hasobject:
        raise ValueError(f"batch[{name!r}] has dtype {dtype.str!r}; allowed: bool, integer or float arrays")


def pack_batch(batch: Mapping[str, Any]) -> bytes:
    """``batch`` (name -> array-like) as one bytes object; :func:`unpack_batch` inverts it."""
    arrays = []
    for name, value in batch.items():
        arr = np.asarray(value)
        _check_dtype(str(name), arr.dtype)
        arrays.append([str(name), arr.dtype.str, list(arr.shape), arr.tobytes()])
    return msgpack.packb([WIRE_VERSION, arrays], use_bin_type=True)


def unpack_batch(data: bytes | bytearray | memoryview) -> dict[str, np.ndarray]:
    """The batch packed by :func:`pack_batch`: read-only arrays viewing ``data``'s copy.

    Raises ValueError on anything else (another version, a dtype that needs pickle, sizes that
    do not match the shapes).
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ValueError(f"a packed batch is {type(data).__name__}; allowed: bytes")
    if len(data) > MAX_PACKED_BYTES:
        raise ValueError(f"a packed batch of {len(data)} bytes is too large; allowed: <= {MAX_PACKED_BYTES}")
    try:
        doc = msgpack.unpackb(data, raw=False, use_list=True, strict_map_key=True)
    except Exception as exc:  # msgpack raises several types for garbage or a truncated document
        raise ValueError(f"not a packed batch ({type(exc).__name__}: {str(exc)[:100]})") from None
    if not (isinstance(doc, list) and len(doc) == 2 and isinstance(doc[1], list)):
        raise ValueError("not a packed batch; allowed: what pack_batch writes")
    if type(doc[0]) is not int or doc[0] != WIRE_VERSION:
        shown = doc[0] if type(doc[0]) is int else repr(str(doc[0])[:40])
        raise ValueError(f"wire version {shown} is not supported; allowed: {WIRE_VERSION}")
    if len(doc[1]) > MAX_ARRAYS:
        raise ValueError(f"a packed batch holds {len(doc[1])} arrays; allowed: <= {MAX_ARRAYS}")
    out: dict[str, np.ndarray] = {}
    for entry in doc[1]:
        if not (isinstance(entry, list) and len(entry) == 4):
            raise ValueError("a packed array is malformed; allowed: [name, dtype, shape, bytes]")
        name, dtype_str, shape, raw = entry
        if not isinstance(name, str) or not isinstance(dtype_str, str) or not isinstance(raw, bytes):
            raise ValueError("a packed array is malformed; allowed: [name, dtype, shape, bytes]")
        name = name[:100]
        try:
            dtype = np.dtype(dtype_str[:16])
        except Exception:  # numpy raises TypeError, ValueError and others for a bad dtype text
            shown = dtype_str[:16]
            raise ValueError(f"batch[{name!r}] has dtype {shown!r}; allowed: a numpy dtype") from None
        _check_dtype(name, dtype)
        if not (
            isinstance(shape, list)
            and len(shape) <= MAX_DIMS
            and all(type(d) is int and 0 <= d <= MAX_PACKED_BYTES for d in shape)
        ):
            raise ValueError(
                f"batch[{name!r}] has shape {str(shape)[:60]}; "
                f"allowed: up to {MAX_DIMS} non-negative integers"
            )
        if name in out:
            raise ValueError(f"batch[{name!r}] is given twice; allowed: each array once")
        count = math.prod(shape)
        if count * dtype.itemsize != len(raw):
            raise ValueError(
                f"batch[{name!r}] holds {len(raw)} bytes; allowed: {count * dtype.itemsize} "
                f"for shape {tuple(shape)} of {dtype_str}"
            )
        out[name] = np.frombuffer(raw, dtype=dtype, count=count).reshape(shape)
    return out


# The learner's new priorities on their way back to a shard: n insert ids (little-endian int64)
# then n priorities (little-endian float32), 12 bytes a transition. Same reason as above: Ray
# submits one bytes argument about 0.2 ms faster than the two arrays (measured on this 2-core
# machine: 264-333 against 483-513 us a call), and the learner sends one with every sample request.
_IDS = np.dtype("<i8")
_PRIOS = np.dtype("<f4")
_PAIR_BYTES = _IDS.itemsize + _PRIOS.itemsize


def pack_priorities(indices: Any, priorities: Any) -> bytes:
    """``indices`` (insert ids from a sample) and their new ``priorities`` as one bytes object."""
    ids = np.asarray(indices)
    prios = np.asarray(priorities)
    if ids.ndim != 1 or prios.ndim != 1:
        raise ValueError(
            f"indices and priorities have shapes {ids.shape} and {prios.shape}; allowed: one-dimensional"
        )
    if ids.size != prios.size:
        raise ValueError(
            f"got {ids.size} indices and {prios.size} priorities; allowed: one priority per index"
        )
    return ids.astype(_IDS, copy=False).tobytes() + prios.astype(_PRIOS, copy=False).tobytes()


def unpack_priorities(data: bytes | bytearray | memoryview) -> tuple[np.ndarray, np.ndarray]:
    """``(indices int64, priorities float32)``: read-only views of what :func:`pack_priorities` made."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ValueError(f"packed priorities are a {type(data).__name__}; allowed: bytes")
    size = memoryview(data).nbytes
    if size % _PAIR_BYTES:
        raise ValueError(
            f"packed priorities hold {size} bytes; allowed: a multiple of {_PAIR_BYTES} "
            "(an int64 id and a float32 priority per transition)"
        )
    n = size // _PAIR_BYTES
    ids = np.frombuffer(data, dtype=_IDS, count=n)
    prios = np.frombuffer(data, dtype=_PRIOS, count=n, offset=n * _IDS.itemsize)
    return ids.astype(np.int64, copy=False), prios.astype(np.float32, copy=False)

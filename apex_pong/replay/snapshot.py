"""Replay snapshots on disk: one uncompressed ``.npz`` per buffer, written atomically, read without pickle.

This module owns the file format only; what a buffer's state is belongs to
:meth:`~apex_pong.replay.ReplayBuffer.snapshot` / :meth:`~apex_pong.replay.ReplayBuffer.restore`.

The file is a standard ``.npz`` (a zip of ``.npy`` members, stored, not compressed; ``numpy.load(path,
allow_pickle=False)`` reads it):

- ``header``: uint8, the UTF-8 bytes of one JSON object: ``format`` (``"apex-pong-replay"``),
  ``version`` (:data:`FORMAT_VERSION`), ``meta`` (the caller's JSON dict: run settings, shard
  number), ``arrays`` (name -> ``[dtype, shape]``) and ``state`` (the buffer's counters, its
  ``layout``: kind, capacity, observation shape and dtype, pixel frame settings, alpha and eps;
  the RNG's ``bit_generator.state`` as JSON integers);
- one member per array, only the filled part (the first ``min(inserts, capacity)`` slots, the
  written frames of the pixel frame ring, each frame once as in memory): ``ids``, ``action``,
  ``reward``, ``discount``, then ``obs`` / ``next_obs`` (state) or ``frames``, ``row_nz``,
  ``obs_seq``, ``next_seq``, ``min_seq``, ``stream_index``, ``stream_frame_id``, ``stream_seq``
  (pixels: the producers' frame tables, entries of frames still held), and
  ``priorities`` (prioritized: the sum tree's leaves).

Writing goes to a temporary file in the same folder, is fsynced and renamed over ``path``
(``os.replace``): a reader sees the old snapshot or the new one, never half of one. Arrays are
written from the buffer's own memory in 16 MiB pieces (no copy of the buffer). Reading checks the
header against the buffer before any array is read, reads each member straight into the buffer's
arrays (again no full-size temporary) and checks each member's CRC-32: a truncated, damaged or
foreign file is a ``ValueError`` naming the path, and the buffer is then left empty.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import time
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from apex_pong.replay.buffer import ReplayBuffer

__all__ = ["FORMAT", "FORMAT_VERSION", "load_replay", "read_replay_header", "save_replay"]

FORMAT = "apex-pong-replay"
FORMAT_VERSION = 1
_HEADER = "header"
_CHUNK = 16 << 20  # bytes per read while loading (numpy writes in pieces of this size too)
_KINDS = frozenset("biuf")  # bool, signed, unsigned, float: nothing that needs pickle


def _write_member(zf: zipfile.ZipFile, name: str, arr: np.ndarray) -> None:
    with zf.open(name + ".npy", "w", force_zip64=True) as fid:
        np.lib.format.write_array(fid, arr, allow_pickle=False)


def _fsync_folder(folder: Path) -> None:
    """Make the rename durable (best effort: some file systems cannot open a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def save_replay(
    path: str | os.PathLike[str], buffer: ReplayBuffer, meta: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Write ``buffer`` to ``path`` atomically; ``meta`` (JSON) is stored in the header.

    Returns ``{"path", "bytes", "seconds", "size", "inserts"}`` (``size``: transitions that can be
    sampled). Raises ``ValueError`` when ``meta`` is not JSON; ``OSError`` from the file system
    (``path`` then still holds what it held before).
    """
    t0 = time.perf_counter()
    path = Path(path)
    try:
        meta_doc = json.loads(json.dumps(dict(meta or {}), allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"meta={meta!r} is not JSON ({exc}); allowed: a dict of JSON values") from None
    state, arrays = buffer.snapshot()
    for name, arr in arrays.items():
        if arr.dtype.kind not in _KINDS or name == _HEADER:
            raise ValueError(f"array {name!r} of dtype {arr.dtype} cannot be stored; allowed: numeric arrays")
    header = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "meta": meta_doc,
        "arrays": {name: [arr.dtype.str, list(arr.shape)] for name, arr in arrays.items()},
        "state": state,
    }
    text = json.dumps(header, allow_nan=False, sort_keys=True).encode()
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "xb") as f:
            with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
                _write_member(zf, _HEADER, np.frombuffer(text, dtype=np.uint8))
                for name, arr in arrays.items():
                    _write_member(zf, name, arr)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    _fsync_folder(path.parent)
    return {
        "path": str(path),
        "bytes": path.stat().st_size,
        "seconds": time.perf_counter() - t0,
        "size": len(buffer),
        "inserts": buffer.inserts,
    }


class _Member:
    """One ``.npy`` member of an open snapshot: its shape and dtype, read into an array on demand."""

    def __init__(self, zf: zipfile.ZipFile, name: str) -> None:
        self.name = name
        self._fid = zf.open(name + ".npy")
        version = np.lib.format.read_magic(self._fid)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(self._fid)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(self._fid)
        else:
            raise ValueError(f"member {name!r} has .npy version {version}; allowed: 1.0, 2.0")
        if fortran or dtype.kind not in _KINDS or dtype.hasobject:
            raise ValueError(
                f"member {name!r} is {dtype} (fortran order {fortran}); allowed: numeric, C order"
            )
        self.shape: tuple[int, ...] = tuple(int(d) for d in shape)
        self.dtype: np.dtype = dtype

    def read_into(self, out: np.ndarray) -> None:
        if not out.flags.c_contiguous:
            tmp = np.empty(out.shape, dtype=out.dtype)
            self.read_into(tmp)
            out[...] = tmp
            return
        view = memoryview(out.reshape(-1).view(np.uint8))
        pos, total = 0, view.nbytes
        while pos < total:
            chunk = self._fid.read(min(_CHUNK, total - pos))
            if not chunk:
                raise ValueError(f"member {self.name!r} ends after {pos} of {total} bytes")
            view[pos : pos + len(chunk)] = chunk
            pos += len(chunk)
        if self._fid.read(1):  # also the point where zipfile has checked the CRC-32
            raise ValueError(f"member {self.name!r} holds more than its {total} bytes")

    def read(self) -> np.ndarray:
        out = np.empty(self.shape, dtype=self.dtype)
        self.read_into(out)
        return out

    def close(self) -> None:
        self._fid.close()


# What a damaged, truncated or foreign file raises while it is read (zipfile, numpy's .npy
# header parser, json); a missing file stays FileNotFoundError.
_DAMAGE = (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, KeyError, ValueError, UnicodeDecodeError)


def _header(zf: zipfile.ZipFile) -> dict[str, Any]:
    if _HEADER + ".npy" not in zf.namelist():
        raise ValueError("it has no header member: not a replay snapshot")
    member = _Member(zf, _HEADER)
    try:
        if member.dtype != np.uint8 or len(member.shape) != 1:
            raise ValueError(f"its header is {member.dtype} {member.shape}; allowed: uint8 (N,)")
        header = json.loads(member.read().tobytes().decode())
    finally:
        member.close()
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ValueError(f"its header does not say format {FORMAT!r}: not a replay snapshot")
    if header.get("version") != FORMAT_VERSION:
        raise ValueError(
            f"it has format version {header.get('version')!r}; allowed: {FORMAT_VERSION} (this version's)"
        )
    if not isinstance(header.get("meta"), dict) or not isinstance(header.get("state"), dict):
        raise ValueError("its header lacks meta or state")
    return header


def read_replay_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON header of the snapshot at ``path`` (no array is read); ``ValueError`` naming the
    path when it is not a readable replay snapshot."""
    path = Path(path)
    with open(path, "rb") as f:
        try:
            with zipfile.ZipFile(f) as zf:
                return _header(zf)
        except _DAMAGE as exc:
            raise ValueError(f"replay snapshot {path} is unreadable: {exc}") from None


def _check_meta(meta: Mapping[str, Any], expect: Mapping[str, Any]) -> None:
    wrong = []
    for key, value in expect.items():
        want = json.loads(json.dumps(value))
        if key not in meta:
            wrong.append(f"{key}: missing in the snapshot, expected {want!r}")
        elif meta[key] != want:
            wrong.append(f"{key}: snapshot {meta[key]!r}, expected {want!r}")
    if wrong:
        raise ValueError(f"it was written for other settings ({'; '.join(wrong)})")


def load_replay(
    path: str | os.PathLike[str], buffer: ReplayBuffer, expect_meta: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Restore ``buffer`` from the snapshot at ``path``; every key of ``expect_meta`` must equal the
    header's ``meta``. Returns ``{"path", "bytes", "seconds", "size", "inserts", "meta"}``.

    A snapshot of another layout (buffer kind, capacity, shapes, ...), other meta, or a damaged
    file raises ``ValueError`` naming the path and what differs; a missing file
    ``FileNotFoundError``. On a layout or meta mismatch the buffer is untouched; when the arrays
    turn out damaged while read, it is left empty.
    """
    t0 = time.perf_counter()
    path = Path(path)
    with open(path, "rb") as f, contextlib.ExitStack() as members:
        try:
            zf = members.enter_context(zipfile.ZipFile(f))
            header = _header(zf)
            _check_meta(header["meta"], dict(expect_meta or {}))
            sources: dict[str, _Member] = {}
            for entry in zf.namelist():
                name = entry.removesuffix(".npy")
                if name != _HEADER and entry.endswith(".npy"):
                    sources[name] = _Member(zf, name)
                    members.callback(sources[name].close)
            buffer.restore(header["state"], sources)
        except _DAMAGE as exc:
            raise ValueError(f"replay snapshot {path}: {exc}") from None
    return {
        "path": str(path),
        "bytes": path.stat().st_size,
        "seconds": time.perf_counter() - t0,
        "size": len(buffer),
        "inserts": buffer.inserts,
        "meta": header["meta"],
    }

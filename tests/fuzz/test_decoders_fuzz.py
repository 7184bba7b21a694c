"""Fuzz of the decoders that read bytes from the network: the replay wire and the Redis store.

Whatever the bytes (random, a real payload truncated or bit-flipped, msgpack documents of the
right outline with wrong members), the decoders either return plain arrays/values or raise
ValueError: never another exception, never a pickle. Bounded example counts keep this fast.
"""

from __future__ import annotations

import contextlib

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from apex_pong.replay.wire import MAX_PACKED_BYTES, WIRE_VERSION, pack_batch, unpack_batch
from apex_pong.store.redis_store import decode_value, decode_weights

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

REAL = pack_batch(
    {
        "obs": np.arange(24, dtype=np.float32).reshape(4, 6),
        "action": np.array([0, 1, 2, 1]),
        "reward": np.ones(4, np.float32),
        "done": np.array([True, False, False, True]),
    }
)


def _decodes_or_value_error(fn, *args) -> None:
    with contextlib.suppress(ValueError):
        fn(*args)


# No subnormal floats: the learner tests turn on flush-to-zero in this process (flush_denormals).
msgpack_leaf = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(allow_subnormal=False),
    st.text(max_size=20), st.binary(max_size=64),
)  # fmt: skip
msgpack_doc = st.recursive(
    msgpack_leaf,
    lambda kids: st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
    max_leaves=20,
)
dtype_text = st.sampled_from(["<f4", "<i8", "|u1", "|b1", "|O", "<U3", "V8", "(2,)f4", "garbage", "", "M8"])
array_entry = st.tuples(
    st.text(max_size=10), dtype_text | st.text(max_size=6), st.lists(st.integers(-3, 2**40), max_size=10),
    st.binary(max_size=64),
).map(list)  # fmt: skip


@FUZZ
@given(st.binary(max_size=512))
def test_wire_random_bytes(data):
    _decodes_or_value_error(unpack_batch, data)


@FUZZ
@given(st.integers(0, len(REAL)), st.integers(0, len(REAL) - 1), st.integers(1, 255))
def test_wire_real_payload_truncated_or_flipped(cut, pos, flip):
    _decodes_or_value_error(unpack_batch, REAL[:cut])
    damaged = bytearray(REAL)
    damaged[pos] ^= flip
    _decodes_or_value_error(unpack_batch, bytes(damaged))


@FUZZ
@given(st.one_of(st.just(WIRE_VERSION), msgpack_leaf), st.lists(array_entry | msgpack_doc, max_size=6))
def test_wire_documents_of_the_right_outline(version, entries):
    data = msgpack.packb([version, entries], use_bin_type=True)
    try:
        out = unpack_batch(data)
    except ValueError:
        return
    for arr in out.values():  # what is accepted is plain numeric data of the declared size
        assert arr.dtype.kind in "biuf" and not arr.dtype.hasobject


@FUZZ
@given(msgpack_doc)
def test_wire_any_msgpack_document(doc):
    _decodes_or_value_error(unpack_batch, msgpack.packb(doc, use_bin_type=True))


@FUZZ
@given(st.binary(max_size=256) | msgpack_doc.map(lambda d: msgpack.packb(d, use_bin_type=True)))
def test_store_value_decoder(data):
    _decodes_or_value_error(decode_value, data)


@FUZZ
@given(st.binary(max_size=24) | st.text(max_size=12), st.binary(max_size=256) | st.just(REAL))
def test_store_weights_decoder(version, data):
    _decodes_or_value_error(decode_weights, version, data)


def test_oversized_payloads_are_refused_before_decoding():
    big = b"\x00" * (MAX_PACKED_BYTES + 1)
    with pytest.raises(ValueError, match="too large"):
        unpack_batch(big)
    with pytest.raises(ValueError, match="too large"):
        decode_value(b"\xc4" + b"\x00" * (2 << 20))


def test_truncated_and_malformed_payloads_name_the_problem():
    with pytest.raises(ValueError, match="not a packed batch"):
        unpack_batch(REAL[: len(REAL) // 2])
    with pytest.raises(ValueError, match="wire version"):
        unpack_batch(msgpack.packb(["1", []]))
    with pytest.raises(ValueError, match="is given twice"):
        unpack_batch(msgpack.packb([WIRE_VERSION, [["a", "<f4", [1], b"\0" * 4]] * 2], use_bin_type=True))
    with pytest.raises(ValueError, match="shape"):
        unpack_batch(msgpack.packb([WIRE_VERSION, [["a", "<f4", [True], b"\0" * 4]]], use_bin_type=True))
    with pytest.raises(ValueError, match="weights version"):
        decode_weights(b"\xff\xfe", REAL)
    with pytest.raises(ValueError, match="not msgpack"):
        decode_value(b"\xc1")
    version, weights = decode_weights(b"7", REAL)
    assert version == 7 and weights["obs"].shape == (4, 6)

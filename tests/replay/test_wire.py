"""The packed wire format: a round trip of real adder batches, and refusal of anything else."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from apex_pong.replay import NStepAdder, pack_batch, unpack_batch
from apex_pong.replay.wire import WIRE_VERSION


def _adder_batches(obs: str) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(0)
    k, shape = 3, ((2, 6, 6) if obs == "pixels" else (5,))
    adder = NStepAdder(k, 3, 0.99, obs, 2)
    dtype = np.uint8 if obs == "pixels" else np.float32
    adder.reset(rng.integers(0, 255, (k, *shape)).astype(dtype))
    out = []
    for t in range(12):
        terminated = np.array([t == 7, False, False])
        truncated = np.array([False, t == 9, False])
        next_obs = rng.integers(0, 255, (k, *shape)).astype(dtype)
        done = terminated | truncated
        batch = adder.add(
            rng.integers(0, 3, k),
            rng.standard_normal(k),
            terminated,
            truncated,
            next_obs,
            next_obs if done.any() else None,
        )
        if batch is not None:
            out.append(batch)
    assert out
    return out


@pytest.mark.parametrize("obs", ["state", "pixels"])
def test_round_trip_of_adder_batches_is_exact(obs: str) -> None:
    for batch in _adder_batches(obs):
        batch = dict(batch, priority=np.abs(np.random.default_rng(1).standard_normal(len(batch["action"]))))
        back = unpack_batch(pack_batch(batch))
        assert set(back) == set(batch)
        for key, value in batch.items():
            value = np.asarray(value)
            assert back[key].dtype == value.dtype, key
            assert back[key].shape == value.shape, key
            np.testing.assert_array_equal(back[key], value)
            assert not back[key].flags.writeable  # views of the received bytes


def test_non_contiguous_and_scalar_arrays_survive() -> None:
    a = np.arange(24, dtype=np.int16).reshape(4, 6)[:, ::2]
    back = unpack_batch(pack_batch({"a": a, "s": np.float64(2.5), "b": np.array([True, False])}))
    np.testing.assert_array_equal(back["a"], a)
    assert back["s"].shape == () and back["s"] == 2.5
    assert back["b"].dtype == np.bool_


def test_object_arrays_are_refused_on_both_sides() -> None:
    with pytest.raises(ValueError, match="dtype"):
        pack_batch({"x": np.array([object()], dtype=object)})
    forged = msgpack.packb([WIRE_VERSION, [["x", "|O", [1], b"\0" * 8]]], use_bin_type=True)
    with pytest.raises(ValueError, match="dtype"):
        unpack_batch(forged)


@pytest.mark.parametrize(
    "data, match",
    [
        (b"\xc1garbage", "not a packed batch"),
        (msgpack.packb({"a": 1}), "not a packed batch"),
        (msgpack.packb([99, []]), "wire version 99"),
        (msgpack.packb([WIRE_VERSION, [["x", "<f4", [3], b"\0" * 8]]], use_bin_type=True), "holds 8 bytes"),
        (msgpack.packb([WIRE_VERSION, [["x", "<f4", [-1], b""]]], use_bin_type=True), "shape"),
        (msgpack.packb([WIRE_VERSION, [["x", "nonsense", [1], b"\0"]]], use_bin_type=True), "dtype"),
        (msgpack.packb([WIRE_VERSION, [["x", "<f4"]]], use_bin_type=True), "malformed"),
    ],
)
def test_malformed_input_is_a_value_error(data: bytes, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        unpack_batch(data)


def test_priorities_round_trip_through_one_bytes_object() -> None:
    from apex_pong.replay.wire import pack_priorities, unpack_priorities

    ids = np.array([0, 7, 2**40, 3], dtype=np.int64)
    prios = np.array([0.5, 1e-6, 3.25, 0.0], dtype=np.float32)
    data = pack_priorities(ids, prios)
    assert isinstance(data, bytes) and len(data) == 4 * 12
    got_ids, got_prios = unpack_priorities(data)
    np.testing.assert_array_equal(got_ids, ids)
    np.testing.assert_array_equal(got_prios, prios)
    assert got_ids.dtype == np.int64 and got_prios.dtype == np.float32
    # Other dtypes are converted; an empty pair packs to nothing.
    i2, p2 = unpack_priorities(pack_priorities([1, 2], np.array([0.25, 4.0], dtype=np.float64)))
    assert i2.tolist() == [1, 2] and p2.tolist() == [0.25, 4.0]
    assert [a.size for a in unpack_priorities(pack_priorities([], []))] == [0, 0]


@pytest.mark.parametrize(
    "ids, prios, match",
    [([1, 2], [0.5], "2 indices and 1 priorities"), ([[1], [2]], [0.5, 0.5], "one-dimensional")],
)
def test_packing_mismatched_priorities_is_a_value_error(ids, prios, match) -> None:
    from apex_pong.replay.wire import pack_priorities

    with pytest.raises(ValueError, match=match):
        pack_priorities(np.array(ids), np.array(prios))


@pytest.mark.parametrize("data", [b"\x00" * 11, b"\x00" * 13, "not bytes"])
def test_malformed_priority_bytes_are_a_value_error(data) -> None:
    from apex_pong.replay.wire import unpack_priorities

    with pytest.raises(ValueError, match="priorities"):
        unpack_priorities(data)

"""SequenceStorage under the prioritized (and uniform) replay: one slot per sequence, sampling,
priority updates and a snapshot's round trip."""

from __future__ import annotations

import numpy as np
import pytest

from apex_pong.replay import PrioritizedReplay, UniformReplay, batch_size, pack_batch, unpack_batch
from apex_pong.replay.sequence import SequenceAdder
from apex_pong.replay.sequence_storage import SequenceStorage


def sequences(pixels: bool = False, steps: int = 30, seed: int = 0) -> list[dict]:
    """Batches of an adder over 2 games (burn-in 2, unroll 3, period 2), state size 4."""
    rng = np.random.default_rng(seed)
    adder = SequenceAdder(
        2, burn_in=2, unroll=3, period=2, obs_type="pixels" if pixels else "state", frame_stack=2
    )

    def observe() -> np.ndarray:
        if pixels:
            return rng.integers(0, 256, (2, 2, 5, 6), dtype=np.uint8)
        return rng.normal(size=(2, 3)).astype(np.float32)

    adder.reset(observe())
    out = []
    for t in range(steps):
        h = rng.normal(size=(2, 4)).astype(np.float32)
        obs = observe()
        term = np.array([t % 11 == 10, False])
        b = adder.add(
            rng.integers(0, 3, 2), rng.normal(size=2), term, [False, False], obs, obs, state=(h, -h)
        )
        if b is not None:
            out.append(b)
    return out


def storage(pixels: bool = False, capacity: int = 8) -> SequenceStorage:
    if pixels:
        return SequenceStorage(capacity, 5, (2, 5, 6), 4, obs_type="pixels")
    return SequenceStorage(capacity, 5, (3,), 4)


@pytest.mark.parametrize("pixels", [False, True])
def test_prioritized_replay_holds_one_sequence_a_slot(pixels: bool) -> None:
    replay = PrioritizedReplay(storage(pixels), alpha=0.9, seed=0)
    batches = sequences(pixels)
    for b in batches:
        replay.add(b)
    total = sum(batch_size(b) for b in batches)
    assert replay.inserts == total and len(replay) == min(total, 8)
    sample = replay.sample(4)
    key = "obs_frames" if pixels else "obs"
    want = {key: (4, 7, 5, 6) if pixels else (4, 6, 3), "action": (4, 5), "state_h": (4, 4), "start": (4,)}
    for k, shape in want.items():
        assert sample[k].shape == shape
    assert sample["weights"].shape == (4,) and sample["indices"].dtype == np.int64
    # the rows are sequences as the adder emitted them (the last 8 inserted)
    kept = {k: np.concatenate([b[k] for b in batches])[-8:] for k in batches[0]}
    for j, ident in enumerate(sample["indices"]):
        row = int(ident) - (total - 8)
        for k in kept:
            np.testing.assert_array_equal(sample[k][j], kept[k][row])
    # new priorities per sequence steer sampling
    applied = replay.update_priorities(sample["indices"][:1], [1e6])
    assert applied == 1
    assert (replay.sample(16)["indices"] == sample["indices"][0]).mean() > 0.8


def test_uniform_replay_too_and_the_priority_column() -> None:
    replay = UniformReplay(storage(), seed=1)
    b = sequences()[0]
    replay.add({**b, "priority": np.ones(batch_size(b))})
    assert len(replay) == batch_size(b)
    assert replay.sample(2)["mask"].dtype == bool


@pytest.mark.parametrize("pixels", [False, True])
def test_snapshot_round_trip(pixels: bool) -> None:
    replay = PrioritizedReplay(storage(pixels), seed=0)
    for b in sequences(pixels):
        replay.add(b)
    replay.update_priorities(replay.sample(3)["indices"], [5.0, 0.1, 2.0])
    state, arrays = replay.snapshot()
    copy = PrioritizedReplay(storage(pixels), seed=5)
    copy.restore(state, {k: np.array(v) for k, v in arrays.items()})
    a, b = replay.sample(6), copy.sample(6)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    other = PrioritizedReplay(SequenceStorage(8, 6, (3,), 4), seed=0)
    with pytest.raises(ValueError, match="sequence_length"):
        other.restore(state, arrays)


def test_bad_batches_and_settings() -> None:
    st = storage()
    b = sequences()[0]
    with pytest.raises(ValueError, match=r"batch lacks key 'mask'"):
        st.check({k: v for k, v in b.items() if k != "mask"})
    with pytest.raises(ValueError, match=r"batch\['obs'\] has shape .*allowed: \(\d+, 6, 3\)"):
        st.check({**b, "obs": b["obs"][:, :5]})
    with pytest.raises(ValueError, match=r"batch\['state_h'\] has shape"):
        st.check({**b, "state_h": b["state_h"][:, :3]})
    with pytest.raises(ValueError, match="sequence_length=0"):
        SequenceStorage(8, 0, (3,), 4)
    with pytest.raises(ValueError, match="state_size=0"):
        SequenceStorage(8, 5, (3,), 0)
    with pytest.raises(ValueError, match="obs_type='rgb'"):
        SequenceStorage(8, 5, (3,), 4, obs_type="rgb")
    with pytest.raises(ValueError, match=r"obs_shape=\(3,\) is invalid for pixels"):
        SequenceStorage(8, 5, (3,), 4, obs_type="pixels")


def test_the_wire_format_carries_sequences_unchanged() -> None:
    b = sequences(pixels=True)[0]
    back = unpack_batch(pack_batch(b))
    assert set(back) == set(b)
    for k in b:
        assert back[k].dtype == b[k].dtype
        np.testing.assert_array_equal(back[k], b[k])
    storage(pixels=True).check(back)

"""Replay snapshots: a restored buffer samples exactly what the original would have, the file is a
plain ``.npz`` (no pickle) written atomically, and a snapshot of another buffer, or a damaged file,
is refused with a ValueError."""

from __future__ import annotations

import json
import os
import zipfile

import numpy as np
import pytest
from replay_fakes import FakeVectorEnv

from apex_pong.replay import NStepAdder, PrioritizedReplay, ReplayBuffer, make_replay
from apex_pong.replay import snapshot as snap
from apex_pong.replay.batches import FrameSender
from apex_pong.replay.snapshot import load_replay, read_replay_header, save_replay
from apex_pong.replay.sum_tree import SumTree

D = 5
FRAME = (5, 6)
S = 3


def _state_replay(capacity: int = 300, prioritized: bool = True, seed: int = 0, **kw) -> ReplayBuffer:
    return make_replay("state", capacity, (D,), prioritized=prioritized, seed=seed, **kw)


def _pixel_replay(capacity: int = 200, prioritized: bool = True, seed: int = 0, **kw) -> ReplayBuffer:
    shape = (S, *FRAME)
    return make_replay("pixels", capacity, shape, prioritized=prioritized, seed=seed, frame_stack=S, **kw)


def _state_batch(rng: np.random.Generator, n: int, priority: bool = True) -> dict[str, np.ndarray]:
    batch = {
        "obs": rng.standard_normal((n, D)).astype(np.float32),
        "next_obs": rng.standard_normal((n, D)).astype(np.float32),
        "action": rng.integers(0, 3, n),
        "reward": rng.standard_normal(n).astype(np.float32),
        "discount": np.full(n, 0.97, np.float32),
    }
    if priority:
        batch["priority"] = rng.random(n).astype(np.float32) * 3
    return batch


class _PixelSource:
    """Adder batches from a fake frame-stacking env, stripped as an Ape-X actor strips them (later
    batches name frames sent before by id: the storage's stream table must resolve them)."""

    def __init__(self, seed: int, k: int = 4, p_end: float = 0.08) -> None:
        self.env = FakeVectorEnv(k, True, S, seed=seed, p_end=p_end)
        self.adder = NStepAdder(k, 3, 0.99, "pixels", frame_stack=S, stream_id=1234 + seed)
        self.adder.reset(self.env.reset())
        self.sender = FrameSender(window=64)
        self.k = k
        self.rng = np.random.default_rng(seed)

    def batches(self, count: int) -> list[dict[str, np.ndarray]]:
        out: list[dict[str, np.ndarray]] = []
        while len(out) < count:
            nxt, rew, term, trunc, final = self.env.step(np.zeros(self.k))
            actions = self.rng.integers(0, 3, self.k)
            batch = self.adder.add(actions, rew, term, trunc, nxt, final if (term | trunc).any() else None)
            if batch is not None:
                batch["priority"] = self.rng.random(batch["action"].size) * 2
                out.append(self.sender.strip(batch))
        return out


def _exercise(replay: ReplayBuffer, batches: list[dict[str, np.ndarray]], rng: np.random.Generator) -> None:
    """Add everything, sampling and updating priorities in between (counters, beta, max priority)."""
    for i, batch in enumerate(batches):
        replay.add(batch)
        if len(replay) and i % 3 == 2:
            s = replay.sample(16)
            replay.update_priorities(s["indices"], rng.random(16) * 4)


def _filled(kind: str, prioritized: bool, capacity: int, seed: int = 0) -> tuple[ReplayBuffer, object]:
    rng = np.random.default_rng(seed + 100)
    if kind == "state":
        replay = _state_replay(capacity, prioritized, seed=seed, beta_steps=50)
        source = None
        _exercise(replay, [_state_batch(rng, 37) for _ in range(capacity // 37 * 2)], rng)
    else:
        # A frame ring just above the transitions: some transitions get invalidated on the way.
        replay = _pixel_replay(capacity, prioritized, seed=seed, beta_steps=50, frame_capacity=capacity + 40)
        source = _PixelSource(seed)
        _exercise(replay, source.batches(capacity // 4 * 2), rng)
    return replay, source


def _fresh_like(replay: ReplayBuffer, seed: int = 99) -> ReplayBuffer:
    """An empty buffer with the same settings (another seed: the snapshot's RNG state must win)."""
    st = replay.storage
    prioritized = isinstance(replay, PrioritizedReplay)
    extra = {"beta_steps": replay.beta_steps} if prioritized else {}
    if st.obs_dtype == np.uint8:
        return _pixel_replay(st.capacity, prioritized, seed=seed, frame_capacity=st.frame_capacity, **extra)
    return _state_replay(st.capacity, prioritized, seed=seed, **extra)


def _assert_same_batch(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert sorted(a) == sorted(b)
    for key in a:
        assert a[key].dtype == b[key].dtype, key
        assert a[key].shape == b[key].shape, key
        assert a[key].tobytes() == b[key].tobytes(), key  # bit for bit


def _counters(replay: ReplayBuffer) -> dict:
    """``state()`` without ``nbytes`` (which counts scratch arrays a sample allocates)."""
    return {k: v for k, v in replay.state().items() if k != "nbytes"}


KINDS = [
    pytest.param("state", True, id="state-prioritized"),
    pytest.param("state", False, id="state-uniform"),
    pytest.param("pixels", True, id="pixels-prioritized"),
    pytest.param("pixels", False, id="pixels-uniform"),
]


@pytest.mark.parametrize(("kind", "prioritized"), KINDS)
def test_restored_buffer_samples_exactly_what_the_original_would(tmp_path, kind, prioritized) -> None:
    original, _ = _filled(kind, prioritized, capacity=240)
    if kind == "pixels":
        assert original.state()["invalidated"] > 0  # the awkward case is covered
    path = tmp_path / "replay.npz"
    save_replay(path, original)
    restored = _fresh_like(original)
    load_replay(path, restored)
    assert _counters(restored) == _counters(original)
    rng = np.random.default_rng(5)
    for _ in range(6):
        a = {k: v.copy() for k, v in original.sample(64).items()}
        b = {k: v.copy() for k, v in restored.sample(64).items()}
        _assert_same_batch(a, b)
        prios = rng.random(64)
        applied = original.update_priorities(a["indices"], prios)
        assert restored.update_priorities(b["indices"], prios) == applied
        if kind == "pixels":
            _assert_same_batch(original.sample_frames(32), restored.sample_frames(32))
    assert _counters(restored) == _counters(original)


@pytest.mark.parametrize(("kind", "prioritized"), KINDS)
def test_restored_buffer_goes_on_like_the_original(tmp_path, kind, prioritized) -> None:
    """Adds after the restore (pixel batches naming frames sent before the snapshot) land alike."""
    original, source = _filled(kind, prioritized, capacity=160, seed=2)
    save_replay(tmp_path / "r.npz", original)
    restored = _fresh_like(original)
    load_replay(tmp_path / "r.npz", restored)
    rng = np.random.default_rng(8)
    if source is None:
        more = [_state_batch(rng, 29) for _ in range(9)]
    else:
        more = source.batches(30)
        assert any(b["frame_ids"].size > b["frames"].shape[0] for b in more)  # references
    for batch in more:
        assert original.add(batch) == restored.add(batch)
        _assert_same_batch(original.sample(8), restored.sample(8))
    assert _counters(restored) == _counters(original)
    assert original.state().get("transitions_dropped", 0) == 0  # every reference resolved


@pytest.mark.parametrize(("kind", "prioritized"), KINDS)
def test_restore_in_memory_over_a_fuller_buffer_and_into_itself(kind, prioritized) -> None:
    """No file: restore() takes snapshot()'s arrays directly; a buffer that held more forgets it."""
    full, _ = _filled(kind, prioritized, capacity=120, seed=4)
    assert full.inserts > full.capacity  # its ring has wrapped
    partial = _fresh_like(full, seed=5)
    if kind == "state":
        partial.add(_state_batch(np.random.default_rng(0), 30))
    else:
        for batch in _PixelSource(9).batches(6):
            partial.add(batch)
    assert 0 < partial.inserts < partial.capacity
    reference = _fresh_like(full)
    reference.restore(*partial.snapshot())
    full.restore(*partial.snapshot())
    assert _counters(full) == _counters(partial) == _counters(reference)
    assert np.all(full._ids[partial.inserts :] == -1)
    for _ in range(3):
        a = {k: v.copy() for k, v in partial.sample(16).items()}
        _assert_same_batch(a, full.sample(16))
    own = full.snapshot()
    frozen = {k: v.copy() for k, v in own[1].items()}
    full.restore(*own)  # its own arrays (views): it must come out unchanged
    for k, v in full.snapshot()[1].items():
        assert v.tobytes() == frozen[k].tobytes(), k
    _assert_same_batch(partial.sample(16), full.sample(16))


def test_priorities_weights_beta_and_tree_are_restored(tmp_path) -> None:
    original, _ = _filled("state", True, capacity=300)
    original.set_beta_progress(0.3)
    save_replay(tmp_path / "r.npz", original)
    restored = _fresh_like(original)
    load_replay(tmp_path / "r.npz", restored)
    assert isinstance(restored, PrioritizedReplay) and isinstance(original, PrioritizedReplay)
    assert restored.beta == original.beta and restored.max_priority == original.max_priority
    assert restored.tree._nodes.tobytes() == original.tree._nodes.tobytes()  # inner sums too
    assert restored.tree.total == original.tree.total


def test_beta_from_sample_calls_is_restored(tmp_path) -> None:
    original = _state_replay(100, beta_steps=10)
    original.add(_state_batch(np.random.default_rng(0), 50))
    for _ in range(4):
        original.sample(4)
    save_replay(tmp_path / "r.npz", original)
    restored = _state_replay(100, beta_steps=10, seed=7)
    load_replay(tmp_path / "r.npz", restored)
    assert restored.beta == original.beta == pytest.approx(0.4 + 0.6 * 0.4)


def test_empty_buffer_round_trip(tmp_path) -> None:
    for make in (_state_replay, _pixel_replay):
        original = make(50)
        save_replay(tmp_path / "empty.npz", original)
        restored = make(50, seed=3)
        load_replay(tmp_path / "empty.npz", restored)
        assert len(restored) == 0 and _counters(restored) == _counters(original)
        assert restored._rng.bit_generator.state == original._rng.bit_generator.state


def test_file_is_a_plain_npz_holding_only_the_filled_part(tmp_path) -> None:
    replay = _pixel_replay(400, frame_capacity=600)
    source = _PixelSource(4)
    for batch in source.batches(20):
        replay.add(batch)
    filled, frames = replay.inserts, replay.storage.frames_written
    assert filled < 400 and frames < 600
    path = tmp_path / "replay.npz"
    info = save_replay(path, replay, meta={"run": "abc"})
    assert info["path"] == str(path) and info["bytes"] == path.stat().st_size
    assert info["size"] == len(replay) and info["seconds"] >= 0
    with np.load(path, allow_pickle=False) as npz:  # no pickle anywhere: this must load all
        arrays = {name: npz[name] for name in npz.files}
    for name, arr in arrays.items():
        assert arr.dtype.kind in "biuf", name
    assert arrays["frames"].shape == (frames, *FRAME)  # each frame once, only the written ones
    assert arrays["obs_seq"].shape == (filled, S) and arrays["action"].shape == (filled,)
    header = json.loads(arrays["header"].tobytes().decode())
    assert header["format"] == snap.FORMAT and header["version"] == snap.FORMAT_VERSION
    assert header["meta"] == {"run": "abc"}
    assert header["state"]["layout"]["frame_capacity"] == 600
    rng_state = header["state"]["rng"]  # the numpy Generator's bit_generator.state, as JSON ints
    assert rng_state["bit_generator"] == "PCG64" and isinstance(rng_state["state"]["state"], int)
    assert read_replay_header(path) == header
    # About the filled share of the in-memory arrays, not the whole allocation.
    assert path.stat().st_size < 0.2 * replay.nbytes


def test_state_snapshot_size_per_transition(tmp_path) -> None:
    replay = _state_replay(1000)
    replay.add(_state_batch(np.random.default_rng(0), 1000))
    info = save_replay(tmp_path / "r.npz", replay)
    per = info["bytes"] / 1000
    # obs + next_obs (2 x 5 float32) + action (8) + reward + discount (4 + 4) + id (8) + priority (8)
    assert 2 * D * 4 + 32 <= per < 2 * D * 4 + 32 + 16


def test_save_is_atomic_and_leaves_no_temporary_file(tmp_path, monkeypatch) -> None:
    path = tmp_path / "replay.npz"
    first = _state_replay(100)
    first.add(_state_batch(np.random.default_rng(0), 60))
    save_replay(path, first)
    before = path.read_bytes()
    second = _state_replay(100)
    second.add(_state_batch(np.random.default_rng(1), 90))
    calls = {"n": 0}
    real = snap._write_member

    def failing(zf, name, arr):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full")
        real(zf, name, arr)

    monkeypatch.setattr(snap, "_write_member", failing)
    with pytest.raises(OSError, match="disk full"):
        save_replay(path, second)
    assert path.read_bytes() == before  # the old snapshot is intact
    assert sorted(os.listdir(tmp_path)) == ["replay.npz"]  # no temporary left behind
    monkeypatch.setattr(snap, "_write_member", real)
    save_replay(path, second)
    check = _state_replay(100)
    load_replay(path, check)
    assert len(check) == 90 and sorted(os.listdir(tmp_path)) == ["replay.npz"]


@pytest.mark.parametrize(
    ("make_other", "named"),
    [
        (lambda: _state_replay(301), "capacity"),
        (lambda: make_replay("state", 300, (D + 1,), seed=0), "obs_shape"),
        (lambda: _state_replay(300, prioritized=False), "kind"),
        (lambda: _state_replay(300, alpha=0.5), "alpha"),
        (lambda: _state_replay(300, eps=1e-3), "eps"),
        (lambda: _pixel_replay(300), "storage"),
    ],
)
def test_snapshot_of_another_buffer_is_refused_naming_the_difference(tmp_path, make_other, named) -> None:
    original, _ = _filled("state", True, capacity=300)
    save_replay(tmp_path / "r.npz", original)
    other = make_other()
    with pytest.raises(ValueError, match=named) as err:
        load_replay(tmp_path / "r.npz", other)
    assert str(tmp_path / "r.npz") in str(err.value)
    assert len(other) == 0 and other.inserts == 0  # untouched


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"frame_stack": 2, "obs_shape": (2, *FRAME)}, "frame_stack"),
        ({"obs_shape": (S, 6, 5)}, "frame_shape"),
        ({"frame_capacity": 500}, "frame_capacity"),
    ],
)
def test_pixel_snapshot_of_another_layout_is_refused(tmp_path, kwargs, named) -> None:
    original = _pixel_replay(200)
    for batch in _PixelSource(0).batches(5):
        original.add(batch)
    save_replay(tmp_path / "r.npz", original)
    settings = {"obs_shape": (S, *FRAME), "frame_stack": S, **kwargs}
    other = make_replay("pixels", 200, settings.pop("obs_shape"), seed=0, **settings)
    with pytest.raises(ValueError, match=named):
        load_replay(tmp_path / "r.npz", other)


def test_meta_mismatch_is_refused_naming_the_key(tmp_path) -> None:
    replay = _state_replay(100)
    replay.add(_state_batch(np.random.default_rng(0), 10))
    save_replay(tmp_path / "r.npz", replay, meta={"shard": 1, "settings": "abc123"})
    header = load_replay(tmp_path / "r.npz", _state_replay(100), expect_meta={"shard": 1})
    assert header["meta"] == {"shard": 1, "settings": "abc123"}
    with pytest.raises(ValueError, match="settings") as err:
        load_replay(tmp_path / "r.npz", _state_replay(100), expect_meta={"shard": 1, "settings": "zzz"})
    assert "abc123" in str(err.value) and "zzz" in str(err.value)
    with pytest.raises(ValueError, match="missing"):
        load_replay(tmp_path / "r.npz", _state_replay(100), expect_meta={"seed": 3})


def test_meta_must_be_json(tmp_path) -> None:
    with pytest.raises(ValueError, match="meta"):
        save_replay(tmp_path / "r.npz", _state_replay(10), meta={"x": object()})
    assert not list(tmp_path.iterdir())


def _damaged_copies(tmp_path) -> tuple[list, ReplayBuffer]:
    original = _pixel_replay(200)
    for batch in _PixelSource(1).batches(30):
        original.add(batch)
    good = tmp_path / "good.npz"
    save_replay(good, original)
    data = good.read_bytes()
    cases = []
    for cut in (0, 10, len(data) // 3, len(data) - 30, len(data) - 1):
        p = tmp_path / f"cut{cut}.npz"
        p.write_bytes(data[:cut])
        cases.append(p)
    with zipfile.ZipFile(good) as zf:
        info = zf.getinfo("frames.npy")
    flipped = bytearray(data)
    flipped[info.header_offset + 400] ^= 0xFF  # inside the frames: only the CRC tells
    p = tmp_path / "flipped.npz"
    p.write_bytes(bytes(flipped))
    cases.append(p)
    p = tmp_path / "garbage.npz"
    p.write_bytes(b"not a zip file at all" * 10)
    cases.append(p)
    p = tmp_path / "other.npz"
    np.savez(p, x=np.arange(3))  # an npz, but not a replay snapshot
    cases.append(p)
    return cases, original


def test_truncated_or_corrupt_file_is_a_value_error_naming_the_path(tmp_path) -> None:
    cases, original = _damaged_copies(tmp_path)
    for path in cases:
        target = _fresh_like(original)
        with pytest.raises(ValueError) as err:
            load_replay(path, target)
        assert str(path) in str(err.value), path
        # The failed load left the buffer empty and usable.
        assert len(target) == 0 and target.inserts == 0 and target.state()["frames_written"] == 0
        for batch in _PixelSource(1).batches(3):
            target.add(batch)
        assert target.sample(4)["obs"].shape == (4, S, *FRAME)


def test_header_of_damaged_file_is_a_value_error(tmp_path) -> None:
    p = tmp_path / "garbage.npz"
    p.write_bytes(b"\x00" * 100)
    with pytest.raises(ValueError, match=r"garbage\.npz"):
        read_replay_header(p)


def test_missing_file_is_file_not_found(tmp_path) -> None:
    with pytest.raises(FileNotFoundError):
        load_replay(tmp_path / "nope.npz", _state_replay(10))


def test_clear_empties_the_buffer() -> None:
    for replay, _ in (_filled("state", True, 100), _filled("pixels", True, 100)):
        replay.clear()
        assert len(replay) == 0 and replay.inserts == 0 and replay.samples == 0
        fresh = _fresh_like(replay)
        assert _counters(replay) == _counters(fresh)
        if isinstance(replay, PrioritizedReplay):
            assert replay.tree.total == 0.0 and replay.max_priority == 1.0


def test_sum_tree_set_leaves_rebuilds_the_same_nodes() -> None:
    rng = np.random.default_rng(0)
    for capacity in (1, 2, 7, 100, 1000):
        tree = SumTree(capacity)
        for _ in range(20):
            idx = rng.integers(0, capacity, 13)
            tree.update(idx, rng.random(13) * 5)
        copy = SumTree(capacity)
        copy.update(np.arange(capacity), 9.0)  # anything before is replaced
        copy.set_leaves(np.array(tree.leaves()))
        assert copy._nodes.tobytes() == tree._nodes.tobytes()
        part = SumTree(capacity)
        n = (capacity + 1) // 2
        part.set_leaves(np.array(tree.leaves()[:n]))  # the rest become 0
        assert part.total == pytest.approx(float(tree.leaves()[:n].sum()))
    with pytest.raises(ValueError, match="finite"):
        SumTree(4).set_leaves(np.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="at most 4"):
        SumTree(4).set_leaves(np.ones(5))

"""ReplayShard: the replay module's buffer behind the rate limiter; stale priority updates dropped."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from apex_pong.apex.replay_actor import ReplayShard, shard_capacity, shard_min_size


def _batch(n, rng):
    return {
        "obs": rng.standard_normal((n, 6)).astype(np.float32),
        "next_obs": rng.standard_normal((n, 6)).astype(np.float32),
        "action": rng.integers(0, 3, n),
        "reward": np.zeros(n, np.float32),
        "discount": np.full(n, 0.97, np.float32),
        "priority": np.ones(n, np.float32),
    }


def test_min_size_and_ratio(small_cfg):
    cfg = dataclasses.replace(small_cfg, samples_per_insert=2.0, samples_per_insert_tolerance=0.5)
    shard = ReplayShard(cfg, (6,))
    rng = np.random.default_rng(0)
    assert shard.sample(32) is None  # empty
    assert shard.add(_batch(150, rng)) == 0
    assert shard.sample(32) is None  # below learning_starts = 200
    assert shard.add(_batch(50, rng)) == 0
    # Buffer 0.5 * 2 * 200 = 200 samples of head start: 6 batches of 32, not 7.
    got = [shard.sample(32) is not None for _ in range(7)]
    assert got == [True] * 6 + [False]
    # Actors may run 100 transitions ahead (buffer / spi), checked before each add; the fifth
    # batch is parked, and so is the sixth (behind it, in order), not stored.
    parked = [shard.add(_batch(50, rng)) for _ in range(6)]
    assert parked == [0, 0, 0, 0, 50, 100]
    st = shard.stats()
    assert st["refused_inserts"] == 2 and st["refused_samples"] == 3 and st["inserts"] == 400
    assert st["parked"] == 100 and shard.parked() == 100


def test_parked_batches_are_stored_in_order_as_samples_allow(small_cfg):
    cfg = dataclasses.replace(small_cfg, samples_per_insert=2.0, samples_per_insert_tolerance=0.5)
    shard = ReplayShard(cfg, (6,))
    rng = np.random.default_rng(3)
    for _ in range(4):
        shard.add(_batch(50, rng))  # 200 = min size: sampling may start
    while shard.add(_batch(50, rng)) == 0:
        pass
    first = _batch(50, rng)
    first["reward"][:] = 7.0  # marks the batches parked next
    second = _batch(50, rng)
    second["reward"][:] = 9.0
    before = shard.stats()["inserts"]
    assert shard.add(first) == 100 and shard.add(second) == 150  # 50 parked before them
    # Sampling lets the limiter open: the parked batches go in, oldest first, none lost.
    for _ in range(200):
        if shard.parked() == 0:
            break
        assert shard.sample(32) is not None
    assert shard.parked() == 0
    assert shard.stats()["inserts"] == before + 150
    assert shard.replay.inserts <= cfg.replay_capacity  # nothing evicted: slots are insert order
    rewards = shard.replay.storage.reward[: shard.replay.inserts].tolist()
    assert [r for r in rewards if r in (7.0, 9.0)] == [7.0] * 50 + [9.0] * 50


def test_split_over_shards(small_cfg):
    cfg = dataclasses.replace(small_cfg, replay_shards=3, replay_capacity=1000, learning_starts=301)
    assert shard_capacity(cfg) == 334 and shard_min_size(cfg) == 101


def test_stale_priority_updates_are_dropped(small_cfg):
    cfg = dataclasses.replace(small_cfg, replay_capacity=100, learning_starts=32)
    shard = ReplayShard(cfg, (6,))
    rng = np.random.default_rng(1)
    shard.add(_batch(100, rng))
    sample = shard.sample(32)
    indices = np.array(sample["indices"])
    shard.add(_batch(100, rng))  # FIFO: every sampled slot now holds a newer transition
    assert shard.update_priorities(indices, np.full(32, 5.0)) == 0
    assert shard.stats()["stale_priority_updates"] == 32


def test_packed_and_dict_batches_store_the_same_transitions(small_cfg):
    from apex_pong.replay import pack_batch

    cfg = dataclasses.replace(small_cfg, replay_capacity=100, learning_starts=32, prioritized=False)
    plain, packed = ReplayShard(cfg, (6,)), ReplayShard(cfg, (6,))
    batch = _batch(40, np.random.default_rng(2))
    assert plain.add(batch) == 0 and packed.add(pack_batch(batch)) == 0
    a, b = plain.sample(32), packed.sample(32)  # same seed: the same slots
    for key in ("obs", "next_obs", "action", "reward", "discount"):
        np.testing.assert_array_equal(a[key], b[key])
    assert packed.stats()["inserts"] == 40


def test_a_failing_add_is_counted_not_raised_and_the_shard_goes_on(small_cfg):
    """Fire-and-forget adds: nobody reads most answers, so the shard counts its failures."""
    rng = np.random.default_rng(0)
    shard = ReplayShard(small_cfg, (6,))
    assert shard.add(b"\x00not msgpack") == 0  # undecodable: counted, no transitions known
    wrong = _batch(10, rng)
    wrong["obs"] = np.zeros((10, 3), np.float32)  # another obs shape: the buffer refuses it
    shard.add(wrong)
    st = shard.stats()
    assert st["add_errors"] == 2 and st["add_errors_in_a_row"] == 2
    assert st["add_error_transitions"] == 10 and st["add_error"]
    shard.add(_batch(10, rng), {"actor": 1, "chunk": 3, "steps": 12, "episodes": [], "open": 2})
    st = shard.stats()
    assert st["inserts"] == 10 and st["add_errors"] == 2 and st["add_errors_in_a_row"] == 0
    assert shard.actor_progress(1, 3)["steps"] == 12


def test_one_request_for_several_batches_gives_what_the_ratio_allows(small_cfg):
    """sample(batches=k): up to k separate batches (copies: the buffer reuses its arrays), as many
    as the rate limiter allows; None (one refusal counted) when it allows none."""
    cfg = dataclasses.replace(small_cfg, samples_per_insert=2.0, samples_per_insert_tolerance=0.5)
    shard = ReplayShard(cfg, (6,))
    rng = np.random.default_rng(0)
    assert shard.sample(32, batches=4) is None
    shard.add(_batch(200, rng))
    # The same head start as above: 6 batches of 32 in all, so 4 then 2, then none.
    first = shard.sample(32, batches=4)
    assert isinstance(first, list) and len(first) == 4
    assert len({id(b["obs"]) for b in first}) == 4 and all(b["obs"].shape == (32, 6) for b in first)
    assert not all(np.array_equal(first[0]["indices"], b["indices"]) for b in first[1:])
    second = shard.sample(32, batches=4)
    assert len(second) == 2
    refused = shard.stats()["refused_samples"]
    assert shard.sample(32, batches=4) is None
    assert shard.stats()["refused_samples"] == refused + 1
    assert shard.replay.samples == 6 * 32


def test_priorities_packed_in_one_bytes_object_are_applied_like_arrays(small_cfg):
    """The learner sends the priorities riding on a sample request as one ``pack_priorities``
    bytes object (cheaper for Ray than two arrays); the shard applies them exactly as arrays."""
    from apex_pong.replay.wire import pack_priorities

    rng = np.random.default_rng(0)
    shards = [ReplayShard(small_cfg, (6,)) for _ in range(2)]
    data = _batch(300, rng)
    for shard in shards:
        shard.add(data)
    ids = shards[0].sample(32)["indices"].copy()
    prios = np.linspace(0.1, 5.0, ids.size).astype(np.float32)
    before = shards[1].replay.tree.total
    shards[0].sample(32, None, ids, prios)
    shards[1].sample(32, None, pack_priorities(ids, prios))
    assert shards[1].replay.tree.total != pytest.approx(before)
    assert shards[1].replay.tree.total == pytest.approx(shards[0].replay.tree.total)
    with pytest.raises(ValueError, match="priorities"):
        shards[1].sample(32, None, b"\x00" * 13)
    with pytest.raises(ValueError, match="priorities"):
        shards[1].sample(32, None, pack_priorities(ids, prios), prios)  # both forms at once


def test_a_replay_shard_process_does_not_import_torch():
    """A shard only stores and samples numpy arrays: its Ray worker imports the shard's module,
    and through it ``apex_pong``, without torch (about 1.5 s of CPU and a few hundred MB of
    memory in each shard process, at the moment the learner and the actors start too). The
    package's torch-backed names still import on first use."""
    code = (
        "import sys\n"
        "import apex_pong.apex.replay_actor\n"
        "import apex_pong\n"
        "assert 'torch' not in sys.modules, sorted(m for m in sys.modules if m.startswith('apex_pong'))\n"
        "from apex_pong import GreedyPolicy, TrainConfig, load_policy, train\n"
        "assert 'torch' in sys.modules and callable(train) and callable(load_policy)\n"
        "assert sorted(apex_pong.__all__) == sorted(n for n in apex_pong.__all__ if hasattr(apex_pong, n))\n"
        "assert {'train', 'load_policy', 'GreedyPolicy'} <= set(dir(apex_pong))\n"
        "print('ok')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]


@pytest.mark.parametrize("obs", ["state-positions", "pixels"])
def test_an_r2d2_replay_shard_sizes_its_sequences_without_torch(obs):
    """An r2d2 shard stores each sequence's LSTM state: with ``lstm_size`` 0 it takes the
    observation's default (64 for a vector, 512 for pixels) from the config layer, not from the
    torch-backed learner (it imported torch into every shard process before)."""
    shape = "(4, 84, 84)" if obs == "pixels" else "(4,)"
    code = (
        "import sys\n"
        "from apex_pong.apex.replay_actor import ReplayShard\n"
        "from apex_pong.config import TrainConfig\n"
        f"cfg = TrainConfig(algo='r2d2', obs={obs!r}, frame_stack={4 if obs == 'pixels' else 1},\n"
        "                  replay_capacity=2000, lstm_size=0)\n"
        f"shard = ReplayShard(cfg, {shape})\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "print(shard.replay.storage.state_size)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == ("512" if obs == "pixels" else "64")

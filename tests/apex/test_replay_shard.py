"""ReplayShard: the replay module's buffer behind the rate limiter; stale priority updates dropped."""

from __future__ import annotations

import dataclasses

import numpy as np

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
    assert shard.add(_batch(150, rng))
    assert shard.sample(32) is None  # below learning_starts = 200
    assert shard.add(_batch(50, rng))
    # Buffer 0.5 * 2 * 200 = 200 samples of head start: 6 batches of 32, not 7.
    got = [shard.sample(32) is not None for _ in range(7)]
    assert got == [True] * 6 + [False]
    # Actors may run 100 transitions ahead (buffer / spi), checked before each add.
    accepted = [shard.add(_batch(50, rng)) for _ in range(5)]
    assert accepted == [True, True, True, True, False]
    st = shard.stats()
    assert st["refused_inserts"] == 1 and st["refused_samples"] == 3 and st["inserts"] == 400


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

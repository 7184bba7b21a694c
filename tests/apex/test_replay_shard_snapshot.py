"""ReplayShard snapshots (no Ray): save_snapshot / load_snapshot, a shard constructed from its last
snapshot, and the rate limiter's state after a restore."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from apex_pong.apex.replay_actor import ReplayShard
from apex_pong.replay.snapshot import read_replay_header


def _batch(n, rng):
    return {
        "obs": rng.standard_normal((n, 6)).astype(np.float32),
        "next_obs": rng.standard_normal((n, 6)).astype(np.float32),
        "action": rng.integers(0, 3, n),
        "reward": rng.standard_normal(n).astype(np.float32),
        "discount": np.full(n, 0.97, np.float32),
        "priority": rng.random(n).astype(np.float32),
    }


def _used_shard(cfg, shard_id=0, seed=0):
    shard = ReplayShard(cfg, (6,), shard_id=shard_id)
    rng = np.random.default_rng(seed)
    for _ in range(8):
        shard.add(_batch(50, rng))
    for _ in range(5):
        s = shard.sample(32, beta_progress=0.25)
        shard.update_priorities(s["indices"], rng.random(32) * 3)
    return shard


def _same_sample(a, b):
    for key in a:
        assert a[key].tobytes() == b[key].tobytes(), key


def test_save_snapshot_reports_and_load_snapshot_restores(small_cfg, tmp_path):
    shard = _used_shard(small_cfg)
    path = tmp_path / "replay-shard0.npz"
    info = shard.save_snapshot(str(path))
    assert info["path"] == str(path) and info["bytes"] == path.stat().st_size
    assert info["size"] == len(shard.replay) == 400 and info["seconds"] >= 0
    assert info["inserts"] == 400 and info["samples"] == 5 * 32 and info["parked_not_saved"] == 0
    assert read_replay_header(path)["meta"]["shard_id"] == 0
    other = ReplayShard(small_cfg, (6,))
    loaded = other.load_snapshot(path)
    assert loaded["size"] == 400 and loaded["path"] == str(path) and loaded["seconds"] >= 0
    for key in ("size", "inserts", "samples", "sample_calls", "max_priority", "priority_total", "beta"):
        assert other.stats()[key] == shard.stats()[key], key
    _same_sample(
        {k: np.array(v) for k, v in shard.sample(32, beta_progress=0.3).items()},
        other.sample(32, beta_progress=0.3),
    )


def test_a_shard_constructed_with_its_snapshot_starts_from_it(small_cfg, tmp_path):
    """What a shard Ray restarts does: the same constructor arguments, the last snapshot's buffer."""
    path = tmp_path / "replay-shard1.npz"
    fresh = ReplayShard(small_cfg, (6,), shard_id=1, snapshot=path)  # none yet: starts empty
    assert len(fresh.replay) == 0
    assert fresh.stats()["snapshot_loaded"] is None and fresh.stats()["snapshot_error"] is None
    used = _used_shard(small_cfg, shard_id=1)
    used.save_snapshot(path)
    again = ReplayShard(small_cfg, (6,), shard_id=1, snapshot=str(path))
    assert len(again.replay) == 400 and again.replay.inserts == used.replay.inserts
    assert again.stats()["snapshot_loaded"]["path"] == str(path)
    _same_sample({k: np.array(v) for k, v in used.sample(32).items()}, again.sample(32))


def test_a_damaged_or_foreign_snapshot_in_the_constructor_leaves_the_shard_empty(small_cfg, tmp_path):
    """A shard Ray restarts must come up: a bad file is recorded, not raised (load_snapshot raises)."""
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"\x00" * 64)
    shard = ReplayShard(small_cfg, (6,), snapshot=bad)
    assert len(shard.replay) == 0 and str(bad) in shard.stats()["snapshot_error"]
    shard.add(_batch(250, np.random.default_rng(0)))
    assert shard.sample(32) is not None
    with pytest.raises(ValueError, match=r"bad\.npz"):
        shard.load_snapshot(bad)
    assert len(shard.replay) == 250  # refused before anything changed


def test_another_shards_snapshot_is_refused(small_cfg, tmp_path):
    path = tmp_path / "s0.npz"
    _used_shard(small_cfg, shard_id=0).save_snapshot(path)
    with pytest.raises(ValueError, match="shard_id"):
        ReplayShard(small_cfg, (6,), shard_id=1).load_snapshot(path)
    wider = dataclasses.replace(small_cfg, replay_capacity=small_cfg.replay_capacity * 2)
    with pytest.raises(ValueError, match="capacity"):
        ReplayShard(wider, (6,), shard_id=0).load_snapshot(path)


def test_rate_limiter_after_a_restore_keeps_the_ratio_and_does_not_block_the_learner(small_cfg, tmp_path):
    """Counters come back with the buffer, so the limiter is where it was; batches parked at the
    snapshot are not saved (they were never in the buffer), so actors are let in no later."""
    cfg = dataclasses.replace(small_cfg, samples_per_insert=2.0, samples_per_insert_tolerance=0.5)
    shard = ReplayShard(cfg, (6,))
    rng = np.random.default_rng(0)
    shard.add(_batch(200, rng))
    while shard.sample(32) is not None:  # the learner uses up its head start
        pass
    while shard.add(_batch(50, rng)) == 0:  # the actors run ahead until one batch is parked
        pass
    assert shard.parked() == 50
    path = tmp_path / "r.npz"
    info = shard.save_snapshot(path)
    assert info["parked_not_saved"] == 50
    restored = ReplayShard(cfg, (6,), snapshot=path)
    a, b = shard.stats(), restored.stats()
    assert (a["inserts"], a["samples"]) == (b["inserts"], b["samples"])
    assert restored.stats()["parked"] == 0
    lim, rep = restored.limiter, restored.replay
    # Actors were ahead: the learner may sample at once, and its samples let the actors in again.
    assert lim.can_sample(rep.inserts, rep.samples, cfg.batch_size)
    assert restored.sample(32) is not None
    got = 1
    while not lim.can_insert(rep.inserts, rep.samples):
        assert restored.sample(32) is not None
        got += 1
    assert got < 20
    assert restored.add(_batch(50, rng)) == 0


def test_pixel_shard_round_trip(small_cfg, tmp_path):
    from apex_pong.replay import NStepAdder

    cfg = dataclasses.replace(small_cfg, obs="pixels", frame_stack=2, replay_capacity=300, learning_starts=40)
    shape = (2, 8, 8)
    shard = ReplayShard(cfg, shape)
    rng = np.random.default_rng(0)
    adder = NStepAdder(4, 3, 0.99, "pixels", frame_stack=2, stream_id=7)
    adder.reset(rng.integers(0, 256, (4, 2, 8, 8), dtype=np.uint8))
    obs = np.zeros((4, 2, 8, 8), np.uint8)
    no = np.zeros(4, bool)
    for _ in range(40):
        obs = np.concatenate([obs[:, 1:], rng.integers(0, 256, (4, 1, 8, 8), dtype=np.uint8)], axis=1)
        batch = adder.add(rng.integers(0, 3, 4), rng.standard_normal(4), no, no, obs)
        if batch is not None:
            shard.add(batch)
    info = shard.save_snapshot(tmp_path / "p.npz")
    other = ReplayShard(cfg, shape, snapshot=tmp_path / "p.npz")
    assert other.stats()["frames_written"] == shard.stats()["frames_written"] and info["size"] > 0
    _same_sample(shard.sample(16), other.sample(16))  # the frames format of a pixel shard

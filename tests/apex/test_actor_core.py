"""ActorCore driven in process: chunks, batching, initial priorities, weight pulls, epsilons."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from apex_pong.agents import apex_epsilons
from apex_pong.apex.actor_core import ActorCore
from apex_pong.apex.actor_setup import actor_epsilons
from apex_pong.apex.replay_actor import ReplayShard
from tests.apex.conftest import LocalShardTransport, WeightServer


def _setup(cfg, actor_id=0, num_actors=2):
    core = ActorCore(cfg, actor_id, num_actors)
    shard = ReplayShard(cfg, (6,))
    server = WeightServer(core.policy.get_weights(), version=0)
    return core, shard, server, LocalShardTransport(shard, server)


def test_chunk_plays_whole_vector_steps_and_batches(small_cfg):
    core, shard, _, transport = _setup(small_cfg)
    res = core.run_chunk(402, transport)  # 4 games: 101 vector steps
    assert res["steps"] == 404 and res["env_steps"] == 404
    assert core.policy.version == 0  # the first chunk starts with the learner's weights
    sizes = [len(b["action"]) for b in transport.sent]
    # At least actor_batch per add, but the chunk's last one: nothing stays batched after a chunk.
    assert sizes and all(s >= small_cfg.actor_batch for s in sizes[:-1])
    assert core._pending_n == 0
    assert sum(sizes) == shard.replay.inserts == res["transitions_sent"]
    for batch in transport.sent:
        assert batch["priority"].dtype == np.float32 and batch["priority"].shape == batch["action"].shape
        assert np.all(np.isfinite(batch["priority"])) and np.all(batch["priority"] >= 0)
    # Nothing lost: every step started one transition; those not sent wait for their n-step
    # future (``open``: at most n - 1 per game).
    assert sum(sizes) + res["open"] == 404
    assert 0 <= res["open"] <= (small_cfg.n_step - 1) * small_cfg.envs


def test_every_add_carries_the_chunks_progress_and_the_shard_keeps_the_last(small_cfg):
    """What the runner reads back from the shard when an actor dies mid-chunk."""
    core, shard, _, transport = _setup(small_cfg)
    seen = []
    real_add = shard.add

    def add(batch, progress=None):
        seen.append((len(batch["action"]), progress))
        return real_add(batch, progress)

    shard.add = add
    res = core.run_chunk(2000, transport, chunk=7)
    assert res["chunk"] == 7 and seen
    sent = 0
    for n, progress in seen:
        sent += n
        assert progress["actor"] == 0 and progress["chunk"] == 7
        # The steps counted by this add = its transitions so far + the open windows.
        assert progress["steps"] == sent + progress["open"]
    assert seen[-1][1]["steps"] == res["steps"]
    assert seen[-1][1]["episodes"] == res["episodes"]
    assert shard.actor_progress(0, 7) == seen[-1][1]
    assert shard.actor_progress(0, 6) is None and shard.actor_progress(1, 7) is None


def test_initial_priorities_are_the_policys_td(small_cfg):
    core, _, _, transport = _setup(small_cfg)
    core.run_chunk(200, transport)
    batch = transport.sent[0]
    again = core.policy.initial_priorities({k: v for k, v in batch.items() if k != "priority"})
    np.testing.assert_allclose(batch["priority"], again, rtol=1e-5)


def test_weight_pulls_follow_the_interval_and_cost_nothing_when_unchanged(small_cfg):
    core, _, server, transport = _setup(small_cfg)
    core.run_chunk(1000, transport)
    # One blocking pull at step 0, then a request at steps 100, 200, ..., 900.
    assert server.requests == 1000 // small_cfg.weight_sync_interval
    assert transport.weight_pulls == 1  # the version never changed: no weights moved
    newer = {k: v + 0.01 for k, v in core.policy.get_weights().items()}
    server.publish(7, newer)
    res = core.run_chunk(200, transport)
    assert res["weights_version"] == 7 and core.policy.version == 7
    assert res["max_weights_lag"] == 7
    held = core.policy.get_weights()
    for key, value in newer.items():
        np.testing.assert_allclose(held[key], value)


def test_episodes_are_reported_with_their_length(small_cfg):
    core, _, _, transport = _setup(small_cfg)
    episodes = []
    for _ in range(10):
        start = core.env_steps
        res = core.run_chunk(1000, transport)
        episodes += [(start, res["wall_seconds"], e) for e in res["episodes"]]
        if episodes:
            break
    assert episodes, "no game of 3 points finished in 10,000 steps"
    start, wall, (reward, length, speed, medium_step, step, seconds) = episodes[0]
    assert -3 <= reward <= 3 and abs(reward) >= 1 and length > 0 and speed == pytest.approx(1.0)
    # Stamped when it ended: env steps and seconds into its chunk, the actor's own medium clock.
    assert 0 < step <= 1000 and step % small_cfg.envs == 0
    assert 0 <= seconds <= wall
    assert medium_step * small_cfg.envs == start + step


def test_epsilons_spread_over_every_game_of_every_actor(small_cfg):
    n, k = 3, small_cfg.envs
    eps = [actor_epsilons(small_cfg, i, n) for i in range(n)]
    assert all(e.shape == (k,) for e in eps)
    np.testing.assert_allclose(np.concatenate(eps), apex_epsilons(n * k, 0.4, 7.0))
    assert len(set(np.concatenate(eps).tolist())) == n * k
    core = ActorCore(small_cfg, 1, n)
    np.testing.assert_allclose(core.epsilon, eps[1])
    noisy = dataclasses.replace(small_cfg, algo="noisy")
    assert not np.any(actor_epsilons(noisy, 0, n))


def test_chunk_reports_its_games_epsilons(small_cfg):
    core, _, _, transport = _setup(small_cfg, actor_id=0, num_actors=2)
    res = core.run_chunk(40, transport)
    np.testing.assert_allclose(res["epsilons"], apex_epsilons(2 * small_cfg.envs)[: small_cfg.envs])


def test_noisy_actors_use_their_own_noise(small_cfg):
    cfg = dataclasses.replace(small_cfg, algo="noisy")
    a, b = ActorCore(cfg, 0, 2), ActorCore(cfg, 1, 2)
    b.policy.set_weights(a.policy.get_weights(), 0)
    obs = np.random.default_rng(0).standard_normal((64, 6)).astype(np.float32)
    assert not np.allclose(a.policy.greedy_q(obs), b.policy.greedy_q(obs))


def test_parked_adds_are_stored_in_the_end(small_cfg):
    cfg = dataclasses.replace(small_cfg, samples_per_insert=4.0, samples_per_insert_tolerance=0.0)
    core, shard, _, transport = _setup(cfg)
    core.run_chunk(2000, transport)
    assert transport.refused > 0
    assert shard.refused_inserts == transport.refused
    # Every batch was stored in the end, and the inserts never ran far ahead of the samples.
    assert shard.replay.inserts == sum(len(b["action"]) for b in transport.sent)
    lim = shard.limiter
    assert lim.diff(shard.replay.inserts, shard.replay.samples) <= (
        lim.min_size * lim.samples_per_insert
        + lim.error_buffer
        + 2 * cfg.actor_batch * lim.samples_per_insert
    )


def test_bad_chunk_size(small_cfg):
    core, _, _, transport = _setup(small_cfg)
    with pytest.raises(ValueError, match="steps=0"):
        core.run_chunk(0, transport)
    with pytest.raises(ValueError, match="actor_id=2"):
        ActorCore(small_cfg, 2, 2)


def test_batches_grow_while_adds_are_outstanding(small_cfg):
    core, shard, _, transport = _setup(small_cfg)
    transport.ready_answer = False  # the previous adds never come back in time
    core.run_chunk(2000, transport)
    sizes = [len(b["action"]) for b in transport.sent]
    cap = core.max_batch
    assert cap == 8 * small_cfg.actor_batch
    # Every add but the chunk's last (which sends whatever is left) waits for a full batch.
    assert sizes and all(cap <= s < cap + small_cfg.envs for s in sizes[:-1])
    assert sizes[-1] < cap + small_cfg.envs
    assert shard.replay.inserts == sum(sizes)


def test_batch_target_follows_the_ray_share(small_cfg):
    cfg = dataclasses.replace(small_cfg, actor_ray_budget=0.05)
    core = ActorCore(cfg, 0, 1)
    base, cap = cfg.actor_batch, core.max_batch
    assert core.batch_target == base
    seen = []
    for _ in range(10):  # Ray took 20% of the chunk: grow by half until the cap
        core._adapt_batch(0.2, 1.0)
        seen.append(core.batch_target)
    assert seen[0] == math.ceil(base * 1.5) and seen == sorted(seen) and seen[-1] == cap
    core._adapt_batch(0.04, 1.0)  # within the budget's band: unchanged
    assert core.batch_target == cap
    for _ in range(20):  # under half the budget: back down, never below actor_batch
        core._adapt_batch(0.001, 1.0)
    assert core.batch_target == base
    fixed = ActorCore(dataclasses.replace(small_cfg, actor_ray_budget=0.0), 0, 1)
    fixed._adapt_batch(0.9, 1.0)
    assert fixed.batch_target == base


def test_sends_wait_for_the_batch_target(small_cfg):
    core, _, _, transport = _setup(small_cfg)
    core.batch_target = 3 * small_cfg.actor_batch
    res = core.run_chunk(1000, transport)
    sizes = [len(b["action"]) for b in transport.sent]
    assert sizes and all(s >= 3 * small_cfg.actor_batch for s in sizes[:-1])  # the last: what was left
    assert res["batch_target"] == core.batch_target and res["batches_sent"] == len(sizes)


def test_episodes_report_the_ended_games_medium_speed(small_cfg):
    cfg = dataclasses.replace(small_cfg, env_preset="changing", medium_sigma=0.2)
    core, _, _, transport = _setup(cfg)
    ended: list[float] = []
    step = core.venv.step

    def recording_step(actions):
        out = step(actions)
        info = out[4]
        if "final_info" in info:
            done = info["_final_info"]
            ended.extend(float(s) for s in np.asarray(info["final_info"]["medium_speed"])[done])
        return out

    core.venv.step = recording_step
    episodes = []
    for _ in range(10):
        episodes += core.run_chunk(1000, transport)["episodes"]
        if len(episodes) >= 3:
            break
    assert len(episodes) >= 3
    speeds = [float(e[2]) for e in episodes]
    assert speeds == pytest.approx(ended[: len(speeds)])
    assert any(s != 1.0 for s in speeds)  # after the autoreset every game starts at 1.0


def test_a_positions_actor_acts_in_numpy_and_sends_the_stacked_vectors(small_cfg):
    """``--obs state-positions``: the numpy MLP on 4 positions per frame, stacked; the shard stores
    them as vectors (the state storage) and samples them back."""
    from apex_pong.agents.numpy_policy import NumpyMLPPolicy

    cfg = dataclasses.replace(small_cfg, obs="state-positions", frame_stack=5, n_step=3)
    core = ActorCore(cfg, 0, 2)
    assert isinstance(core.policy, NumpyMLPPolicy)
    shard = ReplayShard(cfg, (20,))
    server = WeightServer(core.policy.get_weights(), version=0)
    transport = LocalShardTransport(shard, server)
    res = core.run_chunk(400, transport)
    assert res["transitions_sent"] == shard.replay.inserts > 0
    batch = transport.sent[0]
    assert batch["obs"].shape[1:] == (20,) and batch["obs"].dtype == np.float32
    # a step's next observation is its observation shifted by one frame (n-step: n frames)
    n = cfg.n_step
    live = np.flatnonzero(batch["discount"] > 0)
    assert live.size
    np.testing.assert_array_equal(batch["next_obs"][live, : 4 * (5 - n)], batch["obs"][live, 4 * n :])
    sample = shard.replay.sample(8)
    assert sample["obs"].shape == (8, 20)

"""Ape-X R2D2 in process: the actor core plays the recurrent policy into the sequence adder, its
shard holds sequences behind the limiter (in sequences), the learner loop trains R2D2 on them and
sends their priorities back; the evaluator's policy is recurrent."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from apex_pong.agents.build import learner_batch, make_learner, make_policy
from apex_pong.apex.actor_core import ActorCore
from apex_pong.apex.actor_setup import actor_epsilons
from apex_pong.apex.learner_loop import LearnerLoop
from apex_pong.apex.replay_actor import ReplayShard, make_shard_limiter, shard_capacity, shard_min_size
from apex_pong.config import TrainConfig
from tests.apex.conftest import LocalLearnerTransport, LocalShardTransport, WeightServer


@pytest.fixture
def r2d2_cfg() -> TrainConfig:
    return TrainConfig(
        algo="r2d2", obs="state-positions", frame_stack=1, envs=4, hidden=[32], lstm_size=16,
        burn_in=4, unroll=8, period=4, sequence_batch=8, learning_starts=400, replay_capacity=4000,
        actor_batch=4, weight_sync_interval=100, num_actors=2, replay_shards=2,
        samples_per_insert=2.0, target_update_interval=50, weights_publish_interval=5,
        points_to_win=3, max_episode_steps=2000, seed=5,
    ).validate()  # fmt: skip


def test_the_shard_counts_sequences(r2d2_cfg):
    cfg = r2d2_cfg
    assert learner_batch(cfg) == 8 and learner_batch(dataclasses.replace(cfg, algo="dqn")) == 64
    assert shard_capacity(cfg) == 500  # 4000 steps / period 4 = 1000 sequences over 2 shards
    assert shard_min_size(cfg) == 50  # learning_starts 400 steps = 100 sequences over 2 shards
    limiter = make_shard_limiter(cfg)
    # 2 transitions sampled per transition inserted: a sequence trains 8, brings 4: 1 per 1.
    assert limiter.samples_per_insert == pytest.approx(2.0 * 4 / 8)
    assert limiter.min_size == 50 and limiter.error_buffer >= 8


def test_actor_shard_learner_round_trip(r2d2_cfg):
    # The ratio off: in process nobody else inserts while the learner waits (the limiter is above).
    cfg = dataclasses.replace(r2d2_cfg, samples_per_insert=0.0)
    obs_shape = (4,)
    learner = make_learner(cfg, obs_shape, 3)
    server = WeightServer(learner.get_weights(), version=0)
    shards = [ReplayShard(cfg, obs_shape, s) for s in range(2)]
    actors = [ActorCore(cfg, i, 2) for i in range(2)]
    assert type(actors[0].policy).__name__ == "RecurrentPolicy"
    np.testing.assert_allclose(actors[1].epsilon, actor_epsilons(cfg, 1, 2))
    for i, actor in enumerate(actors):
        res = actor.run_chunk(400, LocalShardTransport(shards[i], server))
        assert res["steps"] == 400 and res["weights_version"] == 0
        assert res["transitions_sent"] > 0 and res["open"] >= 0
    for shard in shards:
        st = shard.stats()
        assert st["size"] >= 50 and st["add_errors"] == 0, st
        assert shard.replay.storage._columns["state_h"].shape[1] == 16
    # The actors' initial priorities are not all alike (R2D2's eta-mix, not the max priority).
    tree = shards[0].replay.tree
    leaves = tree.get(np.arange(shards[0].stats()["size"]))
    assert leaves.std() > 0
    transport = LocalLearnerTransport(shards, server)
    loop = LearnerLoop(learner, transport, learner_batch(cfg), prefetch=2, publish_interval=5)
    loop.publish()
    loop.run(max_updates=10)
    assert learner.num_updates == 10 and transport.priority_updates >= 9
    assert loop.stats()["error"] is None and np.isfinite(loop.stats()["loss"])
    assert server.version == 10
    # The actor picks the new weights up and plays on with them.
    res = actors[0].run_chunk(200, LocalShardTransport(shards[0], server))
    assert res["weights_version"] == 10


def test_the_evaluator_policy_is_recurrent(r2d2_cfg):
    from apex_pong.run.evaluate import evaluate

    learner = make_learner(r2d2_cfg, (4,), 3)
    policy = make_policy(r2d2_cfg, (4,), 3)
    policy.set_weights(learner.get_weights(), 3)
    assert policy.version == 3 and hasattr(policy.net, "initial_state")
    result = evaluate(policy.net, r2d2_cfg.env_kwargs(), 1, seed=0)
    assert len(result["rewards"]) == 1

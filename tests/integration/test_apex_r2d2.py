"""Ape-X R2D2 on a real Ray runtime: two actors play the recurrent policy into sequences, the
shards hold them, the learner trains R2D2 on them; checkpoint, resume, summary and evaluation.

`apex-pong train --algo r2d2 --num-actors 2 --obs state-positions --frame-stack 1`, short: the
same actors, shards, limiter, lifecycle and records as Ape-X DQN (tests/integration/test_apex.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from apex_pong.apex.session import start_ray  # noqa: E402
from apex_pong.api import prepare_run, run_training  # noqa: E402
from apex_pong.config import TrainConfig  # noqa: E402
from apex_pong.run.rundir import load_checkpoint, read_episodes  # noqa: E402

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def ray_runtime():
    if ray.is_initialized():
        ray.shutdown()
    start_ray(num_cpus=2)
    yield ray
    ray.shutdown()


def _cfg(tmp_path: Path, **kw) -> TrainConfig:
    """Two R2D2 actors on one frame of positions, short games, a small LSTM and replay."""
    base = {
        "algo": "r2d2",
        "obs": "state-positions",
        "frame_stack": 1,
        "num_actors": 2,
        "envs": 4,
        "hidden": [64],
        "lstm_size": 32,
        "points_to_win": 3,
        "env_steps": 12_000,
        "learning_starts": 1000,
        "replay_capacity": 20_000,
        "sequence_batch": 16,
        "samples_per_insert": 4.0,
        "weight_sync_interval": 200,
        "weights_publish_interval": 5,
        "target_update_interval": 100,
        "eval_interval": 0,
        "eval_episodes": 2,
        "checkpoint_interval": 6000,
        "metrics_port": 0,
        "progress": False,
        "run_dir": str(tmp_path / "run"),
        "seed": 1,
    }
    base.update(kw)
    return TrainConfig(**base).validate()


@pytest.fixture(scope="module")
def r2d2_run(ray_runtime, tmp_path_factory):
    cfg = _cfg(tmp_path_factory.mktemp("apex-r2d2"))
    summary = run_training(prepare_run(cfg))
    return cfg, Path(cfg.run_dir), summary


def test_sequences_reach_the_shards_and_the_learner_updates(r2d2_run):
    cfg, path, summary = r2d2_run
    assert summary["error"] is None and not summary["interrupted"], summary
    assert summary["env_steps"] == cfg.env_steps and summary["algo"] == "r2d2"
    # The shards count sequences: about one per period steps (tails add a few, open ones are missing).
    inserts = summary["replay_inserts"] + summary["replay_parked"]
    assert 0.6 * cfg.env_steps / cfg.period <= inserts <= 1.5 * cfg.env_steps / cfg.period, summary
    assert summary["learner_updates"] > 20 and np.isfinite(summary["last_loss"])
    # The limiter's ratio in sequences: samples_per_insert x period / unroll sampled per inserted.
    # (Its minimum size takes off more than its error buffer adds: at most inserts x ratio.)
    ratio = cfg.samples_per_insert * cfg.period / cfg.unroll
    samples, stored = summary["replay_samples"], summary["replay_inserts"]
    assert 0.3 * (stored - cfg.learning_starts / cfg.period) * ratio <= samples <= stored * ratio, summary
    assert samples >= summary["learner_updates"] * cfg.sequence_batch
    rows = read_episodes(path)
    assert {row["actor"] for row in rows} == {0, 1} and len(rows) == summary["episodes"]
    assert summary["eval"]["episodes"] == cfg.eval_episodes  # the evaluator played the LSTM


def test_checkpoint_is_recurrent_and_the_run_resumes(r2d2_run, tmp_path):
    import shutil

    cfg, path, summary = r2d2_run
    payload = load_checkpoint(path)
    network = payload["learner"]["network"]
    assert network["kind"] == "recurrent" and network["lstm_size"] == 32 and network["obs_shape"] == [4]
    assert payload["counters"]["env_steps"] == cfg.env_steps
    written = json.loads((path / "summary.json").read_text())
    assert written["num_actors"] == 2 and written["actor_restarts"] == 0
    copy = tmp_path / "resumed"
    shutil.copytree(path, copy)
    resumed = run_training(prepare_run(resume=copy, overrides={"env_steps": cfg.env_steps + 4000}))
    assert resumed["error"] is None and resumed["env_steps"] == cfg.env_steps + 4000
    assert resumed["learner_updates"] > summary["learner_updates"]
    assert load_checkpoint(copy)["counters"]["resumes"] == 1


def test_two_r2d2_actors_on_one_pixel_frame_feed_a_learner_that_trains(ray_runtime, tmp_path):
    """`--algo r2d2 --num-actors 2 --obs pixels --frame-stack 1`: the actors' recurrent CNN policies
    play, their sequences of frames reach the shards, the learner updates the LSTM over the Nature
    CNN, and the evaluator carries its state through greedy games."""
    cfg = _cfg(
        tmp_path, obs="pixels", frame_stack=1, envs=2, hidden=[64], lstm_size=16, points_to_win=1,
        burn_in=2, unroll=4, period=2, sequence_batch=4, env_steps=1200, learning_starts=300,
        samples_per_insert=1.0,
        replay_capacity=4000, weight_sync_interval=100, checkpoint_interval=100_000, eval_episodes=1,
    )  # fmt: skip
    summary = run_training(prepare_run(cfg))
    assert summary["error"] is None and summary["env_steps"] >= cfg.env_steps, summary
    assert summary["learner_updates"] > 0 and summary["eval"]["episodes"] == 1
    stored = sum(sh["size"] for sh in summary["shards"].values())
    assert stored > 0
    network = load_checkpoint(Path(cfg.run_dir))["learner"]["network"]
    assert network["kind"] == "recurrent" and network["obs_shape"] == [1, 84, 84]


@pytest.mark.slow
def test_distributed_r2d2_beats_the_scripted_opponent(ray_runtime, tmp_path):
    """`apex-pong train --algo r2d2 --num-actors 2 --obs state-positions --frame-stack 1`, defaults
    otherwise, seed 0, 200,000 env steps: greedy +20 (measured: +19.6 from 120,000 on, 146 s of
    this 2-core machine; docs/reference.md, Ape-X R2D2)."""
    cfg = TrainConfig(
        algo="r2d2", obs="state-positions", frame_stack=1, num_actors=2, env_preset="baseline",
        env_steps=200_000, seed=0, eval_interval=0, eval_episodes=5, metrics_port=0, progress=False,
        run_dir=str(tmp_path / "run"),
    ).validate()  # fmt: skip
    summary = run_training(prepare_run(cfg))
    assert summary["error"] is None and summary["env_steps"] == cfg.env_steps
    assert summary["eval"]["mean_reward"] >= 15, summary

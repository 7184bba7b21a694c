"""The run's Redis store against a real redis-server on 127.0.0.1: weights, episodes, the CLI."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from apex_pong.api import prepare_run, run_training
from apex_pong.config import TrainConfig
from apex_pong.run.rundir import read_episodes
from apex_pong.store import RedisStore

pytestmark = pytest.mark.integration


def _weights(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((4, 3)).astype(np.float32)
    return {"torso.layers.0.weight": w, "head.q.bias": np.arange(3.0)}


def test_weights_round_trip_and_only_newer_versions_win(redis_url: str) -> None:
    first, second = RedisStore(redis_url, "w"), RedisStore(redis_url, "w")  # two writers, one run
    assert first.latest_weights() is None
    assert first.publish_weights(3, _weights(3))
    version, got = second.latest_weights()
    assert version == 3 and set(got) == set(_weights(3))
    for key, value in _weights(3).items():
        np.testing.assert_array_equal(got[key], value)
        assert got[key].dtype == value.dtype and not got[key].flags.writeable
    assert not second.publish_weights(2, _weights(2))  # older than what Redis holds: dropped
    assert second.latest_weights()[0] == 3
    assert second.publish_weights(5, _weights(5)) and first.latest_weights()[0] == 5
    assert RedisStore(redis_url, "other-run").latest_weights() is None  # runs do not mix


def test_pickles_in_redis_are_refused(redis_url: str) -> None:
    store = RedisStore(redis_url, "p")
    store.client.hset(store.key("weights"), mapping={"version": 1, "data": pickle.dumps({"x": object()})})
    with pytest.raises(ValueError, match=r"not a packed batch|wire version|malformed"):
        store.latest_weights()


def test_episode_stream_pages_and_is_trimmed(redis_url: str) -> None:
    store = RedisStore(redis_url, "e", max_episodes=10)
    rows = [
        {
            "episode": i + 1,
            "actor": i % 2,
            "reward": float(i % 7 - 3),
            "length": 100 + i,
            "env_steps": 1000 * i,
            "learner_updates": 10 * i,
            "medium_speed": 1.0,
            "medium_step": 50 * i,
            "wall_time_s": 0.5 * i,
        }
        for i in range(5)
    ]
    assert store.add_episodes(rows) == 5
    entries = store.episodes()
    assert [row for _, row in entries] == rows
    later = store.episodes(after=entries[1][0])
    assert [row["episode"] for _, row in later] == [3, 4, 5]
    store.add_episodes([dict(rows[0], episode=6 + i) for i in range(2000)])
    assert 10 <= store.client.xlen(store.key("episodes")) < 500  # trimmed to about 10 (Redis: ~)


def test_unreachable_or_malformed_urls_are_value_errors() -> None:
    with pytest.raises(ValueError, match=r"redis_url='redis://127.0.0.1:1/0' could not be reached"):
        RedisStore("redis://127.0.0.1:1/0", "x", timeout_s=1.0)
    with pytest.raises(ValueError, match=r"redis_url='http://127\.0\.0\.1:1'.*allowed: redis://"):
        RedisStore("http://127.0.0.1:1", "x")


def test_cli_with_unreachable_redis_exits_2_with_one_line_and_writes_nothing(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "apex_pong.cli",
            "train",
            "--num-actors",
            "0",
            "--env-steps",
            "100",
            "--redis-url",
            "redis://127.0.0.1:1/0",
            "--run-dir",
            str(run_dir),
            "--metrics-port",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "could not be reached" in out.stderr
    assert not run_dir.exists()


def test_sequential_run_keeps_weights_and_episodes_in_redis(redis_url: str, tmp_path: Path) -> None:
    cfg = TrainConfig(
        algo="dqn",
        obs="state",
        envs=4,
        env_steps=9_000,
        points_to_win=2,
        hidden=[32, 32],
        batch_size=32,
        learning_starts=500,
        samples_per_insert=16.0,
        eval_interval=0,
        eval_episodes=1,
        checkpoint_interval=4_000,
        metrics_port=0,
        progress=False,
        run_dir=str(tmp_path / "run"),
        redis_url=redis_url,
    ).validate()
    run = prepare_run(cfg)
    summary = run_training(run)
    store = RedisStore(redis_url, run.path.name)
    version, weights = store.latest_weights()
    assert version == summary["learner_updates"] > 0  # the final checkpoint's weights
    assert "torso.layers.0.weight" in weights
    csv_rows = read_episodes(run.path)
    streamed = [row for _, row in store.episodes()]
    assert len(streamed) == len(csv_rows) == summary["episodes"] > 0
    for mine, theirs in zip(streamed, csv_rows):
        assert mine["episode"] == theirs["episode"] and mine["reward"] == pytest.approx(theirs["reward"])
        assert mine["env_steps"] == theirs["env_steps"] and mine["actor"] == theirs["actor"] == 0
    state = store.read_run()
    assert state["status"] == "finished" and state["env_steps"] == cfg.env_steps
    assert state["config"]["redis_url"] == redis_url and state["config"]["env_steps"] == cfg.env_steps


def test_compose_train_entrypoint_passes_the_redis_url(redis_url: str, tmp_path: Path) -> None:
    """deploy/entrypoints/train.sh (what compose runs) with APEX_REDIS_URL, sequentially here."""
    import os

    root = Path(__file__).resolve().parents[2]
    run_dir = tmp_path / "run"
    env = {
        **os.environ,
        "APEX_BIN": str(Path(sys.executable).with_name("apex-pong")),
        "APEX_NUM_ACTORS": "0",
        "APEX_ENV_STEPS": "1500",
        "APEX_METRICS_PORT": "0",
        "APEX_RUN_DIR": str(run_dir),
        "APEX_REDIS_URL": redis_url,
        "APEX_TRAIN_ARGS": "--obs state --envs 2 --points-to-win 1 --learning-starts 200 --eval-episodes 0",
    }
    out = subprocess.run(
        ["bash", str(root / "deploy" / "entrypoints" / "train.sh")],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert f"--redis-url {redis_url}" in out.stderr
    store = RedisStore(redis_url, run_dir.name)
    assert store.read_run()["status"] == "finished"
    assert len(store.episodes()) == len(read_episodes(run_dir)) > 0

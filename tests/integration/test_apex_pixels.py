"""Ape-X on pixels, on a real local Ray: two actors, frames sent once, learner batches of frames.

A smoke test with a tiny budget: the run finishes, the learner learns from the shards' frame
batches, and the shard stores about one frame per transition (each frame sent once).
"""

from __future__ import annotations

from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from apex_pong.apex.session import start_ray  # noqa: E402
from apex_pong.api import prepare_run, run_training  # noqa: E402
from apex_pong.config import TrainConfig  # noqa: E402

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def ray_runtime():
    if ray.is_initialized():
        ray.shutdown()
    start_ray(num_cpus=2)
    yield ray
    ray.shutdown()


def test_two_actor_pixel_run_learns_from_frame_batches(ray_runtime, tmp_path: Path) -> None:
    cfg = TrainConfig(
        algo="noisy",
        obs="pixels",
        num_actors=2,
        envs=4,
        points_to_win=2,
        env_steps=2000,
        learning_starts=300,
        replay_capacity=4000,
        batch_size=16,
        samples_per_insert=0.5,
        weight_sync_interval=200,
        weights_publish_interval=5,
        eval_interval=0,
        eval_episodes=0,
        checkpoint_interval=100_000,
        metrics_port=0,
        progress=False,
        torch_threads=1,
        run_dir=str(tmp_path / "run"),
        seed=3,
    ).validate()
    summary = run_training(prepare_run(cfg))
    assert summary["error"] is None and not summary["interrupted"]
    assert summary["env_steps"] >= 2000
    assert summary["learner_updates"] > 10
    assert summary["replay_samples"] >= 16 * 10
    sent = sum(a["transitions_sent"] for a in summary["actors"].values())
    # Nothing lost on the way: stored or still parked behind the rate limiter at the end.
    assert sent == summary["replay_inserts"] + summary["replay_parked"], summary
    assert summary["replay_inserts"] > 1000
    # Each frame stored once: about one per transition (episode starts add S more), where
    # self-contained batches without deduplication would store 7 per transition.
    assert summary["replay_transitions_dropped"] == 0
    assert summary["replay_frames_written"] < 1.5 * summary["replay_inserts"]


def test_actors_benchmark_on_pixels_times_a_learner_that_trains(ray_runtime):
    """`apex-pong bench actors --obs pixels --with-learner`: the shard is filled with real frames
    before the windows, so the learner trains alone and beside the actors (alone it made 0
    updates/s before: the state-shaped prefill never reached a pixel shard)."""
    from apex_pong.bench.actors_bench import run_actors_benchmark

    result = run_actors_benchmark(
        counts=(1,), seconds=2.0, warmup=0.5, batch_size=16, obs="pixels", with_learner=True,
        learning_starts=600,
    )  # fmt: skip
    assert result["obs"] == "pixels"
    learner = result["learner"]
    assert min(learner["solo_updates_per_s_before_after"]) > 0
    assert learner["with_one_actor_updates_per_s"] > 0
    (row,) = result["with_learner"]
    assert row["learner_updates_per_s"] > 0 and row["inserts_per_s"] > 0
    # One actor beside the training learner is with_one_actor's window, not a second one.
    assert row["window_s"] == learner["one_actor"]["window_s"]
    assert row["learner_updates_per_s"] == learner["with_one_actor_updates_per_s"]
    assert 0 <= row["ray_call_share_mean"] < 1  # 0 when no 2,000-step chunk ends in a 2 s window

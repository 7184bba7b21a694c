"""Run logs on disk: metrics.csv at a fixed env-step interval, evals.csv, TensorBoard events; resume."""

from __future__ import annotations

import itertools
import json
import struct

import pytest

from apex_pong.cli import main
from apex_pong.run.runlog import EVAL_FIELDS, METRIC_FIELDS, RunLog, read_csv

TINY = [
    "--env-steps", "400", "--envs", "4", "--points-to-win", "2", "--learning-starts", "64",
    "--batch-size", "16", "--replay-capacity", "2000", "--eval-episodes", "1", "--metrics-port", "0",
    "--checkpoint-interval", "200", "--no-progress", "--samples-per-insert", "4", "--hidden", "32,32",
]  # fmt: skip


def tensorboard_scalars(run_dir) -> dict[str, list[tuple[int, float]]]:
    """Every scalar in the run's event files (TFRecord framing read by hand, events by tensorboardX's
    protobuf classes), so the test needs no TensorBoard install."""
    from tensorboardX.proto import event_pb2

    out: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(run_dir.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        pos = 0
        while pos < len(data):
            (length,) = struct.unpack("<Q", data[pos : pos + 8])
            record = data[pos + 12 : pos + 12 + length]
            pos += 12 + length + 4
            event = event_pb2.Event.FromString(record)
            for value in event.summary.value:
                out.setdefault(value.tag, []).append((event.step, value.simple_value))
    return out


def test_rows_at_a_fixed_interval_with_rates(tmp_path):
    log = RunLog(tmp_path, 100, tensorboard=False)
    wall = 0.0
    for steps in range(0, 1001, 8):
        wall += 0.01
        if log.due(steps):
            log.metrics(steps, wall, steps // 4, loss=0.5, q_mean=1.0, epsilon=0.1, replay_size=steps)
    log.eval(1000, wall, {"mean_reward": 1.0, "rewards": [3.0, -1.0]}, 250)
    log.close()
    rows = read_csv(tmp_path / "metrics.csv")
    assert [int(r["env_steps"]) for r in rows] == [0, 104, 200, 304, 400, 504, 600, 704, 800, 904, 1000]
    assert rows[0]["grad_norm"] is None and rows[0]["noisy_sigma"] is None
    assert rows[2]["env_steps_per_s"] == pytest.approx(96 / 0.12, rel=1e-3)
    assert rows[2]["updates_per_s"] == pytest.approx(24 / 0.12, rel=1e-3)
    (ev,) = read_csv(tmp_path / "evals.csv")
    assert ev == {"env_steps": 1000, "wall_time_s": pytest.approx(wall, abs=1e-3), "learner_updates": 250,
                  "episodes": 2, "mean_reward": 1.0, "std_reward": 2.0, "min_reward": -1.0, "max_reward": 3.0,
                  "snapshot_wall_time_s": None}  # fmt: skip
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0]
    assert header == ",".join(METRIC_FIELDS)
    assert (tmp_path / "evals.csv").read_text().splitlines()[0] == ",".join(EVAL_FIELDS)


def test_resume_drops_rows_past_the_checkpoint_and_appends(tmp_path):
    log = RunLog(tmp_path, 100, tensorboard=False)
    for steps in (0, 100, 200, 300):
        log.metrics(steps, steps / 100, steps)
    log.eval(300, 3.0, {"mean_reward": 0.0, "rewards": [0.0]}, 300)
    log.close()
    # the checkpoint was at 200 env steps: the rows at 300 are from after it
    log = RunLog(tmp_path, 100, start_env_steps=200, start_wall_time_s=2.0, resumed=True, tensorboard=False)
    assert not log.due(299) and log.due(300)
    log.metrics(300, 4.0, 300)
    log.close()
    rows = read_csv(tmp_path / "metrics.csv")
    assert [r["env_steps"] for r in rows] == [0, 100, 200, 300]
    assert rows[-1]["env_steps_per_s"] == pytest.approx(50.0)  # 100 steps in 2 s after the resume
    assert read_csv(tmp_path / "evals.csv") == []


def test_bad_interval_and_unknown_metric(tmp_path):
    with pytest.raises(ValueError, match="log_interval=0"):
        RunLog(tmp_path, 0, tensorboard=False)
    log = RunLog(tmp_path, 10, tensorboard=False)
    with pytest.raises(ValueError, match="unknown metric"):
        log.metrics(0, 0.0, 0, los=1.0)
    log.close()


def test_sequential_run_writes_metrics_evals_and_tensorboard_and_resume_appends(tmp_path, capsys):
    run_dir = tmp_path / "run"
    common = ["--algo", "noisy", "--log-interval", "100", "--eval-interval", "200"]
    assert main(["train", "--run-dir", str(run_dir), *TINY, *common]) == 0
    rows = read_csv(run_dir / "metrics.csv")
    steps = [int(r["env_steps"]) for r in rows]
    assert steps == sorted(steps) and len(steps) >= 4
    assert all(b // 100 > a // 100 for a, b in itertools.pairwise(steps))  # one row per interval
    late = [r for r in rows if r["learner_updates"]]
    assert late and all(r["loss"] is not None and r["noisy_sigma"] > 0 for r in late)
    assert all(r["replay_size"] is not None and r["epsilon"] == 0.0 for r in rows)
    evals = read_csv(run_dir / "evals.csv")
    assert [int(e["env_steps"]) for e in evals] == [200, 400]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert evals[-1]["mean_reward"] == summary["eval"]["mean_reward"]
    scalars = tensorboard_scalars(run_dir)
    assert [s for s, _ in scalars["eval/mean_reward"]] == [200, 400]
    assert [s for s, _ in scalars["train/learner_updates"]] == steps
    assert "train/loss" in scalars and "train/noisy_sigma" in scalars and "speed/env_steps_per_s" in scalars

    assert main(["train", "--resume", str(run_dir), "--env-steps", "800"]) == 0
    capsys.readouterr()
    rows2 = read_csv(run_dir / "metrics.csv")
    assert rows2[: len(rows)] == rows
    steps2 = [int(r["env_steps"]) for r in rows2]
    assert steps2 == sorted(steps2) and steps2[-1] >= 700
    assert all(r["env_steps_per_s"] > 0 for r in rows2[len(rows) :])
    assert [int(e["env_steps"]) for e in read_csv(run_dir / "evals.csv")] == [200, 400, 600, 800]
    walls = [r["wall_time_s"] for r in rows2]
    assert walls == sorted(walls)
    assert len(list(run_dir.glob("events.out.tfevents.*"))) == 2
    assert [s for s, _ in tensorboard_scalars(run_dir)["eval/mean_reward"]] == [200, 400, 600, 800]

"""Training during evaluations, read from a run's own records (metrics.csv and evals.csv)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from apex_pong.run.eval_overlap import training_during_evaluations
from apex_pong.run.runlog import EVAL_FIELDS, METRIC_FIELDS


def _write(path: Path, fields: tuple[str, ...], rows: list[dict]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in fields})


def _run(tmp_path: Path, stall: tuple[float, float] | None) -> Path:
    """100 s of training at 100 env steps/s and 10 updates/s (learning from t = 10 s), metrics
    every second, frozen over ``stall``; evaluations snapshotted at 30 s and 60 s, 5 s each, and a
    final one after the end."""
    rows, steps, updates = [], 0.0, 0.0
    for t in range(0, 101):
        frozen = stall is not None and stall[0] < t <= stall[1]
        if t and not frozen:
            steps += 100
            updates += 10 if t > 10 else 0
        rows.append({"env_steps": int(steps), "wall_time_s": float(t), "learner_updates": int(updates)})
    _write(tmp_path / "metrics.csv", METRIC_FIELDS, rows)
    evals = [
        {"env_steps": 3000, "snapshot_wall_time_s": 30.0, "wall_time_s": 35.0, "mean_reward": 1.0},
        {"env_steps": 6000, "snapshot_wall_time_s": 60.0, "wall_time_s": 65.0, "mean_reward": 2.0},
        {"env_steps": int(steps), "snapshot_wall_time_s": 100.0, "wall_time_s": 110.0, "mean_reward": 3.0},
    ]
    _write(tmp_path / "evals.csv", EVAL_FIELDS, evals)
    return tmp_path


def test_a_run_that_trains_on_reads_near_its_mean_rate(tmp_path: Path) -> None:
    out = training_during_evaluations(_run(tmp_path, None))
    assert [e["env_steps"] for e in out["evaluations"]] == [3000, 6000]  # the final one left out
    for ev in out["evaluations"]:
        assert ev["seconds"] == 5.0
        assert ev["env_steps_per_s"] == pytest.approx(100.0)
        assert ev["learner_updates_per_s"] == pytest.approx(10.0)
    assert out["mean"]["env_steps"] == pytest.approx(100.0)
    assert out["min_ratio"] == pytest.approx(1.0)


def test_a_run_that_stops_for_an_evaluation_reads_zero(tmp_path: Path) -> None:
    out = training_during_evaluations(_run(tmp_path, stall=(60.0, 65.0)))
    first, second = out["evaluations"]
    assert first["env_steps_ratio"] > 0.9 and second["env_steps_ratio"] == pytest.approx(0.0)
    assert second["learner_updates_per_s"] == pytest.approx(0.0)
    assert out["min_ratio"] == pytest.approx(0.0)


def test_an_evaluation_before_learning_or_too_short_is_skipped_with_its_reason(tmp_path: Path) -> None:
    run = _run(tmp_path, None)
    _write(
        run / "evals.csv",
        EVAL_FIELDS,
        [
            {"env_steps": 500, "snapshot_wall_time_s": 5.0, "wall_time_s": 8.0},
            {"env_steps": 4000, "snapshot_wall_time_s": 40.0, "wall_time_s": 40.1},
        ],
    )
    out = training_during_evaluations(run)
    assert [e["skipped"] for e in out["evaluations"]] == [
        "before learning began",
        "under 0.3 s inside the records",
    ]
    assert out["min_ratio"] is None

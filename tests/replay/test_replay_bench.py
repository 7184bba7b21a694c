"""Smoke test of ``apex-pong bench replay`` with a tiny budget."""

from __future__ import annotations

import json

import pytest

from apex_pong.bench.replay_bench import main, run_replay_benchmark


def test_benchmark_runs_and_reports_every_figure() -> None:
    result = run_replay_benchmark(capacity=600, batch_size=32, seconds=0.02)
    for obs in ("state", "pixels"):
        for name in (
            "prioritized_sample_update_per_s",
            "prioritized_sample_update_reuse_out_per_s",
            "uniform_sample_per_s",
            "add_transitions_per_s",
            "adder_transitions_per_s",
        ):
            assert result[f"{obs}_{name}"] > 0, name


def test_main_prints_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--json", "--capacity", "600", "--batch-size", "16", "--seconds", "0.01"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["capacity"] == 600 and out["batch_size"] == 16


def test_main_rejects_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--capacity", "0"]) == 2
    assert "capacity=0" in capsys.readouterr().err

"""Smoke test of ``apex-pong bench replay --snapshot`` with tiny buffers."""

from __future__ import annotations

import json

import pytest

from apex_pong.bench.replay_bench import main, run_snapshot_benchmark


def test_snapshot_benchmark_reports_size_and_times_beside_memory(tmp_path) -> None:
    result = run_snapshot_benchmark(state_capacity=400, pixel_capacity=200, folder=tmp_path)
    for obs, capacity in (("state", 400), ("pixels", 200)):
        assert result[f"{obs}_capacity"] == capacity
        assert result[f"{obs}_nbytes"] > 0  # the in-memory baseline
        assert result[f"{obs}_snapshot_bytes"] > 0
        assert result[f"{obs}_save_s"] > 0 and result[f"{obs}_load_s"] > 0
        assert result[f"{obs}_snapshot_bytes_per_transition"] == pytest.approx(
            result[f"{obs}_snapshot_bytes"] / capacity, rel=1e-3
        )
        assert result[f"{obs}_restored_samples_equal"] is True
    assert not list(tmp_path.iterdir())  # the snapshots are removed afterwards


def test_main_snapshot_prints_json(capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    argv = [
        "--snapshot",
        "--json",
        "--capacity",
        "300",
        "--pixel-capacity",
        "100",
        "--snapshot-dir",
        str(tmp_path),
    ]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["state_capacity"] == 300 and out["pixels_capacity"] == 100


def test_main_snapshot_table(capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    argv = ["--snapshot", "--capacity", "300", "--pixel-capacity", "100", "--snapshot-dir", str(tmp_path)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "snapshot" in out and "state" in out and "pixels" in out


def test_main_snapshot_rejects_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--snapshot", "--pixel-capacity", "0"]) == 2
    assert "pixel_capacity=0" in capsys.readouterr().err

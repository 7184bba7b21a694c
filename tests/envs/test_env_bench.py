"""Smoke test of the env benchmark (tiny budget, no ALE: it is an optional extra)."""

from __future__ import annotations

import json

import pytest

from apex_pong.bench import env_bench


def test_run_env_benchmark_smoke(monkeypatch):
    monkeypatch.setattr(env_bench, "VECTOR_SIZES", (4,))
    monkeypatch.setattr(env_bench, "TARGETS", {"single_state_raw": ("steps_per_s", 1.0)})
    result = env_bench.run_env_benchmark(seconds_per_case=0.03, include_ale=False)
    assert result["ale"] is False
    expected = {"single_pixels_raw", "single_pixels_make", "single_state_raw", "vector_pixels_k4"}
    assert expected <= set(result["cases"])
    assert all(c["steps_per_s"] > 0 for c in result["cases"].values())
    assert result["targets"]["single_state_raw"]["met"] is True
    with pytest.raises(ValueError, match="seconds_per_case=0"):
        env_bench.run_env_benchmark(seconds_per_case=0)


def test_main_prints_json(monkeypatch, capsys):
    monkeypatch.setattr(env_bench, "VECTOR_SIZES", (2,))
    monkeypatch.setattr(env_bench, "TARGETS", {})
    assert env_bench.main(["--seconds", "0.03", "--no-ale", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["benchmark"] == "env_throughput"

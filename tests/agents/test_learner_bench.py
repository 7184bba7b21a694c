"""Smoke test of the learner benchmark (tiny budgets): it runs and reports what it promises."""

from __future__ import annotations

import json

import pytest

from apex_pong.bench import learner_bench, learner_measure, learner_sweep


@pytest.mark.parametrize(("obs", "precision"), [("state", "fp32"), ("pixels", "bf16")])
def test_run_learner_benchmark_smoke(obs: str, precision: str) -> None:
    result = learner_measure.run_learner_benchmark(
        obs=obs, batch_size=4, seconds=0.05, precision=precision, rounds=1, replay_capacity=64, prefetch=True
    )
    for key in ("bare", "bare_double_q", "real", "real_prefetch"):
        assert result[key]["samples_per_s"] > 0
    assert result["torch_threads"] >= 1
    assert result["ratio_real_over_bare"] > 0
    assert {"sample_ms", "update_ms", "priorities_ms"} <= set(result["real"])
    json.dumps(result)


def test_main_json_and_bad_input(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(learner_measure, "default_capacity", lambda obs: 64)
    assert (
        learner_bench.main(
            ["--obs", "state", "--batch-size", "8", "--seconds", "0.05", "--rounds", "1", "--json"]
        )
        == 0
    )
    assert json.loads(capsys.readouterr().out)["obs"] == "state"
    assert learner_bench.main(["--batch-size", "0", "--seconds", "0.05"]) == 2
    assert "batch_size=0" in capsys.readouterr().err


def test_sweep_reports_both_precisions_and_the_cpus_bf16(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from apex_pong.run.cpu_features import native_bf16

    monkeypatch.setattr(learner_sweep, "default_capacity", lambda obs: 64)
    argv = ["--obs", "state", "--sweep", "--batch-sizes", "4,8", "--seconds", "0.03", "--rounds", "1"]
    assert learner_bench.main([*argv, "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["benchmark"] == "learner_sweep"
    assert result["cpu_native_bf16"] is native_bf16()
    assert set(result["batches"]) == {"4", "8"}
    for entry in result["batches"].values():
        for key in ("bare_fp32", "real_fp32", "bare_bf16", "real_bf16"):
            assert entry[key] > 0
        assert entry["bf16_over_fp32_real"] > 0
    assert learner_bench.main(argv) == 0
    text = capsys.readouterr().out
    assert "batch    8" in text
    assert ("no bf16 kernels" in text) is (native_bf16() is False)

"""Smoke test of the trainer benchmark: both apex-pong runs happen and are reported (SB3 is optional)."""

from __future__ import annotations

import json

import pytest

from apex_pong.bench import trainer_bench


def test_no_sb3_json_reports_both_algorithms(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--env-steps", "1200", "--envs", "4", "--batch-size", "8", "--no-sb3", "--json"]
    assert trainer_bench.main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    same, defaults = result["apex_pong"], result["apex_pong_defaults"]
    assert same["algorithm"] == {**trainer_bench.SB3_ALGORITHM, "target_update_interval": 2500}
    assert defaults["algorithm"]["prioritized"] and defaults["algorithm"]["double_q"]
    for run in (same, defaults):
        assert run["env_steps"] >= 1200 and run["env_steps_per_s"] > 0
        assert run["learner_updates"] > 0  # learning started after 1,000 transitions
    assert result["sb3"] is None and "ratio_env_steps_per_s" not in result


def test_bad_input_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert trainer_bench.main(["--env-steps", "0", "--no-sb3"]) == 2
    err = capsys.readouterr().err
    assert "env_steps=0" in err and len(err.strip().splitlines()) == 1

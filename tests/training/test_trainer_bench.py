"""Smoke test of the trainer benchmark: both apex-pong runs happen and are reported (SB3 is optional)."""

from __future__ import annotations

import json

import pytest

from apex_pong.bench import trainer_bench


def test_no_sb3_json_reports_both_algorithms(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--env-steps", "1200", "--envs", "4", "--batch-size", "8", "--samples-per-insert", "2",
            "--no-sb3", "--json"]  # fmt: skip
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


@pytest.mark.slow
def test_pixels_beside_sb3_cnn_policy_in_one_run(capsys: pytest.CaptureFixture[str]) -> None:
    """The pixel side by side of issue 12: apex-pong's pixel trainer and SB3's CnnPolicy DQN on
    the same env, replay ratio and batch, in one process, with the ratio reported."""
    pytest.importorskip("stable_baselines3")  # a dev dependency: in CI a skip fails the suite
    argv = ["--obs", "pixels", "--env-steps", "1300", "--envs", "4", "--batch-size", "8",
            "--samples-per-insert", "2", "--json"]  # fmt: skip
    assert trainer_bench.main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["settings"]["obs"] == "pixels"
    assert result["apex_pong"]["obs"] == "pixels" and result["apex_pong"]["learner_updates"] > 0
    sb3 = result["sb3"]
    assert sb3 is not None and sb3["env_steps"] == 1300 and sb3["env_steps_per_s"] > 0
    ratio = result["apex_pong"]["env_steps_per_s"] / sb3["env_steps_per_s"]
    assert result["ratio_env_steps_per_s"] == pytest.approx(ratio)


def test_noisy_vs_dqn_alternates_runs_and_reports_the_median_ratio(monkeypatch: pytest.MonkeyPatch) -> None:
    """Runs alternate dqn, noisy, dqn, noisy; the ratio is the median of the per-round ratios
    (with two rounds, the mean of both, not the larger one)."""
    order: list[str] = []
    speeds = iter([1000.0, 800.0, 1000.0, 900.0])

    def fake_run(*args, algo, **kwargs):
        order.append(algo)
        return {"env_steps_per_s": next(speeds)}

    monkeypatch.setattr(trainer_bench, "run_apex_pong", fake_run)
    res = trainer_bench.run_noisy_vs_dqn(1000, 32, 8.0, 8, 0, rounds=2)
    assert order == ["dqn", "noisy", "dqn", "noisy"]
    assert res["per_round_ratios"] == [0.8, 0.9]
    assert res["ratio_noisy_over_dqn"] == pytest.approx(0.85)


@pytest.mark.parametrize("noisy_vs_dqn", [False, True])
def test_sequential_benches_warm_up_untimed_before_the_timed_runs(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], noisy_vs_dqn: bool
) -> None:
    """The process's one-time costs (torch._dynamo's import by the first optimizer, first-call
    compiles) are paid by short runs of each algorithm before any run is timed, not by the first
    timed one; the JSON says how long they took. Ape-X runs (fresh processes each) skip it."""
    calls: list[tuple[int, str]] = []

    def fake_run(env_steps, *args, algo="dqn", **kwargs):
        calls.append((env_steps, algo))
        return {"env_steps": env_steps, "env_steps_per_s": 1000.0, "learner_updates": 1}

    monkeypatch.setattr(trainer_bench, "run_apex_pong", fake_run)
    extra = ["--noisy-vs-dqn", "--rounds", "1"] if noisy_vs_dqn else []
    assert trainer_bench.main(["--env-steps", "5000", "--no-sb3", "--json", *extra]) == 0
    warm = trainer_bench.WARM_UP_ENV_STEPS
    if noisy_vs_dqn:
        assert calls == [(warm, "dqn"), (warm, "noisy"), (5000, "dqn"), (5000, "noisy")]
    else:
        assert calls == [(warm, "dqn"), (5000, "dqn"), (5000, "dqn")]
    assert json.loads(capsys.readouterr().out)["warm_up_s"] >= 0
    calls.clear()
    assert trainer_bench.main(["--env-steps", "5000", "--no-sb3", "--json", "--num-actors", "2", *extra]) == 0
    assert all(steps == 5000 for steps, _ in calls)

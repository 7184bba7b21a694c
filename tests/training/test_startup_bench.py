"""`apex-pong bench startup`: the seconds from a training command's start to a greedy score.

The watcher's clock arithmetic is checked on files written by hand; one integration test runs
the bench for real (a fresh `apex-pong train` on Ray with two actors, and the floor beside it).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from apex_pong.bench import startup_bench
from apex_pong.bench.startup_bench import RunWatcher

METRICS_HEADER = "env_steps,wall_time_s,learner_updates,loss\n"
EVALS_HEADER = "env_steps,wall_time_s,learner_updates,episodes,mean_reward,std_reward,min_reward,max_reward\n"


def test_rows_are_placed_on_the_commands_clock_by_the_smallest_gap(tmp_path: Path) -> None:
    metrics, evals = tmp_path / "metrics.csv", tmp_path / "evals.csv"
    w = RunWatcher(tmp_path, target=15)
    w.observe(1.0)  # nothing written yet
    assert w.figures()["ray_up_s"] is None
    metrics.write_text(METRICS_HEADER + "0,4.5,0,\n")
    w.observe(10.2)  # the run's clock started 5.7 s after the command's
    metrics.write_text(METRICS_HEADER + "0,4.5,0,\n5000,7.0,300,0.1\n")
    w.observe(12.75)  # seen 0.05 s after it was written: the offset stays
    metrics.write_text(METRICS_HEADER + "0,4.5,0,\n5000,7.0,300,0.1\n10000,9.0,800,0.1\n60")  # a half row
    w.observe(14.8)
    assert w.reached() is None
    evals.write_text(EVALS_HEADER + "5000,7.4,320,5,-17.2,1,-19,-15\n10000,9.9,850,5,15.0,1,13,17\n")
    w.observe(15.62)  # the first evaluation is seen late: it moves nothing
    f = w.figures()
    assert f["ray_up_s"] == pytest.approx(5.7)
    assert f["first_row_s"] == pytest.approx(10.2)
    assert f["first_update_s"] == pytest.approx(12.7)
    assert [e["s"] for e in f["evals"]] == pytest.approx([13.1, 15.6])
    assert f["target_s"] == pytest.approx(15.6)  # 15.0 counts: "at or above"
    assert f["target_env_steps"] == 10000 and f["target_learner_updates"] == 850
    assert len(w.metrics) == 3  # the half-written row waits for its end of line


def test_a_target_never_reached_is_none(tmp_path: Path) -> None:
    (tmp_path / "metrics.csv").write_text(METRICS_HEADER + "0,2.0,0,\n")
    (tmp_path / "evals.csv").write_text(EVALS_HEADER + "5000,3.0,10,5,14.8,1,13,17\n")
    w = RunWatcher(tmp_path, target=15)
    w.observe(8.0)
    assert w.figures()["target_s"] is None and w.figures()["evals"][0]["mean_reward"] == 14.8


@pytest.mark.parametrize(
    ("argv", "name"),
    [
        (["--rounds", "0"], "rounds=0"),
        (["--target", "21"], "target=21"),
        (["--eval-interval", "0"], "eval_interval=0"),
        (["--num-actors", "0"], "num_actors=0"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, name, capsys: pytest.CaptureFixture[str]) -> None:
    assert startup_bench.main(argv) == 2
    err = capsys.readouterr().err
    assert name in err and "allowed" in err and len(err.strip().splitlines()) == 1


@pytest.mark.integration
@pytest.mark.slow
def test_the_bench_times_a_real_two_actor_run_beside_the_floor(capsys: pytest.CaptureFixture[str]) -> None:
    """A greedy target every run reaches at its first evaluation (-20: any game), so the run is
    stopped with SIGINT there; the figures are ordered as the command's start is."""
    argv = ["--target", "-20", "--env-steps", "50000", "--eval-interval", "2000", "--json"]
    argv += ["--", "--envs", "4"]  # passed on to `apex-pong train`
    assert startup_bench.main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    floor = result["baseline"]
    assert floor["import_torch_s"] > 0 and 0 < floor["ray_up_s"] < floor["floor_s"]
    (run,) = result["rounds"]
    assert run["exit_status"] == 130 and result["reached"] == "1/1"  # stopped by Ctrl-C
    assert 0 < run["ray_up_s"] < run["first_row_s"] <= run["target_s"] == result["median_target_s"]
    # The first evaluation the evaluator takes: at 2,000 env steps, or a later multiple of 2,000 when
    # it was still starting (on a loaded machine it once took the snapshot at 4,000).
    first = run["evals"][0]["env_steps"]
    assert run["target_env_steps"] == first and first % 2000 == 0 and first < 50_000
    assert run["stopped_at_s"] >= run["target_s"]  # stopped once seen, as after a Ctrl-C
    assert run["interrupted"] is True and run["env_steps"] < 50_000
    assert result["median_own_startup_s"] == pytest.approx(run["first_row_s"] - floor["floor_s"], abs=1e-3)
    assert "--envs 4" in result["command"]


def test_a_bad_train_argument_is_the_benchs_one_line_and_exit_2(monkeypatch, capsys) -> None:
    """What follows -- goes to `apex-pong train`; its one-line refusal becomes the bench's (the
    floor, which starts Ray, is left out of this unit test)."""
    floor = {"import_torch_s": 1.0, "ray_up_s": 1.0, "floor_s": 2.0}
    monkeypatch.setattr(startup_bench, "measure_floor", lambda: floor)
    assert startup_bench.main(["--json", "--", "--lr", "-1"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    (line,) = captured.err.strip().splitlines()
    assert line.startswith("apex-pong bench startup: error: the training command failed (exit 2)")
    assert "lr=-1" in line

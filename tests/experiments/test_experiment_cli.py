"""Fast tests of `apex-pong experiment` / `apex-pong plot` input checks and of the run plan."""

from __future__ import annotations

import json

import pytest

from apex_pong.cli import main
from apex_pong.experiments.paper import ALGORITHMS, BUDGETS
from apex_pong.experiments.runner import make_experiment


def one_line_error(capsys, argv, match):
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own usage errors
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0], err


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--seeds", "0"], "seeds=0"),
        (["--algos", "dqn,rainbow"], "'dqn,rainbow' is invalid"),
        (["--num-actors", "1,2"], "--num-actors takes one count"),
        (["--num-actors", "0"], "num_actors=0"),
        (["--budget", "huge"], "invalid choice"),
        (["--env-steps", "0"], "env_steps=0"),
    ],
)
def test_bad_input_is_one_line_and_exit_2_with_nothing_written(tmp_path, capsys, argv, match):
    out = tmp_path / "exp"
    one_line_error(capsys, ["experiment", "fig4", "--out", str(out), *argv], match)
    assert not out.exists()


def test_a_folder_of_other_settings_is_refused(tmp_path, capsys):
    exp = make_experiment("fig4", tmp_path, "smoke", seeds=1)
    (tmp_path / "fig4").mkdir()
    saved = {**exp.identity(), "budget": "short"}
    (tmp_path / "fig4" / "experiment.json").write_text(json.dumps({"identity": saved}))
    one_line_error(
        capsys,
        ["experiment", "fig4", "--out", str(tmp_path), "--budget", "smoke", "--seeds", "1"],
        "budget='short'",
    )
    assert sorted(p.name for p in (tmp_path / "fig4").iterdir()) == ["experiment.json"]


def test_plot_refuses_a_folder_without_a_run(tmp_path, capsys):
    one_line_error(capsys, ["plot", str(tmp_path), "--out", str(tmp_path / "f.png")], "no episodes.csv")
    one_line_error(capsys, ["plot", str(tmp_path), "--out", str(tmp_path / "f.jpg")], "suffix")
    assert not (tmp_path / "f.png").exists()


def test_plan_runs_every_algorithm_and_seed_with_the_budget():
    exp = make_experiment("fig5", "/tmp/x", "short", seeds=3, num_actors=4)
    specs = exp.plan()
    assert len(specs) == 4 * 3
    for s in specs:
        a = ALGORITHMS[s.algorithm]
        assert s.overrides["algo"] == a.algo
        assert s.overrides["num_actors"] == (4 if a.distributed else 0)
        assert s.overrides["env_preset"] == "half-speed"
        assert s.env_steps == BUDGETS["short"].env_steps
        assert s.overrides["metrics_port"] == 0
    assert {s.path.name for s in specs} >= {"dqn__seed0", "apex-noisy__seed2"}


def test_scaling_plans_each_actor_count_and_zero_is_the_sequential_counterpart():
    exp = make_experiment(
        "scaling", "/tmp/x", "smoke", seeds=2, actor_counts=(0, 1, 10), algos=("apex-noisy",)
    )
    specs = exp.plan()
    assert [(s.num_actors, s.seed) for s in specs] == [(0, 0), (0, 1), (1, 0), (1, 1), (10, 0), (10, 1)]
    assert all(s.overrides["algo"] == "noisy" for s in specs)

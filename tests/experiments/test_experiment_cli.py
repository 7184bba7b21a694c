"""Fast tests of `apex-pong experiment` / `apex-pong plot` input checks and of the run plan."""

from __future__ import annotations

import json
import shutil

import pytest

from apex_pong.cli import main
from apex_pong.config import TrainConfig
from apex_pong.experiments.paper import ALGORITHMS, BUDGETS
from apex_pong.experiments.planner import chains, make_experiment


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
        (["--jobs", "0"], "jobs=0 is out of range; allowed: an integer >= 1"),
        (["--set", "lr"], "--set 'lr' is invalid; allowed: KEY=VALUE"),
        (["--set", "lr_rate=1e-3"], "unknown setting 'lr_rate'; did you mean `lr`?"),
        (["--set", "lr=-1"], "lr=-1"),
        (["--set", "gamma=high"], "gamma='high' has the wrong type"),
        (["--set", "algo=dqn"], "--set algo: use --algos"),
        (["--set", "seed=3"], "--set seed: the experiment sets it"),
        (["--set", "samples_per_insert=4"], "--set samples_per_insert: use --samples-per-insert"),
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


def _write_run(spec, **changed):
    """A finished run of ``spec`` as an apex-pong run directory holds it, with ``changed`` settings."""
    from apex_pong.config import config_from_dict, dump_toml

    spec.path.mkdir(parents=True)
    cfg = config_from_dict({**spec.overrides, **changed})
    (spec.path / "config.toml").write_text(dump_toml(cfg))
    summary = {"interrupted": False, "error": None, "env_steps": spec.env_steps, "episodes": 50}
    (spec.path / "summary.json").write_text(json.dumps(summary))


def test_a_run_trained_with_other_learning_settings_is_refused_not_reused(tmp_path, capsys):
    """A folder started by an apex-pong with other defaults (lr 5e-4, a target copy every 1,000
    updates, where this one has 1e-3 and 100) must not be mixed into this version's figure, nor
    fine-tuned in fig7 with the new settings: one line, exit 2, nothing trained or removed."""
    exp = make_experiment("fig4", tmp_path, "smoke", seeds=1, algos=("dqn", "noisy"))
    dqn, noisy = exp.plan()
    _write_run(dqn)  # this version's settings: fine
    _write_run(noisy, lr=5e-4, target_update_interval=1000)
    argv = [
        "experiment",
        "fig4",
        "--out",
        str(tmp_path),
        "--budget",
        "smoke",
        "--seeds",
        "1",
        "--algos",
        "dqn,noisy",
    ]
    one_line_error(capsys, argv, "lr=0.0005 (now 0.001)")
    assert sorted(p.name for p in noisy.path.iterdir()) == ["config.toml", "summary.json"]
    with pytest.raises(ValueError, match=r"target_update_interval=1000 \(now 100\)"):
        exp.validate()
    # Run-only settings (threads, evaluation, Ray calls) may differ: the run is reused.
    shutil.rmtree(noisy.path)
    _write_run(noisy, torch_threads=2, eval_episodes=3, sample_batches=1)
    exp.validate()
    # A run cut off before its first checkpoint is trained again from the start: not refused.
    (noisy.path / "summary.json").unlink()
    (noisy.path / "config.toml").write_text("lr = 0.0005\n")
    exp.validate()
    # A reused run of a version that lacked a setting reads it as its default.
    toml = (dqn.path / "config.toml").read_text().splitlines()
    (dqn.path / "config.toml").write_text("\n".join(ln for ln in toml if not ln.startswith("double_q")))
    exp.validate()
    (dqn.path / "config.toml").write_text("lr = [\n")  # a reused run whose settings do not load
    with pytest.raises(ValueError, match="cannot be reused: its settings do not load"):
        exp.validate()
    shutil.rmtree(dqn.path)
    _write_run(dqn)
    # fig7 fine-tunes fig4's runs: a pretraining run of other settings is refused there too.
    (exp.folder / "experiment.json").write_text(json.dumps({"identity": exp.identity()}))
    fig7 = make_experiment("fig7", tmp_path, "smoke", seeds=1, algos=("dqn", "noisy"))
    assert {s.path for s in fig7.plan()} >= {dqn.path, noisy.path}
    shutil.rmtree(dqn.path)
    _write_run(dqn, gamma=0.98)
    with pytest.raises(ValueError, match=r"gamma=0\.98"):
        fig7.validate()


def test_set_passes_training_settings_to_every_run_and_into_the_identity(tmp_path, monkeypatch):
    """`--set KEY=VALUE` (TOML values; a bare word is a string): every run of the plan trains
    with it, and a folder started with it must be continued with it."""
    from apex_pong.experiments import runner

    seen = []
    monkeypatch.setattr(runner, "run_experiment", lambda exp: seen.append(exp) or {"folder": "x"})
    argv = [
        "experiment",
        "fig6",
        "--out",
        str(tmp_path),
        "--budget",
        "smoke",
        "--seeds",
        "1",
        "--set",
        "lr=5e-4",
        "--set",
        "target-update-interval=1000",
        "--set",
        "hidden=[64, 64]",
        "--set",
        "epsilon_schedule=linear",
        "--set",
        "dueling=false",
    ]
    assert main(argv) == 0
    (exp,) = seen
    want = {
        "lr": 5e-4,
        "target_update_interval": 1000,
        "hidden": [64, 64],
        "epsilon_schedule": "linear",
        "dueling": False,
    }
    assert exp.extra == want and exp.identity()["extra"] == dict(sorted(want.items()))
    for spec in exp.plan():
        assert {k: spec.overrides[k] for k in want} == want
        assert spec.overrides["env_preset"] == "changing"  # the experiment's own settings stay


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
    assert {s.path.name for s in specs} >= {"dqn__seed0", "noisy-apex__seed2"}


def test_the_pixels_budget_plans_pixel_runs_at_its_ratio_and_refuses_state(capsys):
    """``--budget pixels`` is sized for pixel observations (its runs are pixel runs without
    ``--obs``) at 4 samples per insert and batch 32 unless the command says otherwise, and a state
    experiment on it is refused in one line: its env steps would mean nothing there."""
    exp = make_experiment("fig4", "/tmp/x", "pixels", seeds=2).validate()
    specs = exp.plan()
    assert exp.obs == "pixels" and len(specs) == 4 * 2
    for s in specs:
        cfg = TrainConfig(**s.overrides)
        assert (cfg.obs, cfg.samples_per_insert, cfg.batch_size) == ("pixels", 4.0, 32)
        assert cfg.eval_interval == 20_000 and s.env_steps == BUDGETS["pixels"].env_steps
    ft = [s for s in make_experiment("fig7", "/tmp/x", "pixels").plan() if s.phase == "finetune"]
    assert ft and all(s.env_steps == BUDGETS["pixels"].finetune_env_steps for s in ft)
    ratio = make_experiment("fig4", "/tmp/x", "pixels", samples_per_insert=2.0).plan()[0]
    assert ratio.overrides["samples_per_insert"] == 2.0
    assert make_experiment("fig4", "/tmp/x", "short").obs == "state"
    with pytest.raises(ValueError, match="obs='state' is not allowed with budget='pixels'"):
        make_experiment("fig4", "/tmp/x", "pixels", obs="state").validate()
    one_line_error(
        capsys,
        ["experiment", "fig4", "--out", "/tmp/x", "--budget", "pixels", "--obs", "state"],
        "budget='pixels'",
    )


def test_the_figures_default_to_the_papers_four_and_pomdp_adds_r2d2():
    from apex_pong.experiments.paper import PAPER_ALGORITHMS

    assert PAPER_ALGORITHMS == ("dqn", "noisy", "dqn-apex", "noisy-apex")
    for name in ("fig4", "fig5", "fig6", "fig7"):
        assert make_experiment(name, "/tmp/x", "short").algos == PAPER_ALGORITHMS
    pomdp = make_experiment("pomdp", "/tmp/x", "short")
    assert pomdp.algos == ("dqn", "noisy", "r2d2", "dqn-apex", "noisy-apex", "r2d2-apex")
    assert make_experiment("fig4", "/tmp/x", "short", algos=("r2d2",)).plan()[0].overrides["algo"] == "r2d2"


def test_pomdp_hides_the_velocities_gives_r2d2_one_frame_and_fine_tunes_its_own_pretraining(tmp_path):
    """pomdp: the positions only (state) in the changing medium, R2D2 on one frame against DQN and
    noisy-net on 4 (pixels: the frames as they are, the same stacks), the distributed runs on one
    shared medium; each fine-tunes its own pretraining run (never fig4's, which saw another
    medium) on the double-speed layer."""
    from apex_pong.experiments.planner import chains
    from apex_pong.experiments.writers import write_experiment_json

    # A fig4 folder of the same settings beside it (fig7 would reuse it) is not its pretraining.
    fig4 = make_experiment("fig4", tmp_path, "short", seeds=3)
    fig4.folder.mkdir()
    write_experiment_json(fig4, fig4.plan(), {"status": "finished"})
    assert make_experiment("fig7", tmp_path, "short", seeds=3)._fig4_reusable()
    exp = make_experiment("pomdp", tmp_path, "short", seeds=3).validate()
    specs = exp.plan()
    assert len(specs) == 6 * 3 * 2 and all(len(c) == 2 for c in chains(specs))
    for s in specs:
        cfg = TrainConfig(**s.overrides)
        a = ALGORITHMS[s.algorithm]
        assert cfg.obs == "state-positions" and cfg.algo == a.algo
        assert cfg.frame_stack == (1 if a.algo == "r2d2" else 4)
        assert cfg.num_actors == (2 if a.distributed else 0)
        if s.phase == "pretrain":
            assert cfg.env_preset == "changing" and s.path.parent == tmp_path / "pomdp" / "pretrain"
            assert cfg.medium_sync == ("shared" if a.distributed else "none")
            assert s.env_steps == BUDGETS["short"].env_steps
        else:
            assert cfg.env_preset == "double-speed" and s.path.parent == tmp_path / "pomdp"
            assert cfg.init_from == str(tmp_path / "pomdp" / "pretrain" / f"{s.algorithm}__seed{s.seed}")
            assert s.env_steps == BUDGETS["short"].finetune_env_steps
    assert exp.outputs()[-1].name == "pretrain.png"
    pixels = make_experiment("pomdp", tmp_path, "pixels", algos=("r2d2", "noisy")).plan()
    assert {(s.algorithm, s.overrides["obs"], s.overrides["frame_stack"]) for s in pixels} == {
        ("r2d2", "pixels", 1), ("noisy", "pixels", 4)
    }  # fmt: skip
    stacked = make_experiment("pomdp", tmp_path, "smoke", algos=("r2d2",), extra={"frame_stack": 2}).plan()
    assert {s.overrides["frame_stack"] for s in stacked} == {2}  # the user's --set wins


def test_scaling_plans_each_actor_count_and_zero_is_the_sequential_counterpart():
    exp = make_experiment(
        "scaling", "/tmp/x", "smoke", seeds=2, actor_counts=(0, 1, 10), algos=("noisy-apex",)
    )
    specs = exp.plan()
    assert [(s.num_actors, s.seed) for s in specs] == [(0, 0), (0, 1), (1, 0), (1, 1), (10, 0), (10, 1)]
    assert all(s.overrides["algo"] == "noisy" for s in specs)


def test_the_distributed_algorithms_are_named_as_their_runs_and_the_old_names_are_read(tmp_path):
    """dqn-apex / noisy-apex, as a run directory names a distributed run (dqn-apex2); an earlier
    version's apex-dqn / apex-noisy still work in --algos and its run folders are reused."""
    from apex_pong.cli.experiment import _algos
    from apex_pong.experiments.paper import ALGORITHM_KEYS, algorithm_key
    from apex_pong.run.rundir import default_run_dir

    assert ALGORITHM_KEYS == ("dqn", "noisy", "dqn-apex", "noisy-apex", "r2d2", "r2d2-apex")
    for key, a in ALGORITHMS.items():
        run = default_run_dir(TrainConfig(algo=a.algo, num_actors=2 if a.distributed else 0))
        assert run.name.split("__")[1] == (f"{key}2" if a.distributed else key)
    assert _algos("dqn,apex-dqn,apex-noisy") == ["dqn", "dqn-apex", "noisy-apex"]
    assert algorithm_key("apex-noisy") == "noisy-apex" and algorithm_key("dqn") == "dqn"
    exp = make_experiment("fig4", tmp_path, "smoke", seeds=1, algos=("apex-dqn", "noisy-apex"))
    assert exp.algos == ("dqn-apex", "noisy-apex")
    (tmp_path / "fig4" / "apex-dqn__seed0").mkdir(parents=True)  # an earlier invocation's run
    paths = {s.algorithm: s.path for s in exp.plan()}
    assert paths == {
        "dqn-apex": tmp_path / "fig4" / "apex-dqn__seed0",
        "noisy-apex": tmp_path / "fig4" / "noisy-apex__seed0",
    }
    assert {s.overrides["run_dir"] for s in exp.plan()} == {str(p) for p in paths.values()}


def test_claims_read_an_earlier_versions_names(tmp_path):
    from apex_pong.experiments.claims import claim_rows

    stats = {"final_avg_reward": (5.0, 4.0, 6.0, 3, 3)}
    _summary(tmp_path / "fig4" / "summary.csv", {"dqn": stats, "apex-dqn": stats})
    row = {r["claim"]: r for r in claim_rows(tmp_path)}[
        "fig4: distributed DQN reaches a higher final reward than DQN"
    ]
    assert row["measured"] == "Distributed 5.0 [4.0, 6.0] vs DQN 5.0 [4.0, 6.0]", row


def _summary(path, rows):
    from apex_pong.experiments.writers import write_csv

    path.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for algo, stats in rows.items():
        row = {"algorithm": algo}
        for key, (mean, lo, hi, n, of) in stats.items():
            row.update(
                {f"{key}_mean": mean, f"{key}_ci_low": lo, f"{key}_ci_high": hi, f"{key}_n": f"{n}/{of}"}
            )
        out.append(row)
    write_csv(path, out)


def test_claims_read_the_summaries_and_judge_by_the_intervals(tmp_path, capsys):
    from apex_pong.experiments.claims import (
        NOT_REPRODUCED,
        NOT_RESOLVED,
        NOT_RUN,
        REPRODUCED,
        claim_rows,
        compare,
    )

    nan = float("nan")
    _summary(
        tmp_path / "fig4" / "summary.csv",
        {
            "dqn": {"episodes_to_target": (nan, nan, nan, 0, 3), "final_avg_reward": (2.0, 1.0, 3.0, 3, 3)},
            "noisy": {
                "episodes_to_target": (40.0, 30.0, 50.0, 3, 3),
                "final_avg_reward": (9.0, 8.0, 10.0, 3, 3),
            },
            "dqn-apex": {
                "episodes_to_target": (nan, nan, nan, 0, 3),
                "final_avg_reward": (2.5, 0.0, 5.0, 3, 3),
            },
            "noisy-apex": {
                "episodes_to_target": (30.0, 20.0, 40.0, 3, 3),
                "final_avg_reward": (5.0, 4.0, 6.0, 3, 3),
            },
        },
    )
    rows = {r["claim"]: r for r in claim_rows(tmp_path)}
    assert rows["fig4: noisy-net converges faster than DQN"]["verdict"] == REPRODUCED
    assert rows["fig4: noisy-net reaches a higher final reward than DQN"]["verdict"] == REPRODUCED
    assert rows["fig4: distributed DQN reaches a higher final reward than DQN"]["verdict"].startswith(
        NOT_RESOLVED
    )
    assert (
        rows["fig4: distributed noisy reaches a higher final reward than noisy"]["verdict"] == NOT_REPRODUCED
    )
    # Experiments that were not run say so, in every row of theirs (forgetting included).
    for claim, row in rows.items():
        if not claim.startswith("fig4"):
            assert row["verdict"] == NOT_RUN, (claim, row)
    assert "never (0/3 seeds)" in rows["fig4: noisy-net converges faster than DQN"]["measured"]
    # Some seeds of one side reached it, later than all of the other side's seeds did.
    partial = {"mean": 54.0, "lo": float("nan"), "hi": float("nan"), "n": 1, "of": 3}
    every = {"mean": 34.0, "lo": 32.0, "hi": 36.0, "n": 3, "of": 3}
    assert compare(partial, every, "lower") == NOT_REPRODUCED
    assert compare(every, partial, "lower") == REPRODUCED
    assert compare({**partial, "mean": 30.0}, every, "lower") == NOT_RESOLVED
    # Only some seeds reached the level: undecided.
    assert (
        compare(
            {"mean": 5, "lo": 4, "hi": 6, "n": 2, "of": 3},
            {"mean": 9, "lo": 8, "hi": 10, "n": 3, "of": 3},
            "lower",
        )
        == NOT_RESOLVED
    )
    assert main(["experiment", "claims", "--out", str(tmp_path)]) == 0
    assert "| fig4: noisy-net converges faster than DQN |" in capsys.readouterr().out
    assert (tmp_path / "claims.md").is_file()
    one_line_error(
        capsys, ["experiment", "claims", "--out", str(tmp_path / "none")], "no experiment's summary"
    )


def test_run_state_and_the_paper_budgets_extension(tmp_path):
    from apex_pong.experiments.reuse import extended_env_steps, run_state

    exp = make_experiment("fig4", tmp_path, "paper", seeds=1, algos=("dqn",))
    (spec,) = exp.plan()
    assert spec.episodes_target == 1_000 and run_state(spec) == "new"
    spec.path.mkdir(parents=True)
    (spec.path / "config.toml").write_text("")
    assert run_state(spec) == "stale"  # cut off before its first checkpoint
    (spec.path / "checkpoint.pt").write_bytes(b"")
    assert run_state(spec) == "resume"
    summary = {"interrupted": False, "error": None, "env_steps": 200_000, "episodes": 100}
    (spec.path / "summary.json").write_text(json.dumps(summary))
    assert run_state(spec) == "resume"  # at its env steps, short of its episodes
    # 2,000 env steps an episode so far: 900 more episodes, with 10% to spare.
    assert extended_env_steps(spec) == 200_000 + int(900 * 2_000 * 1.1)
    (spec.path / "summary.json").write_text(json.dumps({**summary, "episodes": 1_000}))
    assert run_state(spec) == "done"
    (spec.path / "summary.json").write_text(json.dumps({**summary, "episodes": 1_000, "interrupted": True}))
    assert run_state(spec) == "resume"


def test_fig7_chains_each_fine_tuning_after_its_own_pretraining_and_jobs_is_not_identity():
    exp = make_experiment("fig7", "/tmp/x", "short", seeds=2, jobs=3)
    groups = chains(exp.plan())
    assert len(groups) == 4 * 2
    for pre, ft in groups:
        assert (pre.phase, ft.phase) == ("pretrain", "finetune")
        assert ft.overrides["init_from"] == str(pre.path)
        assert (pre.algorithm, pre.seed) == (ft.algorithm, ft.seed)
    assert all(len(c) == 1 for c in chains(make_experiment("fig4", "/tmp/x", "short", seeds=2).plan()))
    assert (
        make_experiment("fig4", "/tmp/x", "short", jobs=1).identity()
        == make_experiment("fig4", "/tmp/x", "short", jobs=4).identity()
    )  # a folder started with --jobs 1 goes on with --jobs 4


@pytest.mark.parametrize("jobs", [1, 2, 4])
def test_every_planned_run_is_trained_whatever_the_jobs(tmp_path, monkeypatch, jobs):
    """One sequential run beside distributed ones (fig5 with one seed, scaling 0,2) must still
    train: with jobs > 1 a lone sequential run trains in this process, not nowhere."""
    from apex_pong.apex import session
    from apex_pong.experiments import executor, runner, writers

    trained = []
    monkeypatch.setattr(executor, "execute", lambda spec, log: trained.append(spec.path.name) or {})
    monkeypatch.setattr(writers, "write_outputs", lambda exp, specs, log, **kw: {})
    monkeypatch.setattr(session, "start_ray", lambda address=None: False)
    monkeypatch.setattr(
        executor,
        "run_sequential_in_parallel",
        lambda exp, todo, n, log: trained.extend(s.path.name for c in todo for s in c),
    )
    for exp in (
        make_experiment("fig5", tmp_path, "smoke", seeds=1, algos=("dqn", "noisy-apex"), jobs=jobs),
        make_experiment(
            "scaling", tmp_path, "smoke", seeds=1, actor_counts=(0, 2), algos=("noisy-apex",), jobs=jobs
        ),
        make_experiment("fig4", tmp_path, "smoke", seeds=2, algos=("dqn", "noisy", "dqn-apex"), jobs=jobs),
    ):
        trained.clear()
        runner.run_experiment(exp, log=lambda m: None)
        assert sorted(trained) == sorted(s.path.name for s in exp.plan()), exp.name

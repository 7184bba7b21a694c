"""Every experiment end to end at the smoke budget: real trainers, the distributed runs on a real
local Ray (one per module, which the experiments join), the tables against the runs' own
episodes.csv and the figure's lines against results.csv."""

from __future__ import annotations

import csv
import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from apex_pong.config import load_toml
from apex_pong.experiments.executor import ExperimentInterrupted
from apex_pong.experiments.paper import ALGORITHMS, PAPER_ALGORITHMS
from apex_pong.experiments.planner import make_experiment
from apex_pong.experiments.runner import run_experiment

pytestmark = [pytest.mark.integration, pytest.mark.slow]
ray = pytest.importorskip("ray")

from apex_pong.apex.session import start_ray  # noqa: E402


@pytest.fixture(scope="module")
def ray_runtime():
    if ray.is_initialized():
        ray.shutdown()
    start_ray(num_cpus=2)
    yield ray
    ray.shutdown()


def read(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def trailing_mean(values, window):
    return [float(np.mean(values[max(0, i + 1 - window) : i + 1])) for i in range(len(values))]


def check_experiment(out: Path, name: str, result: dict, algos, window: int = 10, phase: str | None = None):
    """results.csv is the runs' episodes, summary.csv has every algorithm, the figure is results.csv."""
    folder = out / name
    info = json.loads((folder / "experiment.json").read_text())
    assert info["status"] == "finished" and info["versions"]["rliable"] != "absent"
    results = read(folder / "results.csv")
    for run in info["runs"]:
        run_dir = out / run
        algo, seed = run_dir.name.split("__")[0], int(run_dir.name.split("__seed")[1].split("__")[0])
        own = read(run_dir / "episodes.csv")
        assert own, f"{run_dir} played no episode"
        mine = [
            r
            for r in results
            if r["algorithm"] == algo
            and int(r["seed"]) == seed
            and (phase is None or r["phase"] == ("finetune" if "finetune" in run_dir.name else "pretrain"))
        ]
        assert [(r["episode"], r["reward"], r["length"], r["env_steps"]) for r in mine] == [
            (r["episode"], r["reward"], r["length"], r["env_steps"]) for r in own
        ]
    summary = {r["algorithm"]: r for r in read(folder / "summary.csv")}
    assert sorted(summary) == sorted(algos)
    for algo in algos:
        row = summary[algo]
        assert float(row["samples_per_insert"]) > 0
        label = ALGORITHMS[algo].label
        rewards = [
            float(r["reward"])
            for r in results
            if r["algorithm"] == algo and (phase is None or r["phase"] == phase)
        ]
        lengths = [
            float(r["length"])
            for r in results
            if r["algorithm"] == algo and (phase is None or r["phase"] == phase)
        ]
        np.testing.assert_allclose(float(row["final_avg_reward_mean"]), np.mean(rewards[-window:]), rtol=1e-5)
        x, y = result["lines"][f"reward:{label}"]
        np.testing.assert_allclose(y, trailing_mean(rewards, window))
        np.testing.assert_allclose(x, np.arange(1, len(rewards) + 1))
        np.testing.assert_allclose(result["lines"][f"length:{label}"][1], trailing_mean(lengths, window))
    assert (folder / "figure.png").read_bytes()[:4] == b"\x89PNG"
    return results, summary, info


@pytest.fixture(scope="module")
def fig4(ray_runtime, tmp_path_factory):
    out = tmp_path_factory.mktemp("experiments")
    result = run_experiment(make_experiment("fig4", out, "smoke", seeds=1, num_actors=2), log=lambda m: None)
    return out, result


def test_fig4_runs_all_four_algorithms_and_writes_its_tables(fig4):
    out, result = fig4
    check_experiment(out, "fig4", result, list(PAPER_ALGORITHMS))
    cfg = load_toml(out / "fig4" / "noisy-apex__seed0" / "config.toml")
    assert (cfg["algo"], cfg["num_actors"], cfg["env_preset"]) == ("noisy", 2, "baseline")


def test_plot_draws_any_runs(fig4, tmp_path):
    from apex_pong.cli import main

    out, _ = fig4
    runs = [str(out / "fig4" / f"{a}__seed0") for a in PAPER_ALGORITHMS]
    assert main(["plot", *runs, "--out", str(tmp_path / "p.png")]) == 0
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"


def test_fig7_fine_tunes_fig4s_runs_and_measures_forgetting(fig4):
    out, _ = fig4
    before = {a: (out / "fig4" / f"{a}__seed0" / "summary.json").stat().st_mtime_ns for a in PAPER_ALGORITHMS}
    logs: list[str] = []
    result = run_experiment(make_experiment("fig7", out, "smoke", seeds=1, num_actors=2), log=logs.append)
    results, _, _ = check_experiment(out, "fig7", result, list(PAPER_ALGORITHMS), phase="finetune")
    # fig4's runs were the pretraining: reused, not trained again.
    assert before == {
        a: (out / "fig4" / f"{a}__seed0" / "summary.json").stat().st_mtime_ns for a in PAPER_ALGORITHMS
    }
    assert sum("finished, skipped" in m for m in logs) == 4
    assert {r["phase"] for r in results} == {"pretrain", "finetune"}
    for algo in PAPER_ALGORITHMS:
        cfg = load_toml(out / "fig7" / f"{algo}__seed0__finetune" / "config.toml")
        assert cfg["env_preset"] == "double-speed"
        pretrained = (out / "fig4" / f"{algo}__seed0").resolve()
        # config.toml names where the weights came from: the run or its checkpoint file.
        assert Path(cfg["init_from"]).resolve() in (pretrained, pretrained / "checkpoint.pt")
    forgetting = read(out / "fig7" / "forgetting.csv")
    assert sorted(r["algorithm"] for r in forgetting) == sorted(PAPER_ALGORITHMS)
    for row in forgetting:
        assert int(row["games"]) >= 10
        for key in ("baseline_before", "baseline_after", "double-speed_before", "double-speed_after"):
            assert -2.0 <= float(row[key]) <= 2.0  # smoke games end at 2 points
        assert float(row["forgetting"]) == pytest.approx(
            float(row["baseline_before"]) - float(row["baseline_after"]), abs=1e-5
        )


def test_fig5_trains_on_the_half_speed_layer(ray_runtime, tmp_path):
    """With extra settings (`--set` on the CLI): both trainers' runs record and use them."""
    algos = ("dqn", "noisy-apex")
    extra = {"lr": 5e-4, "target_update_interval": 1000}
    result = run_experiment(
        make_experiment("fig5", tmp_path, "smoke", seeds=1, algos=algos, extra=extra), log=lambda m: None
    )
    results, _, _ = check_experiment(tmp_path, "fig5", result, algos)
    assert {float(r["medium_speed"]) for r in results} == {0.5}
    for algo in algos:
        saved = load_toml(tmp_path / "fig5" / f"{algo}__seed0" / "config.toml")
        assert (saved["lr"], saved["target_update_interval"]) == (5e-4, 1000)
    with pytest.raises(ValueError, match="other settings"):  # without them: another folder
        make_experiment("fig5", tmp_path, "smoke", seeds=1, algos=algos).validate()


def test_fig6_trains_all_four_in_the_changing_medium(ray_runtime, tmp_path):
    result = run_experiment(make_experiment("fig6", tmp_path, "smoke", seeds=1), log=lambda m: None)
    results, _, info = check_experiment(tmp_path, "fig6", result, list(PAPER_ALGORITHMS), window=100)
    speeds = [float(r["medium_speed"]) for r in results]
    assert all(0.5 <= s <= 2.0 for s in speeds) and len(set(speeds)) > 1
    assert info["medium_sync"] == "shared"
    for algo in ("dqn-apex", "noisy-apex"):
        assert load_toml(tmp_path / "fig6" / f"{algo}__seed0" / "config.toml")["medium_sync"] == "shared"
    assert load_toml(tmp_path / "fig6" / "dqn__seed0" / "config.toml")["medium_sync"] == "none"


def test_scaling_times_each_actor_count(ray_runtime, tmp_path):
    exp = make_experiment("scaling", tmp_path, "smoke", seeds=1, actor_counts=(0, 2), algos=("noisy-apex",))
    run_experiment(exp, log=lambda m: None)
    rows = read(tmp_path / "scaling" / "summary.csv")
    assert sorted(int(r["num_actors"]) for r in rows) == [0, 2]
    for r in rows:
        assert float(r["wall_time_s_mean"]) > 0 and "speedup_vs_fewest_actors" in r
    results = read(tmp_path / "scaling" / "results.csv")
    assert {r["num_actors"] for r in results} == {"0", "2"}
    assert (tmp_path / "scaling" / "figure.png").is_file()


def test_a_stopped_experiment_skips_finished_runs_and_resumes_the_cut_off_one(tmp_path):
    exp = make_experiment("fig4", tmp_path, "smoke", seeds=2, algos=("dqn",), jobs=1)
    second = tmp_path / "fig4" / "dqn__seed1"

    def stop_at_first_checkpoint():  # Ctrl-C once the second run has a checkpoint
        deadline = time.monotonic() + 600
        while not (second / "checkpoint.pt").exists() and time.monotonic() < deadline:
            time.sleep(0.005)
        os.kill(os.getpid(), signal.SIGINT)

    watcher = threading.Thread(target=stop_at_first_checkpoint, daemon=True)
    watcher.start()
    with pytest.raises(ExperimentInterrupted):
        run_experiment(exp, log=lambda m: None)
    watcher.join()
    cut = json.loads((second / "summary.json").read_text())
    assert cut["interrupted"] and cut["env_steps"] < 1500
    assert json.loads((tmp_path / "fig4" / "experiment.json").read_text())["status"] == "interrupted"
    assert not (tmp_path / "fig4" / "results.csv").exists()
    first_mtime = (tmp_path / "fig4" / "dqn__seed0" / "summary.json").stat().st_mtime_ns
    episodes_before = read(second / "episodes.csv")

    logs: list[str] = []
    run_experiment(
        make_experiment("fig4", tmp_path, "smoke", seeds=2, algos=("dqn",), jobs=1), log=logs.append
    )
    assert any("DQN seed 0: finished, skipped" in m for m in logs)
    assert any("DQN seed 1: resuming" in m for m in logs)
    assert (tmp_path / "fig4" / "dqn__seed0" / "summary.json").stat().st_mtime_ns == first_mtime
    done = json.loads((second / "summary.json").read_text())
    assert not done["interrupted"] and done["env_steps"] >= 1500
    episodes = read(second / "episodes.csv")
    assert episodes[: len(episodes_before)] == episodes_before  # continued, not started over
    assert [int(r["episode"]) for r in episodes] == list(range(1, len(episodes) + 1))
    from apex_pong.run.rundir import load_checkpoint

    assert load_checkpoint(second)["counters"]["resumes"] == 1


def test_sequential_runs_train_at_once_in_their_own_processes(tmp_path):
    """--jobs 2: the two sequential runs overlap in time, each in a process of its own with
    cores/2 torch threads; every log line comes back to the caller; the tables are whole."""
    logs: list[str] = []
    exp = make_experiment("fig4", tmp_path, "smoke", seeds=1, algos=("dqn", "noisy"), jobs=2, env_steps=3000)
    result = run_experiment(exp, log=logs.append)
    check_experiment(tmp_path, "fig4", result, ("dqn", "noisy"))
    assert any("2 sequential run(s), 2 at a time" in m for m in logs)
    assert sum(": training 3000 env steps" in m for m in logs) == 2
    assert sum("final 10-episode average" in m for m in logs) == 2
    runs = [tmp_path / "fig4" / "dqn__seed0", tmp_path / "fig4" / "noisy__seed0"]
    spans = []
    for run in runs:
        cfg = load_toml(run / "config.toml")
        assert cfg["torch_threads"] == max(1, (os.cpu_count() or 1) // 2)
        spans.append(((run / "config.toml").stat().st_mtime, (run / "summary.json").stat().st_mtime))
    (start_a, end_a), (start_b, end_b) = spans
    assert start_a < end_b and start_b < end_a, spans  # they trained at the same time


def test_ctrl_c_stops_parallel_runs_and_the_same_command_resumes_both(tmp_path):
    """SIGINT to the experiment's process reaches both children: both checkpoint and stop (cut
    off, not lost), ExperimentInterrupted is raised, and the next invocation resumes both."""
    runs = [tmp_path / "fig4" / "dqn__seed0", tmp_path / "fig4" / "dqn__seed1"]
    fired: list[float] = []

    def stop_once_both_have_a_checkpoint():
        deadline = time.monotonic() + 600
        while not all((r / "checkpoint.pt").exists() for r in runs) and time.monotonic() < deadline:
            time.sleep(0.005)
        fired.append(time.monotonic())
        os.kill(os.getpid(), signal.SIGINT)

    def make():
        return make_experiment("fig4", tmp_path, "smoke", seeds=2, algos=("dqn",), jobs=2, env_steps=6000)

    def state() -> str:
        summaries = [
            json.loads((r / "summary.json").read_text()) if (r / "summary.json").exists() else None
            for r in runs
        ]
        return f"SIGINT sent at {fired}, now {time.monotonic()}; summaries: " + "; ".join(
            "none" if s is None else f"env_steps={s['env_steps']} interrupted={s['interrupted']}"
            for s in summaries
        )

    watcher = threading.Thread(target=stop_once_both_have_a_checkpoint, daemon=True)
    watcher.start()
    try:
        run_experiment(make(), log=lambda m: None)
    except ExperimentInterrupted:
        pass
    else:
        pytest.fail(f"the experiment was not interrupted: {state()}")
    watcher.join()
    for run in runs:
        cut = json.loads((run / "summary.json").read_text())
        assert cut["interrupted"] and cut["env_steps"] < 6000, (run, state())
    assert json.loads((tmp_path / "fig4" / "experiment.json").read_text())["status"] == "interrupted"
    logs: list[str] = []
    run_experiment(make(), log=logs.append)
    assert sum(": resuming to 6000 env steps" in m for m in logs) == 2, logs
    for run in runs:
        done = json.loads((run / "summary.json").read_text())
        assert not done["interrupted"] and done["env_steps"] >= 6000
        episodes = read(run / "episodes.csv")
        assert [int(r["episode"]) for r in episodes] == list(range(1, len(episodes) + 1))


def test_pomdp_trains_r2d2_beside_dqn_on_hidden_observations_and_fine_tunes_both(ray_runtime, tmp_path):
    """pomdp at the smoke budget, R2D2 sequential and on two actors beside DQN: its runs see the
    positions only (R2D2 one frame, DQN 4), pretrain in the changing medium, fine-tune on the
    double-speed layer; summary.csv has a row per algorithm and phase, forgetting.csv one per
    fine-tuned run, and both figures are drawn from results.csv."""
    algos = ("dqn", "r2d2", "r2d2-apex")
    result = run_experiment(
        make_experiment("pomdp", tmp_path, "smoke", seeds=1, algos=algos), log=lambda m: None
    )
    results, _, info = check_experiment(tmp_path, "pomdp", result, algos, phase="finetune")
    assert info["medium_sync"] == "shared" and info["pretrain_preset"] == "changing"
    for algo in algos:
        pre = load_toml(tmp_path / "pomdp" / "pretrain" / f"{algo}__seed0" / "config.toml")
        ft = load_toml(tmp_path / "pomdp" / f"{algo}__seed0__finetune" / "config.toml")
        stack = 4 if algo == "dqn" else 1
        assert (pre["obs"], pre["frame_stack"], pre["env_preset"]) == ("state-positions", stack, "changing")
        assert (ft["obs"], ft["frame_stack"], ft["env_preset"]) == ("state-positions", stack, "double-speed")
    pretrain_speeds = {float(r["medium_speed"]) for r in results if r["phase"] == "pretrain"}
    assert len(pretrain_speeds) > 1 and all(0.5 <= s <= 2.0 for s in pretrain_speeds)
    summary = read(tmp_path / "pomdp" / "summary.csv")
    assert sorted((r["algorithm"], r["phase"]) for r in summary) == sorted(
        (a, p) for a in algos for p in ("pretrain", "finetune")
    )
    for row in summary:  # the pretraining rows are the pretraining runs' own episodes
        rewards = [
            float(r["reward"])
            for r in results
            if r["algorithm"] == row["algorithm"] and r["phase"] == row["phase"]
        ]
        np.testing.assert_allclose(float(row["final_avg_reward_mean"]), np.mean(rewards[-10:]), rtol=1e-5)
    forgetting = read(tmp_path / "pomdp" / "forgetting.csv")
    assert sorted(r["algorithm"] for r in forgetting) == sorted(algos)
    for row in forgetting:
        assert row["changing_before"] == row["baseline_before"]  # the medium trained on first
        assert -2.0 <= float(row["double-speed_after"]) <= 2.0
        first = [
            float(r["reward"])
            for r in results
            if r["algorithm"] == row["algorithm"] and r["phase"] == "finetune"
        ][:3]  # the first fine-tuning games on the new medium
        assert float(row["first_games_mean"]) == pytest.approx(np.mean(first), abs=1e-5)
    for row in summary:
        if row["phase"] == "finetune":
            assert row["first_games_mean_mean"] != "" and row["double-speed_before_mean"] != ""
    assert (tmp_path / "pomdp" / "pretrain.png").read_bytes()[:4] == b"\x89PNG"

"""Ape-X on a real Ray runtime: two actors, replay, learner, faults, loopback, the CLI.

One local Ray (``num_cpus=2``, no dashboard, every port on 127.0.0.1) is shared by the module's
tests (ray.init costs seconds); ``train_distributed`` joins it instead of starting its own. The
learning test (``slow``) checks that distributed noisy-net beats the scripted opponent.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from apex_pong.apex.session import start_ray  # noqa: E402
from apex_pong.apex.topology import actor_name  # noqa: E402
from apex_pong.api import prepare_run, run_training  # noqa: E402
from apex_pong.config import TrainConfig  # noqa: E402
from apex_pong.run.rundir import RunDir, load_checkpoint, read_episodes  # noqa: E402

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def ray_runtime():
    """A local Ray for this module's tests, on loopback (see apex_pong.apex.runner)."""
    if ray.is_initialized():
        ray.shutdown()
    start_ray(num_cpus=2)
    yield ray
    ray.shutdown()


def _cfg(tmp_path: Path, **kw) -> TrainConfig:
    """Two DQN actors on state observations with short games, small replay and no exporter."""
    base = {
        "algo": "dqn",
        "obs": "state",
        "num_actors": 2,
        "envs": 4,
        "hidden": [64, 64],
        "points_to_win": 3,
        "env_steps": 24_000,
        "learning_starts": 1000,
        "replay_capacity": 20_000,
        "batch_size": 32,
        "samples_per_insert": 4.0,
        "weight_sync_interval": 200,
        "weights_publish_interval": 5,
        "target_update_interval": 100,
        "eval_interval": 0,
        "eval_episodes": 2,
        "checkpoint_interval": 10_000,
        "metrics_port": 0,
        "progress": False,
        "run_dir": str(tmp_path / "run"),
        "seed": 1,
    }
    base.update(kw)
    return TrainConfig(**base).validate()


@pytest.fixture(scope="module")
def two_actor_run(ray_runtime, tmp_path_factory):
    """One short distributed run shared by the checks below: (cfg, run dir, summary)."""
    tmp = tmp_path_factory.mktemp("apex2")
    cfg = _cfg(tmp)
    run = prepare_run(cfg)
    summary = run_training(run)
    return cfg, Path(cfg.run_dir), summary


def test_both_actors_episodes_arrive(two_actor_run):
    cfg, path, summary = two_actor_run
    assert summary["error"] is None and not summary["interrupted"]
    assert summary["env_steps"] == cfg.env_steps
    rows = read_episodes(path)
    assert {row["actor"] for row in rows} == {0, 1}
    assert len(rows) == summary["episodes"]
    assert all(abs(row["reward"]) <= cfg.points_to_win for row in rows)
    steps = [row["env_steps"] for row in rows]
    assert max(steps) <= cfg.env_steps
    for actor in (0, 1):  # rows of different actors interleave in the order chunks came back
        mine = [row["env_steps"] for row in rows if row["actor"] == actor]
        assert mine == sorted(mine)
    assert sum(a["env_steps"] for a in summary["actors"].values()) == cfg.env_steps


def test_the_summary_names_the_learners_device_and_node(two_actor_run):
    """No GPU here: the learner trained on the CPU and Ray gave it none."""
    _, _, summary = two_actor_run
    assert summary["learner"]["device"] == "cpu"
    assert summary["learner"]["gpu_ids"] == []
    assert summary["learner_node"]["gpus"] == 0.0


def test_cuda_where_ray_counts_no_gpu_fails_before_any_work(ray_runtime, tmp_path, monkeypatch):
    """The driver may see a GPU that the learner's Ray node does not offer (a Ray started with
    no GPUs): --device cuda is then a ValueError naming the value, before any actor starts, and
    what the run had written is undone."""
    from apex_pong.api import NotStarted
    from apex_pong.run import checks

    monkeypatch.setattr(checks, "check_device", lambda cfg: None)  # the driver sees a GPU
    cfg = _cfg(tmp_path, device="cuda")
    run = prepare_run(cfg)
    with pytest.raises(NotStarted, match=r"device='cuda' is invalid.*no GPU.*allowed: auto, cpu"):
        run_training(run)
    mine = f"apex-pong/{run.path.name}/"
    assert not [name for name in ray.util.list_named_actors() if name.startswith(mine)]  # none started
    assert not run.path.exists()


def test_learner_updates_and_replay_ratio(two_actor_run):
    cfg, _, summary = two_actor_run
    assert summary["learner_updates"] > 50
    assert summary["last_loss"] is not None and np.isfinite(summary["last_loss"])
    # The limiter holds samples per insert near the target (4) once learning has started.
    inserts, samples = summary["replay_inserts"], summary["replay_samples"]
    # Every transition sent is stored or parked (held behind the limiter); only each actor's
    # unsent tail (under one batch, which may have grown to 8x actor_batch while Ray was slow)
    # and the n-step tails of unfinished games are missing.
    stored_or_parked = inserts + summary["replay_parked"]
    missing = cfg.num_actors * (8 * cfg.actor_batch + cfg.envs) + cfg.n_step * cfg.envs * 2
    assert stored_or_parked >= cfg.env_steps - missing
    assert (
        samples <= (inserts - cfg.learning_starts) * cfg.samples_per_insert + 0.5 * 4 * 1000 + cfg.batch_size
    )
    assert samples >= 0.5 * (inserts - cfg.learning_starts) * cfg.samples_per_insert


def test_actors_and_shards_stay_off_the_learners_cpu(two_actor_run):
    from apex_pong.apex.placement import cpu_plan, usable_cpus

    cfg, _, summary = two_actor_run
    threads = max(1, (os.cpu_count() or 1) - cfg.num_actors)
    assert summary["cpu_plan"] == cpu_plan("auto", threads)
    if len(usable_cpus()) >= 2:  # CI's machine and this one have 2
        plan = summary["cpu_plan"]
        assert plan["others"] and not set(plan["others"]) & set(plan["learner_reserved"])


def test_pinned_actor_process_has_every_thread_on_its_cpus(ray_runtime, tmp_path):
    from apex_pong.apex.actor import apex_actor_class
    from apex_pong.apex.replay_actor import replay_shard_actor

    cfg = _cfg(tmp_path).to_dict()
    cpu = min(os.sched_getaffinity(0))
    shard = replay_shard_actor().remote(cfg, (6,), 0, [cpu])
    actor = apex_actor_class(0.01, max_restarts=0).remote(cfg, 0, 1, shard, None, [cpu])
    for handle in (actor, shard):
        placement = ray.get(handle.placement.remote())
        assert placement["cpus"] == [cpu]
        tasks = os.listdir(f"/proc/{placement['pid']}/task")
        assert len(tasks) > 1  # Ray's own threads are there, and moved too
        assert all(os.sched_getaffinity(int(t)) == {cpu} for t in tasks)
    ray.kill(actor)
    ray.kill(shard)


def test_a_state_actor_process_never_loads_torch(ray_runtime, tmp_path):
    """A state actor acts in numpy; looking its learner and shard up by name loads their Ray
    classes (for the method tables), and neither module imports torch for that. Checked in the
    process's memory map, after it played a chunk with the learner's weights."""
    from apex_pong.apex.actor import apex_actor_class
    from apex_pong.apex.learner import apex_learner_class
    from apex_pong.apex.replay_actor import replay_shard_actor

    cfg = _cfg(tmp_path).to_dict()
    shard = replay_shard_actor().options(name="no-torch/replay").remote(cfg, (6,), 0)
    learner = apex_learner_class(0.01).options(name="no-torch/learner").remote(cfg, (6,), 3, [shard])
    actor = apex_actor_class(0.01, max_restarts=0).remote(cfg, 0, 1, "no-torch/replay", "no-torch/learner")
    try:
        res = ray.get(actor.run_chunk.remote(200), timeout=120)
        assert res["env_steps"] >= 200 and res["weights_version"] >= 0
        for name, handle in (("actor", actor), ("shard", shard)):
            pid = ray.get(handle.placement.remote())["pid"]
            maps = Path(f"/proc/{pid}/maps").read_text()
            assert "libtorch" not in maps, f"the {name}'s process loaded torch"
    finally:
        for handle in (actor, learner, shard):
            ray.kill(handle)


def test_one_actor_on_state_positions_trains_and_loads_as_that_policy(ray_runtime, tmp_path):
    """``--obs state-positions --num-actors 1``: a numpy actor sends vectors of 4 positions per
    stacked frame, the shard stores them as vectors, the learner's MLP trains on them, and the
    checkpoint loads as a state-positions policy."""
    from apex_pong.apex.actor_setup import actor_policy_class
    from apex_pong.policy.greedy import load_policy

    cfg = _cfg(
        tmp_path, obs="state-positions", frame_stack=4, num_actors=1, env_steps=4000,
        learning_starts=500, eval_episodes=1,
    )  # fmt: skip
    assert actor_policy_class(cfg).__name__ == "NumpyMLPPolicy"
    summary = run_training(prepare_run(cfg))
    assert summary["error"] is None and not summary["interrupted"]
    assert summary["env_steps"] == 4000 and summary["learner_updates"] > 50
    assert summary["replay_inserts"] > 2000 and summary["eval"]["episodes"] == 1
    policy = load_policy(cfg.run_dir)
    assert policy.obs_type == "state-positions" and policy.obs_shape == (16,)


def test_weights_reach_actors_with_bounded_lag(two_actor_run):
    cfg, _, summary = two_actor_run
    final = summary["weights_version"]
    assert final > 0
    for actor in summary["actors"].values():
        assert actor["weight_pulls"] >= 2
        # Each actor ends within a few publications of the learner's last version...
        assert final - actor["weights_version"] <= max(0.5 * final, 20 * cfg.weights_publish_interval)
        # ...and never acted with weights more stale than that at a pull.
        assert actor["max_weights_lag"] <= max(0.5 * final, 50 * cfg.weights_publish_interval)


def test_epsilons_spread_over_every_game_of_every_actor(two_actor_run):
    from apex_pong.agents import apex_epsilons

    cfg, _, summary = two_actor_run
    actors = [summary["actors"][str(i)] for i in range(2)]
    games = np.concatenate([a["epsilons"] for a in actors])
    np.testing.assert_allclose(games, apex_epsilons(2 * cfg.envs, 0.4, 7.0))
    assert actors[0]["epsilon_max"] == pytest.approx(0.4)
    assert actors[1]["epsilon_min"] == pytest.approx(0.4**8)


def test_episodes_are_stamped_when_they_ended_not_per_chunk(two_actor_run):
    cfg, path, summary = two_actor_run
    rows = read_episodes(path)
    assert len(rows) >= 20
    # A chunk of 2,000 env steps ends several games: stamped once per chunk, they would share
    # env_steps and wall_time_s.
    assert len({row["env_steps"] for row in rows}) >= 0.8 * len(rows)
    assert len({row["wall_time_s"] for row in rows}) >= 0.9 * len(rows)
    walls = [row["wall_time_s"] for row in rows]
    assert min(walls) >= 0 and max(walls) <= summary["wall_time_s"]
    # Per actor the stamps follow the order its games ended in.
    for actor in (0, 1):
        mine = [row for row in rows if row["actor"] == actor]
        assert [r["wall_time_s"] for r in mine] == sorted(r["wall_time_s"] for r in mine)
        # Non-shared medium: medium_step is the actor's own vector steps, increasing.
        steps = [r["medium_step"] for r in mine]
        assert steps == sorted(steps) and steps[-1] <= summary["actors"][str(actor)]["env_steps"] // cfg.envs


def test_checkpoint_has_the_sequential_shape(two_actor_run):
    cfg, path, summary = two_actor_run
    payload = load_checkpoint(path)
    assert set(payload) >= {"config", "learner", "counters"}
    assert payload["counters"]["env_steps"] == cfg.env_steps
    assert payload["learner"]["num_updates"] == summary["learner_updates"]
    written = json.loads((path / "summary.json").read_text())
    assert written["num_actors"] == 2 and written["actor_restarts"] == 0 and "weights_version" in written
    # apex-pong eval reads it like a sequential checkpoint.
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "apex_pong.cli",
            "eval",
            "--checkpoint",
            str(path),
            "--episodes",
            "1",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1])["episodes"] == 1


def test_shared_medium_every_game_of_every_actor_plays_medium_csv(ray_runtime, tmp_path):
    """Two actors on one medium: every game's per-step speed is medium.csv's at that medium step."""
    from apex_pong.apex.runner import _Runner
    from apex_pong.apex.shared_medium import read_medium

    cfg = _cfg(
        tmp_path, env_preset="changing", medium_sync="shared", medium_sigma=0.05, env_steps=12_000,
        algo="noisy",
    )  # fmt: skip
    run = prepare_run(cfg)
    with run:
        runner = _Runner(run, trace_medium=True)
        summary = runner.run()
    assert summary["error"] is None and summary["env_steps"] == cfg.env_steps
    medium = read_medium(Path(cfg.run_dir))
    assert sorted(medium) == list(range(len(medium)))  # every step, in order, from 0
    assert len(set(medium.values())) > 100  # it changed
    traces = runner.medium_traces
    assert set(traces) == {0, 1}
    for actor, trace in traces.items():
        steps = [m for m, _ in trace]
        assert steps == sorted(steps) and len(set(steps)) == len(steps)  # never back, never twice
        assert len(trace) == summary["actors"][str(actor)]["env_steps"] // cfg.envs
        for m, speeds in trace:
            assert len(speeds) == cfg.envs
            assert speeds == pytest.approx([medium[m]] * cfg.envs, rel=1e-8), (actor, m)
    # Both actors walked the same stretch of the medium (one clock, not one each).
    common = {m for m, _ in traces[0]} & {m for m, _ in traces[1]}
    assert len(common) > 0.5 * min(len(traces[0]), len(traces[1]))
    # The clock: no actor ran far from the run's env steps / games.
    assert max(medium) <= cfg.env_steps // cfg.envs
    for row in read_episodes(Path(cfg.run_dir)):
        assert row["medium_speed"] == pytest.approx(medium[row["medium_step"]], rel=1e-5)  # 6 digits


def test_distributed_init_from_starts_from_the_sources_weights(two_actor_run, tmp_path):
    import torch

    _, source_dir, source = two_actor_run
    # No learner update here (replay never reaches learning_starts): the final weights are the
    # ones the run started from.
    tuned_cfg = _cfg(
        tmp_path, init_from=str(source_dir), env_preset="half-speed", env_steps=4000,
        learning_starts=20_000,
    )  # fmt: skip
    run = prepare_run(tuned_cfg)
    tuned_cfg = run.cfg
    summary = run_training(run)
    assert summary["error"] is None and summary["learner_updates"] == 0
    mine = load_checkpoint(Path(tuned_cfg.run_dir))["learner"]
    theirs = load_checkpoint(source_dir)["learner"]
    for net in ("online", "target"):
        for key, value in theirs[net].items():
            assert torch.equal(mine[net][key], value), (net, key)
    text = (Path(tuned_cfg.run_dir) / "config.toml").read_text()
    assert str((source_dir / "checkpoint.pt").resolve()) in text
    assert f"learner_updates = {source['learner_updates']}" in text


def test_shared_medium_needs_actors_and_a_changing_medium(tmp_path):
    with pytest.raises(ValueError, match=r"medium_sync='shared' needs num_actors >= 1"):
        TrainConfig(env_preset="changing", medium_sync="shared", num_actors=0).validate()
    with pytest.raises(ValueError, match=r"needs a changing medium; env_preset='baseline'"):
        TrainConfig(medium_sync="shared", num_actors=2).validate()
    out = subprocess.run(
        [sys.executable, "-m", "apex_pong.cli", "train", "--medium-sync", "shared", "--num-actors", "2",
         "--run-dir", str(tmp_path / "r")],
        capture_output=True, text=True, timeout=120, cwd=REPO,
    )  # fmt: skip
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1
    assert "medium_sync" in out.stderr and not (tmp_path / "r").exists()


def _state_batch(n, rng, reward=0.0):
    return {
        "obs": rng.standard_normal((n, 6)).astype(np.float32),
        "next_obs": rng.standard_normal((n, 6)).astype(np.float32),
        "action": rng.integers(0, 3, n),
        "reward": np.full(n, reward, np.float32),
        "discount": np.full(n, 0.97, np.float32),
        "priority": np.ones(n, np.float32),
    }


def test_actor_transport_throttles_on_parked_adds_and_loses_nothing(ray_runtime):
    """Fire-and-forget adds over real Ray: the actor pauses while the shard parks, nothing is lost."""
    from apex_pong.apex.actor_transport import RayActorTransport
    from apex_pong.apex.replay_actor import replay_shard_actor

    cfg = TrainConfig(
        obs="state",
        batch_size=32,
        learning_starts=200,
        samples_per_insert=2.0,
        samples_per_insert_tolerance=0.5,
        replay_capacity=10_000,
        prioritized=False,
    ).validate()
    shard = replay_shard_actor().remote(cfg.to_dict(), (6,), 0)
    transport = RayActorTransport(shard, learner=None, window=4)
    rng = np.random.default_rng(0)
    sent = 0
    for _ in range(8):  # 400: the limiter lets actors run 100 past min size, then parks
        transport.send(_state_batch(50, rng))
        sent += 50
    done = threading.Event()

    def more():
        for _ in range(8):
            transport.send(_state_batch(50, rng))
        transport.flush()
        done.set()

    sender = threading.Thread(target=more, daemon=True)
    sender.start()
    time.sleep(1.0)
    assert not done.is_set(), "the actor did not wait for the learner"
    st = ray.get(shard.stats.remote())
    assert st["inserts"] < sent + 400 and st["parked"] + st["inserts"] <= sent + 400
    samples = 0
    while not done.is_set() and samples < 400:  # the learner's samples open the limiter
        ray.get(shard.sample.remote(32))
        samples += 1
        time.sleep(0.005)
    sender.join(30)
    assert done.is_set()
    st = ray.get(shard.stats.remote())
    assert st["inserts"] == sent + 400 and st["parked"] == 0
    assert transport.refused >= 1 and transport.throttled_seconds > 0
    assert transport.submit_seconds <= transport.ray_seconds
    ray.kill(shard)


def test_priorities_change_sampling(ray_runtime):
    """After learner updates, the shard samples the high-|TD| transitions far above uniform."""
    from apex_pong.apex.learner import apex_learner_class
    from apex_pong.apex.replay_actor import replay_shard_actor

    cfg = TrainConfig(
        obs="state", hidden=[32, 32], batch_size=64, learning_starts=256, samples_per_insert=0.0, num_actors=1
    )
    cfg = cfg.validate()
    shard = replay_shard_actor().remote(cfg.to_dict(), (6,), 0)
    rng = np.random.default_rng(0)
    n, special = 2000, 40
    reward = np.zeros(n, np.float32)
    reward[:special] = 10.0  # surprising transitions: |TD| about 10 where the rest are about 0
    ray.get(
        shard.add.remote(
            {
                "obs": rng.standard_normal((n, 6)).astype(np.float32) * 0.1,
                "next_obs": rng.standard_normal((n, 6)).astype(np.float32) * 0.1,
                "action": rng.integers(0, 3, n),
                "reward": reward,
                "discount": np.zeros(n, np.float32),
                "priority": np.ones(n, np.float32),  # all equal at first
            }
        )
    )
    before = np.concatenate([ray.get(shard.sample.remote(64))["indices"] for _ in range(20)])
    learner = apex_learner_class(0, max_concurrency=4).remote(cfg.to_dict(), (6,), 3, [shard])
    ray.get(learner.start.remote())
    deadline = time.time() + 60
    while ray.get(learner.stats.remote())["num_updates"] < 60 and time.time() < deadline:
        time.sleep(0.1)
    ray.get(learner.stop.remote())
    after = np.concatenate([ray.get(shard.sample.remote(64))["indices"] for _ in range(20)])
    share_before, share_after = np.mean(before < special), np.mean(after < special)
    assert share_before < 0.05  # uniform: 2%
    assert share_after > 5 * share_before and share_after > 0.1
    ray.kill(learner)
    ray.kill(shard)


def test_periodic_evaluations_run_beside_the_actors(ray_runtime, tmp_path, capfd):
    """Evaluations due during the run are played in a background thread and reported."""
    cfg = _cfg(tmp_path, env_steps=12_000, eval_interval=3_000, eval_episodes=1, progress=True)
    summary = run_training(prepare_run(cfg))
    err = capfd.readouterr().err
    assert summary["error"] is None and summary["env_steps"] == cfg.env_steps
    periodic = re.findall(r"eval at (\d+) env steps: mean reward ([+-][\d.]+)", err)
    assert periodic, err[-2000:]
    assert all(3_000 <= int(at) <= cfg.env_steps for at, _ in periodic)
    assert all(abs(float(r)) <= cfg.points_to_win for _, r in periodic)
    assert summary["eval"]["episodes"] == 1  # the last one covers the end of the run


def test_killed_actor_is_restarted_and_the_run_finishes(ray_runtime, tmp_path):
    cfg = _cfg(tmp_path, env_steps=40_000, samples_per_insert=0.0)
    run = prepare_run(cfg)
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(run_training(run)), daemon=True)
    thread.start()
    name = actor_name(run.path.name, 1)
    deadline = time.time() + 120
    handle = None
    while time.time() < deadline and handle is None:
        try:
            handle = ray.get_actor(name)
        except ValueError:
            time.sleep(0.2)
    assert handle is not None, "actor 1 never appeared"
    # Kill it once it is playing (its episodes reach the run directory).
    while time.time() < deadline and not any(r["actor"] == 1 for r in _episodes(run.path)):
        time.sleep(0.2)
    ray.kill(handle, no_restart=False)
    thread.join(300)
    assert not thread.is_alive()
    assert result["error"] is None and not result["interrupted"]
    assert result["actor_restarts"] == 1
    assert result["actors"]["1"]["restarts"] == 1
    assert result["env_steps"] == cfg.env_steps
    assert json.loads((run.path / "summary.json").read_text())["actor_restarts"] == 1


def test_resume_continues_the_run(two_actor_run, tmp_path):
    cfg, path, summary = two_actor_run
    copy = tmp_path / "resumed"
    shutil.copytree(path, copy)
    resumed = run_training(prepare_run(resume=copy, overrides={"env_steps": cfg.env_steps + 8000}))
    assert resumed["error"] is None and resumed["env_steps"] == cfg.env_steps + 8000
    assert resumed["learner_updates"] > summary["learner_updates"]
    rows = read_episodes(copy)
    assert len(rows) > summary["episodes"] and rows[-1]["env_steps"] > cfg.env_steps
    assert load_checkpoint(copy)["counters"]["resumes"] == 1


def test_ctrl_c_during_the_final_evaluation_still_writes_checkpoint_and_summary(
    ray_runtime, tmp_path, monkeypatch
):
    """The env steps are done and the final greedy games are being played when Ctrl-C comes:
    the run still ends as a finished one, its checkpoint and summary written (a first Ctrl-C
    after training is only recorded; a second would abort)."""
    from apex_pong.apex import runner as runner_module

    real = runner_module._Runner._start_eval
    calls = []

    def evaluate_then_ctrl_c(self, final=False):
        if final:  # the final evaluation is under way in the evaluator: Ctrl-C now
            calls.append(1)
            started = real(self, final)
            os.kill(os.getpid(), signal.SIGINT)
            return started
        return real(self, final)

    monkeypatch.setattr(runner_module._Runner, "_start_eval", evaluate_then_ctrl_c)
    cfg = _cfg(tmp_path, env_steps=6000, eval_episodes=1)
    run = prepare_run(cfg)
    summary = run_training(run)
    assert calls == [1]
    on_disk = json.loads((run.path / "summary.json").read_text())
    assert on_disk["env_steps"] == cfg.env_steps and not on_disk["interrupted"] and on_disk["error"] is None
    assert summary["env_steps"] == cfg.env_steps
    assert load_checkpoint(run.path)["counters"]["env_steps"] == cfg.env_steps
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def _run_and_kill(cfg: TrainConfig, victim: str) -> tuple[dict, RunDir]:
    """Run in a thread; once episodes arrive, kill the run's learner or replay shard 0."""
    run = prepare_run(cfg)
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(run_training(run)), daemon=True)
    thread.start()
    deadline = time.time() + 120
    while time.time() < deadline and len(_episodes(run.path)) < 2:
        time.sleep(0.2)
    assert _episodes(run.path), "no episodes before the deadline"
    ray.kill(ray.get_actor(f"apex-pong/{run.path.name}/{victim}"), no_restart=True)
    thread.join(300)
    assert not thread.is_alive()
    return result, run


@pytest.mark.parametrize(("victim", "named"), [("replay-0", "replay shard 0"), ("learner", "learner")])
def test_replay_or_learner_failure_ends_the_run_with_a_checkpoint(ray_runtime, tmp_path, victim, named):
    cfg = _cfg(tmp_path, env_steps=400_000, checkpoint_interval=4000)
    result, run = _run_and_kill(cfg, victim)
    assert result["error"] and result["error"].startswith(named), result["error"]
    assert "\n" not in result["error"]
    assert result["interrupted"] and result["env_steps"] < cfg.env_steps
    written = json.loads((run.path / "summary.json").read_text())
    assert written["error"] == result["error"]
    payload = load_checkpoint(run.path)  # usable: the learner's last state or a periodic one
    assert payload["counters"]["env_steps"] <= result["env_steps"]
    assert payload["learner"]["num_updates"] >= 0 and "online" in payload["learner"]


def _samples(text: str) -> dict[tuple[str, str | None], float]:
    """Prometheus text -> {(metric name, actor label or None): value} (last one wins)."""
    out = {}
    for line in text.splitlines():
        match = re.match(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{[^}]*\})? (\S+)$", line)
        if match:
            actor = re.search(r'actor="([^"]*)"', match.group(2) or "")
            out[(match.group(1), actor.group(1) if actor else None)] = float(match.group(3))
    return out


def test_runner_exports_actor_learner_and_replay_metrics(ray_runtime, tmp_path):
    import urllib.request

    port = _closed_port()
    cfg = _cfg(tmp_path, env_steps=400_000, metrics_port=port)
    run = prepare_run(cfg)
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(run_training(run)), daemon=True)
    thread.start()
    wanted = [
        ("apex_actor_env_steps_total", "0"),
        ("apex_actor_env_steps_total", "1"),
        ("apex_episodes_total", "0"),
        ("apex_actor_epsilon", "1"),
        ("apex_actor_weights_lag", "0"),
        ("apex_learner_updates_total", None),
        ("apex_replay_inserts_total", None),
        ("apex_replay_samples_total", None),
        ("apex_weights_version", None),
    ]
    deadline = time.time() + 120
    values: dict = {}
    try:
        while time.time() < deadline:
            try:
                text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
            except OSError:
                time.sleep(0.5)
                continue
            values = _samples(text)
            ready = [values.get(key, 0.0) > 0 for key in wanted if key[0] != "apex_actor_weights_lag"]
            if all(ready) and ("apex_actor_weights_lag", "0") in values:
                break
            time.sleep(0.5)
    finally:
        ray.kill(ray.get_actor(f"apex-pong/{run.path.name}/learner"), no_restart=True)  # end the run early
        thread.join(300)
    missing = [key for key in wanted if key not in values]
    assert not missing, missing
    assert all(values[key] > 0 for key in wanted if key[0] != "apex_actor_weights_lag"), values
    assert values[("apex_actor_weights_lag", "0")] >= 0


def _episodes(path: Path) -> list[dict]:
    try:
        return read_episodes(path)
    except (FileNotFoundError, ValueError, KeyError):
        return []


def _descendants(root: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        pid, ppid = int(text.split()[0]), int(text.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(pid)
    out, todo = {root}, [root]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in out:
                out.add(child)
                todo.append(child)
    return out


def test_ray_listens_only_on_loopback(ray_runtime):
    if shutil.which("ss") is None:
        pytest.skip("ss (iproute2) is not installed")

    @ray.remote(num_cpus=0)
    class Probe:
        def pid(self) -> int:
            return os.getpid()

    probe = Probe.remote()
    ray.get(probe.pid.remote())  # at least one worker is up
    gcs_host = ray.get_runtime_context().gcs_address.rsplit(":", 1)[0]
    assert gcs_host == "127.0.0.1"
    ours = _descendants(os.getpid())
    listing = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True).stdout
    ray_sockets = []
    for line in listing.splitlines():
        pids = {int(p) for p in re.findall(r"pid=(\d+)", line)}
        if pids & ours:
            local = line.split()[3]
            ray_sockets.append(local)
    assert len(ray_sockets) >= 4, listing  # GCS, raylet, driver and worker at least
    bad = [s for s in ray_sockets if not re.match(r"^(127\.0\.0\.1|\[::ffff:127\.0\.0\.1\]):\d+$", s)]
    assert not bad, f"Ray listens on non-loopback addresses: {bad}"
    ray.kill(probe)


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_ray_address_exits_2_with_one_line(tmp_path):
    address = f"127.0.0.1:{_closed_port()}"
    run_dir = tmp_path / "never"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "apex_pong.cli",
            "train",
            "--num-actors",
            "2",
            "--ray-address",
            address,
            "--run-dir",
            str(run_dir),
            "--metrics-port",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and address in lines[0] and "unreachable" in lines[0]
    assert not run_dir.exists()


@pytest.mark.slow
def test_sigint_stops_cleanly_with_checkpoint_and_summary(tmp_path):
    """Ctrl-C on a terminal hits the whole process group: the run still writes its files."""
    run_dir = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "apex_pong.cli",
        "train",
        "--num-actors",
        "2",
        "--envs",
        "4",
        "--obs",
        "state",
        "--hidden",
        "64,64",
        "--points-to-win",
        "3",
        "--env-steps",
        "2000000",
        "--learning-starts",
        "1000",
        "--metrics-port",
        "0",
        "--no-progress",
        "--eval-episodes",
        "1",
        "--run-dir",
        str(run_dir),
    ]
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        deadline = time.time() + 180
        while time.time() < deadline and len(_episodes(run_dir)) < 4:
            time.sleep(0.5)
        assert len(_episodes(run_dir)) >= 4, "no episodes before the deadline"
        os.killpg(proc.pid, signal.SIGINT)
        _, stderr = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, stderr[-2000:]  # stopped by Ctrl-C (checkpoint and summary written)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["interrupted"] and summary["error"] is None
    payload = load_checkpoint(run_dir)
    assert payload["counters"]["env_steps"] == summary["env_steps"] > 0
    assert payload["learner"]["num_updates"] == summary["learner_updates"]


@pytest.mark.slow
def test_distributed_noisy_net_beats_the_scripted_opponent(ray_runtime, tmp_path):
    """Distributed noisy-net, state observations: greedy mean reward > 0 within the env-step budget."""
    cfg = dataclasses.replace(
        _cfg(tmp_path),
        **LEARNING_SETTINGS,
    ).validate()
    run = prepare_run(cfg)
    summary = run_training(run)
    assert summary["error"] is None and summary["env_steps"] == cfg.env_steps
    assert summary["eval"]["mean_reward"] > 0, summary


# The trainer's learning defaults (a target copy every 100 updates, 16 samples per insert, batch
# 64, MLP 256-256, full games) on two actors of 8 games: fig4's Distributed Noisy runs (the same
# defaults, 16 games an actor) won their greedy games at 150,000 env steps by +18.4 to +19.5.
# 60,000 env steps: with a greedy evaluation every 10,000, seeds 1, 2 and 3 played +19.0, +19.2
# and +11.4 at 30,000 (-14, +6.4 and -17.2 at 20,000) and ended at +19.6, +19.6 and +19.8.
LEARNING_SETTINGS = {
    "algo": "noisy",
    "num_actors": 2,
    "envs": 8,
    "hidden": [256, 256],
    "points_to_win": 20,
    "env_steps": 60_000,
    "learning_starts": 2000,
    "replay_capacity": 100_000,
    "batch_size": 64,
    "samples_per_insert": 16.0,
    "target_update_interval": 100,
    "eval_episodes": 5,
}


def _fresh_driver(code: str, home: Path, timeout_s: float) -> subprocess.CompletedProcess:
    """``code`` in a new Python process with no Ray token settings and ``HOME`` at ``home``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
    env["HOME"] = str(home)
    argv = [sys.executable, "-c", code]
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout_s)


@pytest.mark.integration
def test_local_ray_writes_nothing_into_home(tmp_path):
    """A local run keeps token auth on without writing ~/.ray/auth_token (a per-run token in env)."""
    code = (
        "import ray\n"
        "from apex_pong.apex.session import start_ray\n"
        "assert start_ray(num_cpus=1)\n"
        "import os; assert os.environ['RAY_AUTH_MODE'] == 'token'\n"
        "print(ray.get(ray.remote(lambda: 7).remote()))\n"
        "ray.shutdown()\n"
    )
    proc = _fresh_driver(code, tmp_path, timeout_s=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "7"
    assert not (tmp_path / ".ray").exists()


@pytest.mark.integration
def test_second_local_ray_after_the_token_changed_is_joined(tmp_path):
    """A process that changed RAY_AUTH_TOKEN between two local runs (a notebook; a test that set
    and restored it) starts its second Ray with the new token and presents that one, not the
    token Ray cached at the first run (CI once failed 25 tests on this AuthenticationError)."""
    code = (
        "import os, secrets, ray\n"
        "from apex_pong.apex.session import start_ray, stop_ray\n"
        "assert start_ray(num_cpus=1)\n"
        "assert ray.get(ray.remote(lambda: 1).remote()) == 1\n"
        "stop_ray()\n"
        "os.environ['RAY_AUTH_TOKEN'] = secrets.token_hex(32)\n"
        "assert start_ray(num_cpus=1)\n"
        "print(ray.get(ray.remote(lambda: 7).remote()))\n"
        "stop_ray()\n"
    )
    proc = _fresh_driver(code, tmp_path, timeout_s=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().splitlines()[-1] == "7"


def test_actors_benchmark_reports_acting_and_learner_figures(ray_runtime):
    """`apex-pong bench actors` on the real runtime, tiny windows: every figure is there and sane."""
    from apex_pong.apex.placement import cpu_plan
    from apex_pong.bench.actors_bench import run_actors_benchmark

    result = run_actors_benchmark(counts=(1, 2), seconds=1.5, warmup=0.5, batch_size=64)
    assert [row["num_actors"] for row in result["acting"]] == [1, 2]
    for row in result["acting"]:
        assert row["env_steps_per_s"] > 0 and row["inserts_per_s"] > 0
        assert 0 < row["ray_call_share_mean"] <= row["ray_call_share_max"] < 1
        assert 0 <= row["submit_share_mean"] <= row["ray_call_share_mean"]
        assert row["learner_updates_per_s"] is None  # no learner trains while acting is measured
        assert 50 <= row["mean_batch"] <= 8 * 50 + 8 and row["batch_target_max"] >= 50
    assert result["acting"][0]["scaling_vs_first"] == 1.0
    learner = result["learner"]
    assert learner["solo_updates_per_s"] > 0 and learner["with_one_actor_updates_per_s"] > 0
    kept = learner["with_one_actor_updates_per_s"] / learner["solo_updates_per_s"]
    assert learner["kept"] == pytest.approx(kept)
    assert result["cpu_plan"] == cpu_plan("auto", 1)
    if result["cpu_plan"]:  # the actor beside the learner ran off the learner's CPU
        assert learner["one_actor"]["actor_cpu_set"] == result["cpu_plan"]["others"]
    assert result["with_learner"] == []
    json.dumps(result)


def test_distributed_run_keeps_weights_and_episodes_in_redis(ray_runtime, tmp_path, redis_url):
    """--redis-url on a real Ray run: every actor's episodes stream in, the newest weights land."""
    from apex_pong.store import RedisStore

    cfg = _cfg(tmp_path, env_steps=12_000, redis_url=redis_url)
    run = prepare_run(cfg)
    summary = run_training(run)
    assert summary["error"] is None
    store = RedisStore(redis_url, run.path.name)
    streamed = [row for _, row in store.episodes()]
    csv_rows = read_episodes(run.path)
    assert len(streamed) == len(csv_rows) == summary["episodes"] > 0
    assert {row["actor"] for row in streamed} == {0, 1}
    assert [r["episode"] for r in streamed] == [r["episode"] for r in csv_rows]
    version, weights = store.latest_weights()
    assert 0 < version <= summary["weights_version"]
    assert summary["weights_version"] - version <= cfg.weights_publish_interval  # the last published
    held = load_checkpoint(run.dir.checkpoint_path)["learner"]["online"]
    assert set(weights) == set(held)
    assert store.read_run()["status"] == "finished"


def test_run_logs_on_disk(two_actor_run):
    from itertools import pairwise

    from apex_pong.run.runlog import read_csv

    cfg, path, summary = two_actor_run
    rows = read_csv(path / "metrics.csv")
    steps = [int(r["env_steps"]) for r in rows]
    assert steps == sorted(steps) and len(steps) >= cfg.env_steps // cfg.log_interval - 1
    assert all(b // cfg.log_interval > a // cfg.log_interval for a, b in pairwise(steps))
    trained = [r for r in rows if r["learner_updates"]]
    assert trained and all(r["loss"] is not None and r["q_mean"] is not None for r in trained)
    from apex_pong.agents import apex_epsilons

    mean_eps = float(apex_epsilons(cfg.num_actors * cfg.envs, 0.4, 7.0).mean())  # every game's epsilon
    assert all(r["epsilon"] == pytest.approx(mean_eps, rel=1e-4) for r in rows)  # 6 digits
    assert all(r["replay_size"] is not None for r in rows)
    assert any(r["env_steps_per_s"] for r in rows[1:])
    (final,) = read_csv(path / "evals.csv")  # eval_interval 0: the last evaluation only
    assert int(final["env_steps"]) == cfg.env_steps and final["episodes"] == cfg.eval_episodes
    assert final["mean_reward"] == summary["eval"]["mean_reward"]
    assert list(path.glob("events.out.tfevents.*"))


def test_shared_medium_is_published_to_redis(ray_runtime, tmp_path, redis_url):
    """--medium-sync shared with --redis-url: apex-pong:<run>:medium holds the clock's step and speed."""
    from apex_pong.apex.shared_medium import read_medium
    from apex_pong.store import RedisStore

    cfg = _cfg(
        tmp_path, env_steps=8_000, redis_url=redis_url, env_preset="changing", medium_sync="shared",
        medium_sigma=0.05,
    )  # fmt: skip
    run = prepare_run(cfg)
    summary = run_training(run)
    assert summary["error"] is None
    store = RedisStore(redis_url, run.path.name)
    medium = store.medium()
    assert medium is not None and set(medium) == {"step", "speed"}
    played = read_medium(run.path)
    # The clock at the end, or the last medium step a game played if the clock is past it.
    assert medium["step"] == min(cfg.env_steps // (cfg.num_actors * cfg.envs), max(played))
    assert medium["speed"] == pytest.approx(played[medium["step"]], rel=1e-8)
    raw = store.client.hgetall(f"apex-pong:{run.path.name}:medium")
    assert all(not v.startswith(b"\x80") for v in raw.values())  # msgpack, not a pickle


def test_checkpoint_replay_resumes_every_shard_from_its_buffer(ray_runtime, tmp_path):
    """Ape-X with --checkpoint-replay: each shard's buffer is written beside the checkpoint and a
    resumed run's shards start from it. The resumed budget (1,500 env steps) is far below the
    resumed learning_starts (6,000): only the restored transitions let the learner go on."""
    cfg = _cfg(tmp_path, env_steps=8000, checkpoint_replay=True, replay_shards=2)
    first = run_training(prepare_run(cfg))
    assert first["status"] == "finished", first
    for s in (0, 1):
        assert (Path(cfg.run_dir) / f"replay-{s}.npz").is_file()
    resumed = run_training(
        prepare_run(resume=cfg.run_dir, overrides={"env_steps": 9500, "learning_starts": 6000})
    )
    assert resumed["status"] == "finished", resumed
    assert resumed["learner_updates"] > first["learner_updates"]
    assert sum(sh["size"] for sh in resumed["shards"].values()) > first["env_steps"] * 0.5


@pytest.mark.serial  # its rates against the run's own mean: no other test's load beside it
def test_training_goes_on_while_the_evaluator_plays(ray_runtime, tmp_path):
    """Periodic greedy evaluations play in the evaluator actor: over the wall time of each one
    (from its snapshot to its end, evals.csv) env steps and learner updates advance at no less
    than half the run's mean rate (metrics.csv, a row every 500 env steps), never zero."""
    from apex_pong.run.eval_overlap import training_during_evaluations

    cfg = _cfg(
        tmp_path, env_steps=36_000, eval_interval=6000, eval_episodes=4, points_to_win=5,
        log_interval=500,
    )  # fmt: skip
    summary = run_training(prepare_run(cfg))
    assert summary["status"] == "finished", summary
    overlap = training_during_evaluations(cfg.run_dir)
    periodic = overlap["evaluations"]
    assert len(periodic) >= 2, overlap  # one still playing when the next is due makes that one skip
    read = [e for e in periodic if "skipped" not in e]
    assert read, overlap
    for ev in read:
        assert ev["seconds"] > 0
        assert ev["env_steps_ratio"] >= 0.5 and ev["learner_updates_ratio"] >= 0.5, overlap
    assert overlap["min_ratio"] >= 0.5

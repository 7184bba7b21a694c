"""One distributed run (2 actors, 2 replay shards, rate limiter on) that survives three faults.

In order, while the run plays (the test joins the run's local Ray as a second driver, with the
token it gave the run, and finds each process through its Ray actor):

1. actor 1 is SIGKILLed by pid: Ray restarts it, the runner counts the restart, and the
   transitions the dead incarnation had sent stay in replay shard 1 and are counted;
2. replay shard 0 is SIGKILLed by pid: the runner says so once, the learner samples only shard
   1 meanwhile, Ray brings shard 0 back *empty* (no snapshot), and learning goes on;
3. three malformed adds are sent to shard 1 (fire-and-forget, as actors send): each is counted
   (``replay_add_errors``, ``apex_replay_add_errors_total``) and reported in one line.

Then SIGINT ends the run cleanly and the checks below read its summary, stderr and files.
Shard 1 and actor 1 were never restarted together, so their accounting must be exact:
inserts + parked + dropped transitions == the env steps counted for actor 1.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest

pytestmark = pytest.mark.integration

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def faulty_run(tmp_path_factory, faults):
    tmp = tmp_path_factory.mktemp("distributed-faults")
    run_dir = tmp / "run"
    port = faults.free_port()
    token = faults.ray_token_env()
    args = faults.flags(
        num_actors=2, replay_shards=2, env_steps=10_000_000, checkpoint_interval=20_000,
        samples_per_insert=4.0, weight_sync_interval=200, weights_publish_interval=5,
        metrics_port=port, run_dir=run_dir,
    )  # fmt: skip
    err = tmp / "train.err"
    with err.open("wb") as fe:
        proc = subprocess.Popen(
            [sys.executable, "-m", "apex_pong.cli", "train", *args, "--no-progress"],
            stdout=subprocess.DEVNULL, stderr=fe, cwd=tmp, env=faults.child_env(token),
        )  # fmt: skip
    record: dict = {"run_dir": run_dir, "err": err}
    saved_env = {k: os.environ.get(k) for k in token}
    try:
        r = faults.join_ray(proc.pid, token)
        name = run_dir.name
        actor1 = faults.run_actor(r, name, "actor-1")
        shard0 = faults.run_actor(r, name, "replay-0")
        shard1 = faults.run_actor(r, name, "replay-1")

        def rows_of(actor: int) -> int:
            return sum(1 for row in faults.episode_rows(run_dir) if row["actor"] == str(actor))

        def alive() -> None:
            if proc.poll() is not None:
                pytest.fail(f"the run ended early ({proc.returncode}):\n{err.read_text()[-3000:]}")

        faults.wait_for(lambda: alive() or (rows_of(0) and rows_of(1)), 300, "episodes of both actors")

        # 1. actor 1
        pid = r.get(actor1.ping.remote(), timeout=60)
        record["actor_pid"] = pid
        os.kill(pid, signal.SIGKILL)
        record["actor_pid_after"] = faults.wait_for(
            lambda: alive() or _ping(r, actor1, exclude=pid), 300, "actor 1 restarted"
        )
        after_kill = rows_of(1)
        faults.wait_for(lambda: alive() or rows_of(1) > after_kill, 300, "episodes of the new actor 1")

        # 2. replay shard 0
        pid = r.get(shard0.ping.remote(), timeout=60)
        record["shard_pid"] = pid
        os.kill(pid, signal.SIGKILL)
        faults.wait_for(lambda: alive() or "replay shard 0 is back" in err.read_text(), 300, "shard 0 back")
        record["shard_pid_after"] = r.get(shard0.ping.remote(), timeout=60)
        updates = faults.scrape(port)[("apex_learner_updates_total", None)]
        faults.wait_for(
            lambda: alive() or r.get(shard0.stats.remote(), timeout=60)["size"] > 0, 300, "shard 0 refilled"
        )
        faults.wait_for(
            lambda: alive() or faults.scrape(port)[("apex_learner_updates_total", None)] > updates + 50,
            300, "learner updates after the restart",
        )  # fmt: skip
        episodes = len(faults.episode_rows(run_dir))
        faults.wait_for(lambda: alive() or len(faults.episode_rows(run_dir)) > episodes, 300, "episodes")

        # 3. malformed adds, fire-and-forget
        for _ in range(3):
            shard1.add.remote(b"\x93not a batch")
        faults.wait_for(
            lambda: alive() or faults.scrape(port).get(("apex_replay_add_errors_total", None), 0) >= 3,
            300, "the add errors exported",
        )  # fmt: skip
        record["metrics"] = faults.scrape(port)
    finally:
        if ray.is_initialized():
            ray.shutdown()
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            record["rc"] = proc.wait(300)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(30)
            pytest.fail("the run did not stop within 300 s of SIGINT (a deadlock at the end?)")
    record["summary"] = json.loads((run_dir / "summary.json").read_text())
    record["stderr"] = err.read_text()
    return record


def _ping(r, handle, exclude: int) -> int | None:
    try:
        pid = r.get(handle.ping.remote(), timeout=10)
    except Exception:
        return None
    return pid if pid != exclude else None


def test_run_ends_cleanly_after_the_faults(faulty_run):
    s = faulty_run["summary"]
    assert faulty_run["rc"] == 130, faulty_run["stderr"][-3000:]  # stopped by Ctrl-C
    assert s["error"] is None and s["interrupted"]  # SIGINT: the clean stop
    assert "Traceback" not in faulty_run["stderr"]


def test_killed_actor_is_restarted_counted_and_its_transitions_stay(faulty_run):
    s = faulty_run["summary"]
    assert faulty_run["actor_pid_after"] != faulty_run["actor_pid"]
    assert s["actor_restarts"] == 1 and s["actors"]["1"]["restarts"] == 1
    assert faulty_run["stderr"].count("actor 1 died") == 1
    # Exact accounting on the shard that was never restarted: every env step counted for actor 1
    # is a transition in shard 1 (stored or parked) or a counted dropped one (n-step windows
    # open when its first incarnation died, and at the end); no more than n - 1 per game each.
    a1, shard1 = s["actors"]["1"], s["shards"]["1"]
    assert shard1["inserts"] + shard1["parked"] + a1["dropped_transitions"] == a1["env_steps"]
    assert 0 <= a1["dropped_transitions"] <= 2 * (3 - 1) * 4


def test_killed_shard_comes_back_empty_and_learning_goes_on(faulty_run):
    s, err = faulty_run["summary"], faulty_run["stderr"]
    assert faulty_run["shard_pid_after"] != faulty_run["shard_pid"]
    assert s["replay_shard_restarts"] == 1
    assert err.count("replay shard 0 died") == 1  # said once
    assert err.count("replay shard 0 is back") == 1
    # Shard 0 came back empty: it holds fewer transitions than were ever inserted into it.
    assert s["shards"]["0"]["size"] < s["shards"]["0"]["inserts"]
    assert s["learner_updates"] > 0 and s["env_steps"] > 0


def test_failed_fire_and_forget_adds_are_counted_and_reported_once(faulty_run):
    s, err = faulty_run["summary"], faulty_run["stderr"]
    assert s["replay_add_errors"] == 3 and s["shards"]["1"]["add_errors"] == 3
    assert faulty_run["metrics"][("apex_replay_add_errors_total", None)] == 3
    assert err.count("an add failed") == 1


def test_episode_numbers_have_no_gap(faulty_run):
    from apex_pong.run.rundir import read_episodes

    rows = read_episodes(faulty_run["run_dir"])
    assert [r["episode"] for r in rows] == list(range(1, len(rows) + 1))
    assert len(rows) == faulty_run["summary"]["episodes"]
    assert {r["actor"] for r in rows} == {0, 1}

"""SIGKILL of the whole trainer, then ``--resume RUN_DIR``: the run continues from its checkpoint.

What continues: env steps, learner updates, the weights version, the exploration schedule
(read from the resumed run's exporter) and the episode count. ``episodes.csv`` rows written
after the last checkpoint are dropped at resume (their env steps are played again), so episode
numbers stay 1..N with no gap and no duplicate. A distributed trainer's local Ray dies with it:
within 90 s of the kill no process of its tree is left.
"""

from __future__ import annotations

import math
import shutil
import signal
import time
from pathlib import Path

import pytest

from apex_pong.apex.actor_setup import actor_epsilons
from apex_pong.config import config_from_dict, load_toml
from apex_pong.run.rundir import load_checkpoint, read_episodes
from apex_pong.training.sequential import epsilon_at

pytestmark = pytest.mark.integration


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize("num_actors", [0, 2], ids=["sequential", "distributed"])
def test_killed_trainer_resumes_from_its_checkpoint(num_actors, start_train, faults, tmp_path: Path):
    run_dir = tmp_path / "run"
    settings = dict(
        num_actors=num_actors, env_steps=10_000_000, checkpoint_interval=2000,
        epsilon_decay_steps=40_000, run_dir=run_dir,
    )  # fmt: skip
    if num_actors:
        settings.update(samples_per_insert=0.0, weight_sync_interval=200, weights_publish_interval=5)
    first = start_train(*faults.flags(**settings))
    # Wait for a checkpoint past the start and for episodes logged after it, then kill.
    faults.wait_for(
        lambda: first.proc.poll() is not None
        or ((c := faults.checkpoint_counters(run_dir)) and c["env_steps"] >= 2000
            and len(faults.episode_rows(run_dir)) > c["episodes"]),
        300, "a checkpoint and episodes after it",
    )  # fmt: skip
    assert first.proc.poll() is None, first.stderr()[-3000:]
    tree = faults.process_tree(first.pid)
    first.kill()
    killed_at = time.monotonic()
    shutil.copy(run_dir / "episodes.csv", tmp_path / "episodes-at-kill.csv")
    rows_at_kill = read_episodes(tmp_path / "episodes-at-kill.csv")
    ckpt = load_checkpoint(run_dir)["counters"]

    if num_actors:  # the run's local Ray goes down with its driver
        # The contract is 90 s; without the watchdog (apex_pong.apex.ray_watchdog) Ray's agents
        # outlived the driver by ~68 s here, with it ~1 s: 30 s still catches a regression.
        left = []
        while time.monotonic() - killed_at < 30:
            left = faults.still_running(tree)
            if not left:
                break
            time.sleep(0.5)
        assert not left, f"still running {time.monotonic() - killed_at:.0f}s after the kill: {left}"
        assert len(tree) > 3, tree  # the tree did hold Ray's processes

    port = _free_port()
    token = faults.ray_token_env()
    resumed = start_train("--resume", str(run_dir), "--metrics-port", str(port), env=token)
    # The run's own settings (games per actor included: Ape-X epsilons spread over every game).
    cfg = config_from_dict(load_toml(run_dir / "config.toml"))

    def scraped():
        if resumed.proc.poll() is not None:
            pytest.fail(f"the resumed run ended early:\n{resumed.stderr()[-3000:]}")
        try:
            values = faults.scrape(port)
        except OSError:
            return None
        ready = all(math.isfinite(values.get(("apex_actor_epsilon", str(i)), math.nan))
                    for i in range(max(1, num_actors)))  # fmt: skip
        return values if ready and values.get(("apex_weights_version", None), -1) >= 0 else None

    values = faults.wait_for(scraped, 300, "the resumed run's exporter")
    # Weights continue from the checkpoint's version, not from 0.
    assert values[("apex_weights_version", None)] >= ckpt["learner_updates"]
    if num_actors:  # Ape-X: each actor's gauge is the largest of its games' fixed epsilons
        for i in range(num_actors):
            expected = max(actor_epsilons(cfg, i, num_actors))
            assert values[("apex_actor_epsilon", str(i))] == pytest.approx(expected)
    else:  # the decaying schedule goes on from the checkpoint's env steps
        eps = values[("apex_actor_epsilon", "0")]
        assert eps <= epsilon_at(cfg, ckpt["env_steps"]) + 1e-9, (eps, ckpt)
        assert eps < cfg.epsilon0
    # Let it play past the point of the kill, then stop it cleanly.
    faults.wait_for(
        lambda: resumed.proc.poll() is not None or len(faults.episode_rows(run_dir)) > len(rows_at_kill) + 2,
        300, "episodes of the resumed run",
    )  # fmt: skip
    if not num_actors:
        resumed.proc.send_signal(signal.SIGINT)
        assert resumed.wait() == 130, resumed.stderr()[-3000:]  # stopped by Ctrl-C
    else:
        # The distributed run ends another way: fire-and-forget adds that keep failing (here,
        # malformed ones sent to its shard) end it with one line and its checkpoint written.
        _fail_adds_until_the_run_ends(faults, resumed, run_dir, token)

    final = load_checkpoint(run_dir)["counters"]
    if num_actors:
        assert final["env_steps"] > ckpt["env_steps"]  # the failed run still saved its state
    assert final["resumes"] == 1
    assert final["env_steps"] > ckpt["env_steps"] and final["learner_updates"] >= ckpt["learner_updates"]
    rows = read_episodes(run_dir)
    assert [r["episode"] for r in rows] == list(range(1, len(rows) + 1))  # no gap, no duplicate
    assert final["episodes"] == len(rows)
    kept = ckpt["episodes"]
    # Rows the first life wrote after its checkpoint are dropped: their env steps were played
    # again, so each actor's env-step column never goes back (Ape-X rows of different actors
    # interleave in the order their chunks came back, each stamped when its game ended).
    for actor in {r["actor"] for r in rows}:
        steps = [r["env_steps"] for r in rows if r["actor"] == actor]
        assert steps == sorted(steps), f"rows written after the checkpoint were kept (actor {actor})"
    identity = [(r["reward"], r["length"], r["env_steps"], r["wall_time_s"]) for r in rows]
    dropped = rows_at_kill[kept:]
    assert dropped or len(rows_at_kill) == kept
    for r in dropped:
        assert (r["reward"], r["length"], r["env_steps"], r["wall_time_s"]) not in identity, r
    # The rows up to the checkpoint are the first life's; the ones it wrote after it are gone.
    assert rows[:kept] == rows_at_kill[:kept]
    resumed_rows = rows[kept:]
    assert resumed_rows, "the resumed run logged no episode"
    assert all(r["env_steps"] > ckpt["env_steps"] for r in resumed_rows)
    assert all(r["learner_updates"] >= ckpt["learner_updates"] for r in resumed_rows)
    assert resumed_rows[0]["wall_time_s"] >= ckpt["wall_time_s"]


def _fail_adds_until_the_run_ends(faults, resumed, run_dir: Path, token: dict[str, str]) -> None:
    import os

    saved = {k: os.environ.get(k) for k in token}
    try:
        r = faults.join_ray(resumed.pid, token)
        shard = faults.run_actor(r, run_dir.name, "replay-0")
        deadline = time.monotonic() + 300
        while resumed.proc.poll() is None and time.monotonic() < deadline:
            refs = [shard.add.remote(b"\x93bad") for _ in range(50)]
            r.wait(refs, num_returns=len(refs), timeout=30)
    finally:
        import ray

        if ray.is_initialized():
            ray.shutdown()
        for k, v in saved.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
    assert resumed.wait() == 1, resumed.stderr()[-3000:]
    err = resumed.stderr()
    errors = [ln for ln in err.splitlines() if ln.startswith("apex-pong: error")]
    assert len(errors) == 1 and "replay adds keep failing" in errors[0], err[-3000:]
    assert err.count("an add failed") == 1  # the warning came once
    assert "Traceback" not in err
    import json

    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["error"] == errors[0].split("apex-pong: error: ", 1)[1]
    assert summary["replay_add_errors"] >= 20

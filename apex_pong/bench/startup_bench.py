"""Seconds from a training command's start to its first greedy score at or above a target.

This is README command 1 as a user times it: ``apex-pong train --algo noisy --num-actors 2 --obs
state`` run as a fresh process (Python's start, the imports, ``ray.init`` and the Ray actors'
start included), with greedy evaluations every ``--eval-interval`` env steps so that the moment
the target is reached is seen. The run is stopped with Ctrl-C (SIGINT) once an evaluation scores
``--target`` or more, or when its ``--env-steps`` are played.

The bench reads the run directory while the run writes it (every 50 ms): the first row of
``metrics.csv`` gives the offset between the command's clock and the run's own (``ray_up_s``:
imports, settings, run directory and ``ray.init``), and every row of ``metrics.csv`` and
``evals.csv`` is then placed on the command's clock by its ``wall_time_s``.

The baseline, measured in the same run: the floor under any such command on this machine, a
fresh Python that starts the same local Ray (``start_ray``) and one Ray actor that imports torch
(``floor_s``), and a bare ``python -c "import torch"`` (``import_torch_s``). ``first_row_s -
floor_s`` is what apex-pong itself adds before its actors play: the learner, the replay shard,
the actors' envs and policies.

Evaluations cost CPU: five greedy games every 5,000 env steps take a share of the actors' core (the
driver plays them at a lower priority), so a run under this bench is somewhat slower than the
same run with the default ``--eval-interval`` of 50,000.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from apex_pong.bench.parsing import OneLineParser

POLL_S = 0.05


class CommandFailed(Exception):
    """The timed command (or the floor's) ended with an error: its exit status and last line."""

    def __init__(self, what: str, status: int, stderr: str) -> None:
        lines = [line for line in stderr.strip().splitlines() if line.strip()]
        super().__init__(f"{what} failed (exit {status}): {lines[-1] if lines else 'no message'}")
        self.status = int(status)


FLOOR_CODE = """
import time
t0 = time.perf_counter()
import ray
from apex_pong.apex import session
session._import_torch_beside = lambda: None  # the floor: Ray's start alone, then the actor's torch
session.start_ray()
t_ray = time.perf_counter()

@ray.remote(num_cpus=0)
class Probe:
    def ready(self):
        import torch
        return torch.__version__

ray.get(Probe.remote().ready.remote())
t_actor = time.time()
session.stop_ray()
print(f"{t_ray - t0:.4f} {t_actor:.4f}")
"""


def _read_rows(path: Path) -> list[dict[str, str]]:
    """The complete rows of a CSV the run is still appending to (a half-written last line is left
    for the next read)."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        return []
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    return list(csv.DictReader(text.splitlines()))


class RunWatcher:
    """Places a run's ``metrics.csv`` and ``evals.csv`` rows on the command's clock.

    ``observe(now)`` reads both files; a row first seen at ``now`` (seconds since the command
    started) with the run's ``wall_time_s`` bounds the offset between the clocks from above: the
    smallest ``now - wall_time_s`` seen over all rows is the offset, good to one poll.
    """

    def __init__(self, run_dir: Path, target: float) -> None:
        self.run_dir = Path(run_dir)
        self.target = float(target)
        self.offset: float | None = None
        self.metrics: list[dict[str, str]] = []
        self.evals: list[dict[str, str]] = []

    def observe(self, now: float) -> None:
        metrics = _read_rows(self.run_dir / "metrics.csv")
        evals = _read_rows(self.run_dir / "evals.csv")
        for row in metrics[len(self.metrics) :] + evals[len(self.evals) :]:
            gap = now - float(row["wall_time_s"])
            self.offset = gap if self.offset is None else min(self.offset, gap)
        self.metrics, self.evals = metrics, evals

    def reached(self) -> dict[str, str] | None:
        """The first evaluation whose mean reward is at or above the target."""
        return next((row for row in self.evals if float(row["mean_reward"]) >= self.target), None)

    def figures(self) -> dict[str, Any]:
        """Seconds on the command's clock (None where not seen)."""
        off = self.offset

        def at(row: dict[str, str] | None) -> float | None:
            return None if row is None or off is None else round(off + float(row["wall_time_s"]), 3)

        updated = next((r for r in self.metrics if int(float(r["learner_updates"] or 0)) > 0), None)
        hit = self.reached()
        return {
            "ray_up_s": None if off is None else round(off, 3),
            "first_row_s": at(self.metrics[0] if self.metrics else None),
            "first_update_s": at(updated),  # the first metrics row that shows an update (log_interval apart)
            "evals": [
                {
                    "s": at(r),
                    "env_steps": int(r["env_steps"]),
                    "learner_updates": int(r["learner_updates"]),
                    "mean_reward": float(r["mean_reward"]),
                }
                for r in self.evals
            ],
            "target_s": at(hit),
            "target_env_steps": None if hit is None else int(hit["env_steps"]),
            "target_learner_updates": None if hit is None else int(hit["learner_updates"]),
        }


def train_command(args: Any, run_dir: Path) -> list[str]:
    return [
        sys.executable, "-m", "apex_pong.cli", "train",
        "--algo", args.algo, "--num-actors", str(args.num_actors), "--obs", args.obs,
        "--env-steps", str(args.env_steps), "--eval-interval", str(args.eval_interval),
        "--seed", str(args.seed), "--run-dir", str(run_dir),
        "--metrics-port", "0", "--no-progress", "--json",
        *args.train_args,
    ]  # fmt: skip


def time_one_run(args: Any, run_dir: Path) -> dict[str, Any]:
    """Start the command, watch it until the target or its end, stop it with SIGINT."""
    watcher = RunWatcher(run_dir, args.target)
    cmd = train_command(args, run_dir)
    # The command's output goes to files, not pipes: nothing reads a pipe while the run goes
    # on, and a full one (64 KiB of warnings) would stop the run mid-write.
    with tempfile.TemporaryFile("w+") as out_file, tempfile.TemporaryFile("w+") as err_file:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out_file, stderr=err_file, text=True)
        stopped_at: float | None = None
        while proc.poll() is None:
            now = time.perf_counter() - t0
            watcher.observe(now)
            if stopped_at is None and (watcher.reached() is not None or now > args.timeout):
                proc.send_signal(signal.SIGINT)  # the run ends as after Ctrl-C: flushed, checkpointed
                stopped_at = now
            if stopped_at is not None and now - stopped_at > 180:
                proc.kill()
            time.sleep(POLL_S)
        watcher.observe(time.perf_counter() - t0)
        out_file.seek(0)
        err_file.seek(0)
        out, err = out_file.read(), err_file.read()
    if proc.returncode not in (0, 130) or watcher.offset is None:
        raise CommandFailed("the training command", proc.returncode, err)
    summary: Any = None
    with contextlib.suppress(ValueError, IndexError):
        summary = json.loads(out.strip().splitlines()[-1])
    summary = summary if isinstance(summary, dict) else {}
    learner = summary.get("learner") or {}
    return {
        **watcher.figures(),
        "stopped_at_s": None if stopped_at is None else round(stopped_at, 3),
        "exit_status": proc.returncode,
        "interrupted": summary.get("interrupted"),
        "env_steps": summary.get("env_steps"),
        "learner_busy_fraction": learner.get("busy_fraction"),
        "learner_fill_seconds": learner.get("fill_seconds"),
    }


def measure_floor() -> dict[str, float]:
    """The same machine's floor: a bare torch import, and a fresh Python that starts the same
    local Ray and one actor that imports torch (seconds from its spawn to that actor's answer)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import torch"], check=True)
    import_torch = time.perf_counter() - t0
    spawned = time.time()
    proc = subprocess.run([sys.executable, "-c", FLOOR_CODE], capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        raise CommandFailed("the floor's Ray start", proc.returncode, proc.stderr)
    ray_up, actor_ready = (float(v) for v in proc.stdout.split()[-2:])
    return {
        "import_torch_s": round(import_torch, 3),
        "ray_up_s": round(ray_up, 3),  # in the fresh Python, from its first line (imports included)
        "floor_s": round(actor_ready - spawned, 3),  # the spawn included
    }


def _check(args: Any) -> str | None:
    if args.rounds < 1:
        return f"rounds={args.rounds} is out of range; allowed: >= 1"
    if args.env_steps < 1:
        return f"env_steps={args.env_steps} is out of range; allowed: >= 1"
    if args.eval_interval < 1:
        return f"eval_interval={args.eval_interval} is out of range; allowed: >= 1 (evaluations time it)"
    if args.num_actors < 1:
        return f"num_actors={args.num_actors} is out of range; allowed: >= 1 (an Ape-X run on Ray)"
    if not -20.0 <= args.target <= 20.0:
        return f"target={args.target} is out of range; allowed: -20 to 20 (a game's reward)"
    if args.timeout <= 0:
        return f"timeout={args.timeout} is out of range; allowed: > 0 seconds"
    if args.keep:  # each round trains into a run directory of its own, which must be new
        base = Path(args.keep)
        if base.exists() and not base.is_dir():
            return f"--keep={args.keep!r} is a file; allowed: a folder"
        for i in range(args.rounds):
            run_dir = base / f"round-{i}-seed-{args.seed + i}"
            if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
                return (
                    f"--keep={args.keep!r}: {str(run_dir)!r} already holds files; allowed: a --keep "
                    "folder without this bench's run directories (remove them or pick another)"
                )
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """``apex-pong bench startup``: seconds to a greedy target, beside this machine's floor."""
    parser = OneLineParser(prog="apex-pong bench startup", description=__doc__.splitlines()[0])
    parser.add_argument("--target", type=float, default=15.0, help="greedy mean reward to reach (default 15)")
    parser.add_argument("--algo", choices=("dqn", "noisy"), default="noisy")
    parser.add_argument("--num-actors", type=int, default=2)
    parser.add_argument("--obs", choices=("state", "pixels"), default="state")
    parser.add_argument("--env-steps", type=int, default=200_000, help="budget if the target never comes")
    parser.add_argument("--eval-interval", type=int, default=5_000, help="env steps between evaluations")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=1, help="runs one after another (seed, seed+1, ...)")
    parser.add_argument("--timeout", type=float, default=600.0, help="stop a run after this many seconds")
    parser.add_argument("--keep", metavar="DIR", default=None, help="keep the run directories under DIR")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("train_args", nargs="*", help="more `apex-pong train` arguments, after --")
    args = parser.parse_args(list(argv) if argv is not None else None)
    problem = _check(args)
    if problem:
        print(f"apex-pong bench startup: error: {problem}", file=sys.stderr)
        return 2
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="apex-bench-startup-"))
    rounds = []
    seed0 = args.seed
    try:
        floor = measure_floor()
        base.mkdir(parents=True, exist_ok=True)
        for i in range(args.rounds):
            args.seed = seed0 + i
            run_dir = base / f"round-{i}-seed-{args.seed}"
            rounds.append({"seed": args.seed, **time_one_run(args, run_dir)})
    except CommandFailed as exc:
        # A bad `apex-pong train` argument after -- is the bench's bad input (exit 2 there too).
        print(f"apex-pong bench startup: error: {exc}", file=sys.stderr)
        return 2 if exc.status == 2 else 1
    finally:
        args.seed = seed0
        if not args.keep:
            shutil.rmtree(base, ignore_errors=True)
    reached = [r["target_s"] for r in rounds if r["target_s"] is not None]
    result = {
        "bench": "startup",
        "command": " ".join(["apex-pong", *train_command(args, Path("<run>"))[3:]]),
        "target": args.target,
        "cpus": os.cpu_count(),
        "baseline": floor,
        "rounds": rounds,
        "reached": f"{len(reached)}/{len(rounds)}",
        "median_target_s": statistics.median(reached) if reached else None,
        "median_first_row_s": statistics.median(r["first_row_s"] for r in rounds),
        "median_own_startup_s": round(
            statistics.median(r["first_row_s"] for r in rounds) - floor["floor_s"], 3
        ),
    }
    if args.json:
        print(json.dumps(result))
    else:
        for r in rounds:
            print(
                f"seed {r['seed']}: Ray up {r['ray_up_s']} s, first metrics row {r['first_row_s']} s, "
                f"greedy >= {args.target:g} at {r['target_s']} s ({r['target_env_steps']} env steps)"
            )
        print(
            f"floor on this machine: import torch {floor['import_torch_s']} s, Ray and one torch actor "
            f"{floor['floor_s']} s; apex-pong's own start {result['median_own_startup_s']} s (median)"
        )
    return 0

"""Helpers of the fault tests: real training processes started with the CLI, found by pid.

Every test here starts ``python -m apex_pong.cli train ...`` as a child process (state
observations, small networks, short games), breaks something real (SIGKILL of a process found
through Ray or /proc, a stopped redis-server, a full disk) and checks the run directory, the
exit status and the processes left afterwards. Nothing relies on timing: every wait polls a
condition with a generous timeout.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[3]

# Small and quick: state observations, a 32x32 MLP, games to 3 points, no evaluation.
BASE_FLAGS = {
    "algo": "dqn",
    "obs": "state",
    "envs": 4,
    "hidden": "32,32",
    "points-to-win": 3,
    "learning-starts": 500,
    "replay-capacity": 20000,
    "batch-size": 32,
    "target-update-interval": 100,
    "eval-episodes": 0,
    "eval-interval": 0,
    "metrics-port": 0,
    "seed": 3,
}


def flags(**kw: object) -> list[str]:
    """``BASE_FLAGS`` updated with ``kw`` (underscores become dashes) as CLI arguments."""
    merged = dict(BASE_FLAGS)
    merged.update({k.replace("_", "-"): v for k, v in kw.items()})
    out = []
    for key, value in merged.items():
        if value is True:
            out.append(f"--{key}")
        elif value is False:
            out.append(f"--no-{key}")
        elif value is not None:
            out += [f"--{key}", str(value)]
    return out


def child_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(extra or {})
    return env


@dataclass
class Train:
    """One ``apex-pong train`` child process with its stdout and stderr in files."""

    proc: subprocess.Popen
    out: Path
    err: Path

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stderr(self) -> str:
        return self.err.read_text(errors="replace")

    def stdout(self) -> str:
        return self.out.read_text(errors="replace")

    def wait(self, timeout_s: float = 600) -> int:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(30)
            pytest.fail(f"the training run did not end within {timeout_s:.0f}s:\n{self.stderr()[-3000:]}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(60)


@pytest.fixture
def start_train(tmp_path: Path) -> Iterator[Callable[..., Train]]:
    """Factory: ``start_train(*cli_args, env=None)`` starts ``apex-pong train`` and returns it."""
    started: list[Train] = []

    def start(*args: str, env: dict[str, str] | None = None, **popen: object) -> Train:
        n = len(started)
        out, err = tmp_path / f"train-{n}.out", tmp_path / f"train-{n}.err"
        with out.open("wb") as fo, err.open("wb") as fe:
            proc = subprocess.Popen(
                [sys.executable, "-m", "apex_pong.cli", "train", *args, "--no-progress"],
                stdout=fo, stderr=fe, cwd=tmp_path, env=child_env(env), **popen,
            )  # fmt: skip
        train = Train(proc, out, err)
        started.append(train)
        return train

    yield start
    for train in started:
        train.kill()


# ---------------------------------------------------------------------- processes by pid
def _stat(pid: int) -> tuple[str, int, int] | None:
    """(state, ppid, start time in clock ticks) of a live process, None if gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rest = text[text.rindex(")") + 2 :].split()
    return rest[0], int(rest[1]), int(rest[19])


def process_tree(root: int) -> dict[int, int]:
    """``{pid: start time}`` of ``root`` and every descendant now running (from /proc)."""
    children: dict[int, list[int]] = {}
    starts: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        st = _stat(int(entry))
        if st is None:
            continue
        children.setdefault(st[1], []).append(int(entry))
        starts[int(entry)] = st[2]
    found: dict[int, int] = {}
    todo = [root]
    while todo:
        pid = todo.pop()
        if pid in starts and pid not in found:
            found[pid] = starts[pid]
            todo.extend(children.get(pid, ()))
    return found


def still_running(procs: dict[int, int]) -> list[str]:
    """The processes of ``procs`` (pid -> start time) still running (zombies count as gone)."""
    alive = []
    for pid, start in procs.items():
        st = _stat(pid)
        if st is not None and st[2] == start and st[0] not in ("Z", "X"):
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:120]
            except OSError:
                cmd = "?"
            alive.append(f"{pid} {cmd}")
    return alive


def wait_for(predicate: Callable[[], object], timeout_s: float, what: str, interval_s: float = 0.25) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    pytest.fail(f"timed out after {timeout_s:.0f}s waiting for {what}")


# ---------------------------------------------------------------------- run directory
def checkpoint_counters(run_dir: Path) -> dict | None:
    """The counters of the run's checkpoint, None while there is none (or it cannot be read)."""
    from apex_pong.run.rundir import load_checkpoint

    if not (run_dir / "checkpoint.pt").is_file():
        return None
    try:
        return dict(load_checkpoint(run_dir)["counters"])
    except ValueError:
        return None


def episode_rows(run_dir: Path) -> list[dict[str, str]]:
    path = run_dir / "episodes.csv"
    if not path.is_file():
        return []
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


class Helpers:
    flags = staticmethod(flags)
    child_env = staticmethod(child_env)
    process_tree = staticmethod(process_tree)
    still_running = staticmethod(still_running)
    wait_for = staticmethod(wait_for)
    checkpoint_counters = staticmethod(checkpoint_counters)
    episode_rows = staticmethod(episode_rows)


@pytest.fixture(scope="session")
def faults() -> type[Helpers]:
    """This folder's helpers (a test module cannot import a conftest by name reliably)."""
    return Helpers


# ---------------------------------------------------------------------- the run's local Ray
def ray_token_env() -> dict[str, str]:
    """Environment for a training run whose local Ray this test may join (a known token)."""
    import secrets

    return {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}


def gcs_address(trainer_pid: int) -> str | None:
    """The GCS address of the local Ray a trainer started, read from its raylet's command line."""
    for pid in process_tree(trainer_pid):
        try:
            args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if args and args[0].endswith(b"/raylet"):
            for arg in args:
                if arg.startswith(b"--gcs-address="):
                    return arg.split(b"=", 1)[1].decode()
    return None


def join_ray(trainer_pid: int, token_env: dict[str, str], timeout_s: float = 300) -> Any:
    """Connect this test process to a trainer's local Ray (as a second driver); returns ``ray``."""
    import ray

    from apex_pong.apex.session import _loopback_environment, refresh_ray_token

    address = wait_for(lambda: gcs_address(trainer_pid), timeout_s, "the trainer's local Ray")
    os.environ.update(token_env)
    refresh_ray_token()  # Ray caches the token it read first: read this one
    _loopback_environment()
    if ray.is_initialized():
        ray.shutdown()
    ray.init(address=address, log_to_driver=False, logging_level="ERROR")
    return ray


def run_actor(ray: Any, run_name: str, role: str, timeout_s: float = 300) -> Any:
    """The handle of the run's Ray actor ``role`` (``actor-1``, ``replay-0``, ``learner``)."""
    name = f"apex-pong/{run_name}/{role}"

    def find():
        for entry in ray.util.list_named_actors(all_namespaces=True):
            if entry["name"] == name:
                return ray.get_actor(name, namespace=entry["namespace"])
        return None

    return wait_for(find, timeout_s, f"Ray actor {name}")


def scrape(port: int) -> dict[tuple[str, str | None], float]:
    """Prometheus text of 127.0.0.1:port -> {(metric name, actor label or None): value}."""
    import re
    import urllib.request

    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as resp:
        text = resp.read().decode()
    out = {}
    for line in text.splitlines():
        m = re.match(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{[^}]*\})? (\S+)$", line)
        if m:
            actor = re.search(r'actor="([^"]*)"', m.group(2) or "")
            out[(m.group(1), actor.group(1) if actor else None)] = float(m.group(3))
    return out


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


Helpers.ray_token_env = staticmethod(ray_token_env)
Helpers.join_ray = staticmethod(join_ray)
Helpers.run_actor = staticmethod(run_actor)
Helpers.scrape = staticmethod(scrape)
Helpers.free_port = staticmethod(free_port)

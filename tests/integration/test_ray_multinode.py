"""A two-node Ray cluster on this machine, started with the entrypoint scripts compose runs.

Ray 2.60 refuses a multi-node cluster on 127.0.0.1 (loopback is a one-node setting), so each
node is a test host of its own: a network namespace of this test (``ip netns``) joined to the
other by one veth pair with private addresses; the driver runs in the head's namespace. Nothing
listens outside those namespaces and no traffic leaves them. One token for both nodes.

Checked: joining with a wrong token is refused before anything is written (exit 2, one line);
``apex-pong train --ray-address HEAD --num-actors 4`` places actors on both nodes and
``summary.json`` names each actor's node; killing every process of the worker node mid-run
leaves a run that finishes, the worker's actors restarted on the head and counted.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
ENTRY = ROOT / "deploy" / "entrypoints"


def _sh(*cmd: str) -> None:
    subprocess.run(list(cmd), check=True, capture_output=True, timeout=30)


def _kill_namespace(ns: str) -> None:
    pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, ValueError):
            os.kill(int(pid), signal.SIGKILL)


@pytest.fixture
def two_hosts(tmp_path):
    """Namespaces ``head`` (10.213.N.1) and ``worker`` (10.213.N.2) joined by a veth pair."""
    if os.geteuid() != 0 or shutil.which("ip") is None or shutil.which("nsenter") is None:
        pytest.skip("needs root, ip (iproute2) and nsenter (util-linux)")
    tag = secrets.token_hex(3)
    net = 16 + secrets.randbelow(200)
    hosts = {"head": (f"apxh-{tag}", f"10.213.{net}.1"), "worker": (f"apxw-{tag}", f"10.213.{net}.2")}
    temp = Path(f"/tmp/apx-{tag}")  # short: Ray's Unix socket paths are limited
    temp.mkdir()
    try:
        for ns, _ in hosts.values():
            _sh("ip", "netns", "add", ns)
            _sh("ip", "-n", ns, "link", "set", "lo", "up")
        _sh("ip", "link", "add", f"vh{tag}", "type", "veth", "peer", "name", f"vw{tag}")
        for (ns, ip), dev in zip(hosts.values(), (f"vh{tag}", f"vw{tag}")):
            _sh("ip", "link", "set", dev, "netns", ns)
            _sh("ip", "-n", ns, "addr", "add", f"{ip}/30", "dev", dev)
            _sh("ip", "-n", ns, "link", "set", dev, "up")
        yield hosts, temp
    finally:
        for ns, _ in hosts.values():
            _kill_namespace(ns)
        time.sleep(1)
        for ns, _ in hosts.values():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        shutil.rmtree(temp, ignore_errors=True)


# Ray's GCS settings (read from RAY_<name> when the head starts) for how soon a node that stopped
# answering is declared dead: a check every 0.5 s, 0.5 s to answer, dead after 3 misses.
FAST_NODE_DEATH = {
    "RAY_health_check_period_ms": "500",
    "RAY_health_check_timeout_ms": "500",
    "RAY_health_check_failure_threshold": "3",
}


def _env(token: str, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_", "APEX_"))}
    env.update(
        PATH=f"{Path(sys.executable).parent}:{env.get('PATH', '/usr/bin:/bin')}",
        PYTHONPATH=str(ROOT),
        RAY_AUTH_MODE="token",
        RAY_AUTH_TOKEN=token,
        **extra,
    )
    return env


def _in(ns: str, cmd: list[str], env: dict, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        ["nsenter", f"--net=/var/run/netns/{ns}", *cmd], env=env, start_new_session=True, **kw
    )


def test_two_nodes_one_token_and_a_lost_worker_costs_no_run(two_hosts, tmp_path):
    hosts, temp = two_hosts
    (head_ns, head_ip), (worker_ns, worker_ip) = hosts["head"], hosts["worker"]
    token = secrets.token_hex(32)
    address = f"{head_ip}:6379"
    logs = tmp_path / "logs"
    logs.mkdir()
    # The GCS declares a silent node dead after about 1.5 s here (its default is 5 missed checks
    # 3 s apart): the killed worker's actors then restart while most of the run is still to play,
    # so each plays chunks on the head (at the default, the head's actors finished the run first
    # on a fast day and a restarted actor never played again).
    head_env = _env(token, APEX_TRAIN="0", RAY_NODE_IP=head_ip, RAY_TEMP_DIR=str(temp / "h"),
                    RAY_NUM_CPUS="4", RAY_HEAD_ARGS="--include-dashboard=false",
                    **FAST_NODE_DEATH)  # fmt: skip
    _in(
        head_ns,
        [str(ENTRY / "ray-head.sh")],
        head_env,
        stdout=(logs / "head.log").open("wb"),
        stderr=subprocess.STDOUT,
    )
    worker_env = _env(token, RAY_HEAD_ADDRESS=address, RAY_NODE_IP=worker_ip, RAY_TEMP_DIR=str(temp / "w"),
                      RAY_NUM_CPUS="2")  # fmt: skip
    _in(worker_ns, [str(ENTRY / "ray-worker.sh")], worker_env, stdout=(logs / "worker.log").open("wb"),
        stderr=subprocess.STDOUT)  # fmt: skip
    driver = _env(token)
    wait = _in(head_ns, [sys.executable, "-m", "apex_pong.apex.session", "wait-nodes", address, "2",
                         "--timeout", "240"], driver, stderr=subprocess.PIPE, text=True)  # fmt: skip
    assert wait.wait(300) == 0, wait.stderr.read() + (logs / "worker.log").read_text()[-3000:]
    assert (temp / "w").is_dir() and any((temp / "w").glob("session_*")), "the worker has its own temp dir"

    train = [sys.executable, "-m", "apex_pong.cli", "train", "--ray-address", address]
    # A wrong token: refused with one line before anything is written.
    refused_dir = tmp_path / "refused"
    bad = _in(head_ns, [*train, "--num-actors", "4", "--run-dir", str(refused_dir)],
              _env("0" * 64), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    _out, err = bad.communicate(timeout=180)
    assert bad.returncode == 2, err
    assert len(err.strip().splitlines()) == 1 and "refused this process's token" in err, err
    assert not refused_dir.exists()

    run_dir = tmp_path / "run"
    cmd = [*train, "--num-actors", "4", "--actor-cpus", "0.75", "--obs", "state", "--env-steps", "60000",
           "--points-to-win", "3", "--hidden", "64,64", "--learning-starts", "500",
           "--replay-capacity", "30000", "--eval-episodes", "1", "--checkpoint-interval", "20000",
           "--run-dir", str(run_dir), "--no-progress"]  # fmt: skip
    proc = _in(
        head_ns, cmd, driver, stdout=subprocess.PIPE, stderr=(logs / "train.log").open("wb"), text=True
    )

    # Once every actor has finished games (so each played chunks somewhere), the worker dies.
    deadline = time.monotonic() + 400
    while True:
        assert proc.poll() is None, (logs / "train.log").read_text()[-3000:]
        assert time.monotonic() < deadline, "the actors did not all play within 400 s"
        try:
            with (run_dir / "episodes.csv").open() as f:
                actors = {row["actor"] for row in csv.DictReader(f)}
        except (OSError, KeyError):
            actors = set()
        if len(actors) == 4:
            break
        time.sleep(1)
    killed_at = time.monotonic()
    _kill_namespace(worker_ns)
    proc.communicate(timeout=600)
    assert proc.returncode == 0, (logs / "train.log").read_text()[-4000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["error"] is None and summary["env_steps"] >= 60000
    actors = summary["actors"]
    on_worker = [i for i, a in actors.items() if any(n.startswith(worker_ip + "/") for n in a["nodes"])]
    on_head = [i for i, a in actors.items() if any(n.startswith(head_ip + "/") for n in a["nodes"])]
    assert on_worker and on_head, actors  # placed on both nodes
    for i in on_worker:
        assert actors[i]["node"].startswith(head_ip + "/"), (i, actors[i])  # restarted on the head
        assert actors[i]["restarts"] >= 1
    assert summary["actor_restarts"] >= len(on_worker)
    assert summary["learner_node"]["address"] == head_ip and summary["learner_node"]["torch_threads"] >= 1
    took = time.monotonic() - killed_at
    print(f"multi-node: the run ended {took:.0f}s after the worker was killed; actors on the worker "
          f"{on_worker}, restarts {summary['actor_restarts']}", file=sys.stderr)  # fmt: skip

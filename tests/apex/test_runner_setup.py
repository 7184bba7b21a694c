"""Runner setup without a Ray runtime: address checks and loopback settings."""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
import threading
import time

import pytest

from apex_pong.apex.placement import learner_gpus, learner_threads
from apex_pong.apex.session import (
    LOOPBACK_ENV,
    check_ray_address,
    speaks_grpc,
    split_address,
    version_mismatches,
)
from apex_pong.config import TrainConfig


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unset_address_is_fine():
    check_ray_address(TrainConfig())


def test_unreachable_address_names_it():
    address = f"127.0.0.1:{_closed_port()}"
    with pytest.raises(ValueError, match=rf"ray_address='{address}' is unreachable") as info:
        check_ray_address(dataclasses.replace(TrainConfig(), ray_address=address))
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("address", ["nohost", "127.0.0.1:", "127.0.0.1:99999", ":6379"])
def test_malformed_address(address):
    with pytest.raises(ValueError, match="is invalid; allowed: HOST:PORT"):
        split_address(address)


def _listener(reply: bytes | None):
    """A TCP server on 127.0.0.1 that answers each connection with ``reply`` (None: silence)."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()

    def serve():
        while True:
            try:
                conn, _ = server.accept()
            except OSError:
                return
            with conn:
                conn.recv(64)
                if reply is not None:
                    conn.sendall(reply)
                    time.sleep(0.2)

    threading.Thread(target=serve, daemon=True).start()
    return server


def test_an_open_port_that_is_not_ray_is_refused():
    """Before: any listening port passed the check, and Ray's client then waited ~40 s."""
    with _listener(None) as server:
        port = server.getsockname()[1]
        address = f"127.0.0.1:{port}"
        t0 = time.monotonic()
        with pytest.raises(ValueError, match=rf"ray_address='{address}' answers but is not a Ray head"):
            check_ray_address(dataclasses.replace(TrainConfig(), ray_address=address), timeout_s=1.0)
        assert time.monotonic() - t0 < 15


def test_http_server_is_not_grpc():
    with _listener(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n") as server:
        assert not speaks_grpc("127.0.0.1", server.getsockname()[1], timeout_s=1.0)


def test_a_real_grpc_server_is_recognised():
    from concurrent import futures

    import grpc

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=1))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        assert speaks_grpc("127.0.0.1", port, timeout_s=5.0)
    finally:
        server.stop(None)


def test_the_runner_starts_ray_through_the_session():
    from apex_pong.apex import runner, session

    assert runner.start_ray is session.start_ray and runner.stop_ray is session.stop_ray


def test_version_mismatches_name_the_node_and_what_differs():
    here = {"apex-pong": "0.1.0", "ray": "2.61.0", "python": "3.11.7"}
    nodes = {
        "10.0.0.2 (id aaa)": dict(here),
        "10.0.0.3 (id bbb)": {**here, "apex-pong": "0.0.9"},
        "10.0.0.4 (id ccc)": {**here, "python": "3.11.2", "ray": "2.60.0"},
    }
    found = version_mismatches(here, nodes)
    assert found == [
        "node 10.0.0.3 (id bbb) runs apex-pong 0.0.9 (here 0.1.0)",
        "node 10.0.0.4 (id ccc) runs ray 2.60.0 (here 2.61.0), python 3.11.2 (here 3.11.7)",
    ]
    assert version_mismatches(here, {"n": dict(here)}) == []


@pytest.mark.parametrize(
    ("torch_threads", "node_cpus", "actors", "actor_cpus", "expected"),
    [
        (0, 8, 2, 1.0, 6),  # one node, actors here: the cores the actors leave
        (0, 8, 20, 0.35, 1),  # more actors than cores: at least one thread
        (0, 1, 4, 1.0, 1),  # a head with one CPU, actors elsewhere
        (0, 16, 4, 1.0, 12),
        (0, 4, 8, 0.5, 1),
        (3, 16, 4, 1.0, 3),  # set explicitly
    ],
)
def test_learner_threads_come_from_its_node(torch_threads, node_cpus, actors, actor_cpus, expected):
    assert learner_threads(torch_threads, node_cpus, actors, actor_cpus) == expected
    assert learner_threads(torch_threads, node_cpus, actors, actor_cpus, "state") == expected


@pytest.mark.parametrize(
    ("torch_threads", "node_cpus", "actors", "actor_cpus", "expected"),
    [
        (0, 2, 2, 0.5, 2),  # the 2-core machine: the CNN learner takes both cores beside the actors
        (0, 8, 4, 1.0, 8),
        (0, 1, 4, 1.0, 1),
        (3, 16, 4, 1.0, 3),  # set explicitly
    ],
)
def test_a_pixel_learner_takes_every_cpu_of_its_node(torch_threads, node_cpus, actors, actor_cpus, expected):
    assert learner_threads(torch_threads, node_cpus, actors, actor_cpus, "pixels") == expected


@pytest.mark.parametrize(
    ("device", "node_gpus", "expected"),
    [
        ("auto", 0.0, 0.0),  # no GPU on the learner's node: the CPU
        ("auto", 1.0, 1.0),  # one: ask Ray for it, so that it is given (and counted) to the learner
        ("auto", 4.0, 1.0),  # several: the learner takes one
        ("auto", 0.5, 0.5),  # a declared fraction of one: that fraction
        ("cuda", 2.0, 1.0),
        ("cuda:1", 1.0, 1.0),
        ("cpu", 2.0, 0.0),  # the CPU asked for: no GPU taken from the others
    ],
)
def test_the_learner_asks_ray_for_a_gpu_when_its_device_may_use_one(device, node_gpus, expected):
    assert learner_gpus(device, node_gpus) == expected
    assert learner_gpus(device, node_gpus, free_gpus=node_gpus) == expected


@pytest.mark.parametrize("device", ["auto", "cuda"])
def test_a_gpu_another_learner_holds_is_not_asked_for(device):
    """A second run on a cluster whose one GPU another run's learner holds: asking for it would
    leave this learner pending; it asks for none (and shares the card if it can see it)."""
    assert learner_gpus(device, 1.0, free_gpus=0.0) == 0.0
    assert learner_gpus(device, 2.0, free_gpus=0.25) == 0.25


@pytest.mark.parametrize("device", ["cuda", "cuda:0"])
def test_cuda_without_a_gpu_on_the_learners_node_is_a_clear_error(device):
    with pytest.raises(ValueError, match=rf"device='{device}'.*no GPU.*allowed: auto, cpu"):
        learner_gpus(device, 0.0)


def test_loopback_setting_is_the_documented_one():
    assert LOOPBACK_ENV == {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}


def test_local_ray_temp_dir_comes_from_the_environment(monkeypatch, tmp_path):
    """APEX_PONG_RAY_TEMP_DIR keeps two local runs' Rays apart; a relative or too long path is a
    ValueError naming the variable and what is allowed."""
    import os

    from apex_pong.apex.session import ray_temp_dir

    monkeypatch.delenv("APEX_PONG_RAY_TEMP_DIR", raising=False)
    assert ray_temp_dir() == f"/tmp/apex-ray-{os.getuid()}"
    monkeypatch.setenv("APEX_PONG_RAY_TEMP_DIR", "/tmp/apex-ray-second")
    assert ray_temp_dir() == "/tmp/apex-ray-second"
    for bad in ("relative/dir", "/tmp/" + "x" * 60):
        monkeypatch.setenv("APEX_PONG_RAY_TEMP_DIR", bad)
        with pytest.raises(ValueError, match=r"APEX_PONG_RAY_TEMP_DIR=.*allowed: an absolute path of"):
            ray_temp_dir()


def test_cli_refuses_a_bad_ray_temp_dir_with_one_line_and_writes_nothing(tmp_path, capsys, monkeypatch):
    from apex_pong.cli import main

    monkeypatch.setenv("APEX_PONG_RAY_TEMP_DIR", "relative/dir")
    run_dir = tmp_path / "run"
    argv = ["train", "--num-actors", "1", "--env-steps", "100", "--run-dir", str(run_dir)]
    code = main([*argv, "--metrics-port", "0"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "APEX_PONG_RAY_TEMP_DIR='relative/dir' is invalid" in err[0], err
    assert not run_dir.exists()


# What Ray 2.x says when an actor's __init__ raised (ray.exceptions.ActorDiedError, as printed).
_CREATION_ERROR = (
    "The actor died because of an error raised in its creation task, "
    "\x1b[36mray::apex-pong/compose-test/{name}:{cls}.__init__()\x1b[39m (pid=708, ip=172.18.0.3, "
    "actor_id=d6501bc8c95c114e9f4299be01000000, repr=<apex_pong.apex.learner.{cls} object at 0x7f07>)\n"
    "           ^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^\n"
    '  File "/app/apex_pong/apex/learner.py", line 99, in __init__\n'
    "ValueError: torch_threads=3 is out of range; allowed: 1-2\n"
)


@pytest.mark.parametrize(
    ("name", "cls", "who"),
    [("learner", "ApexLearner", "the learner"), ("replay-0", "ReplayShardActor", "a replay shard")],
)
def test_a_learner_or_shard_that_did_not_start_says_which_and_why(name, cls, who):
    """The run's one error line names the actor and the error its __init__ raised, not only
    Ray's header (what a failed `cluster up` printed before: no cause at all)."""
    from apex_pong.apex.supervision import start_failure

    line = start_failure(RuntimeError(_CREATION_ERROR.format(name=name, cls=cls)))
    assert line == f"{who} did not start: ValueError: torch_threads=3 is out of range; allowed: 1-2"
    assert start_failure(TimeoutError("Get timed out: some object(s) not ready.")) == (
        "the learner or a replay shard did not start: Get timed out: some object(s) not ready."
    )


_EVALUATOR = """
import json, os, sys
import torch
from apex_pong.agents import Policy
from apex_pong.apex.evaluator import EvaluatorCore
from apex_pong.config import TrainConfig

cpus = json.loads(sys.argv[1])
torch.set_num_threads(2)
before = os.getpriority(os.PRIO_PROCESS, 0)
core = EvaluatorCore(TrainConfig(eval_episodes=2, max_episode_steps=50), (6,), 3, seed=10_000, cpus=cpus)
weights = Policy((6,), 3, noisy=False, dueling=True, hidden=(256, 256)).get_weights()
result = core.evaluate(weights, 7, env_steps=1000, learner_updates=7)
again = core.evaluate(weights, 7, env_steps=2000, learner_updates=7)
print(json.dumps({"result": result, "again": again, "placement": core.placement(), "before": before}))
"""


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="Linux CPU affinity")
def test_the_evaluator_plays_on_one_thread_off_the_learners_cpus_at_a_lower_priority():
    """The evaluator's process: one torch thread (a forward on several threads beside busy
    cores waited on busy siblings, 30x slower), the actors' CPUs on a pinned local run, niced
    below the replay shard; its result names the snapshot's counts; same seed every time."""
    from apex_pong.apex.evaluator import EVAL_NICE

    cpus = sorted(os.sched_getaffinity(0))
    others = cpus[:-1] or cpus
    out = subprocess.run(
        [sys.executable, "-c", _EVALUATOR, json.dumps(others)], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]
    seen = json.loads(out.stdout.strip().splitlines()[-1])
    result, placement = seen["result"], seen["placement"]
    assert (result["env_steps"], result["learner_updates"], result["weights_version"]) == (1000, 7, 7)
    assert result["episodes"] == 2 and len(result["rewards"]) == 2
    assert seen["again"]["rewards"] == result["rewards"]  # one seed for every evaluation of a run
    assert placement["torch_threads"] == 1
    assert placement["cpus"] == others
    assert placement["nice"] == min(19, seen["before"] + EVAL_NICE)

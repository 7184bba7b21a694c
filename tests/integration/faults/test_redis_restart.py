"""Redis stopped in the middle of a run and started again (a real redis-server, same port).

The run warns once, counts every failed write in ``apex_store_errors_total``, keeps going with
its run directory, keeps the episodes finished meanwhile and, once Redis answers again, sends
them and every later one to the stream (the restarted server had no persistence: it is empty).
"""

from __future__ import annotations

import signal
import socket
import subprocess
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

redis = pytest.importorskip("redis")


def _start_redis(binary: str, port: int, workdir: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [binary, "--bind", "127.0.0.1", "--port", str(port), "--save", "", "--appendonly", "no",
         "--dir", str(workdir), "--protected-mode", "yes"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip

    def pong() -> bool:
        if proc.poll() is not None:
            pytest.fail(f"redis-server exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1) as conn:
                conn.sendall(b"PING\r\n")
                return conn.recv(16).startswith(b"+PONG")
        except OSError:
            return False

    deadline_s = 30
    import time

    end = time.monotonic() + deadline_s
    while not pong():
        if time.monotonic() > end:
            pytest.fail("redis-server did not answer PING")
        time.sleep(0.1)
    return proc


def test_redis_restart_mid_run(start_train, faults, services, tmp_path: Path):
    binary = services.require_binary("redis-server")
    port, metrics_port = faults.free_port(), faults.free_port()
    server = _start_redis(binary, port, tmp_path)
    run_dir = tmp_path / "run"
    url = f"redis://127.0.0.1:{port}/0"
    train = start_train(
        *faults.flags(num_actors=0, env_steps=10_000_000, checkpoint_interval=100_000,
                      redis_url=url, metrics_port=metrics_port, run_dir=run_dir)
    )  # fmt: skip
    client = redis.Redis(host="127.0.0.1", port=port, socket_timeout=5)
    key = f"apex-pong:{run_dir.name}:episodes"

    def running():
        if train.proc.poll() is not None:
            pytest.fail(f"the run ended early:\n{train.stderr()[-3000:]}")

    try:
        faults.wait_for(lambda: running() or client.xlen(key) >= 2, 300, "episodes in the stream")
        server.kill()  # Redis goes away without a word
        server.wait(30)
        at_stop = len(faults.episode_rows(run_dir))
        faults.wait_for(lambda: running() or "warning: Redis" in train.stderr(), 300, "the warning")
        faults.wait_for(lambda: running() or len(faults.episode_rows(run_dir)) >= at_stop + 3, 300,
                        "episodes during the outage")  # fmt: skip
        outage_last = len(faults.episode_rows(run_dir))
        errors = faults.scrape(metrics_port)[("apex_store_errors_total", None)]
        assert errors >= 1
        server = _start_redis(binary, port, tmp_path)  # empty: no persistence

        def numbers() -> list[int]:
            import msgpack

            return [msgpack.unpackb(f[b"episode"]) for _, f in client.xrange(key)]

        faults.wait_for(lambda: running() or any(n > outage_last for n in numbers()), 300,
                        "episodes after the restart in the stream")  # fmt: skip
        train.proc.send_signal(signal.SIGINT)
        assert train.wait() == 130, train.stderr()[-3000:]  # stopped by Ctrl-C
        got = numbers()
        # The restarted (empty) server has every episode from the first one it missed on, in order.
        assert got == list(range(got[0], got[-1] + 1)) and got[0] <= at_stop + 1
        assert got[-1] == len(faults.episode_rows(run_dir))
        err = train.stderr()
        assert err.count("warning: Redis") == 1, err
        assert "Traceback" not in err
    finally:
        client.close()
        if server.poll() is None:
            server.terminate()
            server.wait(30)

"""Fixtures that start real services on 127.0.0.1, on ephemeral ports, in a tmp dir.

- `start_prometheus`: a factory; ``start_prometheus(config_text)`` runs the ``prometheus`` binary
  from PATH with that config and a tmp TSDB and returns a `Service` once ``/-/ready`` answers.
- `redis_url`: a private ``redis-server`` (no persistence) for one test; yields its URL.
- `metrics_source`: the run whose exporter Prometheus scrapes in test_prometheus.py: a real
  distributed noisy-net training run (`apex-pong train`, two Ray actors) kept going for the module.

A missing binary skips with the reason; under APEX_PONG_STRICT=1 (CI) a skip is a failure.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

LOOPBACK = "127.0.0.1"


def free_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def require_binary(name: str) -> str:
    """Path of `name` on PATH, or skip the test saying how to install it."""
    path = shutil.which(name)
    if path is None:
        pytest.skip(f"'{name}' is not on PATH: apt-get install -y {_PACKAGES.get(name, name)}")
    return path


_PACKAGES = {
    "prometheus": "prometheus",
    "promtool": "prometheus",
    "redis-server": "redis-server",
    "ss": "iproute2",
}


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str, interval_s: float = 0.2) -> None:
    """Poll `predicate` until it is true; fail the test naming `what` after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if predicate():
                return
        except (OSError, urllib.error.URLError, ValueError):
            pass
        time.sleep(interval_s)
    pytest.fail(f"timed out after {timeout_s:.0f}s waiting for {what}")


def listening_addresses(pid: int | None = None, port: int | None = None) -> list[str]:
    """Local addresses (``host:port``) of TCP listeners, of one process and/or one port (``ss``)."""
    require_binary("ss")
    out = subprocess.run(["ss", "-Hltnp"], capture_output=True, text=True, check=True).stdout
    found = []
    for line in out.splitlines():
        cols = line.split()
        if len(cols) < 4:
            continue
        local = cols[3]
        if port is not None and not local.endswith(f":{port}"):
            continue
        if pid is not None and f"pid={pid}," not in line:
            continue
        found.append(local)
    return found


class Helpers:
    """The module's helpers, handed to tests as the `services` fixture (a test module cannot
    import this conftest by name reliably: tests/conftest.py has the same module name)."""

    free_port = staticmethod(free_port)
    require_binary = staticmethod(require_binary)
    wait_until = staticmethod(wait_until)
    listening_addresses = staticmethod(listening_addresses)


@pytest.fixture(scope="session")
def services() -> type[Helpers]:
    """`free_port`, `require_binary`, `wait_until`, `listening_addresses`."""
    return Helpers


@dataclass
class Service:
    """A server process this test session started."""

    name: str
    proc: subprocess.Popen
    port: int
    workdir: Path
    log: Path

    @property
    def url(self) -> str:
        return f"http://{LOOPBACK}:{self.port}"

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)

    def log_tail(self, n: int = 30) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


@pytest.fixture(scope="module")
def start_prometheus(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Callable[[str], Service]]:
    """Factory: start Prometheus with a config text on 127.0.0.1:<ephemeral>, tmp TSDB.

    Module-scoped, like `metrics_source`: one Prometheus and one run serve a test module.
    """
    binary = require_binary("prometheus")
    started: list[Service] = []

    def start(config_text: str) -> Service:
        workdir = tmp_path_factory.mktemp(f"prometheus-{len(started)}")
        (workdir / "data").mkdir()
        config = workdir / "prometheus.yml"
        config.write_text(config_text)
        port = free_port()
        log = workdir / "prometheus.log"
        with log.open("wb") as log_file:
            proc = subprocess.Popen(
                [
                    binary,
                    f"--config.file={config}",
                    f"--storage.tsdb.path={workdir / 'data'}",
                    f"--web.listen-address={LOOPBACK}:{port}",
                    "--storage.tsdb.retention.time=1h",
                ],
                stdout=log_file,
                stderr=subprocess.STDOUT,
                cwd=workdir,
            )
        service = Service("prometheus", proc, port, workdir, log)
        started.append(service)

        def ready() -> bool:
            if proc.poll() is not None:
                pytest.fail(f"prometheus exited with {proc.returncode}:\n{service.log_tail()}")
            with urllib.request.urlopen(f"{service.url}/-/ready", timeout=2) as resp:
                return resp.status == 200

        wait_until(ready, 30, "prometheus /-/ready")
        return service

    yield start
    for service in started:
        service.stop()


@pytest.fixture
def redis_server(tmp_path: Path) -> Iterator[Service]:
    """A private redis-server on 127.0.0.1:<ephemeral>, no persistence, data dir in tmp."""
    binary = require_binary("redis-server")
    workdir = tmp_path / "redis"
    workdir.mkdir()
    port = free_port()
    log = workdir / "redis.log"
    with log.open("wb") as log_file:
        proc = subprocess.Popen(
            [
                binary,
                "--bind",
                LOOPBACK,
                "--port",
                str(port),
                "--save",
                "",
                "--appendonly",
                "no",
                "--dir",
                str(workdir),
                "--daemonize",
                "no",
                "--protected-mode",
                "yes",
            ],
            stdout=log_file,
            stderr=subprocess.STDOUT,
        )
    service = Service("redis-server", proc, port, workdir, log)

    def pong() -> bool:
        if proc.poll() is not None:
            pytest.fail(f"redis-server exited with {proc.returncode}:\n{service.log_tail()}")
        with socket.create_connection((LOOPBACK, port), timeout=1) as conn:
            conn.sendall(b"PING\r\n")
            return conn.recv(16).startswith(b"+PONG")

    wait_until(pong, 15, "redis-server PING")
    yield service
    service.stop()


@pytest.fixture
def redis_url(redis_server: Service) -> str:
    """``redis://127.0.0.1:<port>/0`` of a redis-server started for this test."""
    return f"redis://{LOOPBACK}:{redis_server.port}/0"


# ---------------------------------------------------------------------- the scraped run


@dataclass(frozen=True)
class MetricsSource:
    """What Prometheus scrapes: ``host:port`` of a /metrics endpoint and the run it reports.

    `not_applicable`: metric names this run legitimately never sets (their panels may hold
    only NaN), e.g. noisy sigma in a DQN run or weight pulls in a sequential run.
    `pid`: the process serving the endpoint (for the listening-address check).
    """

    target: str
    run: str
    algo: str
    pid: int
    not_applicable: frozenset[str] = field(default_factory=frozenset)

    @property
    def port(self) -> int:
        return int(self.target.rsplit(":", 1)[1])


@pytest.fixture(scope="module")
def metrics_source(tmp_path_factory: pytest.TempPathFactory) -> Iterator[MetricsSource]:
    """A real training run (`apex-pong train`) with its exporter on an ephemeral loopback port.

    Distributed noisy-net with two Ray actors, so that every panel has real data: sigma, per-actor
    weight pulls and lag, replay shards. Its budget outlasts the tests, which end it with SIGINT
    (the clean stop that writes the checkpoint and summary) at teardown.
    """
    import signal
    import sys

    run_dir = tmp_path_factory.mktemp("metrics-run") / "itest"
    port = free_port()
    cmd = [
        sys.executable, "-m", "apex_pong.cli", "train", "--algo", "noisy", "--obs", "state",
        "--num-actors", "2", "--envs", "8", "--env-steps", "50000000", "--learning-starts", "500",
        "--points-to-win", "3", "--eval-episodes", "1", "--metrics-port", str(port),
        "--weight-sync-interval", "100",  # pulls every few seconds even when actors are throttled
        "--run-dir", str(run_dir), "--no-progress",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def serving() -> bool:
        if proc.poll() is not None:
            raise AssertionError(f"the training run ended early: {proc.stderr.read()}")
        try:
            with urllib.request.urlopen(f"http://{LOOPBACK}:{port}/metrics", timeout=2) as resp:
                return resp.status == 200
        except (urllib.error.URLError, ConnectionError):
            return False

    try:
        wait_until(serving, 120, "the training run's exporter")
        yield MetricsSource(
            f"{LOOPBACK}:{port}",
            run=run_dir.name,
            algo="noisy",
            pid=proc.pid,
        )
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)

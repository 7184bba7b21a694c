"""`docker compose up` for real: the project's docker-compose.yml on a Docker engine of the test's
own, inside a network namespace of its own, with images built without a registry.

deploy/offline/dockerd-netns.sh starts dockerd in a fresh namespace (its bridge, containers and
published ports exist only there; nothing leaves it) with its data root under a folder of this
test; deploy/offline/build-images.sh makes the images (debootstrap + the host's pip wheelhouse,
cached per test session, or in APEX_PONG_OFFLINE_CACHE) and imports them; `apex-pong cluster up`
runs inside the namespace with deploy/offline/compose.offline.yml on top and two workers. Grafana
has no Debian package: apex_pong.telemetry.panel_check stands in for it (the same provisioned
datasource and dashboards; every panel's query asked of Prometheus).

Checked: the run finishes; every actor ran in a worker container; Prometheus, in its container,
scraped the learner's series; the panels have data; `cluster down --volumes` leaves no container,
volume or network. The engine, namespace and data root are removed even when the test fails.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
import time
import urllib.parse
from pathlib import Path

import pytest

# A cold image build (debootstrap, wheelhouse, install): tests/conftest.py starts its root in the
# background at the end of collection (77 s alone on a quiet 2-core machine), the session fixture
# waits for it and then only imports the root (18 s). On a machine loaded by other work debootstrap
# alone was seen taking 12 minutes, so the limit is wide (20 minutes).
pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.compose, pytest.mark.timeout(1200)]

ROOT = Path(__file__).resolve().parents[2]
OFFLINE = ROOT / "deploy" / "offline"
PROJECT = "apxtest"
RUN = "compose-test"
TOOLS = [
    ("dockerd", "docker.io"),
    ("docker-compose", "docker-compose"),
    ("debootstrap", "debootstrap"),
    ("nsenter", "util-linux"),
    ("ip", "iproute2"),
]


def _need(services) -> None:
    if os.geteuid() != 0:
        pytest.skip("needs root (debootstrap, chroot, dockerd, ip netns)")
    for binary, package in TOOLS:
        if shutil.which(binary) is None:
            pytest.skip(f"'{binary}' is not on PATH: apt-get install -y {package}")


@pytest.fixture(scope="session")
def engine(services, tmp_path_factory, offline_root_build):
    """A dockerd in a namespace of this session, with the images imported; yields (env, ns)."""
    _need(services)
    early = offline_root_build  # started at the end of collection (tests/conftest.py)
    if early is not None:
        t0 = time.monotonic()
        code = early.wait(timeout=1500)
        # A failed early build is only logged: the build below does it all again and says why.
        print(
            f"image root built in the background (exit {code}); waited {time.monotonic() - t0:.0f}s",
            file=sys.stderr,
        )
    name = f"apx-{secrets.token_hex(3)}"
    work = Path(f"/tmp/{name}")  # short: Unix socket paths are limited
    work.mkdir()
    cache = Path(os.environ.get("APEX_PONG_OFFLINE_CACHE") or tmp_path_factory.mktemp("offline-images"))
    env = {**os.environ, "DOCKER_HOST": f"unix://{work}/docker.sock", "PYTHON": sys.executable}
    try:
        subprocess.run([str(OFFLINE / "dockerd-netns.sh"), "start", str(work), name], env=env, check=True,
                       capture_output=True, text=True, timeout=120)  # fmt: skip
        t0 = time.monotonic()
        built = subprocess.run([str(OFFLINE / "build-images.sh"), "--cache", str(cache)], env=env,
                               capture_output=True, text=True, timeout=1800)  # fmt: skip
        print(built.stderr[-3000:], file=sys.stderr)
        assert built.returncode == 0, built.stderr[-3000:]
        print(f"images built/imported in {time.monotonic() - t0:.0f}s", file=sys.stderr)
        yield env, name
    finally:
        subprocess.run([str(OFFLINE / "dockerd-netns.sh"), "stop", str(work), name], env=env,
                       capture_output=True, timeout=180)  # fmt: skip
        shutil.rmtree(work, ignore_errors=True)
        assert not Path(f"/var/run/netns/{name}").exists()


def _in_ns(
    ns: str, env: dict, *cmd: str, timeout: float = 120, check: bool = True
) -> subprocess.CompletedProcess:
    """A command inside the engine's namespace (where compose publishes the ports)."""
    proc = subprocess.run(["nsenter", f"--net=/var/run/netns/{ns}", *cmd], env=env, capture_output=True,
                          text=True, timeout=timeout)  # fmt: skip
    if check:
        assert proc.returncode == 0, f"{cmd}: {proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
    return proc


def _docker(env: dict, *args: str) -> str:
    return subprocess.run(
        ["docker", *args], env=env, capture_output=True, text=True, check=True, timeout=120
    ).stdout


def _get_json(ns: str, env: dict, url: str) -> dict:
    code = (
        f"import json,urllib.request;print(json.dumps(json.load(urllib.request.urlopen({url!r},timeout=20))))"
    )
    return json.loads(_in_ns(ns, env, sys.executable, "-c", code).stdout)


def _container(env: dict, service: str) -> list[str]:
    out = _docker(env, "ps", "-a", "-q", "--filter", f"label=com.docker.compose.project={PROJECT}",
                  "--filter", f"label=com.docker.compose.service={service}")  # fmt: skip
    return out.split()


RAY_LOGS = ("raylet.out", "raylet.err", "gcs_server.out", "gcs_server.err", "monitor.log", "monitor.err",
            "dashboard.log", "dashboard_agent.log", "log_monitor.log", "runtime_env_agent.log")  # fmt: skip


def _print_diagnostics(env: dict, dest: Path) -> None:
    """On failure: every container's state and log tail, and the Ray nodes' own session logs
    (copied out of the containers, stopped ones too), so a dead head says why it died."""
    ids = _docker(env, "ps", "-a", "-q", "--filter", f"label=com.docker.compose.project={PROJECT}").split()
    for cid in ids:
        fmt = "{{.Name}} {{.State.Status}} exit={{.State.ExitCode}} oom={{.State.OOMKilled}} {{.State.Error}}"
        print("=== container", _docker(env, "inspect", "-f", fmt, cid).strip(), file=sys.stderr)
        logs = subprocess.run(["docker", "logs", "--tail", "60", cid], env=env, capture_output=True,
                              text=True, timeout=60)  # fmt: skip
        print((logs.stdout + logs.stderr)[-6000:], file=sys.stderr)
        name = _docker(env, "inspect", "-f", "{{.Name}}", cid).strip().lstrip("/")
        target = dest / name
        cp = subprocess.run(["docker", "cp", f"{cid}:/tmp/ray/session_latest/logs", str(target)], env=env,
                            capture_output=True, timeout=120)  # fmt: skip
        if cp.returncode != 0:
            continue
        for log in RAY_LOGS:
            path = target / log
            if path.is_file() and path.stat().st_size:
                lines = path.read_text(errors="replace").splitlines()
                print(f"--- {name}: {log} (last 25 of {len(lines)} lines)", file=sys.stderr)
                print("\n".join(lines[-25:]), file=sys.stderr)
    print(f"(the containers' Ray logs are under {dest})", file=sys.stderr)


def test_compose_cluster_trains_on_the_workers_and_prometheus_scrapes_it(engine, tmp_path):
    env, ns = engine
    env_file = tmp_path / ".env"
    env_file.write_text(f"APEX_RUN_DIR=/app/runs/{RUN}\n")
    cli = [sys.executable, "-m", "apex_pong.cli", "cluster"]
    common = ["--project-dir", str(ROOT), "--env-file", str(env_file), "--project-name", PROJECT,
              "--compose-file", str(OFFLINE / "compose.offline.yml")]  # fmt: skip
    t0 = time.monotonic()
    try:
        up = _in_ns(ns, env, *cli, "up", *common, "--num-actors", "4", "--workers", "2", "--timeout", "400",
                    "--env-steps", "12000", "--obs", "state", "--points-to-win", "3", "--hidden", "64,64",
                    "--learning-starts", "500", "--replay-capacity", "20000", "--eval-episodes", "1",
                    "--checkpoint-interval", "6000", "--no-progress", timeout=600)  # fmt: skip
        assert (
            "Grafana        http://127.0.0.1:3000" in up.stdout
            and "Ray dashboard  not published" in up.stdout
        )
        head = _container(env, "ray-head")[0]
        deadline = time.monotonic() + 420
        while _docker(env, "inspect", "-f", "{{.State.Status}}", head).strip() == "running":
            assert time.monotonic() < deadline, "the training run did not finish within 420 s"
            time.sleep(3)
        assert _docker(env, "inspect", "-f", "{{.State.ExitCode}}", head).strip() == "0", _docker(
            env, "logs", head
        )
        _docker(env, "cp", f"{head}:/app/runs/{RUN}/summary.json", str(tmp_path / "summary.json"))
        summary = json.loads((tmp_path / "summary.json").read_text())
        assert summary["error"] is None and summary["env_steps"] >= 12000 and summary["learner_updates"] > 0

        # Every actor played in a worker container (the head offers Ray only the learner's CPU).
        workers = {
            _docker(
                env, "inspect", "-f", "{{range .NetworkSettings.Networks}}{{.IPAddress}}{{end}}", c
            ).strip()
            for c in _container(env, "ray-worker")
        }
        assert len(workers) == 2
        nodes = {i: a["node"].split("/")[0] for i, a in summary["actors"].items()}
        assert len(nodes) == 4 and set(nodes.values()) <= workers, (nodes, workers)
        assert summary["learner_node"]["address"] not in workers

        # Prometheus, in its container, scraped the learner's series (through its published port).
        query = urllib.parse.quote(f'max_over_time(apex_learner_updates_total{{run="{RUN}"}}[1h])')
        result = _get_json(ns, env, f"http://127.0.0.1:9090/api/v1/query?query={query}")["data"]["result"]
        assert result and float(result[0]["value"][1]) > 0, result

        # The Grafana stand-in: the dashboards' learner panels have data.
        deadline = time.monotonic() + 90
        while True:
            panels = _get_json(ns, env, "http://127.0.0.1:3000/api/panels")["panels"]
            learner = [p for p in panels if "apex_learner" in p["expr"] or "run:apex_learner" in p["expr"]]
            if learner and any(p["series"] for p in learner):
                break
            assert time.monotonic() < deadline, learner
            time.sleep(5)
        assert all(p["error"] is None for p in panels), [p for p in panels if p["error"]]
        status = _in_ns(ns, env, *cli, "status", *common)
        assert "ray-worker" in status.stdout
    except BaseException:
        _print_diagnostics(env, tmp_path / "ray-logs")
        raise
    finally:
        down = _in_ns(ns, env, *cli, "down", *common, "--volumes", check=False, timeout=300)
        print(f"compose test: {time.monotonic() - t0:.0f}s from cluster up to down", file=sys.stderr)
    assert down.returncode == 0, down.stderr
    label = f"label=com.docker.compose.project={PROJECT}"
    assert _docker(env, "ps", "-a", "-q", "--filter", label).split() == []
    assert _docker(env, "volume", "ls", "-q", "--filter", label).split() == []
    assert [
        n for n in _docker(env, "network", "ls", "--format", "{{.Name}}").split() if n.startswith(PROJECT)
    ] == []

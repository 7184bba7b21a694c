"""The cluster's compose project: bring it up, see its containers, their logs, take it down.

:func:`open_project` finds ``docker-compose.yml`` (and any compose files on top) and the tool
that runs it (``docker compose``, else ``docker-compose``); no Docker engine or no compose tool
is a :class:`~apex_pong.cluster.settings.ClusterError` before anything starts. :func:`up` writes
the :class:`~apex_pong.cluster.settings.ClusterSpec` into ``.env`` (secrets made on first use),
runs ``compose up``, waits until every service is healthy and returns where Grafana, Prometheus
and the Ray dashboard are.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import socket
import subprocess
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from apex_pong.cluster.exposure import exposure_warning
from apex_pong.cluster.settings import PORT_FLAGS, ClusterError, ClusterFailed, ClusterSpec, ensure_env

__all__ = [
    "DEFAULT_PROJECT",
    "Project",
    "compose_command",
    "containers",
    "down",
    "logs",
    "open_project",
    "port_taken",
    "up",
    "wait_healthy",
    "where",
]

DEFAULT_PROJECT = "apex-pong"


# ---------------------------------------------------------------------- docker
def _quiet(cmd: Sequence[str], timeout_s: float = 30.0) -> subprocess.CompletedProcess | None:
    try:
        return subprocess.run(list(cmd), capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired):
        return None


def compose_command() -> list[str]:
    """``docker compose`` if the plugin answers, else ``docker-compose``; ClusterError if neither
    is installed or no Docker engine answers."""
    docker = shutil.which("docker")
    legacy = shutil.which("docker-compose")
    if docker is None and legacy is None:
        raise ClusterError("no Docker: install Docker (the engine and `docker compose`)")
    if docker is not None:
        info = _quiet([docker, "version", "--format", "{{.Server.Version}}"])
        if info is None or info.returncode != 0 or not info.stdout.strip():
            where = os.environ.get("DOCKER_HOST", "the default socket")
            raise ClusterError(f"no Docker engine answers at {where}: start dockerd (or set DOCKER_HOST)")
        plugin = _quiet([docker, "compose", "version"])
        if plugin is not None and plugin.returncode == 0:
            return [docker, "compose"]
    if legacy is not None:
        answer = _quiet([legacy, "version"])
        if answer is not None and answer.returncode == 0:
            return [legacy]
    raise ClusterError("no compose tool: install the Docker compose plugin (or docker-compose)")


def port_taken(host: str, port: int) -> bool:
    """True if ``host:port`` cannot be bound now (something listens there)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


@dataclasses.dataclass
class Project:
    """Where the cluster's files are and how compose is called for them."""

    directory: Path
    env_file: Path
    name: str
    files: list[Path]
    compose: list[str] = dataclasses.field(default_factory=list)

    def command(self, *args: str) -> list[str]:
        cmd = [*self.compose, "-p", self.name, "--project-directory", str(self.directory)]
        for f in self.files:
            cmd += ["-f", str(f)]
        return [*cmd, "--env-file", str(self.env_file), *args]

    def run(
        self, *args: str, capture: bool = False, timeout_s: float | None = None
    ) -> subprocess.CompletedProcess:
        return subprocess.run(
            self.command(*args), cwd=self.directory, capture_output=capture, text=True, timeout=timeout_s
        )


def open_project(
    directory: str | Path = ".",
    *,
    env_file: str | Path | None = None,
    name: str = DEFAULT_PROJECT,
    compose_files: Sequence[str | Path] = (),
    ray_dashboard: bool = False,
) -> Project:
    """The compose project of the checkout at ``directory`` (its ``docker-compose.yml``, then
    ``compose_files``, then the Ray dashboard's file when it is published) with its ``.env``
    (default ``directory/.env``), and the compose tool; ClusterError for a missing file or tool."""
    directory = Path(directory).resolve()
    main = directory / "docker-compose.yml"
    if not main.is_file():
        raise ClusterError(
            f"--project-dir={str(directory)!r} has no docker-compose.yml; allowed: the apex-pong checkout"
        )
    files = [main]
    for extra in compose_files:
        path = Path(extra)
        path = path if path.is_absolute() else directory / path
        if not path.is_file():
            raise ClusterError(f"--compose-file={str(extra)!r} does not exist")
        files.append(path)
    if ray_dashboard:
        files.append(directory / "deploy" / "compose" / "ray-dashboard.yml")
    env_path = Path(env_file) if env_file else directory / ".env"
    if env_path.is_dir():
        raise ClusterError(f"--env-file={str(env_path)!r} is a folder; allowed: a file")
    if not env_path.parent.is_dir():
        raise ClusterError(f"--env-file={str(env_path)!r}: folder {str(env_path.parent)!r} does not exist")
    return Project(directory, env_path, name, files, compose_command())


# ---------------------------------------------------------------------- containers
def containers(project: Project) -> list[dict[str, Any]]:
    """Each container of the project: service, name, state, health, exit code."""
    ids = project.run("ps", "-a", "-q", capture=True, timeout_s=60)
    found = [i for i in ids.stdout.split() if i.strip()]
    if not found:
        return []
    docker = shutil.which("docker") or "docker"
    fmt = (
        '{"service": "{{index .Config.Labels "com.docker.compose.service"}}", "name": "{{.Name}}", '
        '"state": "{{.State.Status}}", "exit": {{.State.ExitCode}}, '
        '"health": "{{if .State.Health}}{{.State.Health.Status}}{{end}}"}'
    )
    out = subprocess.run(
        [docker, "inspect", "--format", fmt, *found], capture_output=True, text=True, timeout=60
    )
    return [json.loads(line) for line in out.stdout.splitlines() if line.strip()]


def _ready(container: Mapping[str, Any]) -> bool | None:
    """True: up (healthy if it has a check; the trainer may also have finished), None: not yet,
    False: failed."""
    state, health = container["state"], container["health"]
    if state == "exited":
        return container["exit"] == 0 and container["service"] == "ray-head"
    if state != "running":
        return None if state in ("created", "restarting") else False
    if health == "unhealthy":
        return False
    return True if health in ("", "healthy") else None


def wait_healthy(project: Project, expected: Mapping[str, int], timeout_s: float) -> list[dict[str, Any]]:
    """Wait until every expected service has its containers up and healthy; ClusterFailed naming
    the service that failed or is still not ready after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        found = containers(project)
        pending = []
        for service, count in expected.items():
            mine = [c for c in found if c["service"] == service]
            states = [_ready(c) for c in mine]
            if any(s is False for s in states):
                bad = next(c for c, s in zip(mine, states) if s is False)
                raise ClusterFailed(
                    f"service {service} failed ({bad['state']}, exit {bad['exit']} {bad['health']}); "
                    f"see `apex-pong cluster logs {service}`"
                )
            if len(mine) < count or not all(states):
                pending.append(service)
        if not pending:
            return found
        if time.monotonic() >= deadline:
            raise ClusterFailed(
                f"not healthy within {timeout_s:.0f}s: {', '.join(pending)}; see `apex-pong cluster logs`"
            )
        time.sleep(2.0)


# ---------------------------------------------------------------------- the cluster
def where(env: Mapping[str, str], ray_dashboard: bool) -> list[str]:
    """Where the UIs are, one line each, from the settings in ``.env``."""
    host = env.get("APEX_PUBLISH_HOST", "127.0.0.1")
    lines = [
        f"Grafana        http://{host}:{env.get('GRAFANA_PORT', '3000')}  "
        "(user admin, password: GRAFANA_ADMIN_PASSWORD in .env)",
        f"Prometheus     http://{host}:{env.get('PROMETHEUS_PORT', '9090')}",
        f"Trainer        http://{host}:{env.get('APEX_METRICS_PUBLISH_PORT', '8000')}/metrics",
    ]
    if ray_dashboard:
        lines.append(f"Ray dashboard  http://{host}:{env.get('RAY_DASHBOARD_PORT', '8265')}")
    else:
        lines.append("Ray dashboard  not published (cluster up --ray-dashboard publishes it)")
    return lines


def up(
    project: Project,
    spec: ClusterSpec,
    *,
    build: bool = False,
    wait_s: float | None = 600.0,
    say: Callable[[str], None] = lambda line: None,
) -> list[str]:
    """Start (or rescale) the cluster of ``spec`` (validated); returns :func:`where`'s lines.

    A published port already taken (unless the cluster is running: a rescale keeps its ports) is
    a ClusterError before ``.env`` is written; compose failing, or a service not healthy within
    ``wait_s`` seconds (None: no wait), is ClusterFailed. ``say`` gets the progress lines: the
    exposure warning, the secrets made, the start, health."""
    ports = spec.ports()
    running = [c for c in containers(project) if c["state"] == "running"]
    if not running:  # a rescale of a running cluster keeps its own ports
        for key, port in ports.items():
            if port_taken(spec.publish_host, port):
                raise ClusterError(
                    f"port {spec.publish_host}:{port} ({key}) is already taken; choose another with "
                    f"{PORT_FLAGS[key]}"
                )
    warning = exposure_warning("--publish-host", spec.publish_host, spec.reachable())
    if warning:
        say(warning)
    env, made = ensure_env(project.env_file, spec.env_settings())
    if made:
        say(f"made {', '.join(made)} in {project.env_file} (mode 600)")
    command = ["up", "-d", "--remove-orphans", "--scale", f"ray-worker={spec.workers}"]
    if build:
        command.append("--build")
    say(f"{spec.num_actors} actors on {spec.workers} workers; starting")
    if project.run(*command).returncode != 0:
        raise ClusterFailed("compose up failed (see above)")
    if wait_s is not None:
        expected = {"redis": 1, "ray-head": 1, "ray-worker": spec.workers, "prometheus": 1, "grafana": 1}
        wait_healthy(project, expected, wait_s)
        say("healthy")
    return where(env, spec.ray_dashboard)


def logs(project: Project, services: Sequence[str] = (), *, tail: str = "200", follow: bool = False) -> int:
    """The services' logs (all without ``services``) on this process's output; compose's status."""
    if tail != "all" and not tail.isdigit():
        raise ClusterError(f"--tail={tail!r} is invalid; allowed: a number of lines >= 0, or all")
    command = ["logs", "--no-color", "--tail", str(tail)]
    if follow:
        command.append("--follow")
    return project.run(*command, *services).returncode


def down(project: Project, *, volumes: bool = False, stop_timeout_s: int = 30) -> int:
    """Stop and remove the containers (``volumes``: and the volumes: Redis's append-only file,
    the runs, Prometheus's and Grafana's data); compose's exit status."""
    if stop_timeout_s < 0:
        raise ClusterError(f"--stop-timeout={stop_timeout_s} is out of range; allowed: seconds >= 0")
    if not project.env_file.exists():  # compose needs the secrets' names to parse the file
        ensure_env(project.env_file, {})
    command = ["down", "--remove-orphans", "--timeout", str(stop_timeout_s)]
    if volumes:
        command.append("--volumes")
    return project.run(*command).returncode

"""`apex-pong cluster up|status|logs|down`: the compose cluster, scaled by one flag.

``cluster up --num-actors N --workers W [train options]`` writes the settings that
``docker-compose.yml`` reads into ``.env`` beside it (with the secrets made on first use: the Ray
token, the Redis password and Grafana's admin password; mode 600, never committed), runs
``docker compose`` (or ``docker-compose``), waits until the services are healthy and prints where
Grafana, Prometheus and the Ray dashboard are. ``status`` shows each service's state, ``logs``
their logs, ``down [--volumes]`` removes the containers (and the volumes: Redis's append-only
file, the runs, Prometheus's data, Grafana's).

No Docker engine, no compose tool, or a published port already taken: one line on stderr and
exit status 2, before anything is started.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import secrets
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "SECRETS",
    "ClusterError",
    "add_parser",
    "compose_command",
    "ensure_env",
    "exposure_warning",
    "is_loopback",
    "read_env",
    "run",
    "train_args_text",
]

# The secrets, each made once (the first `cluster up`) and kept in .env from then on.
SECRETS: dict[str, Any] = {
    "RAY_AUTH_TOKEN": lambda: secrets.token_hex(32),
    "REDIS_PASSWORD": lambda: secrets.token_hex(24),
    "GRAFANA_ADMIN_PASSWORD": lambda: secrets.token_urlsafe(18),
}
# Train settings the cluster itself decides (compose wires them): not accepted as train options.
OWNED_BY_CLUSTER = ("ray_address", "metrics_port", "metrics_host", "redis_url", "run_dir")
DEFAULT_PROJECT = "apex-pong"
PORT_FLAGS = {
    "GRAFANA_PORT": "--grafana-port",
    "PROMETHEUS_PORT": "--prometheus-port",
    "APEX_METRICS_PUBLISH_PORT": "--metrics-publish-port",
    "RAY_DASHBOARD_PORT": "--ray-dashboard-port",
}
ENV_HEADER = (
    "# apex-pong cluster settings, read by docker-compose.yml (written by `apex-pong cluster up`).\n"
    "# Secrets: keep this file private (mode 600) and out of version control.\n"
)


class ClusterError(Exception):
    """Reported as one line on stderr with exit status 2."""


# ---------------------------------------------------------------------- .env
def read_env(path: Path) -> dict[str, str]:
    """``KEY=VALUE`` lines of a compose ``.env`` (comments and blank lines skipped)."""
    values: dict[str, str] = {}
    if not path.exists():
        return values
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#") or "=" not in line:
            continue
        key, value = line.split("=", 1)
        value = value.strip()
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
            value = value[1:-1]
        values[key.strip()] = value
    return values


def ensure_env(path: Path, settings: Mapping[str, str]) -> tuple[dict[str, str], list[str]]:
    """Write ``settings`` into the ``.env`` at ``path``, making any missing secret; returns
    (everything the file now holds, the names of the secrets made now).

    Existing secrets and other keys are kept (comments too); the file is written to a temporary
    file of mode 600 and renamed over the old one, so it is never half-written nor readable by
    others.
    """
    for key, value in settings.items():
        if "\n" in str(value) or "\r" in str(value):
            raise ClusterError(f"setting {key}={value!r} has a line break; allowed: one line")
    old_lines = path.read_text().splitlines() if path.exists() else []
    current = read_env(path)
    updates = {k: str(v) for k, v in settings.items()}
    made = []
    for key, make in SECRETS.items():
        if not current.get(key) and key not in updates:
            updates[key] = make()
            made.append(key)
    lines = list(old_lines) if old_lines else ENV_HEADER.splitlines()
    seen = set()
    for i, line in enumerate(lines):
        key = line.split("=", 1)[0].strip() if "=" in line and not line.lstrip().startswith("#") else None
        if key in updates:
            lines[i] = f"{key}={updates[key]}"
            seen.add(key)
    lines += [f"{k}={v}" for k, v in updates.items() if k not in seen]
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        with os.fdopen(fd, "w") as out:
            out.write("\n".join(lines) + "\n")
        os.chmod(tmp, 0o600)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return read_env(path), made


# ---------------------------------------------------------------------- train options
def train_args_text(overrides: Mapping[str, Any]) -> str:
    """Train options as the flags ``train.sh`` passes on (APEX_TRAIN_ARGS, word-split).

    They are validated as ``apex-pong train`` would (a bad value is a ClusterError)."""
    from apex_pong.config import TrainConfig, config_from_dict

    for name in overrides:
        if name in OWNED_BY_CLUSTER:
            flag = "--" + name.replace("_", "-")
            raise ClusterError(f"{flag} is set by the cluster (compose wires it); leave it out of cluster up")
    try:
        config_from_dict(dict(overrides), TrainConfig()).validate()
    except ValueError as exc:
        raise ClusterError(str(exc)) from None
    words = []
    for name, value in overrides.items():
        flag = "--" + name.replace("_", "-")
        if isinstance(value, bool):
            words.append(flag if value else "--no-" + flag[2:])
            continue
        text = ",".join(str(v) for v in value) if isinstance(value, list | tuple) else str(value)
        if not text or any(ch.isspace() for ch in text):
            raise ClusterError(f"{flag}={text!r} is invalid here; allowed: a value without spaces")
        words += [flag, text]
    return " ".join(words)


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


def is_loopback(host: str) -> bool:
    """True if ``host`` (an address or a name) is only ever this machine's loopback (127.0.0.0/8,
    ``::1``, ``localhost``): what is bound there cannot be reached from other machines."""
    import ipaddress

    text = str(host).strip().strip("[]")
    if not text:
        return False
    try:
        return ipaddress.ip_address(text).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(text, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(info[4][0].split("%")[0]).is_loopback for info in infos)


def exposure_warning(prefix: str, setting: str, host: str, services: Sequence[str]) -> str | None:
    """The one-line warning when ``host`` is not loopback: ``services`` ("Prometheus on port
    9090 (no authentication)", ...) become reachable from other machines; None on loopback."""
    if is_loopback(host):
        return None
    return (
        f"{prefix}: warning: {setting}={host!r} is not a loopback address: other machines can reach "
        + ", ".join(services)
        + "; use 127.0.0.1 unless a firewall or a trusted network limits who can"
    )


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


def _project(args: argparse.Namespace, need_engine: bool = True) -> Project:
    directory = Path(args.project_dir).resolve()
    main = directory / "docker-compose.yml"
    if not main.is_file():
        raise ClusterError(
            f"--project-dir={str(directory)!r} has no docker-compose.yml; allowed: the apex-pong checkout"
        )
    files = [main]
    for extra in args.compose_file or []:
        path = Path(extra)
        path = path if path.is_absolute() else directory / path
        if not path.is_file():
            raise ClusterError(f"--compose-file={extra!r} does not exist")
        files.append(path)
    if getattr(args, "ray_dashboard", False):
        files.append(directory / "deploy" / "compose" / "ray-dashboard.yml")
    env_file = Path(args.env_file) if args.env_file else directory / ".env"
    if env_file.is_dir():
        raise ClusterError(f"--env-file={str(env_file)!r} is a folder; allowed: a file")
    if not env_file.parent.is_dir():
        raise ClusterError(f"--env-file={str(env_file)!r}: folder {str(env_file.parent)!r} does not exist")
    project = Project(directory, env_file, args.project_name, files)
    if need_engine:
        project.compose = compose_command()
    return project


def _containers(project: Project) -> list[dict[str, Any]]:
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
    """Wait until every expected service has its containers up and healthy; ClusterError naming
    the service that failed or is still not ready after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        containers = _containers(project)
        pending = []
        for service, count in expected.items():
            mine = [c for c in containers if c["service"] == service]
            states = [_ready(c) for c in mine]
            if any(s is False for s in states):
                bad = next(c for c, s in zip(mine, states) if s is False)
                raise ClusterError(
                    f"service {service} failed ({bad['state']}, exit {bad['exit']} {bad['health']}); "
                    f"see `apex-pong cluster logs {service}`"
                )
            if len(mine) < count or not all(states):
                pending.append(service)
        if not pending:
            return containers
        if time.monotonic() >= deadline:
            raise ClusterError(
                f"not healthy within {timeout_s:.0f}s: {', '.join(pending)}; see `apex-pong cluster logs`"
            )
        time.sleep(2.0)


# ---------------------------------------------------------------------- commands
def _where(env: Mapping[str, str], ray_dashboard: bool) -> list[str]:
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


def _up(args: argparse.Namespace) -> int:
    from apex_pong.config import TrainConfig

    overrides = {k: v for k, v in vars(args).items() if k in TrainConfig.__dataclass_fields__}
    num_actors = overrides.pop("num_actors", 4)
    if num_actors < 1:
        raise ClusterError(f"--num-actors={num_actors} is out of range; allowed: an integer >= 1")
    if args.workers < 1:
        raise ClusterError(f"--workers={args.workers} is out of range; allowed: an integer >= 1")
    if args.worker_cpus <= 0 or args.head_cpus <= 0:
        raise ClusterError("--worker-cpus and --head-cpus must be > 0")
    if not args.timeout > 0:
        raise ClusterError(f"--timeout={args.timeout} is out of range; allowed: seconds > 0 (or --no-wait)")
    try:  # an address of this machine (the ports are published on it)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind((args.publish_host, 0))
    except OSError as exc:
        raise ClusterError(
            f"--publish-host={args.publish_host!r} is not an address of this machine "
            f"({getattr(exc, 'strerror', None) or exc}); allowed: 127.0.0.1, 0.0.0.0 or one of its addresses"
        ) from None
    ports = {"GRAFANA_PORT": args.grafana_port, "PROMETHEUS_PORT": args.prometheus_port,
             "APEX_METRICS_PUBLISH_PORT": args.metrics_publish_port}  # fmt: skip
    if args.ray_dashboard:
        ports["RAY_DASHBOARD_PORT"] = args.ray_dashboard_port
    for key, port in ports.items():
        if not 0 < port < 65536:
            raise ClusterError(f"{key}={port} is out of range; allowed: 1-65535")
    algo = overrides.pop("algo", "dqn")
    env_steps = overrides.pop("env_steps", 1_000_000)
    train_args = train_args_text(overrides) if overrides else "--obs state --env-preset baseline"
    train_args_text({"algo": algo, "env_steps": env_steps, "num_actors": num_actors})  # validated
    project = _project(args)
    running = [c for c in _containers(project) if c["state"] == "running"]
    if not running:  # a rescale of a running cluster keeps its own ports
        for key, port in ports.items():
            if port_taken(args.publish_host, port):
                flag = PORT_FLAGS[key]
                raise ClusterError(
                    f"port {args.publish_host}:{port} ({key}) is already taken; choose another with {flag}"
                )
    settings = {
        "APEX_NUM_ACTORS": str(num_actors),
        "APEX_WORKERS": str(args.workers),
        "APEX_ALGO": str(algo),
        "APEX_ENV_STEPS": str(env_steps),
        "APEX_TRAIN_ARGS": train_args,
        "RAY_WORKER_NUM_CPUS": f"{args.worker_cpus:g}",
        "RAY_HEAD_NUM_CPUS": f"{args.head_cpus:g}",
        "APEX_PUBLISH_HOST": args.publish_host,
        **{k: str(v) for k, v in ports.items()},
    }
    reachable = [
        f"Prometheus on port {ports['PROMETHEUS_PORT']} (no authentication)",
        f"the trainer's /metrics on port {ports['APEX_METRICS_PUBLISH_PORT']} (no authentication)",
        f"Grafana on port {ports['GRAFANA_PORT']} (its admin password)",
    ]
    if args.ray_dashboard:
        reachable.append(f"the Ray dashboard on port {ports['RAY_DASHBOARD_PORT']}")
    warning = exposure_warning("apex-pong cluster", "--publish-host", args.publish_host, reachable)
    if warning:
        print(warning, file=sys.stderr)
    env, made = ensure_env(project.env_file, settings)
    if made:
        print(f"apex-pong cluster: made {', '.join(made)} in {project.env_file} (mode 600)", file=sys.stderr)
    up = ["up", "-d", "--remove-orphans", "--scale", f"ray-worker={args.workers}"]
    if args.build:
        up.append("--build")
    print(f"apex-pong cluster: {num_actors} actors on {args.workers} workers; starting", file=sys.stderr)
    if project.run(*up).returncode != 0:
        print("apex-pong cluster: error: compose up failed (see above)", file=sys.stderr)
        return 1
    if not args.no_wait:
        expected = {"redis": 1, "ray-head": 1, "ray-worker": args.workers, "prometheus": 1, "grafana": 1}
        try:
            wait_healthy(project, expected, args.timeout)
        except ClusterError as exc:
            print(f"apex-pong cluster: error: {exc}", file=sys.stderr)
            return 1
        print("apex-pong cluster: healthy", file=sys.stderr)
    for line in _where(env, args.ray_dashboard):
        print(line)
    return 0


def _status(args: argparse.Namespace) -> int:
    project = _project(args)
    containers = _containers(project)
    if not containers:
        print("apex-pong cluster: nothing is running")
        return 3
    for c in sorted(containers, key=lambda c: (c["service"], c["name"])):
        health = f" ({c['health']})" if c["health"] else ""
        exit_code = f" exit {c['exit']}" if c["state"] == "exited" else ""
        print(f"{c['service']:<12} {c['name'].lstrip('/'):<40} {c['state']}{health}{exit_code}")
    return 0


def _logs(args: argparse.Namespace) -> int:
    if args.tail != "all" and not (args.tail.isdigit()):
        raise ClusterError(f"--tail={args.tail!r} is invalid; allowed: a number of lines >= 0, or all")
    project = _project(args)
    cmd = ["logs", "--no-color", "--tail", str(args.tail)]
    if args.follow:
        cmd.append("--follow")
    return project.run(*cmd, *args.services).returncode


def _down(args: argparse.Namespace) -> int:
    if args.stop_timeout < 0:
        raise ClusterError(f"--stop-timeout={args.stop_timeout} is out of range; allowed: seconds >= 0")
    project = _project(args)
    if not project.env_file.exists():  # compose needs the secrets' names to parse the file
        ensure_env(project.env_file, {})
    cmd = ["down", "--remove-orphans", "--timeout", str(args.stop_timeout)]
    if args.volumes:
        cmd.append("--volumes")
    return project.run(*cmd).returncode


# ---------------------------------------------------------------------- CLI
def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--project-dir", default=".", metavar="DIR",
                   help="the checkout holding docker-compose.yml (default: .)")  # fmt: skip
    p.add_argument(
        "--env-file", default=None, metavar="FILE", help="settings and secrets (default: DIR/.env)"
    )
    p.add_argument(
        "--project-name", default=DEFAULT_PROJECT, help=f"compose project (default {DEFAULT_PROJECT})"
    )
    p.add_argument("--compose-file", action="append", metavar="FILE",
                   help="another compose file on top (e.g. deploy/offline/compose.offline.yml)")  # fmt: skip


def add_parser(subparsers: Any) -> None:
    """Register ``cluster`` and its subcommands."""
    from apex_pong.cli import _add_config_flags

    cluster = subparsers.add_parser("cluster", help="the compose cluster: up, status, logs, down")
    sub = cluster.add_subparsers(dest="cluster_command", required=True, parser_class=type(cluster))
    up = sub.add_parser("up", help="write .env (secrets on first use), start the cluster, wait for health")
    _common(up)
    up.add_argument("--workers", type=int, default=2, metavar="W", help="Ray worker containers (default 2)")
    up.add_argument("--worker-cpus", type=float, default=2.0, help="CPUs each worker offers Ray (default 2)")
    up.add_argument("--head-cpus", type=float, default=1.0,
                    help="CPUs the head offers Ray: 1 keeps the actors off it (default 1)")  # fmt: skip
    up.add_argument("--publish-host", default="127.0.0.1",
                    help="host address the UIs are published on (default 127.0.0.1)")  # fmt: skip
    up.add_argument("--grafana-port", type=int, default=3000)
    up.add_argument("--prometheus-port", type=int, default=9090)
    up.add_argument("--metrics-publish-port", type=int, default=8000,
                    help="host port of the trainer's /metrics (default 8000)")  # fmt: skip
    up.add_argument("--ray-dashboard", action="store_true", help="publish the Ray dashboard too")
    up.add_argument("--ray-dashboard-port", type=int, default=8265)
    up.add_argument("--build", action="store_true", help="build the image first (docker compose up --build)")
    up.add_argument("--no-wait", action="store_true", help="do not wait for the services to be healthy")
    up.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for health (default 600)")
    _add_config_flags(up)
    st = sub.add_parser("status", help="each service's container, state and health")
    _common(st)
    lg = sub.add_parser("logs", help="the services' logs")
    _common(lg)
    lg.add_argument("services", nargs="*", help="only these services (default: all)")
    lg.add_argument("--follow", "-f", action="store_true")
    lg.add_argument("--tail", default="200", help="lines per service (default 200, 'all')")
    dn = sub.add_parser("down", help="stop and remove the containers (--volumes: and the data)")
    _common(dn)
    dn.add_argument(
        "--volumes", action="store_true", help="also remove the volumes (runs, Redis, Prometheus)"
    )
    dn.add_argument("--stop-timeout", type=int, default=30, help="seconds a container gets to stop")


def run(args: argparse.Namespace) -> int:
    """Run the parsed ``cluster`` command; ClusterError is one line on stderr and exit 2."""
    handlers = {"up": _up, "status": _status, "logs": _logs, "down": _down}
    try:
        return handlers[args.cluster_command](args)
    except ClusterError as exc:
        print(f"apex-pong cluster {args.cluster_command}: error: {exc}", file=sys.stderr)
        return 2

"""What a compose cluster is asked for, and the ``.env`` file ``docker-compose.yml`` reads it from.

:class:`ClusterSpec` holds the cluster's own settings (actors, workers, the CPUs each offers Ray,
the published host and ports) and the training run's options; :meth:`ClusterSpec.validate`
refuses a bad one (a :class:`ClusterError`, one line) before Docker is asked anything, and
:meth:`ClusterSpec.env_settings` is what goes into ``.env``. :func:`ensure_env` writes them there
beside the secrets (the Ray token, the Redis password and Grafana's admin password), each made
on first use and kept from then on, in a file of mode 600 that is never committed.
"""

from __future__ import annotations

import dataclasses
import os
import secrets
import socket
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = [
    "OWNED_BY_CLUSTER",
    "PORT_FLAGS",
    "SECRETS",
    "ClusterError",
    "ClusterFailed",
    "ClusterSpec",
    "ensure_env",
    "read_env",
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
ENV_HEADER = (
    "# apex-pong cluster settings, read by docker-compose.yml (written by `apex-pong cluster up`).\n"
    "# Secrets: keep this file private (mode 600) and out of version control.\n"
)
#: The .env key of each published port, and the flag that sets it.
PORT_FLAGS = {
    "GRAFANA_PORT": "--grafana-port",
    "PROMETHEUS_PORT": "--prometheus-port",
    "APEX_METRICS_PUBLISH_PORT": "--metrics-publish-port",
    "RAY_DASHBOARD_PORT": "--ray-dashboard-port",
}
#: The training options when none are given.
DEFAULT_TRAIN_ARGS = "--obs state --env-preset baseline"


class ClusterError(Exception):
    """Bad input or a missing tool, found before anything starts: one line, exit status 2."""


class ClusterFailed(Exception):
    """Compose could not bring the cluster up, or it did not become healthy: exit status 1."""


@dataclasses.dataclass(frozen=True)
class ClusterSpec:
    """A cluster of ``workers`` Ray worker containers training one Ape-X run of ``num_actors``
    actors; ``train`` holds the run's other options (``apex-pong train``'s settings)."""

    num_actors: int = 4
    workers: int = 2
    worker_cpus: float = 2.0
    head_cpus: float = 1.0  # 1 keeps the actors off the head
    publish_host: str = "127.0.0.1"
    grafana_port: int = 3000
    prometheus_port: int = 9090
    metrics_publish_port: int = 8000  # the host port of the trainer's /metrics
    ray_dashboard: bool = False  # published only when asked
    ray_dashboard_port: int = 8265
    algo: str = "dqn"
    env_steps: int = 1_000_000
    train: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def ports(self) -> dict[str, int]:
        """The published ports by their .env key (the Ray dashboard's only when it is published)."""
        ports = {
            "GRAFANA_PORT": self.grafana_port,
            "PROMETHEUS_PORT": self.prometheus_port,
            "APEX_METRICS_PUBLISH_PORT": self.metrics_publish_port,
        }
        if self.ray_dashboard:
            ports["RAY_DASHBOARD_PORT"] = self.ray_dashboard_port
        return ports

    def validate(self) -> ClusterSpec:
        """ClusterError naming the first bad value and what is allowed; nothing is started."""
        if self.num_actors < 1:
            raise ClusterError(f"--num-actors={self.num_actors} is out of range; allowed: an integer >= 1")
        if self.workers < 1:
            raise ClusterError(f"--workers={self.workers} is out of range; allowed: an integer >= 1")
        if self.worker_cpus <= 0 or self.head_cpus <= 0:
            raise ClusterError("--worker-cpus and --head-cpus must be > 0")
        try:  # an address of this machine (the ports are published on it)
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                s.bind((self.publish_host, 0))
        except OSError as exc:
            raise ClusterError(
                f"--publish-host={self.publish_host!r} is not an address of this machine "
                f"({getattr(exc, 'strerror', None) or exc}); allowed: 127.0.0.1, 0.0.0.0 or one of its "
                "addresses"
            ) from None
        for key, port in self.ports().items():
            if not 0 < port < 65536:
                raise ClusterError(f"{key}={port} is out of range; allowed: 1-65535")
        self.train_args()
        train_args_text({"algo": self.algo, "env_steps": self.env_steps, "num_actors": self.num_actors})
        return self

    def train_args(self) -> str:
        """The run's other options as the flags ``train.sh`` passes on (validated)."""
        return train_args_text(self.train) if self.train else DEFAULT_TRAIN_ARGS

    def env_settings(self) -> dict[str, str]:
        """What ``.env`` holds for this cluster (the secrets apart)."""
        return {
            "APEX_NUM_ACTORS": str(self.num_actors),
            "APEX_WORKERS": str(self.workers),
            "APEX_ALGO": str(self.algo),
            "APEX_ENV_STEPS": str(self.env_steps),
            "APEX_TRAIN_ARGS": self.train_args(),
            "RAY_WORKER_NUM_CPUS": f"{self.worker_cpus:g}",
            "RAY_HEAD_NUM_CPUS": f"{self.head_cpus:g}",
            "APEX_PUBLISH_HOST": self.publish_host,
            **{k: str(v) for k, v in self.ports().items()},
        }

    def reachable(self) -> list[str]:
        """The published services, as the exposure warning names them."""
        ports = self.ports()
        services = [
            f"Prometheus on port {ports['PROMETHEUS_PORT']} (no authentication)",
            f"the trainer's /metrics on port {ports['APEX_METRICS_PUBLISH_PORT']} (no authentication)",
            f"Grafana on port {ports['GRAFANA_PORT']} (its admin password)",
        ]
        if self.ray_dashboard:
            services.append(f"the Ray dashboard on port {ports['RAY_DASHBOARD_PORT']}")
        return services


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

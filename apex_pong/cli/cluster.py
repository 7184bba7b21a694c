"""`apex-pong cluster up|status|logs|down`: the compose cluster (:mod:`apex_pong.cluster`),
scaled by one flag.

``cluster up --num-actors N --workers W [train options]`` writes the settings that
``docker-compose.yml`` reads into ``.env`` beside it (with the secrets made on first use: the Ray
token, the Redis password and Grafana's admin password; mode 600, never committed), runs
``docker compose`` (or ``docker-compose``), waits until the services are healthy and prints where
Grafana, Prometheus and the Ray dashboard are. ``status`` shows each service's state (exit status
3: nothing is there), ``logs`` their logs, ``down [--volumes]`` removes the containers (and the
volumes: Redis's append-only file, the runs, Prometheus's data, Grafana's).

No Docker engine, no compose tool, or a published port already taken: one line on stderr and
exit status 2, before anything is started.
"""

from __future__ import annotations

import argparse
import sys

from apex_pong.cli.common import (
    CliError,
    CommandFailed,
    Formatter,
    add_command,
    add_config_flags,
    config_overrides,
)
from apex_pong.cluster.settings import OWNED_BY_CLUSTER, ClusterError, ClusterFailed, ClusterSpec

DEFAULTS = ClusterSpec()
#: The train settings whose default is the cluster's own, and how cluster up describes them.
TRAIN_DEFAULTS = {"num_actors": DEFAULTS.num_actors, "algo": DEFAULTS.algo, "env_steps": DEFAULTS.env_steps}
TRAIN_HELPS = {"num_actors": "Ape-X actors, spread over the workers (>= 1)"}
EXAMPLES = """examples:
  apex-pong cluster up --num-actors 8 --workers 4 --algo noisy --env-steps 2000000
  apex-pong cluster status
  apex-pong cluster logs ray-head -f
  apex-pong cluster down --volumes"""


def _common(p: argparse.ArgumentParser) -> None:
    from apex_pong.cluster.compose import DEFAULT_PROJECT

    p.add_argument("--project-dir", default=".", metavar="DIR",
                   help="the checkout holding docker-compose.yml (default: .)")  # fmt: skip
    p.add_argument(
        "--env-file", default=None, metavar="FILE", help="settings and secrets (default: DIR/.env)"
    )
    p.add_argument(
        "--project-name",
        default=DEFAULT_PROJECT,
        metavar="NAME",
        help=f"compose project (default: {DEFAULT_PROJECT})",
    )
    p.add_argument("--compose-file", action="append", metavar="FILE",
                   help="another compose file on top (e.g. deploy/offline/compose.offline.yml)")  # fmt: skip


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``cluster`` and its subcommands."""
    d = DEFAULTS
    cluster = subparsers.add_parser(
        "cluster",
        help="the compose cluster: up, status, logs, down",
        epilog=EXAMPLES,
        formatter_class=Formatter,
    )
    sub = cluster.add_subparsers(dest="cluster_command", required=True, parser_class=type(cluster))
    up = add_command(
        sub, "up", run_up, help="write .env (secrets on first use), start the cluster, wait for health",
        description="Write .env (secrets on first use), start the cluster and wait until it is healthy. "
        "Every option of `apex-pong train` passes on to the run, but those the cluster sets itself "
        "(" + ", ".join("--" + n.replace("_", "-") for n in OWNED_BY_CLUSTER) + ").",
    )  # fmt: skip
    _common(up)
    g = up.add_argument_group("cluster")
    for flag, kind, metavar, what, default in (
        ("--workers", int, "W", "Ray worker containers", d.workers),
        ("--worker-cpus", float, "X", "CPUs each worker offers Ray", d.worker_cpus),
        ("--head-cpus", float, "X", "CPUs the head offers Ray: 1 keeps the actors off it", d.head_cpus),
        ("--publish-host", str, "HOST", "host address the UIs are published on", d.publish_host),
        ("--grafana-port", int, "PORT", "host port of Grafana", d.grafana_port),
        ("--prometheus-port", int, "PORT", "host port of Prometheus", d.prometheus_port),
        (
            "--metrics-publish-port",
            int,
            "PORT",
            "host port of the trainer's /metrics",
            d.metrics_publish_port,
        ),
        ("--ray-dashboard-port", int, "PORT", "host port of the Ray dashboard", d.ray_dashboard_port),
        ("--timeout", float, "S", "seconds to wait for health", 600.0),
    ):
        shown = f"{default:g}" if isinstance(default, float) else default
        g.add_argument(flag, type=kind, default=default, metavar=metavar, help=f"{what} (default: {shown})")
    g.add_argument("--ray-dashboard", action="store_true", help="publish the Ray dashboard too")
    g.add_argument("--build", action="store_true", help="build the image first (docker compose up --build)")
    g.add_argument("--no-wait", action="store_true", help="do not wait for the services to be healthy")
    add_config_flags(up, defaults=TRAIN_DEFAULTS, helps=TRAIN_HELPS, hidden=OWNED_BY_CLUSTER)
    st = add_command(sub, "status", run_status, help="each service's container, state and health")
    _common(st)
    lg = add_command(sub, "logs", run_logs, help="the services' logs")
    _common(lg)
    lg.add_argument("services", nargs="*", help="only these services (default: all)")
    lg.add_argument("--follow", "-f", action="store_true", help="keep printing new lines")
    lg.add_argument("--tail", default="200", metavar="N", help="lines per service, or all (default: 200)")
    dn = add_command(sub, "down", run_down, help="stop and remove the containers (--volumes: and the data)")
    _common(dn)
    dn.add_argument(
        "--volumes", action="store_true", help="also remove the volumes (runs, Redis, Prometheus)"
    )
    dn.add_argument("--stop-timeout", type=int, default=30, metavar="S",
                    help="seconds a container gets to stop (default: 30)")  # fmt: skip
    return cluster


def _project(args: argparse.Namespace):
    from apex_pong.cluster.compose import open_project

    return open_project(
        args.project_dir, env_file=args.env_file, name=args.project_name,
        compose_files=args.compose_file or (), ray_dashboard=getattr(args, "ray_dashboard", False),
    )  # fmt: skip


def _say(line: str) -> None:
    print(f"apex-pong cluster: {line}", file=sys.stderr)


def _reported(work):
    """ClusterError is bad input (exit 2), ClusterFailed a failure (exit 1)."""

    def run(args: argparse.Namespace) -> int:
        try:
            return work(args)
        except ClusterError as exc:
            raise CliError(str(exc)) from None
        except ClusterFailed as exc:
            raise CommandFailed(str(exc)) from None

    run.__doc__ = work.__doc__
    return run


@_reported
def run_up(args: argparse.Namespace) -> int:
    from apex_pong.cluster.compose import up

    train = config_overrides(args)
    if not args.timeout > 0:
        raise ClusterError(f"--timeout={args.timeout} is out of range; allowed: seconds > 0 (or --no-wait)")
    spec = ClusterSpec(
        num_actors=train.pop("num_actors", DEFAULTS.num_actors),
        workers=args.workers,
        worker_cpus=args.worker_cpus,
        head_cpus=args.head_cpus,
        publish_host=args.publish_host,
        grafana_port=args.grafana_port,
        prometheus_port=args.prometheus_port,
        metrics_publish_port=args.metrics_publish_port,
        ray_dashboard=args.ray_dashboard,
        ray_dashboard_port=args.ray_dashboard_port,
        algo=train.pop("algo", DEFAULTS.algo),
        env_steps=train.pop("env_steps", DEFAULTS.env_steps),
        train=train,
    ).validate()
    where = up(
        _project(args), spec, build=args.build, wait_s=None if args.no_wait else args.timeout, say=_say
    )
    for line in where:
        print(line)
    return 0


@_reported
def run_status(args: argparse.Namespace) -> int:
    from apex_pong.cluster.compose import containers

    found = containers(_project(args))
    if not found:
        print("apex-pong cluster: nothing is running")
        return 3
    for c in sorted(found, key=lambda c: (c["service"], c["name"])):
        health = f" ({c['health']})" if c["health"] else ""
        exit_code = f" exit {c['exit']}" if c["state"] == "exited" else ""
        print(f"{c['service']:<12} {c['name'].lstrip('/'):<40} {c['state']}{health}{exit_code}")
    return 0


@_reported
def run_logs(args: argparse.Namespace) -> int:
    from apex_pong.cluster.compose import logs

    return logs(_project(args), args.services, tail=args.tail, follow=args.follow)


@_reported
def run_down(args: argparse.Namespace) -> int:
    from apex_pong.cluster.compose import down

    return down(_project(args), volumes=args.volumes, stop_timeout_s=args.stop_timeout)

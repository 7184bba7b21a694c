"""The Ray session of a distributed run: start a local Ray, or join a cluster and check it first.

This module owns :func:`start_ray` (a local Ray whose every port is on 127.0.0.1, or joining
``--ray-address``), :func:`check_ray_address` (joining is checked before anything is written)
and the version check of a cluster's nodes.

Joining a cluster (``--ray-address HOST:PORT`` or ``auto``) is checked in this order, each
failure a ValueError naming the address (the CLI prints it as one line and exits 2):

1. the address parses and something listens there (TCP);
2. it speaks gRPC, as a Ray head's GCS does (an HTTP/2 handshake answered within seconds;
   otherwise Ray's own client would wait about 40 s before giving up);
3. the head accepts this process's token (``RAY_AUTH_TOKEN`` or ``RAY_AUTH_TOKEN_PATH``, Ray's
   token authentication): a wrong or missing token is refused here, saying so;
4. every live node runs the same apex-pong, Ray and Python versions as this process (a tiny
   task on each node reports them; Ray compares Python at patch level by default, and so do
   we). Nodes that join later are not checked.

The connection made by the check is kept, so that :func:`start_ray` with the same address
reuses it; :func:`joined_here` tells the runner that this process owns it and shuts it down.

Loopback: ``ray.init(_node_ip_address="127.0.0.1")`` alone is not enough in Ray 2.60: it maps
127.0.0.1 to the host's routable address and the GCS, raylet, workers and agents listen there
(or on all addresses). With ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` in the environment of the
driver and of the processes it starts, Ray resolves the node to the loopback address and binds
every server to 127.0.0.1 (verified with ``ss -ltn`` in tests/integration/test_apex.py).
"""

from __future__ import annotations

import contextlib
import os
import platform
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Iterable, Iterator
from typing import Any

from apex_pong.apex.ray_private import reload_auth_token, set_cluster_mode

__all__ = [
    "LOOPBACK",
    "LOOPBACK_ENV",
    "check_ray_address",
    "joined_here",
    "node_versions",
    "ray_temp_dir",
    "split_address",
    "start_ray",
    "stop_ray",
    "version_mismatches",
    "versions_here",
]

LOOPBACK = "127.0.0.1"
LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
GRPC_TIMEOUT_S = 3.0
PROBE_TIMEOUT_S = 120.0

# The address this process joined through check_ray_address / start_ray (None: not joined).
_joined: str | None = None


def split_address(address: str) -> tuple[str, int]:
    text = address.split("://", 1)[-1]
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(
            f"ray_address={address!r} is invalid; "
            "allowed: HOST:PORT of a Ray head (e.g. 127.0.0.1:6379) or 'auto'"
        )
    return host.strip("[]"), int(port)


def _resolve(address: str) -> str:
    """``auto`` as the address of the Ray cluster running on this machine."""
    if address != "auto":
        return address
    from apex_pong.apex.ray_private import resolve_auto_address

    try:
        return resolve_auto_address()
    except Exception as exc:  # Ray raises ConnectionError and others when no cluster runs here
        raise ValueError(
            f"ray_address='auto' found no running Ray cluster on this machine ({exc}".splitlines()[0]
            + "); allowed: HOST:PORT of a running Ray head, or leave it unset"
        ) from None


def speaks_grpc(host: str, port: int, timeout_s: float = GRPC_TIMEOUT_S) -> bool:
    """True if a gRPC channel to ``host:port`` becomes ready within ``timeout_s`` (a Ray head's
    GCS is a gRPC server; grpcio comes with Ray). Anything else (an HTTP/1 server, a silent
    port) never gets the channel ready: False once the time is up."""
    import grpc

    channel = grpc.insecure_channel(f"{host}:{port}")
    try:
        grpc.channel_ready_future(channel).result(timeout=timeout_s)
        return True
    except grpc.FutureTimeoutError:
        return False
    finally:
        channel.close()


def _reachable(address: str, host: str, port: int, timeout_s: float) -> None:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ValueError(
            f"ray_address={address!r} is unreachable ({reason}); "
            "allowed: HOST:PORT of a running Ray head, or leave it unset to start Ray on 127.0.0.1"
        ) from None
    if not speaks_grpc(host, port, timeout_s):
        raise ValueError(
            f"ray_address={address!r} answers but is not a Ray head (no gRPC handshake within "
            f"{timeout_s:.0f}s); allowed: HOST:PORT of a running Ray head's GCS (ray start --head --port)"
        )


def versions_here() -> dict[str, str]:
    """This process's apex-pong, Ray and Python versions."""
    import ray

    from apex_pong.config.constants import package_version

    return {"apex-pong": package_version(), "ray": ray.__version__, "python": platform.python_version()}


def version_mismatches(reference: dict[str, str], nodes: dict[str, dict[str, str]]) -> list[str]:
    """One text per node whose versions differ from ``reference`` (empty when all match).

    ``nodes`` maps a node's name (its address and id) to what it reported.
    """
    found = []
    for name, seen in sorted(nodes.items()):
        differ = [f"{k} {seen.get(k, '?')} (here {v})" for k, v in reference.items() if seen.get(k) != v]
        if differ:
            found.append(f"node {name} runs " + ", ".join(differ))
    return found


def _probe() -> dict[str, str]:
    try:
        return versions_here()
    except ImportError as exc:  # a node without apex-pong installed
        import ray

        found = {"ray": ray.__version__, "python": platform.python_version()}
        return {"apex-pong": f"missing ({exc.name})", **found}


def node_versions(timeout_s: float = PROBE_TIMEOUT_S) -> dict[str, dict[str, str]]:
    """What every live node of the joined cluster reports: ``{"ADDRESS (id ...)": versions}``.

    One task per node, pinned there, reserving no CPU.
    """
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    probe = ray.remote(num_cpus=0, max_retries=0)(_probe)
    refs = {}
    for node in ray.nodes():
        if not node.get("Alive"):
            continue
        name = f"{node['NodeManagerAddress']} (id {node['NodeID'][:12]})"
        strategy = NodeAffinitySchedulingStrategy(node_id=node["NodeID"], soft=False)
        refs[name] = probe.options(scheduling_strategy=strategy).remote()
    out = {}
    for name, ref in refs.items():
        try:
            out[name] = ray.get(ref, timeout=timeout_s)
        except Exception as exc:  # the node died meanwhile, or cannot start a worker
            out[name] = {"apex-pong": f"no answer ({type(exc).__name__})"}
    return out


@contextlib.contextmanager
def _quiet_stderr() -> Iterator[None]:
    """File descriptor 2 goes to a temporary file meanwhile (Ray's C++ core writes there)."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


def _join(address: str) -> None:
    import logging

    import ray

    refresh_ray_token()  # present the token the environment holds now, not one cached earlier
    try:
        with _quiet_stderr():  # Ray's core logs a refused join itself; ours is the one line
            ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
    except Exception as exc:  # a wrong token, a version mismatch, a head that is not Ray, ...
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if type(exc).__name__ == "AuthenticationError":
            raise ValueError(
                f"ray_address={address!r} refused this process's token ({first.split('. ')[0]}); "
                "set RAY_AUTH_TOKEN (or RAY_AUTH_TOKEN_PATH) to the cluster's token"
            ) from None
        raise ValueError(f"ray_address={address!r} could not be joined: {first}") from None


def check_ray_address(cfg: Any, timeout_s: float = GRPC_TIMEOUT_S) -> None:
    """Join ``cfg.ray_address`` and check it (see the module docstring); no-op when unset.

    Raises ValueError naming the address. On success this process stays connected.
    """
    global _joined
    address = getattr(cfg, "ray_address", None)
    if not address:
        return
    import ray

    if _joined is not None and ray.is_initialized():
        return
    resolved = _resolve(address)
    host, port = split_address(resolved)
    _reachable(address, host, port, timeout_s)
    if ray.is_initialized():  # connected by someone else (a notebook): leave it to them
        return
    _join(resolved)
    _joined = address
    try:
        wrong = version_mismatches(versions_here(), node_versions())
    except Exception:
        _disconnect()
        raise
    if wrong:
        _disconnect()
        here = ", ".join(f"{k} {v}" for k, v in versions_here().items())
        raise ValueError(
            f"ray_address={address!r}: {wrong[0]}"
            + (f" (and {len(wrong) - 1} more)" if len(wrong) > 1 else "")
            + f"; every node must run what this process runs ({here})"
        )


def _disconnect() -> None:
    global _joined
    import ray

    _joined = None
    ray.shutdown()


def joined_here() -> bool:
    """True while this process is connected to a cluster it joined itself."""
    import ray

    return _joined is not None and ray.is_initialized()


# What start_ray put into os.environ for the local Ray it starts: name -> (the value before, or
# None when unset; the value put there). stop_ray takes it out again (_restore_environment).
_env_set_here: dict[str, tuple[str | None, str]] = {}


def _set_env(name: str, value: str) -> bool:
    """``os.environ[name] = value``, remembered for :func:`_restore_environment`; False (and
    nothing remembered) when it already was ``value``."""
    before = os.environ.get(name)
    if before == value:
        return False
    if name in _env_set_here:  # changed again: the value to restore is still the first one
        before = _env_set_here[name][0]
    _env_set_here[name] = (before, value)
    os.environ[name] = value
    return True


def _restore_environment(names: Iterable[str] | None = None) -> None:
    """Undo what :func:`_set_env` did (for ``names``, default all): each variable back to its
    value before, unless someone changed it since (then theirs stays). Ray's loopback constant
    is read again from the environment and its cached token dropped, so that a later
    ``ray.init`` of this process sees the environment as it is now."""
    names = list(_env_set_here) if names is None else [n for n in names if n in _env_set_here]
    if not names:
        return
    for name in names:
        before, ours = _env_set_here.pop(name)
        if os.environ.get(name) != ours:
            continue
        if before is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = before
    if any(n in LOOPBACK_ENV for n in names):
        with contextlib.suppress(Exception):  # Ray's own reading of it (ray_constants.py)
            set_cluster_mode(None)
    refresh_ray_token()


def _loopback_environment() -> list[str]:
    """Make this process and every Ray process it starts resolve the node to 127.0.0.1;
    returns the variables this call changed."""
    changed = [name for name, value in LOOPBACK_ENV.items() if _set_env(name, value)]
    set_cluster_mode(False)  # ray already imported: its import-time reading of the variable
    return changed


def _run_token() -> None:
    """Token authentication for a local Ray without touching ``~/.ray``.

    Ray 2.60 turns token auth on for a new local cluster and, with no token in the environment,
    writes one to ``~/.ray/auth_token``. A token in ``RAY_AUTH_TOKEN`` (inherited by every Ray
    process this one starts) keeps the protection and writes nothing outside the temp dir. A
    token or mode the user set is left alone. What it sets is taken out again by :func:`stop_ray`
    (a later ``ray.init(address=...)`` of this process must not present a dead Ray's token).
    """
    if "RAY_AUTH_TOKEN" in os.environ or "RAY_AUTH_MODE" in os.environ:
        return
    import secrets

    os.environ["RAY_AUTH_MODE"] = "token"
    os.environ["RAY_AUTH_TOKEN"] = secrets.token_hex(32)
    for name in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN"):
        _env_set_here[name] = (None, os.environ[name])


def refresh_ray_token() -> None:
    """Make this process's Ray read its token settings again from the environment.

    Ray reads ``RAY_AUTH_MODE`` and the token once per process and caches them. A process that
    starts a second local Ray after the environment changed (a notebook or a test that set and
    restored ``RAY_AUTH_TOKEN``) would otherwise present the old token to a head started with the
    new one and be refused (``AuthenticationError: InvalidAuthToken``).
    """
    reload_auth_token()


TEMP_DIR_ENV = "APEX_PONG_RAY_TEMP_DIR"
MAX_TEMP_DIR = 48  # Ray adds about 60 bytes of session and socket names; Unix allows ~107

# Ray settings of a local Ray (its GCS and raylet read them at start). The GCS keeps the events
# of every task in memory, by default up to 100,000 tasks and then the ids of up to a million
# dropped attempts: an Ape-X run's calls (hundreds a second) grew it by ~550 MiB an hour. The
# run's actors report no task events (their classes are built with ``enable_task_events=False``);
# these caps bound what any other task leaves there (benchmarks/README.md, the soak).
RAY_SYSTEM_CONFIG: dict[str, int] = {
    "task_events_max_num_task_in_gcs": 10_000,
    "task_events_max_dropped_task_attempts_tracked_per_job_in_gcs": 10_000,
}


def ray_temp_dir() -> str:
    """The temp dir of a local Ray: ``$APEX_PONG_RAY_TEMP_DIR`` (so that two local runs at once
    keep apart), else ``/tmp/apex-ray-<uid>``. Short: Unix socket paths are limited to ~107 bytes.

    Raises ValueError when the variable holds a relative path or one too long for Ray's sockets.
    """
    chosen = os.environ.get(TEMP_DIR_ENV)
    if not chosen:
        return f"/tmp/apex-ray-{os.getuid()}"
    if not os.path.isabs(chosen) or len(chosen) > MAX_TEMP_DIR:
        raise ValueError(
            f"{TEMP_DIR_ENV}={chosen!r} is invalid; allowed: an absolute path of at most "
            f"{MAX_TEMP_DIR} characters (Ray's socket paths must stay under ~107 bytes)"
        )
    return chosen


def start_ray(num_cpus: int | None = None, address: str | None = None) -> bool:
    """Start a local Ray on 127.0.0.1 (or join ``address``); returns True if this process owns
    the connection (and so shuts it down after the run).

    Already connected (a test fixture, a notebook): nothing is done and False is returned, so the
    caller leaves the runtime to whoever started it. Joining goes through
    :func:`check_ray_address` (token and versions) unless that already joined.
    """
    import logging

    if address is not None:
        from types import SimpleNamespace

        check_ray_address(SimpleNamespace(ray_address=address))
        return joined_here()
    changed = _loopback_environment()
    import ray

    if ray.is_initialized():  # someone else's Ray: its environment is theirs
        _restore_environment(changed)
        return False
    try:
        temp_dir = ray_temp_dir()
        _run_token()
        refresh_ray_token()  # the head started below inherits os.environ's token: present that one
        warm = _import_torch_beside()
        ray.init(
            num_cpus=num_cpus or os.cpu_count() or 1,
            include_dashboard=False,
            dashboard_host=LOOPBACK,
            _node_ip_address=LOOPBACK,
            _temp_dir=temp_dir,
            object_store_memory=1 << 30,
            log_to_driver=False,
            logging_level=logging.WARNING,
            _system_config=dict(RAY_SYSTEM_CONFIG),
        )
    except BaseException:  # no local Ray: nothing of its environment stays
        _restore_environment()
        raise
    if warm is not None:
        warm.join()
    from apex_pong.apex.ray_watchdog import guard_local_ray

    guard_local_ray()  # a SIGKILL of this process takes the local Ray down with it
    return True


IMPORT_TORCH_DELAY_S = 0.2  # far below ray.init's seconds of waiting for Ray's processes


def _import_torch_beside() -> threading.Thread | None:
    """Import torch in a thread of its own while ``ray.init`` runs, if nothing has yet.

    ``ray.init`` mostly waits for Ray's processes to start (measured on a 2-core machine: 3.9 s,
    42% of both cores idle), and the driver needs torch once the run is built (its greedy
    evaluations and checkpoints), 1.3-1.8 s of CPU that can fill that wait. A failed import is
    left to the import that needs it, which raises it there.
    """
    if "torch" in sys.modules:
        return None

    def run() -> None:
        # Let the calling thread get into ray.init first: the import is to overlap Ray's start,
        # not to run ahead of it (a thread started just before the call could win that race).
        time.sleep(IMPORT_TORCH_DELAY_S)
        with contextlib.suppress(Exception):
            import torch  # noqa: F401

    thread = threading.Thread(target=run, name="apex-pong-import-torch", daemon=True)
    thread.start()
    return thread


def stop_ray() -> None:
    """Disconnect what :func:`start_ray` connected (a joined cluster keeps running); a local Ray's
    leftover processes are killed by its watchdog, and what :func:`start_ray` put into
    ``os.environ`` for it (its token, the loopback setting) is taken out again."""
    from apex_pong.apex.ray_watchdog import release_guard

    try:
        _disconnect()
        release_guard()
    finally:
        _restore_environment()


def wait_for_nodes(address: str, count: int, timeout_s: float = 300.0) -> int:
    """Wait until ``count`` nodes of the cluster at ``address`` are alive (asks the GCS only; the
    token comes from the environment as for any Ray client); returns how many are.

    Raises ValueError naming the address when they are not all there within ``timeout_s``.
    """
    import time

    from apex_pong.apex.ray_private import alive_node_count

    address = _resolve(address)
    deadline = time.monotonic() + timeout_s
    alive = 0
    while True:
        try:
            alive = alive_node_count(address, timeout_s=10)
        except Exception:  # the head is still starting
            alive = 0
        if alive >= count:
            return alive
        if time.monotonic() >= deadline:
            raise ValueError(
                f"ray_address={address!r} has {alive} live nodes after {timeout_s:.0f}s; waited for {count}"
            )
        time.sleep(2.0)


def _main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m apex_pong.apex.session")
    sub = parser.add_subparsers(dest="command", required=True)
    wait = sub.add_parser("wait-nodes", help="wait until N nodes of a cluster are alive")
    wait.add_argument("address")
    wait.add_argument("count", type=int)
    wait.add_argument("--timeout", type=float, default=300.0)
    args = parser.parse_args(argv)
    try:
        alive = wait_for_nodes(args.address, args.count, args.timeout)
    except ValueError as exc:
        print(f"apex-pong: error: {exc}", file=sys.stderr)
        return 2
    print(f"apex-pong: {alive} Ray nodes are up", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(_main())

"""Every use of Ray's private APIs, in one place, each behind a function with a test of its own
(``tests/apex/test_ray_private.py``): a Ray upgrade that moves one fails loudly there.

Ray has no public equivalent for these (checked against Ray 2.x's ``ray.util.state``, which needs
the dashboard's state server, off in a local run here):

- :func:`actor_state`: an actor's state in the GCS's actor table (ALIVE, RESTARTING, DEAD);
- :func:`local_node_processes`: the processes the driver's local Ray node started (the watchdog
  that stops them if the driver dies);
- :func:`resolve_auto_address`: the address ``ray_address='auto'`` stands for;
- :func:`set_cluster_mode`: Ray's import-time reading of ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER``
  style switches (``ENABLE_RAY_CLUSTER``), set again after the environment changed;
- :func:`reload_auth_token`: Ray's per-process cache of its token settings, dropped;
- :func:`alive_node_count`: the GCS's count of live nodes, without joining the cluster.
"""

from __future__ import annotations

import sys
from typing import Any

__all__ = [
    "actor_state",
    "alive_node_count",
    "cluster_mode",
    "local_node_processes",
    "reload_auth_token",
    "resolve_auto_address",
    "set_cluster_mode",
]


def actor_state(handle: Any) -> str | None:
    """Ray's state of an actor (``ALIVE``, ``RESTARTING``, ``DEAD``, ...), None when it cannot be read."""
    try:
        import ray

        info = ray._private.state.actors(handle._actor_id.hex())  # the GCS's actor table
        return str(info.get("State")) if info else None
    except Exception:
        return None


def local_node_processes() -> list[int]:
    """The pids of the processes this driver's local Ray node started ([] when it started none)."""
    import ray

    node = getattr(ray._private.worker, "_global_node", None)
    pids = []
    for infos in getattr(node, "all_processes", {}).values():
        for info in infos:
            pid = getattr(getattr(info, "process", None), "pid", None)
            if pid:
                pids.append(int(pid))
    return pids


def resolve_auto_address() -> str:
    """The address of the Ray cluster running on this machine (what ``auto`` means to Ray);
    raises what Ray raises when none runs here (a ConnectionError, among others)."""
    from ray._private.services import canonicalize_bootstrap_address_or_die

    return canonicalize_bootstrap_address_or_die("auto")


def set_cluster_mode(enabled: bool | None) -> bool:
    """Set Ray's import-time switch ``ENABLE_RAY_CLUSTER`` (False: a one-node Ray on loopback;
    None: read again from the environment, as Ray does at import). Returns whether Ray was
    imported (before it is, Ray reads the environment itself)."""
    constants = sys.modules.get("ray._private.ray_constants")
    if constants is None:
        return False
    if enabled is None:
        enabled = constants.env_bool(constants.ENABLE_RAY_CLUSTERS_ENV_VAR, not constants.IS_WINDOWS_OR_OSX)
    constants.ENABLE_RAY_CLUSTER = bool(enabled)
    return True


def cluster_mode() -> bool | None:
    """Ray's ``ENABLE_RAY_CLUSTER`` now (None before Ray is imported)."""
    constants = sys.modules.get("ray._private.ray_constants")
    return None if constants is None else bool(constants.ENABLE_RAY_CLUSTER)


def reload_auth_token() -> bool:
    """Make this process's Ray read ``RAY_AUTH_MODE`` and its token again from the environment
    (it caches them once per process). Returns whether there was a cache to drop."""
    if "ray._raylet" not in sys.modules:  # not read yet: Ray will read the environment as it is
        return False
    from ray._raylet import AuthenticationTokenLoader, Config

    Config.initialize("")
    AuthenticationTokenLoader.instance().reset_cache()
    return True


def alive_node_count(address: str, timeout_s: float = 10.0) -> int:
    """How many nodes the GCS at ``address`` counts alive (the token from the environment, as
    for any Ray client); raises what the GCS client raises when it cannot be asked."""
    from ray._raylet import GcsClient

    nodes = GcsClient(address=address).get_all_node_info(timeout=timeout_s)
    return sum(1 for info in nodes.values() if info.state == 0)  # GcsNodeInfo.ALIVE

"""One test per wrapper of Ray's private APIs (apex_pong.apex.ray_private): a Ray upgrade that
moves or changes one of them fails here, by name, rather than somewhere in a run."""

from __future__ import annotations

import os

import pytest

ray = pytest.importorskip("ray")

from apex_pong.apex import ray_private  # noqa: E402


def test_set_cluster_mode_sets_and_rereads_rays_switch(monkeypatch):
    import ray._private.ray_constants  # noqa: F401  (what the switch lives in)

    before = ray_private.cluster_mode()
    try:
        assert ray_private.set_cluster_mode(False) is True
        assert ray_private.cluster_mode() is False
        assert ray_private.set_cluster_mode(True) is True
        assert ray_private.cluster_mode() is True
        ray_private.set_cluster_mode(None)  # as Ray reads it at import
        from ray._private import ray_constants as c

        expected = c.env_bool(c.ENABLE_RAY_CLUSTERS_ENV_VAR, not c.IS_WINDOWS_OR_OSX)
        assert ray_private.cluster_mode() is expected
    finally:
        ray_private.set_cluster_mode(before)


def test_reload_auth_token_drops_rays_cached_token():
    import ray._raylet  # noqa: F401

    assert ray_private.reload_auth_token() is True


def test_resolve_auto_address_reads_what_ray_reads(monkeypatch):
    """``auto`` is the cluster Ray finds from this machine: RAY_ADDRESS first (Ray writes this
    machine's address for a loopback one)."""
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:6553")
    host, _, port = ray_private.resolve_auto_address().rpartition(":")
    assert port == "6553" and host


@pytest.fixture(scope="module")
def local_ray():
    from apex_pong.apex.session import start_ray, stop_ray

    if ray.is_initialized():
        ray.shutdown()
    start_ray(num_cpus=1)
    yield ray
    stop_ray()


@pytest.mark.integration
def test_actor_state_reads_the_gcs_actor_table(local_ray):
    @ray.remote(num_cpus=0)
    class Probe:
        def ping(self):
            return os.getpid()

    probe = Probe.remote()
    ray.get(probe.ping.remote())
    assert ray_private.actor_state(probe) == "ALIVE"
    ray.kill(probe, no_restart=True)
    import time

    deadline = time.time() + 30
    while ray_private.actor_state(probe) != "DEAD" and time.time() < deadline:
        time.sleep(0.2)
    assert ray_private.actor_state(probe) == "DEAD"
    assert ray_private.actor_state(object()) is None  # not an actor handle: unreadable, not a crash


@pytest.mark.integration
def test_local_node_processes_are_the_ray_processes_this_driver_started(local_ray):
    pids = ray_private.local_node_processes()
    assert pids and all(os.path.exists(f"/proc/{pid}") for pid in pids)
    names = set()
    for pid in pids:
        with open(f"/proc/{pid}/comm") as fh:
            names.add(fh.read().strip())
    assert any("gcs" in n or "raylet" in n for n in names), names


@pytest.mark.integration
def test_alive_node_count_asks_the_gcs(local_ray):
    address = ray.get_runtime_context().gcs_address
    assert ray_private.alive_node_count(address) == 1

"""The run's hot Ray calls leave no task events in Ray's GCS (benchmarks/README.md, the soak).

Ray's GCS keeps the events of every task (up to ``task_events_max_num_task_in_gcs``, 100,000,
then the ids of up to a million dropped attempts); an Ape-X run makes hundreds of actor calls a
second (adds, samples, priority updates, chunks, weight pulls, polls), so with task events on the
GCS grew for the first hour of every run. The actor classes are built with task events off; the
first test reads what Ray resolves for each hot method from the classes (no Ray started), the
second (integration) counts the tasks a real local Ray recorded.
"""

from __future__ import annotations

import base64
import json
import os

import pytest

pytest.importorskip("ray")

# Every method some process calls many times a run, per actor class builder.
HOT = {
    "actor": ("run_chunk", "flush", "ping"),
    "learner": ("get_weights", "stats", "set_progress", "state_dict", "ping"),
    "replay": ("add", "sample", "update_priorities", "parked", "stats", "actor_progress", "ping"),
}


def _classes() -> dict[str, object]:
    from apex_pong.apex.actor import apex_actor_class
    from apex_pong.apex.learner import apex_learner_class
    from apex_pong.apex.replay_actor import replay_shard_actor

    return {
        "actor": apex_actor_class(0.5),
        "learner": apex_learner_class(1.0),
        "replay": replay_shard_actor(),
    }


def _command_lines() -> list[list[str]]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/cmdline", "rb") as fh:
                    argv = [a.decode(errors="replace") for a in fh.read().split(b"\0") if a]
            except OSError:
                continue
            if argv:
                out.append(argv)
    return out


def _task_events(cls: object, method: str) -> bool:
    """What a handle of ``cls`` does for ``method``: its own setting, else the actor's default
    (``ActorHandle._actor_method_call``: ``method_enable_task_events.get(name, default)``)."""
    default = cls._default_options.get("enable_task_events")  # type: ignore[attr-defined]
    per_method = cls.__ray_metadata__.method_meta.enable_task_events  # type: ignore[attr-defined]
    value = per_method.get(method, default)
    return True if value is None else bool(value)  # Ray's default: on


@pytest.mark.parametrize("kind", sorted(HOT))
def test_hot_methods_have_task_events_off(kind: str) -> None:
    cls = _classes()[kind]  # building a Ray actor class needs no running Ray
    on = [m for m in HOT[kind] if _task_events(cls, m)]
    assert not on, f"{kind}: task events on for {on}"


@pytest.mark.integration
@pytest.mark.slow
def test_a_local_ray_records_no_task_of_the_hot_calls(monkeypatch) -> None:
    """Calls from the driver and from an actor that found the shard by name (as the Ape-X
    actors do for their ``add``) leave no task of the shard's in the GCS; the caller's do.

    Ray's state API (``list_tasks``) is served by the dashboard, which the runner's local Ray
    leaves out, so this Ray has one."""
    import secrets
    import shutil
    import tempfile
    import time

    import ray
    from ray.util.state import list_tasks

    from apex_pong.apex.session import refresh_ray_token
    from apex_pong.config import TrainConfig

    if ray.is_initialized():
        pytest.skip("a Ray is already connected in this process")
    temp = tempfile.mkdtemp(prefix="apex-te-", dir="/tmp")  # short: Ray's socket paths
    monkeypatch.setenv("RAY_AUTH_MODE", "token")  # no token file written outside the temp dir
    monkeypatch.setenv("RAY_AUTH_TOKEN", secrets.token_hex(32))
    # Ray caches the token it read first in a process: a test before this one in the same
    # process (another pytest-xdist file) may have had it read an older one.
    refresh_ray_token()
    ray.init(
        num_cpus=2, include_dashboard=True, dashboard_host="127.0.0.1", _node_ip_address="127.0.0.1",
        _temp_dir=temp, log_to_driver=False,
    )  # fmt: skip
    try:
        cfg = TrainConfig(obs="state", replay_capacity=1000, learning_starts=10, batch_size=8).to_dict()
        shard = _classes()["replay"].options(name="te-shard").remote(cfg, (6,), 0)

        @ray.remote(num_cpus=0)
        class Caller:
            def __init__(self, by_name: str) -> None:
                self.shard = ray.get_actor(by_name)

            def parked(self, n: int) -> int:
                return sum(ray.get([self.shard.parked.remote() for _ in range(n)]))

        caller = Caller.remote("te-shard")
        for _ in range(20):
            ray.get(shard.stats.remote())
            ray.get(shard.sample.remote(8))
        ray.get(caller.parked.remote(20))
        address = ray.get_runtime_context().gcs_address
        deadline = time.monotonic() + 30
        names: list[str] = []
        while time.monotonic() < deadline:  # task events reach the GCS about once a second
            names = [t.name for t in list_tasks(address=address, limit=10_000, raise_on_missing_output=False)]
            if any(n.endswith("Caller.parked") for n in names):
                break
            time.sleep(1)
        assert any(n.endswith("Caller.parked") for n in names), names  # the check sees tasks
        time.sleep(2)  # the shard's, had it any, were sent with or before the caller's
        names = [t.name for t in list_tasks(address=address, limit=10_000, raise_on_missing_output=False)]
        assert not [n for n in names if "ReplayShardActor." in n], names
    finally:
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)
        monkeypatch.undo()
        refresh_ray_token()  # the next Ray of this process reads the environment's own again


def test_local_ray_caps_the_gcs_task_store() -> None:
    """The caps start_ray gives a local Ray are Ray settings (a misspelt one would be ignored),
    each below Ray's default."""
    import ray._raylet

    from apex_pong.apex.session import RAY_SYSTEM_CONFIG

    assert RAY_SYSTEM_CONFIG
    for key, value in RAY_SYSTEM_CONFIG.items():
        default = getattr(ray._raylet.Config, key)()  # AttributeError: not a Ray setting
        assert 0 < value < default, (key, value, default)


@pytest.mark.integration
@pytest.mark.slow
def test_start_ray_applies_the_caps(monkeypatch) -> None:
    import shutil
    import tempfile

    import ray
    import ray._raylet

    from apex_pong.apex.session import RAY_SYSTEM_CONFIG, start_ray, stop_ray

    if ray.is_initialized():
        pytest.skip("a Ray is already connected in this process")
    temp = tempfile.mkdtemp(prefix="apex-te-", dir="/tmp")
    monkeypatch.setenv("APEX_PONG_RAY_TEMP_DIR", temp)
    assert start_ray(num_cpus=1)
    try:
        for key, value in RAY_SYSTEM_CONFIG.items():  # the driver's copy
            assert getattr(ray._raylet.Config, key)() == value
        gcs = [argv for argv in _command_lines() if argv[0].endswith("gcs_server") and temp in " ".join(argv)]
        assert len(gcs) == 1, gcs
        (encoded,) = [a.split("=", 1)[1] for a in gcs[0] if a.startswith("--config_list=")]
        started_with = json.loads(base64.b64decode(encoded))
        assert {k: started_with.get(k) for k in RAY_SYSTEM_CONFIG} == RAY_SYSTEM_CONFIG
    finally:
        stop_ray()
        shutil.rmtree(temp, ignore_errors=True)

"""A local Ray's token and loopback settings leave os.environ with it (no Ray is started here).

``start_ray`` puts a random ``RAY_AUTH_TOKEN`` (and ``RAY_AUTH_MODE``) and the loopback setting
into this process's environment for the Ray it starts; ``stop_ray`` takes out what it put there,
so that a later ``ray.init(address=...)`` of the same process presents the user's token (or
none), not the dead local one's. A token or setting the user had is never touched.
"""

from __future__ import annotations

import os

import pytest

from apex_pong.apex import session

NAMES = ("RAY_AUTH_TOKEN", "RAY_AUTH_MODE", *session.LOOPBACK_ENV)


@pytest.fixture
def fake_ray(monkeypatch):
    """``ray.init`` records the environment it would start Ray with; nothing is started."""
    ray = pytest.importorskip("ray")
    seen: list[dict[str, str | None]] = []
    state = {"up": False}

    def init(**kwargs):
        seen.append({name: os.environ.get(name) for name in NAMES})
        state["up"] = True

    monkeypatch.setattr(ray, "init", init)
    monkeypatch.setattr(ray, "is_initialized", lambda: state["up"])
    monkeypatch.setattr(ray, "shutdown", lambda: state.update(up=False))
    monkeypatch.setattr("apex_pong.apex.ray_watchdog.guard_local_ray", lambda: None)
    monkeypatch.setattr("apex_pong.apex.ray_watchdog.release_guard", lambda: None)
    monkeypatch.setattr(session, "_import_torch_beside", lambda: None)
    refreshed = []
    monkeypatch.setattr(session, "refresh_ray_token", lambda: refreshed.append(dict(os.environ)))
    constants = pytest.importorskip("ray._private.ray_constants")
    monkeypatch.setattr(constants, "ENABLE_RAY_CLUSTER", constants.ENABLE_RAY_CLUSTER)
    for name in NAMES:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(session, "_env_set_here", {}, raising=False)  # nothing left from before
    return seen, state, refreshed, constants


def test_stop_ray_takes_out_the_token_it_set(fake_ray):
    seen, _, refreshed, constants = fake_ray
    cluster_before = constants.ENABLE_RAY_CLUSTER
    assert session.start_ray(num_cpus=1)
    started_with = seen[-1]
    assert started_with["RAY_AUTH_MODE"] == "token" and len(started_with["RAY_AUTH_TOKEN"]) == 64
    assert started_with["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] == "0" and not constants.ENABLE_RAY_CLUSTER
    session.stop_ray()
    assert {name: os.environ.get(name) for name in NAMES} == dict.fromkeys(NAMES)
    assert cluster_before == constants.ENABLE_RAY_CLUSTER
    # Ray's cached token is dropped after the restore: a later join reads the environment anew.
    assert "RAY_AUTH_TOKEN" not in refreshed[-1]


def test_a_second_local_ray_gets_a_new_token_and_it_goes_too(fake_ray):
    seen, _, _, _ = fake_ray
    assert session.start_ray(num_cpus=1)
    session.stop_ray()
    assert session.start_ray(num_cpus=1)
    assert seen[1]["RAY_AUTH_TOKEN"] != seen[0]["RAY_AUTH_TOKEN"]
    session.stop_ray()
    assert "RAY_AUTH_TOKEN" not in os.environ and "RAY_AUTH_MODE" not in os.environ


def test_the_users_own_token_and_settings_are_left_alone(fake_ray, monkeypatch):
    seen, _, _, _ = fake_ray
    monkeypatch.setenv("RAY_AUTH_TOKEN", "users-token")
    monkeypatch.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "1")
    assert session.start_ray(num_cpus=1)
    assert seen[-1]["RAY_AUTH_TOKEN"] == "users-token" and seen[-1]["RAY_AUTH_MODE"] is None
    assert seen[-1]["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] == "0"  # loopback for the local Ray
    session.stop_ray()
    assert os.environ["RAY_AUTH_TOKEN"] == "users-token" and "RAY_AUTH_MODE" not in os.environ
    assert os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] == "1"  # the user's value is back


def test_a_token_the_user_set_while_the_run_went_on_is_kept(fake_ray):
    assert session.start_ray(num_cpus=1)
    os.environ["RAY_AUTH_TOKEN"] = "set-meanwhile"
    session.stop_ray()
    assert os.environ["RAY_AUTH_TOKEN"] == "set-meanwhile"
    assert "RAY_AUTH_MODE" not in os.environ  # unchanged since start_ray set it: taken out


def test_ray_started_by_someone_else_changes_nothing(fake_ray):
    _, state, _, constants = fake_ray
    state["up"] = True  # a notebook's or a fixture's Ray
    cluster_before = constants.ENABLE_RAY_CLUSTER
    assert session.start_ray(num_cpus=1) is False
    assert {name: os.environ.get(name) for name in NAMES} == dict.fromkeys(NAMES)
    assert cluster_before == constants.ENABLE_RAY_CLUSTER


def test_a_failed_start_leaves_nothing_behind(fake_ray, monkeypatch):
    import ray

    def refuse(**kwargs):
        raise RuntimeError("no room for Ray")

    monkeypatch.setattr(ray, "init", refuse)
    with pytest.raises(RuntimeError):
        session.start_ray(num_cpus=1)
    assert {name: os.environ.get(name) for name in NAMES} == dict.fromkeys(NAMES)

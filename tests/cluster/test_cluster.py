"""`apex-pong cluster`: .env and its secrets, argument handling and the refusals, without Docker.

The refusals run the real CLI with PATH set to a folder of stand-in `docker`/`docker-compose`
scripts (or none): no engine, no compose tool, a port already taken. The compose file's own
hardening (passwords, health checks, published addresses) is checked by reading it.
"""

from __future__ import annotations

import os
import re
import socket
import stat
from pathlib import Path

import pytest
import yaml

from apex_pong.cli import main
from apex_pong.cluster import settings as cluster

ROOT = Path(__file__).resolve().parents[2]


# ---------------------------------------------------------------------- .env
def test_first_use_makes_every_secret_in_a_private_file(tmp_path):
    env_file = tmp_path / ".env"
    values, made = cluster.ensure_env(env_file, {"APEX_NUM_ACTORS": "8"})
    assert sorted(made) == sorted(cluster.SECRETS)
    assert stat.S_IMODE(env_file.stat().st_mode) == 0o600
    assert values["APEX_NUM_ACTORS"] == "8"
    assert len(values["RAY_AUTH_TOKEN"]) == 64 and int(values["RAY_AUTH_TOKEN"], 16) >= 0
    assert len(values["REDIS_PASSWORD"]) >= 32 and len(values["GRAFANA_ADMIN_PASSWORD"]) >= 20
    assert len({values[k] for k in cluster.SECRETS}) == 3
    assert [p.name for p in tmp_path.iterdir()] == [".env"]  # no temporary file left


def test_secrets_are_kept_and_settings_updated(tmp_path):
    env_file = tmp_path / ".env"
    first, _ = cluster.ensure_env(env_file, {"APEX_NUM_ACTORS": "4"})
    with env_file.open("a") as f:
        f.write("# mine\nMY_SETTING=yes\n")
    env_file.chmod(0o644)
    second, made = cluster.ensure_env(env_file, {"APEX_NUM_ACTORS": "16", "APEX_WORKERS": "4"})
    assert made == []
    assert all(second[k] == first[k] for k in cluster.SECRETS)
    assert second["APEX_NUM_ACTORS"] == "16" and second["APEX_WORKERS"] == "4"
    assert second["MY_SETTING"] == "yes" and "# mine" in env_file.read_text()
    assert env_file.read_text().count("APEX_NUM_ACTORS=") == 1
    assert stat.S_IMODE(env_file.stat().st_mode) == 0o600


def test_a_secret_already_set_by_the_user_is_not_replaced(tmp_path):
    env_file = tmp_path / ".env"
    env_file.write_text("RAY_AUTH_TOKEN=abc123\n")
    values, made = cluster.ensure_env(env_file, {})
    assert values["RAY_AUTH_TOKEN"] == "abc123"
    assert "RAY_AUTH_TOKEN" not in made and len(made) == 2


def test_a_line_break_in_a_setting_is_refused(tmp_path):
    with pytest.raises(cluster.ClusterError, match="line break"):
        cluster.ensure_env(tmp_path / ".env", {"APEX_TRAIN_ARGS": "--lr 1\nRAY_AUTH_TOKEN=x"})
    assert not (tmp_path / ".env").exists()


def test_env_is_ignored_by_git_and_the_example_lists_every_setting():
    assert ".env" in (ROOT / ".gitignore").read_text().splitlines()
    used = set()
    for f in [ROOT / "docker-compose.yml", *sorted((ROOT / "deploy" / "compose").glob("*.yml"))]:
        used |= set(re.findall(r"\$\{([A-Z][A-Z0-9_]*)", f.read_text()))
    listed = set(cluster.read_env(ROOT / ".env.example")) | {
        line.split("=", 1)[0] for line in (ROOT / ".env.example").read_text().splitlines() if "=" in line
    }
    assert used - listed == set()
    assert all(not cluster.read_env(ROOT / ".env.example").get(k) for k in cluster.SECRETS)


# ---------------------------------------------------------------------- train options
def test_train_options_become_flags():
    text = cluster.train_args_text({"obs": "state", "lr": 0.0003, "hidden": [64, 64], "dueling": False})
    assert text == "--obs state --lr 0.0003 --hidden 64,64 --no-dueling"


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"ray_address": "x:1"}, "--ray-address is set by the cluster"),
        ({"metrics_port": 9}, "--metrics-port is set by the cluster"),
        ({"redis_url": "redis://h"}, "--redis-url is set by the cluster"),
        ({"lr": -1.0}, "lr"),
        ({"env_preset": "no-such-preset"}, "env_preset"),
    ],
)
def test_bad_train_options_are_refused(overrides, message):
    with pytest.raises(cluster.ClusterError, match=message):
        cluster.train_args_text(overrides)


# ---------------------------------------------------------------------- refusals, through the CLI
def _bin(tmp_path: Path, **scripts: str) -> Path:
    """A folder with stand-in executables (name -> shell body) to put alone on PATH."""
    folder = tmp_path / "bin"
    folder.mkdir(exist_ok=True)
    for name, body in scripts.items():
        path = folder / name.replace("_", "-")
        path.write_text("#!/bin/sh\n" + body + "\n")
        path.chmod(0o755)
    return folder


ENGINE_OK = 'case "$1" in version) echo 20.10.24; exit 0;; compose) exit 1;; *) exit 0;; esac'
COMPOSE_OK = "exit 0"  # version, ps -a -q (nothing running), ...


def _up(tmp_path, capsys, *extra: str) -> tuple[int, str]:
    """`apex-pong cluster up ...`: its exit status (argparse's own refusals exit 2 too) and stderr."""
    try:
        rc = main(["cluster", "up", "--project-dir", str(ROOT), "--env-file", str(tmp_path / ".env"), *extra])
    except SystemExit as exc:
        rc = exc.code
    return rc, capsys.readouterr().err


@pytest.mark.parametrize(
    ("scripts", "message"),
    [
        ({}, "no Docker: install Docker"),
        ({"docker": "exit 1"}, "no Docker engine answers"),
        ({"docker": ENGINE_OK}, "no compose tool"),
        ({"docker": ENGINE_OK, "docker_compose": "exit 1"}, "no compose tool"),
    ],
)
def test_no_engine_or_no_compose_tool_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys, scripts, message):
    monkeypatch.setenv("PATH", str(_bin(tmp_path, **scripts)))
    rc, err = _up(tmp_path, capsys, "--num-actors", "2")
    assert rc == 2
    assert err.count("\n") == 1 and message in err, err
    assert not (tmp_path / ".env").exists()


def test_a_taken_port_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PATH", str(_bin(tmp_path, docker=ENGINE_OK, docker_compose=COMPOSE_OK)))
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        rc, err = _up(tmp_path, capsys, "--num-actors", "2", "--prometheus-port", str(port))
    assert rc == 2
    assert err.count("\n") == 1
    assert f"port 127.0.0.1:{port} (PROMETHEUS_PORT) is already taken" in err and "--prometheus-port" in err
    assert not (tmp_path / ".env").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--num-actors", "0"], "--num-actors=0 is out of range"),
        (["--workers", "0"], "--workers=0 is out of range"),
        (["--grafana-port", "70000"], "GRAFANA_PORT=70000 is out of range"),
        (["--ray-address", "h:1"], "--ray-address is set by the cluster"),
        (["--algo", "nope"], "algo"),
    ],
)
def test_bad_up_arguments_exit_2_before_docker_is_asked(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.setenv("PATH", str(_bin(tmp_path)))  # no docker at all: the arguments fail first
    rc, err = _up(tmp_path, capsys, *argv)
    assert rc == 2 and err.count("\n") == 1 and message in err, err


def test_up_passes_settings_and_scale_to_compose(tmp_path, monkeypatch, capsys):
    """With stand-ins that record their arguments: .env holds the settings, compose gets them."""
    log = tmp_path / "calls.log"
    compose = f'echo "$@" >> {log}; exit 0'
    monkeypatch.setenv("PATH", str(_bin(tmp_path, docker=ENGINE_OK, docker_compose=compose)))
    rc, err = _up(tmp_path, capsys, "--num-actors", "8", "--workers", "4", "--no-wait", "--obs", "state",
                  "--grafana-port", "3999", "--prometheus-port", "3998",
                  "--metrics-publish-port", "3997")  # fmt: skip
    assert rc == 0, err
    env = cluster.read_env(tmp_path / ".env")
    assert env["APEX_NUM_ACTORS"] == "8" and env["APEX_WORKERS"] == "4"
    assert env["APEX_TRAIN_ARGS"] == "--obs state" and env["GRAFANA_PORT"] == "3999"
    calls = log.read_text()
    assert "--scale ray-worker=4" in calls and f"--env-file {tmp_path / '.env'}" in calls
    assert "ray-dashboard.yml" not in calls
    for secret in cluster.SECRETS:
        assert env[secret] not in calls and env[secret] not in err  # secrets stay in the file


def test_down_with_volumes(tmp_path, monkeypatch, capsys):
    log = tmp_path / "calls.log"
    monkeypatch.setenv("PATH", str(_bin(tmp_path, docker=ENGINE_OK, docker_compose=f'echo "$@" >> {log}')))
    rc = main(
        ["cluster", "down", "--volumes", "--project-dir", str(ROOT), "--env-file", str(tmp_path / ".env")]
    )
    assert rc == 0
    assert re.search(r"down --remove-orphans --timeout \d+ --volumes", log.read_text())


# ---------------------------------------------------------------------- the compose file itself
@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_every_published_port_binds_the_publish_host(compose):
    published = [p for s in compose["services"].values() for p in s.get("ports", [])]
    assert published and all(p.startswith("${APEX_PUBLISH_HOST:-127.0.0.1}:") for p in published)
    extra = yaml.safe_load((ROOT / "deploy" / "compose" / "ray-dashboard.yml").read_text())
    assert all(
        p.startswith("${APEX_PUBLISH_HOST:-127.0.0.1}:") for p in extra["services"]["ray-head"]["ports"]
    )
    assert not any("8265" in p for p in compose["services"]["ray-head"].get("ports", []))


def test_redis_has_a_password_protected_mode_and_an_aof_volume(compose):
    redis = compose["services"]["redis"]
    text = " ".join(redis["command"])
    assert "requirepass" in text and "--protected-mode yes" in text and "--appendonly yes" in text
    assert "$$REDIS_PASSWORD" in text and redis["environment"]["REDIS_PASSWORD"].startswith(
        "${REDIS_PASSWORD:?"
    )
    assert any(v.startswith("redis-data:/data") for v in redis["volumes"])
    assert "REDISCLI_AUTH" in " ".join(redis["healthcheck"]["test"])


def test_no_default_secret(compose):
    env = compose["services"]["grafana"]["environment"]
    assert env["GF_SECURITY_ADMIN_PASSWORD"].startswith("${GRAFANA_ADMIN_PASSWORD:?")
    text = (ROOT / "docker-compose.yml").read_text()
    assert ":-admin}" not in text and "--protected-mode no" not in text
    assert compose["x-ray-env"]["RAY_AUTH_TOKEN"].startswith("${RAY_AUTH_TOKEN:?")


def test_health_checks_and_healthy_dependencies(compose):
    services = compose["services"]
    for name in ("redis", "ray-head", "prometheus", "grafana"):
        assert "healthcheck" in services[name], name
    assert services["ray-head"]["depends_on"]["redis"]["condition"] == "service_healthy"
    assert services["ray-worker"]["depends_on"]["ray-head"]["condition"] == "service_healthy"
    assert services["grafana"]["depends_on"]["prometheus"]["condition"] == "service_healthy"


def test_dockerfile_base_image_is_a_build_argument():
    text = (ROOT / "deploy" / "Dockerfile").read_text()
    assert "ARG BASE_IMAGE=python:3.11-slim-bookworm" in text and "FROM ${BASE_IMAGE}" in text


def test_cluster_command_is_registered():
    with pytest.raises(SystemExit) as info:
        main(["cluster", "--help"])
    assert info.value.code == 0
    assert os.environ.get("PATH")  # unchanged by the tests above (monkeypatch restores it)


def test_train_sh_says_what_it_runs_without_a_password(tmp_path):
    """train.sh prints the command it runs (with the compose settings turned into flags), but a
    password inside a URL is shown as ***."""
    import subprocess

    fake = tmp_path / "apex-pong"
    fake.write_text('#!/bin/sh\necho "ran: $*"\n')
    fake.chmod(0o755)
    env = {
        **os.environ,
        "APEX_BIN": str(fake),
        "APEX_NUM_ACTORS": "0",
        "APEX_REDIS_URL": "redis://:s3cret-pw@redis:6379/0",
        "APEX_TRAIN_ARGS": "--obs state",
    }
    script = ROOT / "deploy" / "entrypoints" / "train.sh"
    out = subprocess.run([str(script), "--seed", "3"], env=env, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    said = out.stderr.strip().splitlines()[-1]
    assert said.startswith("train.sh: ") and "--num-actors 0" in said and "--obs state" in said
    assert "--seed 3" in said and "redis://:***@redis:6379/0" in said
    assert "s3cret-pw" not in out.stderr
    assert "s3cret-pw" in out.stdout  # the trainer itself gets the real URL

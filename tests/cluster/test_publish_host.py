"""`cluster up --publish-host` other than loopback says which services other machines can reach.

Prometheus and the trainer's /metrics have no authentication: ``--publish-host 0.0.0.0`` put
them on every interface without a word. Without Docker: stand-in ``docker`` scripts on PATH.
"""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from apex_pong.cli import main
from apex_pong.cluster.exposure import is_loopback
from apex_pong.cluster.settings import read_env

ROOT = Path(__file__).resolve().parents[2]
ENGINE_OK = 'case "$1" in version) echo 20.10.24; exit 0;; compose) exit 1;; *) exit 0;; esac'


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("0.0.0.0", 0))
        return s.getsockname()[1]


def _up(tmp_path, monkeypatch, capsys, *extra: str) -> tuple[int, list[str]]:
    folder = tmp_path / "bin"
    folder.mkdir(exist_ok=True)
    for name, body in {"docker": ENGINE_OK, "docker-compose": "exit 0"}.items():
        (folder / name).write_text("#!/bin/sh\n" + body + "\n")
        (folder / name).chmod(0o755)
    monkeypatch.setenv("PATH", str(folder))
    ports = []
    for flag in ("--grafana-port", "--prometheus-port", "--metrics-publish-port", "--ray-dashboard-port"):
        ports += [flag, str(_free_port())]
    argv = ["cluster", "up", "--project-dir", str(ROOT), "--env-file", str(tmp_path / ".env"), "--no-wait"]
    rc = main([*argv, *ports, *extra])
    return rc, capsys.readouterr().err.splitlines()


def _warnings(lines: list[str]) -> list[str]:
    return [line for line in lines if "warning" in line]


def test_every_interface_is_one_warning_naming_the_reachable_services(tmp_path, monkeypatch, capsys):
    rc, err = _up(tmp_path, monkeypatch, capsys, "--publish-host", "0.0.0.0", "--ray-dashboard")
    assert rc == 0, err
    env = read_env(tmp_path / ".env")
    (warning,) = _warnings(err)
    assert warning.startswith("apex-pong cluster: warning: --publish-host='0.0.0.0' is not a loopback")
    for name, key in (("Prometheus", "PROMETHEUS_PORT"), ("/metrics", "APEX_METRICS_PUBLISH_PORT"),
                      ("Grafana", "GRAFANA_PORT"), ("Ray dashboard", "RAY_DASHBOARD_PORT")):  # fmt: skip
        assert f"{name} on port {env[key]}" in warning, (name, warning)
    assert "no authentication" in warning


def test_loopback_says_nothing(tmp_path, monkeypatch, capsys):
    rc, err = _up(tmp_path, monkeypatch, capsys)
    assert rc == 0, err
    assert not _warnings(err)


@pytest.mark.parametrize(
    ("host", "loopback"),
    [("127.0.0.1", True), ("127.0.1.1", True), ("::1", True), ("localhost", True),
     ("0.0.0.0", False), ("::", False), ("192.0.2.7", False), ("", False)],
)  # fmt: skip
def test_what_counts_as_loopback(host, loopback):
    assert is_loopback(host) is loopback

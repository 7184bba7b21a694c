"""`apex-pong train --metrics-host` other than loopback warns: /metrics has no authentication."""

from __future__ import annotations

import socket

import pytest

from apex_pong.cli import main
from tests.cli.conftest import TINY


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("0.0.0.0", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("host", ["0.0.0.0", "127.0.0.1"])
def test_a_non_loopback_exporter_is_one_warning(tmp_path, monkeypatch, capsys, host):
    monkeypatch.setenv("APEX_FINAL_SCRAPE_S", "0")
    port = _free_port()
    argv = ["train", "--run-dir", str(tmp_path / "r"), *TINY, "--env-steps", "64", "--eval-episodes", "0",
            "--metrics-port", str(port), "--metrics-host", host]  # fmt: skip
    assert main(argv) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if ": warning:" in line]
    if host == "127.0.0.1":
        assert warnings == []
        return
    (warning,) = warnings
    assert warning.startswith("apex-pong train: warning: --metrics-host='0.0.0.0' is not a loopback address")
    assert f"/metrics on port {port} (no authentication)" in warning


def test_no_exporter_no_warning(tmp_path, capsys):
    argv = ["train", "--run-dir", str(tmp_path / "r"), *TINY, "--env-steps", "64", "--eval-episodes", "0",
            "--metrics-port", "0", "--metrics-host", "0.0.0.0"]  # fmt: skip
    assert main(argv) == 0
    assert ": warning:" not in capsys.readouterr().err

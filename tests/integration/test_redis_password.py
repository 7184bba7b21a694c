"""A real redis-server behind a password (``requirepass``, protected mode on), as in the compose
cluster: the store takes the password from the URL or from REDIS_PASSWORD, refuses a wrong or
missing one with one line, and never prints it."""

from __future__ import annotations

import os
import secrets
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from apex_pong.store import RedisStore

pytestmark = pytest.mark.integration


@pytest.fixture
def locked_redis(tmp_path: Path, services):
    """redis-server on 127.0.0.1:<ephemeral> with a password given on stdin; yields (port, password)."""
    binary = services.require_binary("redis-server")
    password = secrets.token_hex(16)
    port = services.free_port()
    log = (tmp_path / "redis.log").open("wb")
    proc = subprocess.Popen(
        [binary, "-", "--bind", "127.0.0.1", "--port", str(port), "--save", "", "--appendonly", "yes",
         "--dir", str(tmp_path), "--protected-mode", "yes"],
        stdin=subprocess.PIPE, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    proc.stdin.write(f'requirepass "{password}"\n'.encode())
    proc.stdin.close()

    def answers() -> bool:
        with socket.create_connection(("127.0.0.1", port), timeout=1) as conn:
            conn.sendall(b"PING\r\n")
            return conn.recv(64).startswith(b"-NOAUTH")

    services.wait_until(answers, 15, "redis-server with requirepass")
    yield port, password
    proc.terminate()
    proc.wait(15)
    log.close()


def test_password_from_the_url(locked_redis):
    port, password = locked_redis
    store = RedisStore(f"redis://:{password}@127.0.0.1:{port}/0", "run-a")
    store.write_run(status="running")
    assert store.read_run() == {"status": "running"}
    assert password not in store.shown_url
    store.close()


def test_password_from_the_environment(locked_redis, monkeypatch):
    port, password = locked_redis
    monkeypatch.setenv("REDIS_PASSWORD", password)
    store = RedisStore(f"redis://127.0.0.1:{port}/0", "run-b")
    store.write_run(status="running")
    assert store.read_run()["status"] == "running"
    store.close()


@pytest.mark.parametrize("how", ["none", "wrong-env", "wrong-url"])
def test_missing_or_wrong_password_is_one_line_without_the_password(locked_redis, monkeypatch, how):
    port, password = locked_redis
    monkeypatch.delenv("REDIS_PASSWORD", raising=False)
    url = f"redis://127.0.0.1:{port}/0"
    wrong = "not-" + password[:8]
    if how == "wrong-env":
        monkeypatch.setenv("REDIS_PASSWORD", wrong)
    elif how == "wrong-url":
        url = f"redis://:{wrong}@127.0.0.1:{port}/0"
    with pytest.raises(ValueError, match="could not be reached") as info:
        RedisStore(url, "run-c")
    text = str(info.value)
    assert "\n" not in text and wrong not in text and password not in text
    assert "REDIS_PASSWORD" in text


def test_train_cli_refuses_a_wrong_password_with_exit_2(locked_redis, tmp_path):
    port, password = locked_redis
    wrong = "bad-" + password[:6]
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "apex_pong.cli", "train", "--obs", "state", "--env-steps", "100",
         "--redis-url", f"redis://:{wrong}@127.0.0.1:{port}/0", "--run-dir", str(run_dir), "--no-progress"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and wrong not in proc.stderr and "***" in lines[0]
    assert not run_dir.exists()


def _holds(path: Path, secret: bytes) -> bool:
    return path.is_file() and secret in path.read_bytes()


def test_a_password_in_the_url_is_saved_nowhere_and_a_resume_takes_it_from_the_environment(
    locked_redis, tmp_path
):
    """config.toml, summary.json, the checkpoint, every other file of the run and the Redis
    ``run`` record keep the URL without its password; resuming that run reads the password from
    REDIS_PASSWORD (the saved URL has none)."""
    port, password = locked_redis
    run_dir = tmp_path / "run"
    common = ["--obs", "state", "--points-to-win", "2", "--hidden", "32", "--learning-starts", "100",
              "--eval-episodes", "0", "--checkpoint-interval", "200", "--metrics-port", "0",
              "--no-progress"]  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "REDIS_PASSWORD"}
    first = subprocess.run(
        [sys.executable, "-m", "apex_pong.cli", "train", *common, "--env-steps", "400",
         "--redis-url", f"redis://:{password}@127.0.0.1:{port}/0", "--run-dir", str(run_dir)],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert first.returncode == 0, first.stderr[-3000:]
    assert password not in first.stdout + first.stderr
    files = [p for p in run_dir.rglob("*") if p.is_file()]
    assert {"config.toml", "summary.json", "checkpoint.pt"} <= {p.name for p in files}
    assert [p.name for p in files if _holds(p, password.encode())] == []
    assert f'redis_url = "redis://127.0.0.1:{port}/0"' in (run_dir / "config.toml").read_text()
    import redis

    client = redis.Redis(host="127.0.0.1", port=port, password=password)
    record = client.hgetall(f"apex-pong:{run_dir.name}:run")
    client.close()
    assert record and not [k for k, v in record.items() if password.encode() in v], record.keys()

    # The resume: no password on the command line nor in the saved URL; REDIS_PASSWORD has it.
    again = subprocess.run(
        [sys.executable, "-m", "apex_pong.cli", "train", "--resume", str(run_dir), "--env-steps", "600"],
        capture_output=True, text=True, timeout=300, env={**env, "REDIS_PASSWORD": password},
    )  # fmt: skip
    assert again.returncode == 0, again.stderr[-3000:]
    assert [p.name for p in run_dir.rglob("*") if _holds(p, password.encode())] == []

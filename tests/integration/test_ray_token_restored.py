"""After a local run, the same process joins a cluster with the user's own token.

``start_ray`` gives its local Ray a random ``RAY_AUTH_TOKEN``; left in ``os.environ`` it took
precedence over the user's ``RAY_AUTH_TOKEN_PATH``, and a later ``ray.init(address=...)`` of the
process (the Python API, a notebook) presented the dead local Ray's token and was refused.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]


def test_a_join_after_a_local_run_presents_the_users_token(tmp_path, services):
    ray_bin = Path(sys.executable).with_name("ray")
    if not ray_bin.exists():
        pytest.skip(f"no 'ray' next to {sys.executable}: pip install 'ray[default]'")
    token_file = tmp_path / "cluster_token"
    token_file.write_text(secrets.token_hex(32))
    token_file.chmod(0o600)
    head_dir = Path(tempfile.mkdtemp(prefix="apxtok", dir="/tmp"))  # Ray's socket paths are short
    local_dir = Path(tempfile.mkdtemp(prefix="apxloc", dir="/tmp"))
    port = services.free_port()
    dropped = ("RAY_AUTH_TOKEN", "RAY_AUTH_MODE", "RAY_ADDRESS")
    base = {k: v for k, v in os.environ.items() if k not in dropped}
    # The user's own settings for their cluster: its token in a file, and (a head on 127.0.0.1)
    # the loopback setting, without which Ray maps 127.0.0.1 to the host's address.
    base.update(
        RAY_AUTH_TOKEN_PATH=str(token_file), HOME=str(tmp_path), RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0"
    )
    head_env = {**base, "RAY_AUTH_MODE": "token"}
    log = tmp_path / "head.log"
    with log.open("wb") as out:
        head = subprocess.Popen(
            [str(ray_bin), "start", "--head", "--block", "--node-ip-address=127.0.0.1", f"--port={port}",
             "--num-cpus=1", f"--temp-dir={head_dir}", "--include-dashboard=false", "--disable-usage-stats"],
            env=head_env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
    try:
        wait = subprocess.run(
            [sys.executable, "-m", "apex_pong.apex.session", "wait-nodes", f"127.0.0.1:{port}", "1",
             "--timeout", "180"],
            env=head_env, cwd=ROOT, capture_output=True, text=True, timeout=240,
        )  # fmt: skip
        assert wait.returncode == 0, wait.stderr + log.read_text()[-3000:]
        code = (
            "import os, ray\n"
            "from apex_pong.apex.session import start_ray, stop_ray\n"
            "assert 'RAY_AUTH_TOKEN' not in os.environ and 'RAY_AUTH_MODE' not in os.environ\n"
            "assert start_ray(num_cpus=1)\n"
            "assert ray.get(ray.remote(lambda: 1).remote()) == 1\n"
            "stop_ray()\n"
            "assert 'RAY_AUTH_TOKEN' not in os.environ, 'the local Ray token stayed'\n"
            "os.environ['RAY_AUTH_MODE'] = 'token'  # the user's, for their cluster\n"
            f"ray.init(address='127.0.0.1:{port}', log_to_driver=False)\n"
            "print(ray.get(ray.remote(num_cpus=0)(lambda: 7).remote()))\n"
            "ray.shutdown()\n"
        )
        driver_env = {**base, "APEX_PONG_RAY_TEMP_DIR": str(local_dir)}
        proc = subprocess.run(
            [sys.executable, "-c", code], env=driver_env, cwd=ROOT, capture_output=True, text=True,
            timeout=300,
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert proc.stdout.strip().splitlines()[-1] == "7"
    finally:
        head.terminate()  # `ray start --block` stops its own node on SIGTERM
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait(timeout=10)
        shutil.rmtree(head_dir, ignore_errors=True)
        shutil.rmtree(local_dir, ignore_errors=True)

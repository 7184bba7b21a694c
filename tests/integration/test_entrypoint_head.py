"""ray-head.sh fails as soon as its Ray head dies, instead of waiting out the trainer's timeouts.

The head runs on loopback inside a network namespace of this test (so its fixed ports collide
with nothing), with APEX_TRAIN=1 and the trainer waiting for three workers that never come
(APEX_WAIT_S=600). Once the head answers, its GCS server is killed: the script must exit 1 well
before that 600 s wait would have ended, and say why.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(1500)]

ROOT = Path(__file__).resolve().parents[2]
ENTRY = ROOT / "deploy" / "entrypoints"


def _children(pid: int) -> list[int]:
    """Every descendant of ``pid`` (from /proc)."""
    parent: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                text = Path(f"/proc/{entry}/stat").read_text()
                parent[int(entry)] = int(text[text.rindex(")") + 2 :].split()[1])
    found, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        found += kids
        todo += kids
    return found


def _comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


@pytest.fixture
def netns():
    if os.geteuid() != 0 or shutil.which("ip") is None or shutil.which("nsenter") is None:
        pytest.skip("needs root, ip (iproute2) and nsenter (util-linux)")
    name = f"apxhd-{secrets.token_hex(3)}"
    subprocess.run(["ip", "netns", "add", name], check=True, capture_output=True, timeout=30)
    subprocess.run(["ip", "-n", name, "link", "set", "lo", "up"], check=True, capture_output=True, timeout=30)
    try:
        yield name
    finally:
        pids = subprocess.run(["ip", "netns", "pids", name], capture_output=True, text=True).stdout
        for pid in pids.split():
            with contextlib.suppress(ProcessLookupError, ValueError):
                os.kill(int(pid), signal.SIGKILL)
        time.sleep(1)
        subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=30)


def test_head_script_exits_at_once_when_its_ray_head_dies(netns, tmp_path):
    temp = Path(f"/tmp/{netns}")  # short: Ray's Unix socket paths are limited
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_", "APEX_"))}
    env.update(PATH=f"{Path(sys.executable).parent}:{env.get('PATH', '/usr/bin:/bin')}", PYTHONPATH=str(ROOT),
               RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=secrets.token_hex(32), RAY_TEMP_DIR=str(temp),
               RAY_NUM_CPUS="1", RAY_HEAD_ARGS="--include-dashboard=false", APEX_TRAIN="1",
               APEX_NUM_ACTORS="2", APEX_WAIT_WORKERS="3", APEX_WAIT_S="600")  # fmt: skip
    log = tmp_path / "head.log"
    with log.open("wb") as out:
        cmd = ["nsenter", f"--net=/var/run/netns/{netns}", str(ENTRY / "ray-head.sh")]
        head = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        # The trainer's wait for its 3 workers (4 nodes) has begun once the head registered (the
        # script's own check of the head is a wait for 1 node).
        deadline = time.monotonic() + 900
        gcs = []
        while not (gcs and any("wait-nodes" in c and " 4 " in c for c in _cmdlines(head.pid))):
            assert head.poll() is None, log.read_text()[-3000:]
            assert time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(1)
            gcs = [p for p in _children(head.pid) if _comm(p) == "gcs_server"]
        os.kill(gcs[0], signal.SIGKILL)
        killed = time.monotonic()
        status = head.wait(timeout=240)  # the trainer alone would have waited 600 s
        text = log.read_text()
        assert status == 1, text[-3000:]
        assert "the Ray head exited" in text, text[-3000:]
        print(f"ray-head.sh exited {time.monotonic() - killed:.0f}s after its GCS died", file=sys.stderr)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(head.pid, signal.SIGKILL)
        head.wait(timeout=60)
        shutil.rmtree(temp, ignore_errors=True)


def _cmdlines(pid: int) -> list[str]:
    out = []
    for p in _children(pid):
        with contextlib.suppress(OSError):
            out.append(Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ").decode())
    return out

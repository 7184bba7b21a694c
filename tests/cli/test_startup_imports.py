"""What the command line imports before it has work for torch.

Importing torch costs this project's machines 1.3-1.8 s of CPU. `apex-pong --help`, a bad
argument (one line, exit 2) and everything a training run does before it starts Ray need none of
it; a distributed run imports torch in the driver while `ray.init` waits for Ray's processes
(about 40% of a 2-core machine is idle then), not before.
"""

from __future__ import annotations

import subprocess
import sys

import pytest


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(
    "argv",
    [
        ["--help"],
        ["train", "--help"],
        ["export", "--help"],
        ["train", "--num-actors", "-1"],
        ["train", "--algo", "nope"],
    ],
)
def test_help_and_bad_input_do_not_import_torch(argv):
    code = (
        "import sys\n"
        "import apex_pong.cli as cli\n"
        "try:\n"
        f"    rc = cli.main({argv!r})\n"
        "except SystemExit as exc:\n"
        "    rc = exc.code\n"
        "assert rc in (0, 2), rc\n"
        "assert 'torch' not in sys.modules\n"
        "print('ok', file=sys.stderr)\n"
    )
    proc = _run(code)
    assert proc.returncode == 0 and proc.stderr.strip().endswith("ok"), proc.stderr[-2000:]


def test_a_distributed_run_imports_torch_only_once_ray_is_starting(tmp_path):
    """Up to ``ray.init`` (the config resolved and checked, the run directory made) nothing
    imports torch; ``start_ray`` imports it beside ``ray.init``, so it is there once Ray is."""
    code = (
        "import sys, threading\n"
        "import ray\n"
        "seen = {}\n"
        "def fake_init(*args, **kwargs):\n"
        "    seen['torch_before_init'] = 'torch' in sys.modules\n"
        "    seen['threads'] = [t.name for t in threading.enumerate()]\n"
        "    raise SystemExit(7)\n"
        "ray.init = fake_init\n"
        "ray.is_initialized = lambda: False\n"
        "import apex_pong.cli as cli\n"
        "try:\n"
        f"    cli.main(['train', '--num-actors', '2', '--env-steps', '1000',\n"
        f"              '--run-dir', {str(tmp_path / 'run')!r}, '--metrics-port', '0', '--no-progress'])\n"
        "except SystemExit as exc:\n"
        "    assert exc.code == 7, exc.code\n"
        "assert seen['torch_before_init'] is False, seen\n"
        "assert any('torch' in name for name in seen['threads']), seen\n"
        "print('ok', file=sys.stderr)\n"
    )
    proc = _run(code)
    assert proc.returncode == 0 and proc.stderr.strip().endswith("ok"), proc.stderr[-3000:]
    assert (tmp_path / "run" / "config.toml").exists()

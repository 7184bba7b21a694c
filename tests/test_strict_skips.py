"""CI's rule that nothing may skip: with APEX_PONG_STRICT=1 a skipped test fails."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SKIP_IN_TEST = "import pytest\n\ndef test_needs_a_service():\n    pytest.skip('no redis-server on PATH')\n"
# A whole module skipped while it is collected (what `pytest.importorskip("ray")` does).
SKIP_AT_IMPORT = (
    "import pytest\n\npytest.importorskip('no_such_module_for_apex')\n\ndef test_x():\n    pass\n"
)


def run_skipping_tests(tmp_path: Path, strict: bool, xdist: bool = False) -> subprocess.CompletedProcess:
    """One pytest process over a test that skips itself, a module skipped while collected and a
    test that passes (one process per mode: each costs a pytest start-up); with ``xdist``, in two
    pytest-xdist workers as CI runs the fast tests (the hooks then run in the workers)."""
    shutil.copy(Path(__file__).parent / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_skips.py").write_text(SKIP_IN_TEST)
    (tmp_path / "test_skips_at_import.py").write_text(SKIP_AT_IMPORT)
    (tmp_path / "test_ok.py").write_text("def test_ok():\n    pass\n")  # something else runs
    env = {k: v for k, v in os.environ.items() if k != "APEX_PONG_STRICT"}
    if strict:
        env["APEX_PONG_STRICT"] = "1"
    cmd = [sys.executable, "-m", "pytest", "-q", "-rA", "-p", "no:cacheprovider", "--rootdir", str(tmp_path)]
    cmd += ["--continue-on-collection-errors", str(tmp_path)]  # the other files run after the failed one
    if xdist:
        cmd += ["-n", "2"]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path)


@pytest.mark.parametrize("xdist", [False, True], ids=["one-process", "xdist"])
def test_a_skip_in_a_test_or_at_collection_fails_under_strict(tmp_path, xdist):
    proc = run_skipping_tests(tmp_path, strict=True, xdist=xdist)
    assert proc.returncode != 0, proc.stdout
    assert proc.stdout.count("skipped under APEX_PONG_STRICT=1") >= 2, proc.stdout
    assert "no redis-server on PATH" in proc.stdout  # the test's own skip
    assert "no_such_module_for_apex" in proc.stdout  # the module skipped at collection
    assert "1 passed" in proc.stdout and "skipped" not in proc.stdout.strip().splitlines()[-1]


def test_skips_are_skips_locally(tmp_path):
    proc = run_skipping_tests(tmp_path, strict=False)
    assert proc.returncode == 0, proc.stdout
    assert "1 passed, 2 skipped" in proc.stdout

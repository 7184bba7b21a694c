"""CI's rule that nothing may skip: with APEX_PONG_STRICT=1 a skipped test fails."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

SKIP_IN_TEST = "import pytest\n\ndef test_needs_a_service():\n    pytest.skip('no redis-server on PATH')\n"
# A whole module skipped while it is collected (what `pytest.importorskip("ray")` does).
SKIP_AT_IMPORT = (
    "import pytest\n\npytest.importorskip('no_such_module_for_apex')\n\ndef test_x():\n    pass\n"
)


def run_skipping_test(
    tmp_path: Path, strict: bool, source: str = SKIP_IN_TEST
) -> subprocess.CompletedProcess:
    shutil.copy(Path(__file__).parent / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_skips.py").write_text(source)
    (tmp_path / "test_ok.py").write_text("def test_ok():\n    pass\n")  # something else runs
    env = {k: v for k, v in os.environ.items() if k != "APEX_PONG_STRICT"}
    if strict:
        env["APEX_PONG_STRICT"] = "1"
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--rootdir", str(tmp_path)]
    cmd.append(str(tmp_path))
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path)


def test_a_skip_fails_under_strict(tmp_path):
    proc = run_skipping_test(tmp_path, strict=True)
    assert proc.returncode == 1, proc.stdout
    assert "skipped under APEX_PONG_STRICT=1" in proc.stdout
    assert "no redis-server on PATH" in proc.stdout


def test_a_skip_is_a_skip_locally(tmp_path):
    proc = run_skipping_test(tmp_path, strict=False)
    assert proc.returncode == 0, proc.stdout
    assert "1 skipped" in proc.stdout


def test_a_module_skipped_at_collection_fails_under_strict(tmp_path):
    proc = run_skipping_test(tmp_path, strict=True, source=SKIP_AT_IMPORT)
    assert proc.returncode != 0, proc.stdout
    assert "skipped under APEX_PONG_STRICT=1" in proc.stdout
    assert "no_such_module_for_apex" in proc.stdout


def test_a_module_skipped_at_collection_is_a_skip_locally(tmp_path):
    proc = run_skipping_test(tmp_path, strict=False, source=SKIP_AT_IMPORT)
    assert proc.returncode == 0, proc.stdout
    assert "1 skipped" in proc.stdout

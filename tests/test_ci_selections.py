"""CI's pytest runs (the README's test command, `.ci/run`) select every test exactly once, and a
`serial` test that is neither slow nor integration is refused (it would run in two selections)."""

from __future__ import annotations

import itertools
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MARKERS = ("slow", "integration", "compose", "serial")


def ci_selections() -> list[str]:
    command = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    runs = [part for part in command.split("&&") if "pytest" in part]
    selections = []
    for run in runs:
        args = run.split("-m pytest", 1)[1]  # the options after `python -m pytest`
        found = re.search(r'-m "([^"]+)"|-m (\w+)', args)
        assert found, f"a pytest run of CI selects no marker expression: {run.strip()}"
        selections.append(found.group(1) or found.group(2))
    return selections


def selects(expression: str, marks: set[str]) -> bool:
    """A marker expression (names, and, or, not, parentheses: Python's own syntax) on a test."""
    assert re.fullmatch(r"[\w\s()]+", expression), expression
    return bool(eval(expression, {"__builtins__": {}}, {m: m in marks for m in MARKERS}))


def test_every_test_is_in_exactly_one_of_cis_selections():
    selections = ci_selections()
    assert len(selections) == 3, selections
    for picked in itertools.product((False, True), repeat=len(MARKERS)):
        marks = {m for m, on in zip(MARKERS, picked) if on}
        if "serial" in marks and not marks & {"slow", "integration"}:
            continue  # refused at collection (the next test)
        hits = [s for s in selections if selects(s, marks)]
        assert len(hits) == 1, (sorted(marks), hits)


def test_a_serial_test_that_is_neither_slow_nor_integration_is_refused(tmp_path):
    shutil.copy(ROOT / "tests" / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_loose.py").write_text(
        "import pytest\n\n@pytest.mark.serial\ndef test_alone():\n    pass\n\n"
        "@pytest.mark.serial\n@pytest.mark.slow\ndef test_alone_and_slow():\n    pass\n"
    )
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--rootdir", str(tmp_path),
         str(tmp_path)],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 4, proc.stdout + proc.stderr
    out = proc.stdout + proc.stderr
    assert "test_loose.py::test_alone" in out and "test_alone_and_slow" not in out

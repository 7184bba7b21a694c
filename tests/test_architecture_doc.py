"""docs/architecture.md stays true: every module or folder it names exists, and every package
folder of apex_pong is on it."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "architecture.md"


def _named() -> set[str]:
    text = DOC.read_text()
    paths = set(re.findall(r"`(apex_pong/[A-Za-z0-9_/]+(?:\.py)?)`", text))
    # "`apex_pong/apex/` ... (`actor.py`, ...)": a bare file name in a folder's row or step
    for line in text.splitlines():
        folders = re.findall(r"`(apex_pong/[a-z_]+/)`", line)
        for name in re.findall(r"`([a-z_]+\.py)`", line):
            for folder in folders:
                paths.add(folder + name)
    return paths


def test_every_name_on_the_page_exists():
    missing = sorted(p for p in _named() if not (ROOT / p).exists())
    assert not missing, f"docs/architecture.md names what does not exist: {missing}"


def test_every_package_folder_is_on_the_page():
    folders = {p.parent.name for p in (ROOT / "apex_pong").glob("*/__init__.py")}
    named = {p.split("/")[1] for p in _named() if p.count("/") >= 2}
    assert folders <= named, f"not on docs/architecture.md: {sorted(folders - named)}"


def test_every_module_of_a_folder_row_is_named():
    """A folder's row lists its modules: a new module is named there too (packages' faces aside)."""
    text = DOC.read_text()
    named = _named()
    for folder in re.findall(r"\| `(apex_pong/[a-z_]+/)` \|", text):
        modules = {f"{folder}{p.name}" for p in (ROOT / folder).glob("*.py") if not p.name.startswith("__")}
        unnamed = sorted(modules - named)
        assert not unnamed or folder in ("apex_pong/bench/", "apex_pong/experiments/", "apex_pong/envs/"), (
            unnamed
        )

"""Python 3.10 has no ``tomllib``: settings files are read with ``tomli`` there (same API)."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_settings_load_with_tomli_when_tomllib_is_missing(tmp_path):
    pytest.importorskip("tomli")  # a dev dependency (pyproject.toml), as on Python 3.10
    (tmp_path / "my.toml").write_text('[learning_rule]\nlr = 3e-4\n[env]\nobs = "state"\n')
    code = textwrap.dedent(
        f"""
        import sys
        sys.modules["tomllib"] = None  # as on Python 3.10: `import tomllib` fails
        from apex_pong import config
        from apex_pong.cli.experiment import parse_settings

        assert config.tomllib.__name__ == "tomli", config.tomllib
        cfg = config.resolve_config({str(tmp_path / "my.toml")!r}, {{}})
        assert cfg.lr == 3e-4 and cfg.obs == "state"
        (open({str(tmp_path / "bad.toml")!r}, "w")).write("lr = = 1")
        try:
            config.load_toml({str(tmp_path / "bad.toml")!r})
        except ValueError as exc:
            assert "is not valid TOML" in str(exc), exc
        else:
            raise AssertionError("bad TOML was read")
        assert parse_settings(["lr=5e-4", "epsilon_schedule=linear"]) == {{
            "lr": 5e-4, "epsilon_schedule": "linear"
        }}
        print("ok")
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().splitlines()[-1] == "ok"


def test_the_python_floor_is_said_the_same_everywhere():
    """requires-python, ruff's target and the README agree; tomli is required below 3.11."""
    import re

    pyproject = (ROOT / "pyproject.toml").read_text()
    floor = re.search(r'requires-python = ">=3\.(\d+)"', pyproject).group(1)
    assert f'target-version = "py3{floor}"' in pyproject
    assert f"Python 3.{floor}+" in (ROOT / "README.md").read_text()
    if int(floor) < 11:
        assert 'tomli>=1.1; python_version < "3.11"' in pyproject

"""A distributed run's stdout is the program's own output only: Ray's messages go to stderr."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from apex_pong.cli import build_parser

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.integration
def test_distributed_train_stdout_is_valid_json(tmp_path):
    train_help = build_parser()._subparsers._group_actions[0].choices["train"].format_help()
    as_json = ["--json"] if "--json" in train_help else []  # the result as JSON, where a flag asks
    out = tmp_path / "out.json"
    cmd = [
        sys.executable, "-m", "apex_pong.cli", "train", "--num-actors", "1", "--env-steps", "3000",
        "--envs", "4", "--points-to-win", "2", "--learning-starts", "200", "--batch-size", "32",
        "--replay-capacity", "5000", "--hidden", "32,32", "--eval-episodes", "1", "--eval-interval", "0",
        "--metrics-port", "0", "--no-progress", "--run-dir", str(tmp_path / "run"), *as_json,
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    with open(out, "w") as fh:
        proc = subprocess.run(
            cmd, stdout=fh, stderr=subprocess.PIPE, text=True, timeout=600, env=env, cwd=tmp_path
        )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())  # nothing but the program's JSON
    assert result["env_steps"] == 3000 and result["num_actors"] == 1

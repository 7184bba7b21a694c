"""A finished tiny run shared by the CLI tests (trained once per session, then only read)."""

from __future__ import annotations

import pytest

from apex_pong.cli import main

TINY = [
    "--env-steps", "400", "--envs", "4", "--points-to-win", "2", "--learning-starts", "64",
    "--batch-size", "16", "--replay-capacity", "2000", "--eval-episodes", "1", "--metrics-port", "0",
    "--checkpoint-interval", "200", "--no-progress", "--samples-per-insert", "4", "--hidden", "32,32",
    "--eval-interval", "0",
]  # fmt: skip


@pytest.fixture(scope="session")
def finished_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("finished") / "run"
    assert main(["train", "--run-dir", str(run), *TINY]) == 0
    return run

"""One exit status rule for every command: 0 finished, 1 failed, 2 bad input, 130 Ctrl-C.

`apex-pong train` stopped by Ctrl-C wrote its checkpoint and summary and exited 0, like a
finished run, while `apex-pong experiment` exited 130.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest

from apex_pong import cli
from apex_pong.cli import main
from apex_pong.cli.common import exit_status
from tests.cli.conftest import TINY


def _interrupt_once_training(run_dir, done: threading.Event) -> threading.Thread:
    """SIGINT to this process once the run has logged a row of metrics.csv (it is training)."""

    def press() -> None:
        deadline = time.monotonic() + 120
        metrics = run_dir / "metrics.csv"
        while time.monotonic() < deadline and not done.is_set():
            if metrics.exists() and len(metrics.read_text().splitlines()) >= 2:
                os.kill(os.getpid(), signal.SIGINT)
                return
            time.sleep(0.02)

    thread = threading.Thread(target=press, daemon=True)
    thread.start()
    return thread


def test_train_stopped_by_ctrl_c_exits_130_with_its_summary(tmp_path, capsys):
    run_dir = tmp_path / "r"
    done = threading.Event()
    presser = _interrupt_once_training(run_dir, done)
    argv = ["train", "--run-dir", str(run_dir), *TINY, "--num-actors", "0", "--obs", "state",
            "--env-steps", "10000000", "--log-interval", "64", "--eval-episodes", "0", "--json"]  # fmt: skip
    try:
        code = main(argv)
    finally:
        done.set()
        presser.join(10)
    out = capsys.readouterr().out
    assert code == 130
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["interrupted"] and not summary.get("error")
    assert summary["env_steps"] < 10_000_000 and (run_dir / "checkpoint.pt").exists()
    assert json.loads(out)["interrupted"]  # the summary is still printed


@pytest.mark.parametrize(
    ("summary", "code"),
    [
        ({"status": "finished", "interrupted": False, "error": None}, 0),
        ({"status": "stopped", "interrupted": True, "error": None}, 130),
        ({"status": "failed", "interrupted": True, "error": "the learner died"}, 1),
        # Older summaries (no status): interrupted is also true for a failed run.
        ({"interrupted": True, "error": "a shard died"}, 1),
        ({"interrupted": True, "error": None}, 130),
        ({"interrupted": False, "error": None}, 0),
    ],
)
def test_the_exit_status_of_a_summary(summary, code):
    assert exit_status(summary) == code


def test_ctrl_c_in_a_command_of_its_own_module_is_130(monkeypatch, capsys, tmp_path):
    """`plot` (like `experiment`) runs in its own module: Ctrl-C there is 130 too, one line."""
    from apex_pong.experiments import plots

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(plots, "groups_from_run_dirs", interrupted)
    code = main(["plot", str(tmp_path), "--out", str(tmp_path / "x.png")])
    assert code == 130
    assert capsys.readouterr().err.strip() == "apex-pong plot: interrupted"


def test_the_rule_is_written_down_once():
    from pathlib import Path

    reference = (Path(__file__).resolve().parents[2] / "docs" / "reference.md").read_text()
    for text in (cli.__doc__, reference):
        assert "130" in text and "exit status" in text.lower()

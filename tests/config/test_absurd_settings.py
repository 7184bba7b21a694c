"""A setting far past any use is refused in one line before anything is made, and a run with a
large but allowed learner ratio still answers Ctrl-C at once (the learner loop checks the stop
flag between updates, not only between env steps)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from apex_pong.config import TrainConfig
from apex_pong.config.checks import MAXIMA


@pytest.mark.parametrize("name", sorted(MAXIMA))
def test_each_setting_past_its_maximum_is_a_value_error_naming_it(name):
    high = MAXIMA[name]
    value = (
        float(high) * 10
        if isinstance(TrainConfig.__dataclass_fields__[name].default, float)
        else int(high) * 10
    )
    with pytest.raises(ValueError, match=rf"{name}=.* is out of range; allowed: at most"):
        TrainConfig(**{name: value}).validate()


def test_the_cli_refuses_an_absurd_ratio_in_one_line_and_writes_nothing(tmp_path):
    run = tmp_path / "run"
    t0 = time.monotonic()
    out = subprocess.run(
        [sys.executable, "-m", "apex_pong.cli", "train", "--samples-per-insert", "1e308",
         "--run-dir", str(run), "--metrics-port", "0", "--no-progress"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "samples_per_insert" in lines[0], out.stderr
    assert not run.exists()
    assert time.monotonic() - t0 < 60


def test_a_sequential_run_answers_ctrl_c_between_updates(tmp_path):
    """256 updates per inserted transition (the largest ratio allowed at batch 16 is 4096 / 16):
    a Ctrl-C during learning ends the run within a few updates, not after the whole burst."""
    from apex_pong.api import prepare_run, run_training

    cfg = TrainConfig(
        obs="state", env_steps=10**9, envs=1, batch_size=16, samples_per_insert=4096.0, learning_starts=64,
        replay_capacity=2000, hidden=[32, 32], eval_episodes=0, eval_interval=0, metrics_port=0,
        progress=False, checkpoint_interval=10**9, run_dir=str(tmp_path / "run"),
    )  # fmt: skip
    run = prepare_run(cfg)
    sent = {}

    def ctrl_c_once_learning():
        while not (tmp_path / "run" / "metrics.csv").exists() or run.metrics is None:
            time.sleep(0.05)
        time.sleep(1.0)
        sent["t"] = time.monotonic()
        os.kill(os.getpid(), signal.SIGINT)

    thread = threading.Thread(target=ctrl_c_once_learning, daemon=True)
    thread.start()
    summary = run_training(run)
    stopped_after = time.monotonic() - sent["t"]
    assert summary["status"] == "stopped"
    assert stopped_after < 2.0, stopped_after

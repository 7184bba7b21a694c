"""The Ape-X learner asks Ray for a GPU when its node has one (``--device auto``).

This machine has no GPU, so the test declares one to Ray (``RAY_OVERRIDE_RESOURCES``, Ray's own
override of a node's resources): Ray then counts a GPU on the node and gives it to an actor that
asks for it, by setting that process's ``CUDA_VISIBLE_DEVICES``. The learner must ask: an actor
that asks for none is given none, and (depending on the Ray release) sees either no GPU at all
or every GPU of the node uncounted. With the CPU build of torch the learner still trains on the
CPU, and the summary says both where it trained and which GPU Ray gave it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("ray")

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.integration
@pytest.mark.slow
def test_on_a_node_with_a_gpu_the_learner_is_given_it(tmp_path):
    out = tmp_path / "out.json"
    cmd = [
        sys.executable, "-m", "apex_pong.cli", "train", "--num-actors", "1", "--env-steps", "3000",
        "--envs", "4", "--points-to-win", "2", "--learning-starts", "200", "--batch-size", "32",
        "--replay-capacity", "5000", "--hidden", "32,32", "--eval-episodes", "1", "--eval-interval", "0",
        "--metrics-port", "0", "--no-progress", "--device", "auto", "--run-dir", str(tmp_path / "run"),
        "--json",
    ]  # fmt: skip
    env = {
        **os.environ,
        "PYTHONPATH": str(REPO),
        "RAY_OVERRIDE_RESOURCES": json.dumps({"GPU": 1}),
        # A Ray of its own: not the temp dir (and sockets) of another local run.
        "APEX_PONG_RAY_TEMP_DIR": f"/tmp/apex-gpu-{os.getpid()}",
    }
    with open(out, "w") as fh:
        proc = subprocess.run(
            cmd, stdout=fh, stderr=subprocess.PIPE, text=True, timeout=600, env=env, cwd=tmp_path
        )
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(out.read_text())
    assert summary["env_steps"] == 3000 and summary["learner_updates"] > 0
    assert summary["learner_node"]["gpus"] == 1.0
    assert summary["learner"]["gpu_ids"] == ["0"], "the learner did not ask Ray for the node's GPU"
    import torch

    assert summary["learner"]["device"] == ("cuda:0" if torch.cuda.is_available() else "cpu")

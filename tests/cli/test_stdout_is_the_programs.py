"""`apex-pong train --json > out.json` is JSON: what the run's own processes print goes to stderr.

Ray's processes inherit file descriptor 1, and Ray itself prints warnings with ``print``; both
are stood in for here by a child process writing to its stdout and a ``print`` inside the run,
so the test fails if ``train`` stops redirecting them (the real-Ray version is
tests/integration/test_stdout_json.py).
"""

from __future__ import annotations

import json
import subprocess
import sys

from apex_pong import api
from apex_pong.cli import main


def test_train_keeps_stdout_for_its_json(tmp_path, capfd, monkeypatch):
    def noisy_run(run):
        print("a Ray-style warning on sys.stdout")
        subprocess.run([sys.executable, "-c", "print('a child process on fd 1')"], check=True)
        return {"env_steps": 1, "error": None, "run_dir": str(run.path)}

    monkeypatch.setattr(api, "run_training", noisy_run)
    code = main(["train", "--run-dir", str(tmp_path / "r"), "--metrics-port", "0", "--no-progress", "--json"])
    out, err = capfd.readouterr()
    assert code == 0
    assert json.loads(out) == {"env_steps": 1, "error": None}
    assert "a Ray-style warning" in err and "a child process on fd 1" in err

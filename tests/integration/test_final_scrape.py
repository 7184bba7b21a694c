"""A run that ends between two scrapes still leaves its final figures in Prometheus.

A real Prometheus scrapes a real `apex-pong train` (sequential) every second; once it has seen the
run learn, the run is stopped with Ctrl-C, and its exporter goes away at the end. Without the
exporter's wait for the scraper's next visit (`Metrics.await_final_scrape`), Prometheus keeps
what it saw up to a second before the end, not the counts in ``summary.json`` (in a compose
cluster, whose scrape interval is 10 s, a short run's learner updates were still 0 in Prometheus
when the head container exited).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from typing import Any

import pytest
from prom_util import query, render_config

pytestmark = pytest.mark.integration


# Serial: its Prometheus scrapes every second with a 1 s timeout, and the run's wait for its last
# scrape is on the wall clock; with another test's load beside it (CI, two at a time) the last
# scrape Prometheus stored was an earlier one (778 of 815 updates).
@pytest.mark.serial
def test_prometheus_holds_the_final_counts_of_a_run_that_ends_between_scrapes(
    start_prometheus: Any, services: Any, tmp_path
):
    port = services.free_port()
    prom = start_prometheus(render_config(f"127.0.0.1:{port}", tmp_path))
    run_dir = tmp_path / "short"
    cmd = [sys.executable, "-m", "apex_pong.cli", "train", "--num-actors", "0", "--obs", "state",
           "--env-steps", "10000000", "--learning-starts", "500", "--points-to-win", "3", "--hidden", "64,64",
           "--eval-episodes", "0", "--metrics-port", str(port), "--run-dir", str(run_dir),
           "--no-progress"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def seen(metric: str) -> float:
        result = query(prom, f'max_over_time({metric}{{run="{run_dir.name}"}}[10m])')
        return sum(float(r["value"][1]) for r in result)

    try:
        # Once Prometheus has scraped the run while it learns, the run is stopped (Ctrl-C, a clean
        # end): its last figures come after that scrape, at a moment that is no scrape's.
        def learning_seen() -> bool:
            assert proc.poll() is None, proc.stderr.read()[-3000:]
            return seen("apex_learner_updates_total") > 0

        services.wait_until(learning_seen, 120, "a scrape of the run's learner updates")
        proc.send_signal(signal.SIGINT)
        _out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-3000:]  # stopped by Ctrl-C, its summary written
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["learner_updates"] > 0

    # Prometheus stores a scrape's samples when the scrape ends: give the last one a few seconds.
    want = {
        "apex_learner_updates_total": summary["learner_updates"],
        "apex_actor_env_steps_total": summary["env_steps"],
    }
    deadline = time.monotonic() + 10
    while (got := {m: seen(m) for m in want}) != want and time.monotonic() < deadline:
        time.sleep(0.5)
    assert got == want, (got, want, err[-2000:])

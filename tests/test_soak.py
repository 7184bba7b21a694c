"""The soak's bookkeeping (``benchmarks/soak.py``): which processes are the run's, what each one
is called, and how growth after warm-up is judged. No training run here (the soak itself is the
30-minute measurement in benchmarks/README.md)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _soak():
    spec = importlib.util.spec_from_file_location("soak", REPO / "benchmarks" / "soak.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_ray_process_gets_a_name() -> None:
    soak = _soak()
    site = "/venv/lib/python3.11/site-packages/ray"
    cases = {
        ("ray::ApexActor.run_chunk",): "actor",
        ("ray::ApexLearner",): "learner",
        ("ray::ReplayShardActor.sample",): "replay",
        ("ray::EvaluatorCore",): "evaluator",
        ("ray::DashboardAgent",): "dashboard-agent",
        ("ray::RuntimeEnvAgent",): "runtime-env-agent",
        ("ray::IDLE",): "idle-worker",
        ("ray::SomethingElse",): "worker",
        (f"{site}/core/src/ray/gcs/gcs_server", "--log_dir=x"): "gcs",
        (f"{site}/core/src/ray/raylet/raylet", "--raylet_socket_name=x"): "raylet",
        ("python", f"{site}/dashboard/dashboard.py", "--host=127.0.0.1"): "dashboard",
        ("python", "-u", f"{site}/_private/log_monitor.py"): "log-monitor",
        ("python", "-u", f"{site}/autoscaler/_private/monitor.py"): "autoscaler-monitor",
        ("python", "-S", "/repo/apex_pong/apex/ray_watchdog.py"): "watchdog",
        ("/usr/bin/strange",): "other:strange",
    }
    for argv, role in cases.items():
        assert soak.role_of(list(argv)) == role, argv
    assert soak.role_of(["python", "-m", "apex_pong.cli", "train"], is_driver=True) == "driver"


def test_the_run_is_the_driver_its_descendants_and_its_session() -> None:
    """A grandchild is found through its parents, and a process of the driver's session whose
    parent is gone (re-parented: Ray's agents when the raylet dies) through the session."""
    soak = _soak()
    code = (
        "import os, subprocess, sys, time\n"
        "subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(30)'])\n"  # a child
        "pid = os.fork()\n"  # an orphan of the session: its parent exits at once
        "if pid == 0:\n"
        "    if os.fork() == 0:\n"
        "        time.sleep(30)\n"
        "    os._exit(0)\n"
        "os.waitpid(pid, 0)\n"
        "time.sleep(30)\n"
    )
    driver = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    try:
        deadline = time.monotonic() + 20
        found: set[int] = set()
        while time.monotonic() < deadline:
            found = soak.run_processes(driver.pid)
            if len(found) >= 3:
                break
            time.sleep(0.1)
        assert driver.pid in found
        assert len(found) == 3, found  # the driver, its child, the orphan
        assert os.getpid() not in found
        seen = soak.sample(driver.pid)
        assert seen[driver.pid][0] == "driver"
        assert all(mem["rss"] > 0 for _, mem, _ in seen.values())
    finally:
        os.killpg(driver.pid, 9)
        driver.wait()


def _report(series: dict[str, list[tuple[float, float]]], minutes: float = 10.0) -> dict:
    total = [
        (t, sum(s[i][1] for s in series.values())) for i, (t, _) in enumerate(next(iter(series.values())))
    ]
    return {
        "minutes": minutes,
        "warmup_s": 0.25 * minutes * 60,
        "max_growth": 0.05,
        "total": {"samples": total},
        "processes": {k: {"samples": s} for k, s in series.items()},
        "env_steps_samples": [(t, int(t * 1000)) for t, _ in total],
    }


def test_growth_after_warm_up_is_judged_per_process_and_in_total() -> None:
    soak = _soak()
    times = [float(t) for t in range(0, 601, 5)]
    flat = [(t, 100.0 + (50.0 if t < 60 else 0.0)) for t in times]  # a warm-up bump, then flat
    leak = [(t, 100.0 + t / 60) for t in times]  # +1 MiB a minute: +7.5% over the last 7.5 minutes
    ok = soak.analyse(_report({"a": flat, "b": flat}))
    assert ok["passed"] and ok["total"]["growth"] == 0.0
    bad = soak.analyse(_report({"a": flat, "b": leak}))
    assert not bad["passed"] and bad["worst"] == "b"
    assert 0.05 < bad["processes"]["b"]["growth"] < 0.10
    assert abs(bad["processes"]["b"]["mib_per_hour"] - 60.0) < 1e-6
    assert bad["total"]["mib_per_million_env_steps"] > 0
    again = soak.analyse({**bad, "warmup_s": 540.0, "max_growth": 0.2})  # the same samples, judged again
    assert again["passed"]


def test_a_bounded_swing_is_not_growth_whatever_its_phase() -> None:
    """A pixel actor's RSS swings by about a tenth within a couple of minutes (the allocator taking
    and giving back chunk buffers) around a flat level: that passes wherever the swing's troughs and
    crests fall against the windows, and the same swing on top of a leak still fails."""
    import math

    soak = _soak()
    times = [float(t) for t in range(0, 1801, 5)]
    for phase in range(0, 120, 10):
        swing = [(t, 400.0 + 48.0 * math.sin(2 * math.pi * (t + phase) / 120.0)) for t in times]
        judged = soak.analyse(_report({"actor-0": swing}, minutes=30.0))
        assert judged["passed"], (phase, judged["processes"]["actor-0"]["growth"])
        leaking = [(t, mb + t / 12.0) for t, mb in swing]  # +5 MiB a minute under the same swing
        assert not soak.analyse(_report({"actor-0": leaking}, minutes=30.0))["passed"], phase


def test_a_few_mib_on_a_small_process_is_noise_not_a_leak() -> None:
    soak = _soak()
    times = [float(t) for t in range(0, 601, 5)]
    big = [(t, 2000.0) for t in times]
    small = [(t, 36.0 + (3.0 if t > 300 else 0.0)) for t in times]  # 36 -> 39 MiB: +8%, 3 MiB
    grown = [(t, 36.0 + (20.0 if t > 300 else 0.0)) for t in times]  # 36 -> 56 MiB: +56%, 20 MiB
    judged = soak.analyse({**_report({"learner": big, "raylet": small}), "noise_mib": 8.0})
    assert judged["passed"] and judged["within_noise"] == ["raylet"]
    assert judged["processes"]["raylet"]["growth"] > 0.05  # still reported as it is
    strict = soak.analyse({**_report({"learner": big, "raylet": small}), "noise_mib": 0.0})
    assert not strict["passed"] and strict["worst"] == "raylet"
    assert not soak.analyse({**_report({"learner": big, "raylet": grown}), "noise_mib": 8.0})["passed"]

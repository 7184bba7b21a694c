"""Did training go on while the greedy evaluations played? Read from a run's own records.

``evals.csv`` gives each periodic evaluation's snapshot time (``snapshot_wall_time_s``: when its
weights were taken) and its end (``wall_time_s``); ``metrics.csv`` gives the env steps and learner
updates over wall time. :func:`training_during_evaluations` sets the two side by side: for each
evaluation, the env steps and updates per second between its snapshot and its end, and those
rates over the run's mean while it learned. A distributed run's evaluations play in the
evaluator actor on a snapshot of the weights, so both rates stay near 1x (on 2 cores the
evaluator's games take some CPU from the rest); the sequential trainer plays its evaluations
between its steps, so its ratios are 0 over them (they cost their own games, nothing more).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from apex_pong.run.runlog import read_csv

__all__ = ["RATES", "training_during_evaluations"]

RATES = ("env_steps", "learner_updates")


def _at(rows: list[dict], t: float, key: str) -> float:
    """``key`` at wall time ``t``, linear between the rows around it (NaN outside them)."""
    before = [r for r in rows if r["wall_time_s"] <= t]
    after = [r for r in rows if r["wall_time_s"] >= t]
    if not before or not after:
        return math.nan
    a, b = before[-1], after[0]
    if b["wall_time_s"] == a["wall_time_s"]:
        return float(a[key] or 0)
    f = (t - a["wall_time_s"]) / (b["wall_time_s"] - a["wall_time_s"])
    return float(a[key] or 0) + f * (float(b[key] or 0) - float(a[key] or 0))


def training_during_evaluations(run_dir: str | Path, min_seconds: float = 0.3) -> dict[str, Any]:
    """Rates of env steps and learner updates over each periodic evaluation's wall time.

    Returns ``mean`` (each rate over the run's learning span: from the first row with an update
    to the last row), ``evaluations`` (one dict per evaluation: ``env_steps`` at its snapshot, its
    ``seconds``, each rate and its ratio to the mean; ``skipped`` with the reason for one too
    short to read or from before learning began) and ``min_ratio`` (the lowest ratio of any rate
    over the evaluations read; None when none could be). The final evaluation, which plays after
    training ended, is left out.
    """
    run_dir = Path(run_dir)
    rows = [r for r in read_csv(run_dir / "metrics.csv") if r.get("wall_time_s") is not None]
    evals = read_csv(run_dir / "evals.csv") if (run_dir / "evals.csv").exists() else []
    learning = [r for r in rows if (r.get("learner_updates") or 0) > 0]
    out: dict[str, Any] = {"run_dir": str(run_dir), "mean": None, "evaluations": [], "min_ratio": None}
    if len(learning) < 2 or learning[-1]["wall_time_s"] <= learning[0]["wall_time_s"]:
        return out
    start, end = learning[0]["wall_time_s"], rows[-1]["wall_time_s"]
    last_steps = float(rows[-1].get("env_steps") or 0)
    span = learning[-1]["wall_time_s"] - start
    mean = {k: (float(learning[-1][k] or 0) - float(learning[0][k] or 0)) / span for k in RATES}
    out["mean"] = mean
    ratios = []
    for ev in evals:
        t0, t1 = ev.get("snapshot_wall_time_s"), ev.get("wall_time_s")
        if t0 is None or t1 is None or t0 >= end or (ev.get("env_steps") or 0) >= last_steps:
            continue  # no snapshot time (an older run's) or the final evaluation, after training
        item: dict[str, Any] = {"env_steps": ev.get("env_steps"), "seconds": t1 - t0}
        t1 = min(t1, end)  # the last rows may come before the evaluation's end
        if t1 - t0 < min_seconds:
            item["skipped"] = f"under {min_seconds:g} s inside the records"
        elif t0 < start:
            item["skipped"] = "before learning began"
        else:
            for key in RATES:
                rate = (_at(rows, t1, key) - _at(rows, t0, key)) / (t1 - t0)
                item[f"{key}_per_s"] = rate
                item[f"{key}_ratio"] = rate / mean[key] if mean[key] > 0 else math.nan
                ratios.append(item[f"{key}_ratio"])
        out["evaluations"].append(item)
    out["min_ratio"] = min(ratios) if ratios else None
    return out

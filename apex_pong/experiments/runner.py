"""Runs one of the paper's experiments into ``DIR/<experiment>/``: plans, trains, then writes its files."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any

# Named through their modules: a stand-in set there (a test's) is the one called.
from apex_pong.experiments import executor, writers
from apex_pong.experiments.executor import ExperimentFailed, ExperimentInterrupted
from apex_pong.experiments.planner import Experiment, chains, default_jobs
from apex_pong.experiments.reuse import run_state


def run_experiment(exp: Experiment, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run every missing run of ``exp``, then write results.csv, summary.csv, figure.png (and
    fig7's forgetting.csv). Raises ExperimentInterrupted when a run was stopped.

    With ``exp.jobs`` > 1 (default :func:`default_jobs`), the sequential runs train first,
    that many at once in processes of their own; then the distributed runs, one after another
    on one Ray (each uses every core it is given). All distributed runs of one invocation share
    one local Ray, started once.

    Starting an experiment again with the same ``DIR`` skips every finished run (``summary.json``
    present, not interrupted, at the budget) and resumes a cut-off one from its ``checkpoint.pt``;
    a run cut off before its first checkpoint starts over."""
    exp.validate()
    prefix = f"apex-pong experiment {exp.name}"
    log = log or (lambda msg: print(f"{prefix}: {msg}", file=sys.stderr, flush=True))
    specs = exp.plan()
    exp.folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    writers.write_experiment_json(exp, specs, {"status": "running"})
    started_ray, asked_ray = False, False
    jobs = exp.jobs or default_jobs()
    try:
        order = chains(specs)
        if jobs > 1:
            sequential = [c for c in order if all(s.num_actors == 0 for s in c)]
            todo = [c for c in sequential if any(run_state(s) != "done" for s in c)]
            if len(todo) > 1:  # one alone trains in this process, in order, like the rest
                log(f"training {len(todo)} sequential run(s), {min(jobs, len(todo))} at a time")
                executor.run_sequential_in_parallel(exp, todo, min(jobs, len(todo)), log)
                order = [c for c in order if c not in todo]
        for spec in (s for c in order for s in c):
            if spec.num_actors >= 1 and not asked_ray and run_state(spec) != "done":
                # Once, at the first distributed run that trains: later runs join it.
                from apex_pong.apex.session import start_ray

                started_ray, asked_ray = start_ray(address=exp.ray_address), True
            executor.execute_reported(spec, log)
    except ExperimentInterrupted:
        writers.write_experiment_json(
            exp, specs, {"status": "interrupted", "invocation_wall_s": time.perf_counter() - t0}
        )
        raise
    except ExperimentFailed:
        writers.write_experiment_json(
            exp, specs, {"status": "failed", "invocation_wall_s": time.perf_counter() - t0}
        )
        raise
    finally:
        if started_ray:
            from apex_pong.apex.session import stop_ray

            stop_ray()
    return writers.write_outputs(exp, specs, log, invocation_wall_s=time.perf_counter() - t0)

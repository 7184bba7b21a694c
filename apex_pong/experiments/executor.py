"""Trains an experiment's runs, each to its end, and sequential ones at once in a pool passing on Ctrl-C."""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from collections.abc import Callable
from typing import Any

from apex_pong.experiments.planner import Experiment
from apex_pong.experiments.reuse import extended_env_steps, is_finished, load_summary, run_state
from apex_pong.experiments.runspec import RunSpec
from apex_pong.run.errors import one_line


class ExperimentInterrupted(Exception):
    """A run was stopped (Ctrl-C); the same command resumes it."""


class ExperimentFailed(Exception):
    """A run ended with an error (its summary names it)."""


def execute(spec: RunSpec, log: Callable[[str], None]) -> dict[str, Any]:
    """Run (or resume, or extend) one run until it is finished; returns its summary."""
    from apex_pong.api import NotStarted, prepare_run, run_training

    state = run_state(spec)
    what = f"{spec.label} seed {spec.seed}" + (f" ({spec.phase})" if spec.phase != "train" else "")
    if spec.num_actors:
        what += f", {spec.num_actors} actors"
    if state == "done":
        log(f"{what}: finished, skipped ({spec.path})")
        return load_summary(spec.path) or {}
    if state == "stale":
        from apex_pong.run.lock import RunLock

        log(f"{what}: cut off before its first checkpoint, starting over ({spec.path})")
        try:
            with RunLock(spec.path):  # not a run another process is training right now
                shutil.rmtree(spec.path)
        except ValueError as exc:
            raise ExperimentFailed(f"{what}: {exc}") from None
    while True:
        if state in ("new", "stale"):
            log(f"{what}: training {spec.env_steps} env steps ({spec.path})")
            run = prepare_run(overrides=spec.overrides)
        else:
            target = max(spec.env_steps, extended_env_steps(spec))
            log(f"{what}: resuming to {target} env steps ({spec.path})")
            run = prepare_run(resume=spec.path, overrides={"env_steps": target})
        t0 = time.perf_counter()
        try:
            summary = run_training(run)
        except NotStarted as exc:  # what the run wrote was undone
            raise ExperimentFailed(f"{what}: {exc}") from None
        if summary.get("error"):
            raise ExperimentFailed(f"{what}: {summary['error']} ({spec.path})")
        if summary.get("interrupted"):
            raise ExperimentInterrupted(f"{what} was stopped at {summary.get('env_steps')} env steps")
        log(
            f"{what}: {summary.get('episodes')} episodes, final 10-episode average "
            f"{_fmt(summary.get('final_avg_reward_10'))}, {time.perf_counter() - t0:.0f} s"
        )
        if is_finished(spec, summary):
            return summary
        state = "resume"  # the paper budget: more episodes needed


def execute_reported(spec: RunSpec, log: Callable[[str], None]) -> dict[str, Any]:
    """:func:`execute`, with any error of the run (a checkpoint that does not load, a full disk,
    a library's exception) as ExperimentFailed naming the run, in one line."""
    try:
        return execute(spec, log)
    except (ExperimentFailed, ExperimentInterrupted):
        raise
    except Exception as exc:
        kind = "" if isinstance(exc, (ValueError, OSError)) else f"{type(exc).__name__}: "
        raise ExperimentFailed(f"{spec.path}: {kind}{one_line(exc)}") from None


def _fmt(x: Any) -> str:
    return "n/a" if x is None else f"{float(x):+.2f}"


_CHILD_LOG: Any = None  # in a pool's child: the queue its log lines go back to the parent by


def _child_init(queue: Any) -> None:
    """A pool child's start: a process group of its own (a Ctrl-C at the terminal reaches the
    parent only, which passes exactly one SIGINT on to each child), and a log back to the parent."""
    global _CHILD_LOG
    os.setpgrp()
    _CHILD_LOG = queue
    queue.put(("pid", os.getpid()))


def _execute_chain(chain: list[RunSpec]) -> None:
    """A pool's job: run ``chain`` in this (child) process; its log lines go to the parent."""
    for spec in chain:
        execute_reported(spec, lambda msg: _CHILD_LOG.put(("log", msg)))


def run_sequential_in_parallel(
    exp: Experiment, todo: list[list[RunSpec]], jobs: int, log: Callable[[str], None]
) -> None:
    """Train the sequential chains ``todo``, ``jobs`` at a time, each in a spawned process with
    ``max(1, cores // jobs)`` torch threads (unless the experiment sets ``torch_threads``).

    Ctrl-C (SIGINT to this process) is passed on to every child: each checkpoints its run and
    stops (a second Ctrl-C aborts them, as it does a single run), and ExperimentInterrupted is
    raised once all have. A failed run's error is raised after the runs already going have
    finished (they are not cut off); chains not started yet are dropped.
    """
    import concurrent.futures
    import multiprocessing
    import queue as queue_module
    import signal

    threads = max(1, (os.cpu_count() or 1) // jobs)
    for chain in todo:
        for spec in chain:
            if "torch_threads" not in exp.extra:
                spec.overrides["torch_threads"] = threads
    ctx = multiprocessing.get_context("spawn")  # no fork of a process that may hold Ray or torch threads
    messages = ctx.Queue()
    pool = concurrent.futures.ProcessPoolExecutor(
        max_workers=jobs, mp_context=ctx, initializer=_child_init, initargs=(messages,)
    )
    children: set[int] = set()
    interrupted = False

    def drain(timeout_s: float) -> None:
        try:
            kind, value = messages.get(timeout=timeout_s)
            while True:
                if kind == "pid":
                    children.add(int(value))
                else:
                    log(str(value))
                kind, value = messages.get_nowait()
        except queue_module.Empty:
            pass

    try:
        futures = [pool.submit(_execute_chain, chain) for chain in todo]
        error: BaseException | None = None
        pending = set(futures)
        while pending:
            try:
                drain(0.2)
                done = {f for f in pending if f.done()}
                pending -= done
                for fut in done:
                    exc = None if fut.cancelled() else fut.exception()
                    if exc is not None and error is None:
                        error = exc
                        for other in futures:
                            other.cancel()
            except KeyboardInterrupt:
                interrupted = True
                for other in futures:
                    other.cancel()
                for pid in children:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGINT)
        drain(0.0)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    if interrupted:
        raise ExperimentInterrupted("stopped (Ctrl-C) while sequential runs were training")
    if isinstance(error, concurrent.futures.process.BrokenProcessPool):
        raise ExperimentFailed(f"a run's process died ({error})") from None
    if error is not None:
        raise error

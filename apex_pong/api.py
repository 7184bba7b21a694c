"""The Python API: train without the CLI.

``train`` is what ``apex-pong train`` runs: settings are validated and every check that can
refuse the run (a bad value, an unreachable Ray or Redis, a run directory that already holds a
run) happens before anything is written. It dispatches to the sequential trainer
(``num_actors=0``) or the Ape-X runner and returns the summary that is also written to the run's
``summary.json``, with ``run_dir`` added::

    from apex_pong import TrainConfig, train

    summary = train(TrainConfig(algo="noisy", num_actors=0, obs="state", env_steps=20_000))
    print(summary["run_dir"], summary["eval"])

Bad input raises ``ValueError`` naming the value and the allowed range.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from apex_pong.config import TrainConfig
from apex_pong.run.lifecycle import NotStarted, RunLifecycle
from apex_pong.run.plan import RunPlan

__all__ = [
    "NotStarted",
    "RunLifecycle",
    "RunPlan",
    "check_services",
    "plan_run",
    "prepare_run",
    "run_training",
    "train",
]


def plan_run(
    cfg: TrainConfig | None = None,
    *,
    config_file: str | Path | None = None,
    resume: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> RunPlan:
    """Every check that can refuse a run, in one pass, writing nothing: the settings, a resume's
    checkpoint (its run, network, game and budget), the run directory, the device, the CPUs and
    memory, a fine-tuning source, then Redis and Ray (last: checking a Ray address joins it).

    ``cfg`` (or the defaults) < ``config_file`` < ``overrides``. With ``resume`` the run's saved
    settings replace ``cfg`` and ``config_file`` (only ``overrides`` change them)."""
    from apex_pong.run.plan import plan_run as plan_settings

    plan = plan_settings(cfg, config_file=config_file, resume=resume, overrides=overrides)
    check_services(plan.cfg)
    return plan


def check_services(cfg: TrainConfig) -> None:
    """An unreachable ``ray_address`` or ``redis_url`` is a ValueError, before anything is written."""
    if cfg.redis_url:
        from apex_pong.store import RedisStore

        RedisStore(cfg.redis_url, "check").close()
    if cfg.num_actors >= 1 and not cfg.ray_address:
        from apex_pong.apex.session import ray_temp_dir

        ray_temp_dir()  # a bad APEX_PONG_RAY_TEMP_DIR is refused here, not when Ray starts
    if cfg.num_actors >= 1 and cfg.ray_address:  # last: it joins the cluster (and stays joined)
        from apex_pong.apex.session import check_ray_address

        check_ray_address(cfg)


def prepare_run(
    cfg: TrainConfig | None = None,
    *,
    config_file: str | Path | None = None,
    resume: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> RunLifecycle:
    """:func:`plan_run`, then open the run: its lock taken, its port bound, its files written.

    The returned :class:`~apex_pong.run.lifecycle.RunLifecycle` holds the run directory until
    :func:`run_training` (or its ``close()``) releases it."""
    plan = plan_run(cfg, config_file=config_file, resume=resume, overrides=overrides)
    actors = [0] if plan.cfg.num_actors == 0 else list(range(plan.cfg.num_actors))
    return RunLifecycle(plan).open(actors)


def run_training(run: RunLifecycle) -> dict[str, Any]:
    """Train a prepared run (see :func:`prepare_run`); returns its summary plus ``run_dir``.

    The run is closed however it ends. A ValueError before any work was done (Ray could not be
    started or joined) undoes what :func:`prepare_run` wrote and raises :class:`NotStarted`, so
    the same ``run_dir`` can be used again."""
    with run:
        try:
            if run.cfg.num_actors == 0:
                from apex_pong.training.sequential import train_sequential

                summary = train_sequential(run)
            else:
                from apex_pong.apex.runner import train_distributed

                summary = train_distributed(run)
        except ValueError as exc:
            if run.holds_no_work():
                run.discard()
                raise NotStarted(str(exc)) from None
            raise
        except KeyboardInterrupt:  # before the run's stop flag listened (Ray starting, ...)
            if run.holds_no_work():
                run.discard()
            raise
    return {**summary, "run_dir": str(run.path)}


def train(
    cfg: TrainConfig | None = None,
    *,
    config_file: str | Path | None = None,
    resume: str | Path | None = None,
    **overrides: Any,
) -> dict[str, Any]:
    """Train one run and return its summary (``run_dir`` names its folder).

    ``train(TrainConfig(...))``, ``train(algo="noisy", env_steps=50_000)``,
    ``train(config_file="my.toml", lr=3e-4)`` or ``train(resume="runs/...", env_steps=400_000)``.
    """
    run = prepare_run(cfg, config_file=config_file, resume=resume, overrides=overrides)
    print(f"apex-pong: run directory {run.path}", file=sys.stderr)
    return run_training(run)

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

import dataclasses
import sys
from pathlib import Path
from typing import Any

from apex_pong.config import TrainConfig, config_from_dict, resolve_config

__all__ = ["prepare_run", "run_training", "train"]


def prepare_run(
    cfg: TrainConfig | None = None,
    *,
    config_file: str | Path | None = None,
    resume: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> tuple[TrainConfig, Any, dict[str, Any] | None]:
    """Validated settings, the run directory (created or reopened) and the resume payload.

    ``cfg`` (or the defaults) < ``config_file`` < ``overrides``. With ``resume`` the run's saved
    settings replace ``cfg`` and ``config_file`` (only ``overrides`` change them).
    """
    from apex_pong.training.rundir import RunDir

    overrides = dict(overrides or {})
    if resume is not None:
        if config_file is not None:
            raise ValueError("resume and config_file cannot be combined: a resumed run keeps its settings")
        run, saved, payload = RunDir.open_for_resume(resume)
        cfg = config_from_dict(overrides, config_from_dict(saved)).validate()
        check_services(cfg)
        cfg.run_dir = str(run.path)
        run.write_config(cfg)
        return cfg, run, payload
    if cfg is None:
        cfg = resolve_config(config_file, overrides)
    else:
        if config_file is not None:
            raise ValueError("pass either a TrainConfig or a config_file, not both")
        cfg = config_from_dict(overrides, dataclasses.replace(cfg)).validate()
    check_services(cfg)
    records = None
    if cfg.init_from is not None:
        from apex_pong.training.init_from import RECORD_TABLE, resolve_init_from

        source = resolve_init_from(cfg)  # a mismatch is refused before anything is written
        cfg.init_from = str(source.path)
        records = {RECORD_TABLE: source.record}
    return cfg, RunDir.create(cfg, records), None


def check_services(cfg: TrainConfig) -> None:
    """An unreachable ``ray_address`` or ``redis_url`` is a ValueError, before anything is written."""
    if cfg.num_actors >= 1 and cfg.ray_address:
        from apex_pong.apex.runner import check_ray_address

        check_ray_address(cfg)
    if cfg.redis_url:
        from apex_pong.store import RedisStore

        RedisStore(cfg.redis_url, "check").close()


def run_training(cfg: TrainConfig, run: Any, payload: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train a prepared run (see :func:`prepare_run`); returns its summary plus ``run_dir``."""
    if cfg.num_actors == 0:
        from apex_pong.training.sequential import train_sequential

        summary = train_sequential(cfg, run, resume=payload)
    else:
        from apex_pong.apex.runner import train_distributed

        summary = train_distributed(cfg, run, resume=payload)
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
    cfg, run, payload = prepare_run(cfg, config_file=config_file, resume=resume, overrides=overrides)
    print(f"apex-pong: run directory {run.path}", file=sys.stderr)
    return run_training(cfg, run, payload)

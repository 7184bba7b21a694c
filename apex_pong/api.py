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
import os
import sys
from pathlib import Path
from typing import Any

from apex_pong.config import TrainConfig, config_from_dict, resolve_config

__all__ = ["NotStarted", "prepare_run", "run_training", "train"]


# Settings that shape the network: a resumed run keeps them (its checkpoint holds that network).
NETWORK_SETTINGS = ("algo", "obs", "hidden", "dueling", "frame_stack")
# Local Ray: beyond this many actors per CPU they starve one another and the learner (each actor
# is a process of its own with torch imported; seen here: 50 actors on 2 cores, 40 never stepped).
MAX_ACTORS_PER_CPU = 2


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

    Every check comes first (settings, device, a resume's network and budget, the run directory,
    Ray and Redis, the metrics port, which is bound here); only then is anything written.
    """
    from apex_pong.run.rundir import RunDir

    overrides = dict(overrides or {})
    payload = None
    if resume is not None:
        if config_file is not None:
            raise ValueError("resume and config_file cannot be combined: a resumed run keeps its settings")
        run, saved, payload = RunDir.read_for_resume(resume)
        base = config_from_dict(saved)
        cfg = config_from_dict(overrides, base).validate()
        check_resume(cfg, base, payload, run.path)
        cfg.run_dir = str(run.path)
        path = run.path
    else:
        if cfg is None:
            cfg = resolve_config(config_file, overrides)
        else:
            if config_file is not None:
                raise ValueError("pass either a TrainConfig or a config_file, not both")
            cfg = config_from_dict(overrides, dataclasses.replace(cfg)).validate()
        path = RunDir.check_new(cfg)
        cfg.run_dir = str(path)
    check_device(cfg)
    check_precision(cfg)
    check_actors(cfg)
    check_services(cfg)
    records = None
    if cfg.init_from is not None and payload is None:
        from apex_pong.run.init_from import RECORD_TABLE, resolve_init_from

        source = resolve_init_from(cfg)  # a mismatch is refused before anything is written
        cfg.init_from = str(source.path)
        records = {RECORD_TABLE: source.record}
    metrics = bind_metrics(cfg, path.name)
    try:
        if payload is None:
            run = RunDir.create(cfg, records)
        else:
            run.reopen(payload)  # keeps config.toml's bytes, for discard()
            run.write_config(cfg)
    except BaseException:
        _release_metrics(metrics, path.name)
        raise
    return cfg, run, payload


def check_device(cfg: TrainConfig) -> None:
    """``device=cuda`` without CUDA is a ValueError (``auto`` falls back to the CPU).

    Only a CUDA device needs torch to be checked: ``auto`` and ``cpu`` cannot fail here (their
    names were checked with the other settings), and importing torch before a distributed run
    starts Ray would put its 1-2 s of CPU in front of ``ray.init`` instead of beside it."""
    if not str(cfg.device).startswith("cuda"):
        return
    from apex_pong.agents.learner import resolve_device

    resolve_device(cfg.device)


# Device nodes of a GPU driver: with ``device=auto`` a learner may find a GPU where one exists.
GPU_DEVICE_NODES = ("/dev/nvidiactl", "/dev/nvidia0", "/dev/kfd")


def _may_use_gpu(device: str) -> bool:
    """Whether a learner with ``device`` may run on a GPU here (``auto``: if torch, when already
    imported, sees CUDA, else if a GPU driver's device node exists; no torch import for this)."""
    if str(device).startswith("cuda"):
        return True
    if device != "auto":
        return False
    torch = sys.modules.get("torch")
    if torch is not None:
        return bool(torch.cuda.is_available())
    return any(os.path.exists(node) for node in GPU_DEVICE_NODES)


def check_precision(cfg: TrainConfig) -> None:
    """``precision=bf16`` for a CPU learner on a CPU without bf16 kernels is a warning: it runs,
    several times slower than fp32 (``apex_pong.cpu_features``). The learner runs on the driver's
    node, sequential or Ape-X, so this machine's CPU is the one that matters."""
    if cfg.precision != "bf16" or _may_use_gpu(cfg.device):
        return
    from apex_pong.cpu_features import native_bf16

    if native_bf16() is False:
        print(
            "apex-pong: warning: precision=bf16 on a CPU without bf16 kernels (they need AVX-512 or "
            "AMX on x86, the bf16 extension on ARM): torch converts to fp32 around every operation and "
            "the learner runs several times slower than with --precision fp32 (0.12x for the pixel "
            "network measured on an AVX2 CPU)",
            file=sys.stderr,
        )


def check_actors(cfg: TrainConfig) -> None:
    """More actors than a local Ray can run is refused; more than its CPUs is a warning."""
    if cfg.num_actors < 1 or cfg.ray_address:
        return  # a joined cluster: its CPUs are known only once joined
    cpus = os.cpu_count() or 1
    limit = MAX_ACTORS_PER_CPU * cpus
    if cfg.num_actors > limit:
        raise ValueError(
            f"num_actors={cfg.num_actors} is out of range on this machine; allowed: 1..{limit} on a "
            f"local Ray with {cpus} CPUs (each actor is a process: more starve one another and the "
            "learner); join a larger cluster with --ray-address for more"
        )
    if cfg.num_actors > cpus:
        print(
            f"apex-pong: warning: num_actors={cfg.num_actors} is more than the {cpus} CPUs here: "
            "actors will share cores and each steps slower",
            file=sys.stderr,
        )


def check_resume(cfg: TrainConfig, saved: TrainConfig, payload: dict[str, Any], path: Path) -> None:
    """A resume keeps the checkpoint's network and has env steps left to play."""
    for name in NETWORK_SETTINGS:
        if getattr(cfg, name) != getattr(saved, name):
            raise ValueError(
                f"{name}={getattr(cfg, name)!r} differs from the run's {getattr(saved, name)!r}; allowed: "
                f"the run's own value (its checkpoint holds that network: {', '.join(NETWORK_SETTINGS)} "
                "cannot change on --resume; start a new run instead)"
            )
    done = int(payload["counters"].get("env_steps", 0))
    if cfg.env_steps <= done:
        raise ValueError(
            f"run {str(path)!r} is already at its budget ({done} of env_steps={cfg.env_steps}); "
            f"allowed: --env-steps larger than {done} to continue it"
        )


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


def bind_metrics(cfg: TrainConfig, run_name: str) -> Any:
    """Bind the run's exporter now (a busy port is a ValueError before anything is written); the
    trainer takes it over. None with ``metrics_port=0``."""
    if not cfg.metrics_port:
        return None
    from apex_pong.training.sequential import PREOPENED_METRICS, open_metrics

    stale = PREOPENED_METRICS.pop(run_name, None)
    if stale is not None:  # a run prepared before and never trained
        stale.close()
    metrics = open_metrics(cfg, run_name, actors=[])
    PREOPENED_METRICS[run_name] = metrics
    return metrics


def _release_metrics(metrics: Any, run_name: str) -> None:
    if metrics is None:
        return
    from apex_pong.training.sequential import PREOPENED_METRICS

    if PREOPENED_METRICS.get(run_name) is metrics:
        del PREOPENED_METRICS[run_name]
    metrics.close()


def run_training(cfg: TrainConfig, run: Any, payload: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train a prepared run (see :func:`prepare_run`); returns its summary plus ``run_dir``.

    A ValueError before any work was done (Ray could not be joined, the metrics port was taken)
    undoes what :func:`prepare_run` wrote, so the same ``run_dir`` can be used again.
    """
    try:
        if cfg.num_actors == 0:
            from apex_pong.training.sequential import train_sequential

            summary = train_sequential(cfg, run, resume=payload)
        else:
            from apex_pong.apex.runner import train_distributed

            summary = train_distributed(cfg, run, resume=payload)
    except ValueError as exc:
        _release_metrics(_preopened(run), run.path.name)
        if run.holds_no_work():
            run.discard()
            raise NotStarted(str(exc)) from None
        raise
    return {**summary, "run_dir": str(run.path)}


class NotStarted(ValueError):
    """A run that failed before it did any work (what it wrote was undone)."""


def _preopened(run: Any) -> Any:
    from apex_pong.training.sequential import PREOPENED_METRICS

    return PREOPENED_METRICS.get(run.path.name)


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

"""What both trainers write the same way: episode rows, the checkpoint payload, the summary.

The sequential trainer (:mod:`apex_pong.training.sequential`) and the Ape-X runner
(:mod:`apex_pong.apex.runner`) differ in where they act and learn, not in what they record:

- :class:`EpisodeLog`: one finished game becomes a row of ``episodes.csv`` (and of the Redis
  stream), the Prometheus episode series, the medium-speed gauge and the progress line.
- :func:`checkpoint_payload`: the ``checkpoint.pt`` dict (settings, learner state, counters).
- :func:`run_summary`: the fields of ``summary.json`` that every run has; the Ape-X runner adds
  its own (actors, shards, restarts) on top.
- :class:`StopFlag` (Ctrl-C ends a run cleanly, a second one aborts) and :func:`open_metrics`
  (the run's lifecycle binds the exporter before it writes a file).
"""

from __future__ import annotations

import signal
import time
from typing import Any

from apex_pong.config import TrainConfig
from apex_pong.telemetry.metrics import Metrics

__all__ = ["EpisodeLog", "StopFlag", "checkpoint_payload", "open_metrics", "run_summary"]


class StopFlag:
    """Ctrl-C ends the run cleanly (checkpoint and summary written); a second one aborts."""

    def __init__(self) -> None:
        self.stop = False
        self._old: Any = None

    def __enter__(self) -> StopFlag:
        def handler(signum, frame):
            if self.stop:
                raise KeyboardInterrupt
            self.stop = True

        try:
            self._old = signal.signal(signal.SIGINT, handler)
        except ValueError:  # not the main thread
            self._old = None
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


def open_metrics(cfg: TrainConfig, run_name: str, actors: list[int]) -> Metrics:
    """The run's exporter, bound now; a busy port is a ValueError: the user asked for metrics."""
    try:
        return Metrics(
            run=run_name, algo=cfg.algo, port=cfg.metrics_port, host=cfg.metrics_host, actors=actors
        )
    except OSError as exc:
        raise ValueError(
            f"metrics_port={cfg.metrics_port} on {cfg.metrics_host} cannot be used ({exc.strerror or exc}); "
            "allowed: a free port, or 0 for no exporter"
        ) from None


class EpisodeLog:
    """Finished games into the run directory, the metrics and the progress line.

    Args:
        run: the :class:`~apex_pong.run.rundir.RunDir`.
        metrics: the run's :class:`~apex_pong.telemetry.metrics.Metrics`.
        progress: the run's progress display (``episode(reward)``).
    """

    def __init__(self, run: Any, metrics: Metrics, progress: Any) -> None:
        self.run = run
        self.metrics = metrics
        self.progress = progress

    def log(
        self,
        actor: int,
        episodes: list[Any],
        env_steps: list[int],
        learner_updates: int,
        wall_time_s: list[float],
    ) -> None:
        """Record ``episodes`` (:class:`~apex_pong.agents.acting.Episode` or rows of
        ``reward, length, medium_speed, medium_step``) of one actor, each with its own
        ``env_steps`` and ``wall_time_s`` stamp (when it ended)."""
        if not episodes:
            return
        speeds = 0.0
        for ep, steps, wall in zip(episodes, env_steps, wall_time_s):
            reward, length, speed, medium_step = ep[0], int(ep[1]), float(ep[2]), int(ep[3])
            self.run.log_episode(actor, reward, length, steps, learner_updates, speed, medium_step, wall)
            self.metrics.episode(actor, float(reward), length)
            self.progress.episode(float(reward))
            speeds += speed
        self.metrics.medium_speed(speeds / len(episodes))


def checkpoint_payload(
    cfg: TrainConfig, learner_state: dict[str, Any], counters: dict[str, Any]
) -> dict[str, Any]:
    """The ``checkpoint.pt`` dict of either trainer: ``config``, ``learner`` and ``counters``
    (``env_steps``, ``learner_updates``, ``wall_time_s``, ``episodes``, ``resumes`` and what the
    trainer adds)."""
    return {"config": cfg.to_saved_dict(), "learner": learner_state, "counters": dict(counters)}


def run_summary(
    cfg: TrainConfig,
    *,
    env_steps: int,
    start_env_steps: int,
    started: float,
    learner_updates: int,
    weights_version: int,
    run: Any,
    wall_time_s: float,
    last_eval: dict[str, Any] | None,
    interrupted: bool,
    replay_inserts: int,
    last_loss: float | None,
    **extra: Any,
) -> dict[str, Any]:
    """The ``summary.json`` fields every run has (``extra`` adds the trainer's own)."""
    summary = {
        "algo": cfg.algo,
        "num_actors": cfg.num_actors,
        "env_preset": cfg.env_preset,
        "obs": cfg.obs,
        "env_steps": env_steps,
        "learner_updates": learner_updates,
        "weights_version": weights_version,
        "episodes": run.num_episodes,
        "wall_time_s": wall_time_s,
        "env_steps_per_s": (env_steps - start_env_steps) / max(1e-9, time.perf_counter() - started),
        "final_avg_reward_10": run.avg_reward_10,
        "eval": {"mean_reward": last_eval["mean_reward"], "episodes": last_eval["episodes"]}
        if last_eval
        else None,
        "interrupted": interrupted,
        "replay_inserts": replay_inserts,
        "samples_per_insert": cfg.samples_per_insert,
        "init_from": cfg.init_from,
        "medium_sync": cfg.medium_sync,
        "last_loss": last_loss,
    }
    summary.update(extra)
    return summary

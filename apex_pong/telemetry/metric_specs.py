"""What a run exports to Prometheus: every metric family's name, type, labels, help and buckets.

`METRICS` is the single list (docs/reference.md, metric names): the per-run facade
(:class:`apex_pong.telemetry.metrics.Metrics`) makes one prometheus_client family of each, and
the tests and the dashboard checks read it. Nothing here touches prometheus_client itself.

Every series carries the labels ``run`` and ``algo``; per-actor series add ``actor``. Nothing
else is used as a label (no step numbers, no seeds, no hostnames): the cardinality is
(number of runs) x (number of actors) x (histogram buckets).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = [
    "ACTOR_LABELS",
    "EPISODE_LENGTH_BUCKETS",
    "EPISODE_REWARD_BUCKETS",
    "METRICS",
    "PER_ACTOR_ON_USE",
    "RUN_LABELS",
    "SPECS",
    "MetricSpec",
    "check_finite_nonneg",
]

RUN_LABELS = ("run", "algo")
ACTOR_LABELS = ("run", "algo", "actor")

# Pong to 20 points: an episode's return lies in [-20, 20].
EPISODE_REWARD_BUCKETS: tuple[float, ...] = tuple(float(v) for v in range(-20, 21, 2))
EPISODE_LENGTH_BUCKETS: tuple[float, ...] = (
    100, 250, 500, 1_000, 2_500, 5_000, 10_000, 25_000, 50_000, 100_000,
)  # fmt: skip
LEARNER_STEP_BUCKETS: tuple[float, ...] = (
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
)  # fmt: skip
REPLAY_SAMPLE_BUCKETS: tuple[float, ...] = (
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0,
)  # fmt: skip
WEIGHT_PULL_BUCKETS: tuple[float, ...] = (
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 5.0,
)  # fmt: skip


@dataclass(frozen=True)
class MetricSpec:
    """One exported metric family: its exposed name, Prometheus type, labels and help text."""

    name: str
    kind: str  # "counter", "gauge" or "histogram"
    labels: tuple[str, ...]
    help: str
    buckets: tuple[float, ...] = ()


# The single list of what the exporter serves; tests and the dashboard checks read it.
_R, _A = RUN_LABELS, ACTOR_LABELS
METRICS: tuple[MetricSpec, ...] = (
    # learner
    MetricSpec("apex_learner_updates_total", "counter", _R, "Gradient updates applied by the learner."),
    MetricSpec("apex_learner_loss", "gauge", _R, "Loss of the latest learner update (Huber, IS-weighted)."),
    MetricSpec("apex_learner_q_mean", "gauge", _R, "Mean online Q(s, a) over the latest update's batch."),
    MetricSpec("apex_learner_grad_norm", "gauge", _R, "Gradient norm of the latest update, before clipping."),
    MetricSpec(
        "apex_learner_step_seconds", "histogram", _R,
        "Wall time of one learner update (forward, backward, optimizer step), in seconds.",
        LEARNER_STEP_BUCKETS,
    ),
    MetricSpec("apex_weights_version", "gauge", _R, "Version of the newest weights the learner published."),
    MetricSpec("apex_noisy_sigma_mean", "gauge", _R, "Mean |sigma| of the noisy layers (noisy-net only)."),
    # replay
    MetricSpec("apex_replay_size", "gauge", _R, "Transitions held in replay (all shards)."),
    MetricSpec("apex_replay_inserts_total", "counter", _R, "Transitions inserted into replay."),
    MetricSpec(
        "apex_replay_samples_total", "counter", _R,
        "Transitions sampled from replay (batch size per sample call).",
    ),
    MetricSpec(
        "apex_replay_samples_per_insert", "gauge", _R,
        "Transitions sampled per transition inserted, over the whole run.",
    ),
    MetricSpec(
        "apex_replay_sample_seconds", "histogram", _R,
        "Wall time of one replay sample call as the learner sees it, in seconds.",
        REPLAY_SAMPLE_BUCKETS,
    ),
    # environment
    MetricSpec(
        "apex_medium_speed", "gauge", _A,
        "Speed of the refractive medium relative to the default (actor=\"shared\" for one medium).",
    ),
    # actors
    MetricSpec("apex_actor_env_steps_total", "counter", _A, "Environment steps taken by the actor."),
    MetricSpec("apex_episodes_total", "counter", _A, "Episodes finished by the actor."),
    MetricSpec(
        "apex_episode_reward", "histogram", _A, "Undiscounted return of finished episodes.",
        EPISODE_REWARD_BUCKETS,
    ),
    MetricSpec(
        "apex_episode_reward_mean", "gauge", _A,
        "Mean return of the actor's last episodes (reward_window of them, default 100).",
    ),
    MetricSpec(
        "apex_episode_length", "histogram", _A, "Length of finished episodes, in env steps.",
        EPISODE_LENGTH_BUCKETS,
    ),
    MetricSpec("apex_actor_epsilon", "gauge", _A, "Epsilon of the actor's epsilon-greedy policy."),
    MetricSpec(
        "apex_actor_weights_lag", "gauge", _A,
        "Learner weights version minus the version the actor acts with.",
    ),
    MetricSpec(
        "apex_actor_weight_pull_seconds", "histogram", _A,
        "Wall time of one weight pull by the actor, in seconds.",
        WEIGHT_PULL_BUCKETS,
    ),
    MetricSpec("apex_actor_restarts_total", "counter", _A, "Times the runner restarted the actor."),
    # faults
    MetricSpec(
        "apex_replay_add_errors_total", "counter", _R,
        "Replay adds that failed in a shard (counted there; their transitions are dropped).",
    ),
    MetricSpec(
        "apex_store_errors_total", "counter", _R,
        "Writes to the run's Redis store that failed (the run keeps going and retries).",
    ),
)  # fmt: skip

#: name -> spec of every family in `METRICS`.
SPECS = {spec.name: spec for spec in METRICS}
#: Per-actor families whose children are created only on use (one shared medium is the usual case).
PER_ACTOR_ON_USE = frozenset({"apex_medium_speed"})


def check_finite_nonneg(name: str, value: float) -> float:
    """``value`` as a float; ValueError naming ``name`` unless it is finite and >= 0 (a count, a
    duration, a wait: what a counter grows by or a histogram observes)."""
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return value

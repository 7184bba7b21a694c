"""Prometheus metrics for one training run: the `Metrics` facade the trainers call.

prometheus_client does the job: `Metrics` owns one `prometheus_client.CollectorRegistry` (never
the global one, so tests and several runs in one process do not collide) with a prometheus_client
``Counter``, ``Gauge`` or ``Histogram`` for each family of
:data:`~apex_pong.telemetry.metric_specs.METRICS` (the names: docs/reference.md) and, unless
``port == 0``, the HTTP exporter of :mod:`apex_pong.telemetry.exporter` on ``host:port`` serving
``/metrics``. The sequential trainer and the distributed runner create one each and call the
same methods, so both export the same names.

Actors never open a port of their own: their figures travel to the runner (or learner) process
with the data they already send, and the runner passes them on here with the actor's id.
The runner often receives cumulative counts (an actor's env steps since it started); the
``*_total`` setters turn those into counter increments, and treat a count that goes backwards
as an actor that restarted from zero.

Series that exist before anything happened: at construction every run-level counter is 0, every
run-level gauge is NaN ("not reported yet") and every histogram is empty; the first call that
names an actor (or `register_actors`) creates that actor's counters at 0 and its gauges at NaN.
A dashboard therefore shows "no data" rather than a made-up zero for, say, noisy sigma in a
plain DQN run.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from apex_pong.telemetry.exporter import DEFAULT_PORT, Exporter, stderr_line
from apex_pong.telemetry.metric_specs import (
    ACTOR_LABELS,
    METRICS,
    PER_ACTOR_ON_USE,
    RUN_LABELS,
    SPECS,
    check_finite_nonneg,
)

__all__ = ["Metrics"]


class Metrics:
    """Prometheus metrics of one run, with their exporter.

    Args:
        run: the run's name (the ``run`` label); usually the run directory's name.
        algo: ``"dqn"`` or ``"noisy"`` (the ``algo`` label).
        port: ``0``: no HTTP server (the registry still records, for tests and progress
            output); ``-1``: an ephemeral port chosen by the OS (see `port` after
            construction); otherwise the TCP port to serve ``/metrics`` on (default 8000).
        host: address to bind; default ``$APEX_METRICS_HOST`` or ``127.0.0.1``.
        actors: actor ids whose series should exist from the start (see `register_actors`).
        reward_buckets: bucket bounds of the episode-reward histogram (default -20..20 by 2,
            matching Pong to 20 points).
        reward_window: episodes in the per-actor moving average ``apex_episode_reward_mean``.

    Why a moving-average gauge beside the reward histogram: prometheus_client leaves out the
    ``_sum`` of a histogram with negative buckets (OpenMetrics), so ``_sum / _count`` cannot
    give the mean return; the histogram still gives quantiles (``histogram_quantile``).

    Actor ids may be ints or strings; they are exported as ``str(actor)``. The sequential
    trainer uses actor ``0``.
    """

    def __init__(
        self,
        run: str,
        algo: str,
        port: int = DEFAULT_PORT,
        host: str | None = None,
        *,
        actors: Iterable[int | str] = (),
        reward_buckets: Sequence[float] | None = None,
        reward_window: int = 100,
    ) -> None:
        if not run:
            raise ValueError("run must be a non-empty string")
        if not algo:
            raise ValueError("algo must be a non-empty string")
        if port < -1 or port > 65535:
            raise ValueError(f"port must be -1 (ephemeral), 0 (no exporter) or 1..65535, got {port}")
        if reward_window < 1:
            raise ValueError(f"reward_window must be >= 1, got {reward_window}")
        self.reward_window = int(reward_window)
        self._recent_rewards: dict[str, deque[float]] = {}
        self.run = str(run)
        self.algo = str(algo)
        self.registry = CollectorRegistry(auto_describe=True)
        self._lock = threading.Lock()
        self._families: dict[str, Any] = {}
        for spec in METRICS:
            kwargs: dict[str, Any] = {"labelnames": spec.labels, "registry": self.registry}
            if spec.kind == "counter":
                family: Any = Counter(spec.name, spec.help, **kwargs)
            elif spec.kind == "gauge":
                family = Gauge(spec.name, spec.help, **kwargs)
            else:
                buckets = spec.buckets
                if spec.name == "apex_episode_reward" and reward_buckets is not None:
                    buckets = tuple(sorted(float(b) for b in reward_buckets))
                family = Histogram(spec.name, spec.help, buckets=buckets, **kwargs)
            self._families[spec.name] = family
        # Run-level children exist from the start: counters at 0, gauges NaN, histograms empty.
        self._run: dict[str, Any] = {}
        for spec in METRICS:
            if spec.labels == RUN_LABELS:
                child = self._families[spec.name].labels(self.run, self.algo)
                if spec.kind == "gauge":
                    child.set(math.nan)
                self._run[spec.name] = child
        self._families["apex_medium_speed"].labels(self.run, self.algo, "shared").set(math.nan)
        self._actors: dict[str, dict[str, Any]] = {}
        # Last cumulative totals seen, for the absolute-total setters: (metric, actor) -> total.
        self._seen_totals: dict[tuple[str, str], float] = {}
        self.register_actors(actors)
        # Last, once every series exists. A bad $APEX_FINAL_SCRAPE_S fails here, at the start,
        # not when the run is over.
        self._exporter = Exporter(self.registry, port, host)
        self.host = self._exporter.host
        self.port = self._exporter.port
        self.final_scrape_max_s = self._exporter.final_scrape_max_s

    # ------------------------------------------------------------------ lifecycle

    @property
    def url(self) -> str | None:
        """``http://host:port/metrics`` of the exporter, or None without one."""
        return self._exporter.url

    @property
    def scrapes(self) -> int:
        """How many of the latest scrapes of ``/metrics`` are on record (at most 16)."""
        return len(self._exporter.log.starts)

    def await_final_scrape(
        self, max_wait_s: float | None = None, say: Callable[[str], None] | None = stderr_line
    ) -> float | None:
        """At the end of a run: wait until a scraper that has visited the exporter fetches the
        final figures, so that a run shorter than a few scrape intervals (or one whose process, a
        container, exits right after) still leaves its last values in Prometheus.

        Returns at once (None) without an exporter or when nothing has scraped it; otherwise waits
        up to 1.5 scrape intervals (measured from the scrapes seen; 10 s assumed after a single
        one), at most ``max_wait_s`` (default ``$APEX_FINAL_SCRAPE_S`` or 30 s; 0: no wait), and
        returns the seconds waited. ``say`` (default: stderr; None: silent) gets one line for people
        when the wait may last over 2 s. Ctrl-C ends the wait.
        """
        return self._exporter.await_final_scrape(max_wait_s, say)

    def close(self) -> None:
        """Stop the exporter (if any). The registry stays readable. Safe to call twice."""
        self._exporter.close()

    def __enter__(self) -> Metrics:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def exposition(self) -> bytes:
        """The registry in the Prometheus text format (what ``/metrics`` serves)."""
        from prometheus_client import generate_latest

        return generate_latest(self.registry)

    # ------------------------------------------------------------------ actors

    def register_actors(self, actors: Iterable[int | str]) -> None:
        """Create the per-actor series of these actors now (counters 0, gauges NaN)."""
        for actor in actors:
            self._actor(actor)

    def _actor(self, actor: int | str) -> dict[str, Any]:
        key = str(actor)
        children = self._actors.get(key)
        if children is None:
            with self._lock:
                children = self._actors.get(key)
                if children is None:
                    children = {}
                    for spec in METRICS:
                        if spec.labels == ACTOR_LABELS and spec.name not in PER_ACTOR_ON_USE:
                            child = self._families[spec.name].labels(self.run, self.algo, key)
                            if spec.kind == "gauge":
                                child.set(math.nan)
                            children[spec.name] = child
                    self._actors[key] = children
        return children

    def _advance(self, counter: Any, name: str, actor: str, total: float) -> None:
        """Move a counter to a cumulative `total` reported by a source that may restart."""
        total = check_finite_nonneg(name, total)
        with self._lock:
            last = self._seen_totals.get((name, actor), 0.0)
            # A total below the last one means the source restarted from zero: all of the new
            # total is fresh work.
            delta = total - last if total >= last else total
            self._seen_totals[(name, actor)] = total
        if delta > 0:
            counter.inc(delta)

    def actor_steps(self, actor: int | str, n: int) -> None:
        """Add `n` env steps taken by `actor` (``apex_actor_env_steps_total``)."""
        self._actor(actor)["apex_actor_env_steps_total"].inc(check_finite_nonneg("n", n))

    def actor_steps_total(self, actor: int | str, total: int) -> None:
        """Report `actor`'s cumulative env steps; the counter grows by the difference."""
        self._advance(self._actor(actor)["apex_actor_env_steps_total"], "steps", str(actor), total)

    def episode(self, actor: int | str, reward: float, length: int) -> None:
        """One finished episode of `actor`: counts it, observes its return and length and
        updates the actor's moving-average return."""
        children = self._actor(actor)
        reward = float(reward)
        children["apex_episodes_total"].inc()
        children["apex_episode_reward"].observe(reward)
        with self._lock:
            recent = self._recent_rewards.setdefault(str(actor), deque(maxlen=self.reward_window))
            recent.append(reward)
            mean = sum(recent) / len(recent)
        children["apex_episode_reward_mean"].set(mean)
        children["apex_episode_length"].observe(check_finite_nonneg("length", length))

    def episodes_total(self, actor: int | str, total: int) -> None:
        """Report `actor`'s cumulative episode count, where rewards are not sent one by one."""
        self._advance(self._actor(actor)["apex_episodes_total"], "episodes", str(actor), total)

    def actor_epsilon(self, actor: int | str, eps: float) -> None:
        """Current epsilon of `actor` (0 for noisy-net actors, which act greedily)."""
        self._actor(actor)["apex_actor_epsilon"].set(float(eps))

    def actor_weights_lag(self, actor: int | str, lag: int) -> None:
        """Learner version minus the version `actor` acts with (``apex_actor_weights_lag``)."""
        self._actor(actor)["apex_actor_weights_lag"].set(float(lag))

    def weight_pull(self, actor: int | str, seconds: float) -> None:
        """Observe one weight pull by `actor` (``apex_actor_weight_pull_seconds``)."""
        self._actor(actor)["apex_actor_weight_pull_seconds"].observe(check_finite_nonneg("seconds", seconds))

    def actor_restart(self, actor: int | str) -> None:
        """Count one restart of `actor` by the runner (``apex_actor_restarts_total``)."""
        self._actor(actor)["apex_actor_restarts_total"].inc()

    # ------------------------------------------------------------------ learner

    def learner_update(
        self,
        loss: float,
        q_mean: float,
        step_seconds: float | None = None,
        grad_norm: float | None = None,
        updates: int = 1,
    ) -> None:
        """`updates` learner updates done (default 1); the latest one's loss, Q mean, grad norm.

        `step_seconds` is the wall time of one update (observed once, in the step histogram);
        a caller batching several updates into one report passes their mean.
        """
        self._run["apex_learner_updates_total"].inc(check_finite_nonneg("updates", updates))
        self._run["apex_learner_loss"].set(float(loss))
        self._run["apex_learner_q_mean"].set(float(q_mean))
        if grad_norm is not None:
            self._run["apex_learner_grad_norm"].set(float(grad_norm))
        if step_seconds is not None:
            self._run["apex_learner_step_seconds"].observe(check_finite_nonneg("step_seconds", step_seconds))

    def learner_updates_total(self, total: int) -> None:
        """Report the learner's cumulative update count (e.g. from a learner Ray actor)."""
        self._advance(self._run["apex_learner_updates_total"], "updates", "", total)

    def learner_step_seconds(self, seconds: float) -> None:
        """Observe one learner update's wall time without touching the other learner series."""
        self._run["apex_learner_step_seconds"].observe(check_finite_nonneg("seconds", seconds))

    def weights(self, version: int) -> None:
        """Version of the newest weights published by the learner (``apex_weights_version``)."""
        self._run["apex_weights_version"].set(float(version))

    def noisy_sigma(self, mean: float) -> None:
        """Mean |sigma| over the learner's noisy layers (``apex_noisy_sigma_mean``)."""
        self._run["apex_noisy_sigma_mean"].set(float(mean))

    # ------------------------------------------------------------------ replay

    def replay(
        self,
        size: int,
        inserts_total: int,
        samples_total: int,
        sample_seconds: float | None = None,
    ) -> None:
        """Replay's state: size now and cumulative inserts and samples (in transitions).

        The counters grow by the difference to the previous report; the samples-per-insert
        gauge is ``samples_total / inserts_total`` (all shards together).
        """
        self._run["apex_replay_size"].set(float(size))
        self._advance(self._run["apex_replay_inserts_total"], "inserts", "", inserts_total)
        self._advance(self._run["apex_replay_samples_total"], "samples", "", samples_total)
        if inserts_total > 0:
            self._run["apex_replay_samples_per_insert"].set(samples_total / inserts_total)
        if sample_seconds is not None:
            self.replay_sample_seconds(sample_seconds)

    def replay_add_errors(self, n: int = 1) -> None:
        """``n`` more replay adds failed."""
        self._run["apex_replay_add_errors_total"].inc(check_finite_nonneg("n", n))

    def store_error(self, n: int = 1) -> None:
        """``n`` more writes to the Redis store failed."""
        self._run["apex_store_errors_total"].inc(check_finite_nonneg("n", n))

    def replay_sample_seconds(self, seconds: float) -> None:
        """Observe one replay sample call's wall time (``apex_replay_sample_seconds``)."""
        self._run["apex_replay_sample_seconds"].observe(check_finite_nonneg("seconds", seconds))

    # ------------------------------------------------------------------ environment

    def medium_speed(self, speed: float, actor: int | str | None = None) -> None:
        """Speed of the medium; ``actor=None`` (label ``"shared"``) when all envs share one."""
        key = "shared" if actor is None else str(actor)
        self._families["apex_medium_speed"].labels(self.run, self.algo, key).set(float(speed))

    # ------------------------------------------------------------------ reading back

    def value(self, name: str, actor: int | str | None = None) -> float:
        """Current value of a counter or gauge (observation count for a histogram)."""
        spec = SPECS.get(name)
        if spec is None:
            raise ValueError(f"unknown metric {name!r}; known: {sorted(SPECS)}")
        labels = {"run": self.run, "algo": self.algo}
        if "actor" in spec.labels:
            if actor is None:
                raise ValueError(f"{name} is per actor: pass actor=")
            labels["actor"] = str(actor)
        sample = name + "_count" if spec.kind == "histogram" else name
        value = self.registry.get_sample_value(sample, labels)
        return math.nan if value is None else float(value)

"""Prometheus metrics for one training run.

`Metrics` owns one `prometheus_client.CollectorRegistry` (never the global one, so tests and
several runs in one process do not collide) and, unless ``port == 0``, an HTTP exporter on
``host:port`` serving ``/metrics``. The sequential trainer and the distributed runner create
one each and call the same methods, so both export the same names (docs/reference.md, metric names).

Actors never open a port of their own: their figures travel to the runner (or learner) process
with the data they already send, and the runner passes them on here with the actor's id.
The runner often receives cumulative counts (an actor's env steps since it started); the
``*_total`` setters turn those into counter increments, and treat a count that goes backwards
as an actor that restarted from zero.

Every series carries the labels ``run`` and ``algo``; per-actor series add ``actor``. Nothing
else is used as a label (no step numbers, no seeds, no hostnames): the cardinality is
(number of runs) x (number of actors) x (histogram buckets).

Series that exist before anything happened: at construction every run-level counter is 0, every
run-level gauge is NaN ("not reported yet") and every histogram is empty; the first call that
names an actor (or `register_actors`) creates that actor's counters at 0 and its gauges at NaN.
A dashboard therefore shows "no data" rather than a made-up zero for, say, noisy sigma in a
plain DQN run.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import statistics
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "EPISODE_LENGTH_BUCKETS",
    "EPISODE_REWARD_BUCKETS",
    "METRICS",
    "MetricSpec",
    "Metrics",
]

DEFAULT_PORT = 8000
# Loopback unless told otherwise; a container sets APEX_METRICS_HOST=0.0.0.0 so that Prometheus
# on the compose network can reach it (the port is then published on the host's 127.0.0.1 only).
DEFAULT_HOST = "127.0.0.1"
HOST_ENV_VAR = "APEX_METRICS_HOST"
# The longest a finished run waits for a scraper's next visit (see Metrics.await_final_scrape);
# 0 turns the wait off.
FINAL_SCRAPE_ENV_VAR = "APEX_FINAL_SCRAPE_S"
FINAL_SCRAPE_MAX_S = 30.0

RUN_LABELS = ("run", "algo")
ACTOR_LABELS = ("run", "algo", "actor")

# Pong to 20 points: an episode's return lies in [-20, 20].
EPISODE_REWARD_BUCKETS: tuple[float, ...] = tuple(float(v) for v in range(-20, 21, 2))
EPISODE_LENGTH_BUCKETS: tuple[float, ...] = (
    100, 250, 500, 1_000, 2_500, 5_000, 10_000, 25_000, 50_000, 100_000,
)
LEARNER_STEP_BUCKETS: tuple[float, ...] = (
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
)
REPLAY_SAMPLE_BUCKETS: tuple[float, ...] = (
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0,
)
WEIGHT_PULL_BUCKETS: tuple[float, ...] = (
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 5.0,
)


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
)

_SPECS = {spec.name: spec for spec in METRICS}
# Per-actor families whose children are created only on use (one shared medium is the usual case).
_NOT_PER_ACTOR_AT_START = frozenset({"apex_medium_speed"})


def _resolve_host(host: str | None) -> str:
    return host if host is not None else os.environ.get(HOST_ENV_VAR, DEFAULT_HOST)


class _ScrapeLog:
    """The registry as the HTTP exporter sees it: every ``collect()`` is one scrape, and its start
    is noted (only the exporter reads through this; `Metrics.exposition` does not count)."""

    def __init__(self, registry: CollectorRegistry) -> None:
        self._registry = registry
        self._cond = threading.Condition()
        self.starts: deque[float] = deque(maxlen=16)  # time.monotonic() of the latest scrapes

    def _note(self) -> None:
        with self._cond:
            self.starts.append(time.monotonic())
            self._cond.notify_all()

    def collect(self) -> Iterable[Any]:
        self._note()
        return self._registry.collect()

    def restricted_registry(self, names: Iterable[str]) -> Any:  # ``/metrics?name[]=...``
        self._note()
        return self._registry.restricted_registry(names)

    def interval(self) -> float | None:
        """The median gap between the scrapes seen (None before the second one)."""
        with self._cond:
            starts = list(self.starts)
        gaps = [b - a for a, b in itertools.pairwise(starts) if b - a > 0.05]  # not one scrape's retry
        return statistics.median(gaps) if gaps else None

    def wait_after(self, since: float, timeout_s: float) -> bool:
        """Wait until a scrape starts after ``since`` (monotonic); False if none within the timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not (self.starts and self.starts[-1] > since):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True


def _stderr_line(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _final_scrape_limit() -> float:
    raw = os.environ.get(FINAL_SCRAPE_ENV_VAR, "").strip()
    if not raw:
        return FINAL_SCRAPE_MAX_S
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{FINAL_SCRAPE_ENV_VAR}={raw!r} is not allowed: seconds >= 0 (0: do not wait)")
    return value


def _check_finite_nonneg(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return value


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
        # A bad $APEX_FINAL_SCRAPE_S fails here, at the start, not when the run is over.
        self.final_scrape_max_s = _final_scrape_limit()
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
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self.host = _resolve_host(host)
        self.port: int | None = None
        self.register_actors(actors)
        self._scrapes = _ScrapeLog(self.registry)
        if port != 0:
            self._server, self._thread = start_http_server(
                0 if port == -1 else port, addr=self.host, registry=self._scrapes
            )
            self.port = int(self._server.server_address[1])

    # ------------------------------------------------------------------ lifecycle

    @property
    def url(self) -> str | None:
        """``http://host:port/metrics`` of the exporter, or None without one."""
        if self.port is None:
            return None
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/metrics"

    @property
    def scrapes(self) -> int:
        """How many of the latest scrapes of ``/metrics`` are on record (at most 16)."""
        return len(self._scrapes.starts)

    def await_final_scrape(
        self, max_wait_s: float | None = None, say: Callable[[str], None] | None = _stderr_line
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
        limit = self.final_scrape_max_s
        if max_wait_s is not None:
            limit = _check_finite_nonneg("max_wait_s", max_wait_s)
        if self._server is None or not self._scrapes.starts or limit == 0:
            return None
        interval = self._scrapes.interval() or 10.0
        wait_s = min(limit, 1.5 * interval)
        if say is not None and wait_s > 2:
            say(f"apex-pong: waiting up to {wait_s:.0f} s for the last scrape of {self.url} "
                f"({FINAL_SCRAPE_ENV_VAR}=0: no wait)")  # fmt: skip
        t0 = time.monotonic()
        with contextlib.suppress(KeyboardInterrupt):
            self._scrapes.wait_after(t0, wait_s)
        return time.monotonic() - t0

    def close(self) -> None:
        """Stop the exporter (if any). The registry stays readable. Safe to call twice."""
        server, self._server = self._server, None
        if server is not None:
            server.shutdown()
            server.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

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
                        if spec.labels == ACTOR_LABELS and spec.name not in _NOT_PER_ACTOR_AT_START:
                            child = self._families[spec.name].labels(self.run, self.algo, key)
                            if spec.kind == "gauge":
                                child.set(math.nan)
                            children[spec.name] = child
                    self._actors[key] = children
        return children

    def _advance(self, counter: Any, name: str, actor: str, total: float) -> None:
        """Move a counter to a cumulative `total` reported by a source that may restart."""
        total = _check_finite_nonneg(name, total)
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
        self._actor(actor)["apex_actor_env_steps_total"].inc(_check_finite_nonneg("n", n))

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
        children["apex_episode_length"].observe(_check_finite_nonneg("length", length))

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
        self._actor(actor)["apex_actor_weight_pull_seconds"].observe(_check_finite_nonneg("seconds", seconds))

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
        self._run["apex_learner_updates_total"].inc(_check_finite_nonneg("updates", updates))
        self._run["apex_learner_loss"].set(float(loss))
        self._run["apex_learner_q_mean"].set(float(q_mean))
        if grad_norm is not None:
            self._run["apex_learner_grad_norm"].set(float(grad_norm))
        if step_seconds is not None:
            self._run["apex_learner_step_seconds"].observe(_check_finite_nonneg("step_seconds", step_seconds))

    def learner_updates_total(self, total: int) -> None:
        """Report the learner's cumulative update count (e.g. from a learner Ray actor)."""
        self._advance(self._run["apex_learner_updates_total"], "updates", "", total)

    def learner_step_seconds(self, seconds: float) -> None:
        """Observe one learner update's wall time without touching the other learner series."""
        self._run["apex_learner_step_seconds"].observe(_check_finite_nonneg("seconds", seconds))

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
        self._run["apex_replay_add_errors_total"].inc(_check_finite_nonneg("n", n))

    def store_error(self, n: int = 1) -> None:
        """``n`` more writes to the Redis store failed."""
        self._run["apex_store_errors_total"].inc(_check_finite_nonneg("n", n))

    def replay_sample_seconds(self, seconds: float) -> None:
        """Observe one replay sample call's wall time (``apex_replay_sample_seconds``)."""
        self._run["apex_replay_sample_seconds"].observe(_check_finite_nonneg("seconds", seconds))

    # ------------------------------------------------------------------ environment

    def medium_speed(self, speed: float, actor: int | str | None = None) -> None:
        """Speed of the medium; ``actor=None`` (label ``"shared"``) when all envs share one."""
        key = "shared" if actor is None else str(actor)
        self._families["apex_medium_speed"].labels(self.run, self.algo, key).set(float(speed))

    # ------------------------------------------------------------------ reading back

    def value(self, name: str, actor: int | str | None = None) -> float:
        """Current value of a counter or gauge (observation count for a histogram)."""
        spec = _SPECS.get(name)
        if spec is None:
            raise ValueError(f"unknown metric {name!r}; known: {sorted(_SPECS)}")
        labels = {"run": self.run, "algo": self.algo}
        if "actor" in spec.labels:
            if actor is None:
                raise ValueError(f"{name} is per actor: pass actor=")
            labels["actor"] = str(actor)
        sample = name + "_count" if spec.kind == "histogram" else name
        value = self.registry.get_sample_value(sample, labels)
        return math.nan if value is None else float(value)

"""The learner and the replay shards as the runner sees them between polls: the learner's
cumulative counters turned into metrics, the shards' health (a restart waited for, a dead one or
failing adds end the run) and their counters summed across restarts, for the summary."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from apex_pong.apex.ray_private import actor_state
from apex_pong.apex.supervision import RunFailed
from apex_pong.run.errors import one_line

__all__ = [
    "LEARNER_SUMMARY_KEYS",
    "MAX_ADD_ERRORS",
    "MAX_ADD_ERRORS_IN_A_ROW",
    "SHARD_RESTART_TIMEOUT_S",
    "LearnerWatch",
    "ShardWatch",
]

# A shard whose adds keep failing ends the run: this many failed in a row, or this many in all.
MAX_ADD_ERRORS_IN_A_ROW = 20
MAX_ADD_ERRORS = 1000
SHARD_RESTART_TIMEOUT_S = 300.0  # a dead shard that Ray has not brought back by then ends the run

_RESTARTED = ("inserts", "samples", "add_errors", "add_error_transitions")  # start again at 0


class ShardWatch:
    """What the runner knows of its ``count`` replay shards between two polls.

    Args:
        count: the number of shards.
        say: a line for the user (above the progress bar).
        on_add_errors: called with the number of newly failed adds (the metric).
    """

    def __init__(self, count: int, say: Callable[[str], None], on_add_errors: Callable[[int], None]) -> None:
        self.say = say
        self.on_add_errors = on_add_errors
        self.stats: list[dict[str, Any]] = []  # each shard's last stats
        self.base = {s: dict.fromkeys(_RESTARTED, 0) for s in range(count)}  # before its restarts
        self.down: dict[int, float] = {}  # shard -> when its outage was noticed
        self.restarts = 0
        self._add_errors_seen: dict[int, int] = {}
        self._add_errors_reported = False

    def last(self, s: int) -> dict[str, Any]:
        return self.stats[s] if s < len(self.stats) else {}

    def failed(self, s: int, handle: Any, exc: BaseException) -> None:
        """A call to shard ``s`` failed: one Ray restarts (it comes back empty, or from its replay
        snapshot) is reported once and waited for (the learner samples the other shards, or
        pauses); a dead one, or one not back within SHARD_RESTART_TIMEOUT_S, ends the run."""
        if actor_state(handle) == "DEAD":
            raise RunFailed(f"replay shard {s} died: {one_line(exc)}")
        now = time.perf_counter()
        if s not in self.down:
            self.down[s] = now
            self.restarts += 1
            self.say(
                f"apex-pong: replay shard {s} died ({one_line(exc)}); the learner pauses on it "
                "while Ray restarts it (empty: the transitions it held are lost)"
            )
        elif now - self.down[s] > SHARD_RESTART_TIMEOUT_S:
            raise RunFailed(
                f"replay shard {s} died and was not restarted within {SHARD_RESTART_TIMEOUT_S:.0f} s"
            )

    def answered(self, s: int, stats: dict[str, Any]) -> None:
        """Fresh stats of shard ``s``: note a restart (its counters start again) and add errors."""
        previous = self.stats[s] if s < len(self.stats) else None
        if previous is not None and previous.get("pid") != stats.get("pid"):
            for key in _RESTARTED:
                self.base[s][key] += int(previous.get(key, 0))
            self._add_errors_seen[s] = 0
            if s not in self.down:  # died and came back between two polls
                self.restarts += 1
        if s in self.down:
            del self.down[s]
            self.say(f"apex-pong: replay shard {s} is back (empty); learning goes on")
        errors = int(stats.get("add_errors", 0))
        if errors > self._add_errors_seen.get(s, 0):
            if not any(self._add_errors_seen.values()) and not self._add_errors_reported:
                self._add_errors_reported = True
                self.say(
                    f"apex-pong: warning: replay shard {s}: an add failed ({stats.get('add_error')}); "
                    "failed adds are counted (replay_add_errors) and their transitions dropped"
                )
            self.on_add_errors(errors - self._add_errors_seen.get(s, 0))
            self._add_errors_seen[s] = errors
        total = errors + self.base[s]["add_errors"]
        if int(stats.get("add_errors_in_a_row", 0)) >= MAX_ADD_ERRORS_IN_A_ROW or total >= MAX_ADD_ERRORS:
            if s < len(self.stats):  # the summary counts these errors too
                self.stats[s] = stats
            raise RunFailed(
                f"replay adds keep failing: shard {s}, {total} failed "
                f"({stats.get('add_errors_in_a_row', 0)} in a row), first: {stats.get('add_error')}"
            )

    def total(self, key: str) -> int:
        """``key`` summed over the shards, counting what each held before its restarts."""
        extra = key in _RESTARTED
        return sum(
            int(st.get(key, 0)) + (self.base[s][key] if extra else 0) for s, st in enumerate(self.stats)
        )

    def summary(self) -> dict[str, Any]:
        """The shards' part of ``summary.json``."""
        return {
            "replay_refused_inserts": self.total("refused_inserts"),
            "replay_parked": self.total("parked"),
            "replay_shard_restarts": self.restarts,
            "shards": {
                str(s): {
                    key: int(st.get(key, 0)) + self.base[s][key]
                    for key in ("inserts", "samples", "add_errors")
                }
                | {"size": int(st.get("size", 0)), "parked": int(st.get("parked", 0))}
                for s, st in enumerate(self.stats)
            },
            "replay_add_errors": self.total("add_errors"),
            "replay_frames_written": self.total("frames_written"),
            "replay_transitions_dropped": self.total("transitions_dropped"),
        }


# The learner's stats that summary.json's ``learner`` block keeps.
LEARNER_SUMMARY_KEYS = (
    "busy_fraction",
    "busy_fraction_after_fill",
    "fill_seconds",
    "refused_samples",
    "noisy_sigma",
    "updates_total",
    "step_seconds_total",
    "wait_seconds_total",
    "device",
    "gpu_ids",
)


class LearnerWatch:
    """The learner's last stats; each poll's counters (cumulative in the learner) become what
    changed since the previous poll in the run's metrics."""

    def __init__(self, metrics: Any) -> None:
        self.metrics = metrics
        self.stats: dict[str, Any] = {}
        self.last_loss: float | None = None
        self._seen = {"updates_total": 0, "step_seconds_total": 0.0, "sample_waits_total": 0}

    def take(self, stats: dict[str, Any], weights_version: int) -> None:
        """One poll's stats of the learner into the metrics."""
        m, seen = self.metrics, self._seen
        updates = int(stats["updates_total"]) - seen["updates_total"]
        if updates > 0:
            self.last_loss = stats.get("loss")
            step_s = (stats["step_seconds_total"] - seen["step_seconds_total"]) / updates
            m.learner_update(stats["loss"], stats["q_mean"], step_s, stats.get("grad_norm"), updates=updates)
        waits = int(stats["sample_waits_total"]) - seen["sample_waits_total"]
        recent = stats["sample_waits_recent"]
        for seconds in recent[max(0, len(recent) - waits) :] if waits > 0 else ():
            m.replay_sample_seconds(seconds)
        for key in seen:
            seen[key] = stats[key]
        m.weights(weights_version)
        if stats.get("noisy_sigma") is not None:
            m.noisy_sigma(stats["noisy_sigma"])
        self.stats = stats

    def summary(self) -> dict[str, Any]:
        """``summary.json``'s ``learner`` block."""
        return {k: self.stats.get(k) for k in LEARNER_SUMMARY_KEYS}

"""Samples-per-insert rate limiter for a replay shard (Reverb's ``SampleToInsertRatio``).

This module owns the rule that keeps the learner and the actors at a fixed replay ratio: on
average every inserted transition is sampled ``samples_per_insert`` times, within an error
buffer. It is plain Python over two counters (transitions inserted, transitions sampled), so
the replay shard asks it before each ``add`` and ``sample`` and tests can tabulate it.

With ``spi = samples_per_insert``, ``m = min_size`` and ``b = error_buffer`` (all in
transitions), and ``diff = inserts * spi - samples`` (Reverb's definition):

- sampling ``n`` transitions is allowed when ``inserts >= m`` and ``diff - n >= m * spi - b``,
  i.e. ``samples + n <= (inserts - m) * spi + b``: the learner may run ahead of the ratio by
  at most ``b`` samples, counted from the moment the replay held ``m`` transitions;
- inserting is allowed while ``inserts < m`` (filling up never waits) or while
  ``diff <= m * spi + b``: actors may run ahead by at most ``b / spi`` transitions. The check
  is on the state before the insert, so one batch may overshoot by its own size.

``spi = 0`` turns the ratio off: only ``min_size`` gates sampling and inserts always pass.

Departure from Reverb: Reverb blocks the caller; here a refused call returns at once (the
learner asks again, the actor backs off and resends). And the buffer is raised to at least one
learner batch (``min_buffer``): with a smaller one a refused sample and a refused insert could
wait for each other forever.
"""

from __future__ import annotations

import math

__all__ = ["SampleToInsertRatio", "error_buffer_for"]


def _number(name: str, value: float, low: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value < low:
        raise ValueError(f"{name}={value!r} is out of range; allowed: a finite number >= {low}")
    return value


def error_buffer_for(samples_per_insert: float, min_size: int, tolerance: float) -> float:
    """The error buffer in samples from the config's tolerance: ``tolerance * spi * min_size``."""
    return _number("tolerance", tolerance, 0.0) * float(samples_per_insert) * float(min_size)


class SampleToInsertRatio:
    """Decides whether a shard may take an insert or serve a sample now.

    Args:
        samples_per_insert: target transitions sampled per transition inserted (>= 0; 0: off).
        min_size: transitions inserted before the first sample (>= 1).
        error_buffer: allowed drift from the ratio, in sampled transitions (>= 0).
        min_buffer: the buffer is raised to at least this (the learner's batch size), so that
            the two sides can never block each other.
    """

    def __init__(
        self, samples_per_insert: float, min_size: int, error_buffer: float, min_buffer: float = 1.0
    ) -> None:
        self.samples_per_insert = _number("samples_per_insert", samples_per_insert, 0.0)
        if isinstance(min_size, bool) or int(min_size) != min_size or min_size < 1:
            raise ValueError(f"min_size={min_size!r} is out of range; allowed: an integer >= 1")
        self.min_size = int(min_size)
        self.error_buffer = max(
            _number("error_buffer", error_buffer, 0.0), _number("min_buffer", min_buffer, 0.0)
        )

    @property
    def enabled(self) -> bool:
        """False when ``samples_per_insert == 0`` (only the minimum size applies)."""
        return self.samples_per_insert > 0

    def diff(self, inserts: int, samples: int) -> float:
        """Reverb's ``inserts * spi - samples``."""
        return inserts * self.samples_per_insert - samples

    def can_sample(self, inserts: int, samples: int, n: int) -> bool:
        """May ``n`` more transitions be sampled after ``inserts`` inserts and ``samples`` samples?"""
        if inserts < self.min_size:
            return False
        if not self.enabled:
            return True
        return samples + n <= (inserts - self.min_size) * self.samples_per_insert + self.error_buffer

    def can_insert(self, inserts: int, samples: int) -> bool:
        """May a batch be inserted now (checked before the batch, so it may overshoot by one batch)?"""
        if not self.enabled or inserts < self.min_size:
            return True
        return self.diff(inserts, samples) <= self.min_size * self.samples_per_insert + self.error_buffer

    def max_samples(self, inserts: int) -> float:
        """The most transitions that may have been sampled after ``inserts`` inserts (inf when off)."""
        if inserts < self.min_size:
            return 0.0
        if not self.enabled:
            return math.inf
        return (inserts - self.min_size) * self.samples_per_insert + self.error_buffer

    def __repr__(self) -> str:
        return (
            f"SampleToInsertRatio(samples_per_insert={self.samples_per_insert}, "
            f"min_size={self.min_size}, error_buffer={self.error_buffer})"
        )

"""The refractive layer's medium: its speed ratio over time.

A medium is a small object with a ``speed`` (the layer's speed relative to the water around
it) and ``step(rng)`` (advance one env step, return the new speed). The env calls ``step`` once
per env step. The env builds its own medium from ``medium="static" | "random_walk" |
[(start_step, speed), ...]``, or takes an externally driven ``Medium`` instance (for example
one shared by every actor of a run, the paper's missing piece for a distributed changing
medium): such an instance is stepped but never reset by the env; its owner decides.

Departures from the paper: the paper's random walk (fig. 6) does not say whether the speed
restarts each episode; here a medium the env owns restarts at ``refraction_speed`` on every
reset, and a schedule counts env steps over the medium's lifetime (it restarts only when the env
is reset with a seed), which is what a fine-tuning run (fig. 7) needs.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence

import numpy as np


class Medium:
    """Base class: a constant speed. Subclasses override ``step`` (and ``reset``)."""

    #: Largest speed this medium can reach; bounds the state observation's velocity entries.
    max_speed: float = math.inf

    def __init__(self, speed: float = 1.0) -> None:
        self.speed = float(speed)

    def reset(self) -> None:
        """Back to the initial speed (called by an env only for media it owns)."""

    def step(self, rng: np.random.Generator) -> float:
        """Advance one env step and return the speed for that step."""
        return self.speed


class StaticMedium(Medium):
    """A layer whose speed never changes."""

    def __init__(self, speed: float) -> None:
        super().__init__(speed)
        self.max_speed = self.speed


def random_walk_step(speed: float, z: float, sigma: float, low: float, high: float) -> float:
    """One random-walk step on floats: ``clip(speed + sigma * z, low, high)``."""
    s = speed + sigma * z
    return low if s < low else (high if s > high else s)


def random_walk_step_batch(
    speed: np.ndarray, z: np.ndarray, sigma: float, low: float, high: float
) -> np.ndarray:
    """``random_walk_step`` on arrays (same formula, same rounding)."""
    return np.minimum(np.maximum(speed + sigma * z, low), high)


class RandomWalkMedium(Medium):
    """Each step the speed changes by ``sigma * N(0, 1)``, clipped to ``[low, high]``."""

    def __init__(self, initial: float, sigma: float, low: float, high: float) -> None:
        if not low <= initial <= high:
            raise ValueError(f"initial={initial!r} is outside [low, high] = [{low}, {high}]")
        super().__init__(initial)
        self.initial = float(initial)
        self.sigma = float(sigma)
        self.low = float(low)
        self.high = float(high)
        self.max_speed = self.high

    def reset(self) -> None:
        self.speed = self.initial

    def advance(self, z: float) -> float:
        """Step with a given standard-normal draw (lets an env feed draws from its own stream)."""
        self.speed = random_walk_step(self.speed, z, self.sigma, self.low, self.high)
        return self.speed

    def step(self, rng: np.random.Generator) -> float:
        return self.advance(float(rng.standard_normal()))


class ScheduleMedium(Medium):
    """Piecewise-constant speed: ``schedule[i] = (start_step, speed)`` holds from ``start_step``
    until the next entry's start. Steps are counted over the medium's lifetime."""

    def __init__(self, schedule: Sequence[tuple[int, float]]) -> None:
        self.starts = [int(s) for s, _ in schedule]
        self.speeds = [float(v) for _, v in schedule]
        if not self.starts or self.starts[0] != 0:
            raise ValueError(f"schedule={list(schedule)!r} must start at step 0")
        self.t = 0
        super().__init__(self.speeds[0])
        self.max_speed = max(self.speeds)

    def restart(self) -> None:
        """Back to step 0 of the schedule."""
        self.t = 0
        self.speed = self.speeds[0]

    def step(self, rng: np.random.Generator) -> float:
        self.t += 1
        self.speed = schedule_speed(self.starts, self.speeds, self.t)
        return self.speed


def schedule_speed(starts: Sequence[int], speeds: Sequence[float], t: int) -> float:
    """The schedule's speed at step ``t``."""
    return speeds[bisect.bisect_right(starts, t) - 1]

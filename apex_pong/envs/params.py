"""Validated parameters and the field geometry shared by the single and the vector env.

Everything a user can pass to ``RefractivePongEnv`` / ``RefractivePongVectorEnv`` is checked
here once, so both classes accept exactly the same keyword arguments and reject bad ones with
the same ``ValueError`` (naming the value and the allowed range).

Units: the field is 1.0 wide and ``aspect_ratio`` high; speeds are distances per env step.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

OBS_TYPES = ("pixels", "state", "state-positions")
MEDIUM_NAMES = ("static", "random_walk")
RENDER_MODES = ("rgb_array",)

# Fixed shape of the field (fractions of the field's width).
BALL_RADIUS = 0.0125  # the ball is a square of this half-size
PADDLE_INSET = 0.04  # distance from a goal line to the paddle's face
PADDLE_THICKNESS = 0.02  # drawn only; the physics uses the face

# Bounds of the random-walk medium, as multiples of refraction_speed (paper, fig. 6).
RANDOM_WALK_LOW = 0.5
RANDOM_WALK_HIGH = 2.0

DEFAULTS: dict[str, Any] = {
    "obs_type": "pixels",
    "frame_stack": 4,
    "refraction_speed": 1.0,
    "layer": (0.4, 0.6),
    "medium": "static",
    "medium_sigma": 0.02,
    "points_to_win": 20,
    "opponent_speed": 0.015,
    "opponent_noise": 1.0,
    "max_episode_steps": 20_000,
    "render_mode": None,
    "aspect_ratio": 0.75,
    "ball_speed": 0.025,
    "max_ball_speed": 0.04,
    "paddle_speed": 0.04,
    "paddle_height": 0.12,
    "max_bounce_angle": 50.0,
    "hit_speedup": 1.05,
}


def _number(
    name: str, value: Any, low: float, high: float, *, low_open: bool = False, high_open: bool = False
) -> float:
    """Check that ``value`` is a real number in the given interval and return it as a float."""
    lb = "(" if low_open else "["
    rb = ")" if high_open else "]"
    allowed = f"{lb}{low}, {high}{rb}"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name}={value!r} is not a number; allowed range is {allowed}")
    v = float(value)
    if not math.isfinite(v) and not (v == high == math.inf):
        raise ValueError(f"{name}={value!r} is not finite; allowed range is {allowed}")
    too_low = v <= low if low_open else v < low
    too_high = v >= high if high_open else v > high
    if too_low or too_high:
        raise ValueError(f"{name}={value!r} is out of range; allowed range is {allowed}")
    return v


def _integer(name: str, value: Any, low: int, high: float) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name}={value!r} is not an integer; allowed range is [{low}, {high}]")
    if not low <= int(value) <= high:
        raise ValueError(f"{name}={value!r} is out of range; allowed range is [{low}, {high}]")
    return int(value)


def _choice(name: str, value: Any, allowed: Sequence[Any]) -> Any:
    if value not in allowed:
        raise ValueError(f"{name}={value!r} is not one of {list(allowed)}")
    return value


def is_medium_object(value: Any) -> bool:
    """True for an externally driven medium: anything with a ``speed`` and a ``step(rng)``."""
    return hasattr(value, "speed") and callable(getattr(value, "step", None))


def _schedule(value: Any) -> tuple[tuple[int, float], ...]:
    """A piecewise-constant schedule: ``[(start_step, speed), ...]``, starts 0 and increasing."""
    hint = "a sequence of (start_step, speed) pairs starting at step 0 with increasing steps"
    try:
        pairs = [tuple(p) for p in value]
    except TypeError:
        raise ValueError(f"medium={value!r} is not a schedule: expected {hint}") from None
    if not pairs or any(len(p) != 2 for p in pairs):
        raise ValueError(f"medium={value!r} is not a schedule: expected {hint}")
    out = []
    for i, (start, speed) in enumerate(pairs):
        s = _integer(f"medium[{i}] start_step", start, 0, math.inf)
        v = _number(f"medium[{i}] speed", speed, 0.0, math.inf, low_open=True, high_open=True)
        if (i == 0 and s != 0) or (i > 0 and s <= out[-1][0]):
            raise ValueError(f"medium={value!r} is not a schedule: expected {hint}")
        out.append((s, v))
    return tuple(out)


@dataclass(frozen=True)
class EnvParams:
    """The env's validated keyword arguments (see ``RefractivePongEnv`` for their meaning)."""

    obs_type: str
    frame_stack: int
    refraction_speed: float
    layer: tuple[float, float]
    medium: Any  # "static" | "random_walk" | schedule tuple | external medium object
    medium_sigma: float
    points_to_win: int
    opponent_speed: float
    opponent_noise: float
    max_episode_steps: int | None
    render_mode: str | None
    aspect_ratio: float
    ball_speed: float
    max_ball_speed: float
    paddle_speed: float
    paddle_height: float
    max_bounce_angle: float
    hit_speedup: float

    @property
    def medium_kind(self) -> str:
        """``static``, ``random_walk``, ``schedule`` or ``external``."""
        if isinstance(self.medium, str):
            return self.medium
        if isinstance(self.medium, tuple):
            return "schedule"
        return "external"

    @property
    def medium_max_speed(self) -> float:
        """The largest speed ratio the layer can take (``inf`` for an external medium)."""
        kind = self.medium_kind
        if kind == "static":
            return self.refraction_speed
        if kind == "random_walk":
            return RANDOM_WALK_HIGH * self.refraction_speed
        if kind == "schedule":
            return max(s for _, s in self.medium)
        return float(getattr(self.medium, "max_speed", math.inf))


def make_params(**kwargs: Any) -> EnvParams:
    """Validate keyword arguments (missing ones take ``DEFAULTS``) and return ``EnvParams``."""
    unknown = sorted(set(kwargs) - set(DEFAULTS))
    if unknown:
        raise TypeError(f"unknown keyword argument(s) {unknown}; allowed: {sorted(DEFAULTS)}")
    k = {**DEFAULTS, **kwargs}
    aspect = _number("aspect_ratio", k["aspect_ratio"], 0.25, 2.0)
    layer = k["layer"]
    try:
        x0, x1 = layer
    except (TypeError, ValueError):
        raise ValueError(f"layer={layer!r} is not a pair (x0, x1); allowed: 0 <= x0 < x1 <= 1") from None
    x0 = _number("layer x0", x0, 0.0, 1.0)
    x1 = _number("layer x1", x1, 0.0, 1.0)
    if not x0 < x1:
        raise ValueError(f"layer={layer!r} has x0 >= x1; allowed: 0 <= x0 < x1 <= 1")
    medium = k["medium"]
    if isinstance(medium, str):
        medium = _choice("medium", medium, MEDIUM_NAMES)
    elif not is_medium_object(medium):
        medium = _schedule(medium)
    ball_speed = _number("ball_speed", k["ball_speed"], 0.0, 0.2, low_open=True)
    max_ball_speed = _number("max_ball_speed", k["max_ball_speed"], ball_speed, 0.3)
    paddle_height = _number("paddle_height", k["paddle_height"], 0.02, aspect / 2)
    max_steps = k["max_episode_steps"]
    if max_steps is not None:
        max_steps = _integer("max_episode_steps", max_steps, 1, math.inf)
    render_mode = k["render_mode"]
    if render_mode is not None:
        _choice("render_mode", render_mode, RENDER_MODES)
    return EnvParams(
        obs_type=_choice("obs_type", k["obs_type"], OBS_TYPES),
        frame_stack=_integer("frame_stack", k["frame_stack"], 1, 32),
        refraction_speed=_number("refraction_speed", k["refraction_speed"], 0.0, 10.0, low_open=True),
        layer=(x0, x1),
        medium=medium,
        medium_sigma=_number("medium_sigma", k["medium_sigma"], 0.0, 1.0),
        points_to_win=_integer("points_to_win", k["points_to_win"], 1, 1000),
        opponent_speed=_number("opponent_speed", k["opponent_speed"], 0.0, 1.0, low_open=True),
        opponent_noise=_number("opponent_noise", k["opponent_noise"], 0.0, 10.0),
        max_episode_steps=max_steps,
        render_mode=render_mode,
        aspect_ratio=aspect,
        ball_speed=ball_speed,
        max_ball_speed=max_ball_speed,
        paddle_speed=_number("paddle_speed", k["paddle_speed"], 0.0, 1.0, low_open=True),
        paddle_height=paddle_height,
        max_bounce_angle=_number("max_bounce_angle", k["max_bounce_angle"], 0.0, 80.0, low_open=True),
        hit_speedup=_number("hit_speedup", k["hit_speedup"], 1.0, 2.0),
    )


@dataclass(frozen=True)
class Geometry:
    """Numbers the physics needs, derived once from ``EnvParams``.

    The ball is treated as its centre point: walls sit one ball radius inside the field, and a
    paddle is met when the centre reaches its *contact line* (face minus one radius).
    """

    height: float
    y_lo: float  # ball centre limits (walls)
    y_hi: float
    left_contact: float  # ball centre x where it meets the opponent's paddle face
    right_contact: float  # ... and the agent's
    x0: float  # layer boundaries
    x1: float
    reach: float  # |ball_y - paddle_y| <= reach is a hit (half paddle + ball radius)
    max_angle: float  # radians
    speedup: float
    vmax: float
    paddle_lo: float  # paddle centre limits
    paddle_hi: float

    @classmethod
    def from_params(cls, p: EnvParams) -> Geometry:
        h = p.aspect_ratio
        half = p.paddle_height / 2
        return cls(
            height=h,
            y_lo=BALL_RADIUS,
            y_hi=h - BALL_RADIUS,
            left_contact=PADDLE_INSET + BALL_RADIUS,
            right_contact=1.0 - PADDLE_INSET - BALL_RADIUS,
            x0=p.layer[0],
            x1=p.layer[1],
            reach=half + BALL_RADIUS,
            max_angle=math.radians(p.max_bounce_angle),
            speedup=p.hit_speedup,
            vmax=p.max_ball_speed,
            paddle_lo=half,
            paddle_hi=h - half,
        )

    def as_tuple(self) -> tuple[float, ...]:
        """The order ``physics.advance_ball`` / ``advance_balls`` unpack."""
        return (
            self.y_lo,
            self.y_hi,
            self.left_contact,
            self.right_contact,
            self.x0,
            self.x1,
            self.reach,
            self.max_angle,
            self.speedup,
            self.vmax,
        )


# Standard-normal draws are taken from each game's generator in blocks of this size (one numpy
# call per block instead of one per draw); the single and the vector env use the same block
# size, so a game's stream of draws does not depend on which of them runs it.
NORMAL_BLOCK = 256

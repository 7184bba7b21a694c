"""The scripted, stochastic opponent (the paper's transmitter, left paddle).

Behaviour, per approach of the ball (from the moment the ball starts moving towards it):

- it draws an *aim*: the offset along its paddle where it wants the ball to land, in units of
  the paddle's reach, ``aim = opponent_noise * N(0, 1)``. Landing off-centre sends the ball back
  at an angle (``offset * max_bounce_angle``), so the aim is how the transmitter steers its
  signal; ``|aim| > 1`` is an aim that misses outright;
- each step it moves its paddle towards ``ball_y - aim * reach`` at most ``opponent_speed``
  (it follows the ball's *current* height, it does not predict), so a steep, fast ball outruns
  it;
- while the ball moves away it drifts back to the centre.

With the defaults it misses roughly a third of ordinary returns and most steep ones: a policy
that tracks the ball beats it clearly, a random policy loses heavily, and a policy that hits
with the paddle's ends can win 20-0. The randomness is one standard-normal draw per approach
from the env's seeded stream, so the opponent is deterministic for a seed.

Departures from the paper: the paper's "stochastic opponent" is not specified; this is one.
"""

from __future__ import annotations

import numpy as np


def opponent_move(
    paddle_y: float,
    ball_y: float,
    ball_vx: float,
    aim: float,
    reach: float,
    speed: float,
    center: float,
    lo: float,
    hi: float,
) -> float:
    """The opponent paddle's centre after one step (floats)."""
    target = ball_y - aim * reach if ball_vx < 0.0 else center
    d = target - paddle_y
    d = -speed if d < -speed else (speed if d > speed else d)
    p = paddle_y + d
    return lo if p < lo else (hi if p > hi else p)


def opponent_move_batch(
    paddle_y: np.ndarray,
    ball_y: np.ndarray,
    ball_vx: np.ndarray,
    aim: np.ndarray,
    reach: float,
    speed: float,
    center: float,
    lo: float,
    hi: float,
) -> np.ndarray:
    """``opponent_move`` on arrays (same formula, same rounding)."""
    target = np.where(ball_vx < 0.0, ball_y - aim * reach, center)
    d = np.minimum(np.maximum(target - paddle_y, -speed), speed)
    return np.minimum(np.maximum(paddle_y + d, lo), hi)


def agent_move(paddle_y: float, dy: float, lo: float, hi: float) -> float:
    """The agent paddle's centre after moving by ``dy`` (floats)."""
    p = paddle_y + dy
    return lo if p < lo else (hi if p > hi else p)


def agent_move_batch(paddle_y: np.ndarray, dy: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """``agent_move`` on arrays."""
    return np.minimum(np.maximum(paddle_y + dy, lo), hi)

"""Ball physics: exact-time events, Snell refraction at the layer, paddle bounces.

Pure functions, no gymnasium. ``advance_ball`` works on Python floats (the single env's hot
path: a numpy scalar op costs about 1 us, a float op about 30 ns). ``advance_balls`` moves K
balls given as numpy arrays ``(K,)`` (the vector env): in a step most balls meet nothing, so it
moves those with one vectorized ``x + vx * t`` (the scalar code's own last line) and hands the
few near a wall, boundary or paddle to ``advance_ball``, or, when there are many, to the
vectorized event passes of ``advance_balls_passes`` (the same formulas in the same order).
``tests/envs/test_physics.py`` checks that all paths agree bit for bit, which is what makes K
vector games equal K single games. Trigonometry on the (rare) hits goes through ``math``
everywhere, so no path differs from another by a libm ulp.

Model. The ball is a point (its centre) moving in straight lines at constant velocity between
events. Within one call the events below are found in time order and resolved at their exact
time, so the path does not depend on how the time is cut into steps:

- wall: top and bottom reflect ``vy``;
- layer boundary (vertical lines ``x0``, ``x1``): Snell's law for rays. With ``r = v2 / v1`` the
  speed becomes ``|v| r`` and ``sin t2 = r sin t1`` (t from the boundary normal, i.e. the x axis).
  In components: ``vy2 = vy r^2`` and ``vx2 = sign(vx) r sqrt(vx^2 + vy^2 (1 - r^2))``. When the
  root's argument is <= 0 (``sin t2 >= 1``) the ball is totally reflected: ``vx`` flips, speed kept;
- paddle contact line: a hit when ``|y - paddle_y| <= reach``. The offset from the paddle's
  centre sets the outgoing angle (``offset * max_angle``; the paddle aims, as the paper's
  transmitter does); the speed is multiplied by ``speedup`` and capped at ``vmax`` (times the
  layer's speed if the contact line lies inside the layer). A miss lets the ball go on;
- goal line (x = 0 or 1): the point is over; the rest of the step is dropped.

Departures from the paper: the paper does not specify its physics; this one is chosen so that
trajectories are exact and step-size free. Grazing refraction (``sin t2 == 1`` exactly) is
treated as total reflection, so a ball never travels along a boundary. Paddles are held where
the env put them for the whole step (they move first, then the ball).
"""

from __future__ import annotations

import math

import numpy as np

MAX_EVENTS = 32  # per ball per call; far more than a step can hold in practice

# Event codes (the vector code tests them in this order; ties go to the earlier one).
NO_EVENT, WALL, BOUNDARY, PADDLE, GOAL = 0, 1, 2, 3, 4
# Hit codes returned per call.
HIT_NONE, HIT_AGENT, HIT_OPPONENT = 0, 1, 2


def refract(vx: float, vy: float, r: float) -> tuple[float, float, bool]:
    """Velocity after meeting a vertical boundary with speed ratio ``r = v2 / v1``.

    Returns ``(vx2, vy2, transmitted)``; ``transmitted`` is False for total reflection.
    """
    d = vx * vx + vy * vy * (1.0 - r * r)
    if d > 0.0:
        return math.copysign(r * math.sqrt(d), vx), vy * r * r, True
    return -vx, vy, False


def refract_batch(vx: np.ndarray, vy: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``refract`` on arrays."""
    d = vx * vx + vy * vy * (1.0 - r * r)
    ok = d > 0.0
    vx2 = np.where(ok, np.copysign(r * np.sqrt(np.maximum(d, 0.0)), vx), -vx)
    vy2 = np.where(ok, vy * r * r, vy)
    return vx2, vy2, ok


def bounce_velocity(offset: float, speed: float, direction: float, max_angle: float) -> tuple[float, float]:
    """Outgoing velocity off a paddle: angle ``offset * max_angle``, x along ``direction``."""
    ang = offset * max_angle
    return direction * speed * math.cos(ang), speed * math.sin(ang)


def advance_ball(
    x: float,
    y: float,
    vx: float,
    vy: float,
    inside: bool,
    ratio: float,
    left_y: float,
    right_y: float,
    g: tuple[float, ...],
    t: float = 1.0,
) -> tuple[float, float, float, float, bool, int, int]:
    """Move one ball for time ``t`` (in steps). Scalar version.

    Args:
        x, y, vx, vy: the ball's centre and velocity (per step).
        inside: whether the ball is inside the layer (kept explicitly so a ball sitting exactly
            on a boundary is unambiguous).
        ratio: the layer's speed relative to outside.
        left_y, right_y: centres of the opponent's and the agent's paddles.
        g: ``Geometry.as_tuple()``.
        t: duration.

    Returns:
        ``(x, y, vx, vy, inside, outcome, hit)``: outcome +1 if the ball reached x = 0 (the agent
        scores), -1 if it reached x = 1 (the opponent scores), else 0; hit is the last paddle
        that hit the ball (``HIT_AGENT``/``HIT_OPPONENT``) or ``HIT_NONE``.
    """
    y_lo, y_hi, lc, rc, x0, x1, reach, max_angle, speedup, vmax = g
    hit = HIT_NONE
    for _ in range(MAX_EVENTS):
        dt = t
        ev = NO_EVENT
        if vy > 0.0:
            tt = (y_hi - y) / vy
            if tt < dt:
                dt, ev = tt, WALL
        elif vy < 0.0:
            tt = (y_lo - y) / vy
            if tt < dt:
                dt, ev = tt, WALL
        if vx > 0.0:
            xb = x1 if inside else (x0 if x <= x0 else -1.0)
            if xb >= 0.0:
                tt = (xb - x) / vx
                if tt < dt:
                    dt, ev = tt, BOUNDARY
            xp = rc if x < rc else 1.0
            tt = (xp - x) / vx
            if tt < dt:
                dt, ev = tt, (PADDLE if x < rc else GOAL)
        elif vx < 0.0:
            xb = x0 if inside else (x1 if x >= x1 else -1.0)
            if xb >= 0.0:
                tt = (xb - x) / vx
                if tt < dt:
                    dt, ev = tt, BOUNDARY
            xp = lc if x > lc else 0.0
            tt = (xp - x) / vx
            if tt < dt:
                dt, ev = tt, (PADDLE if x > lc else GOAL)
        if ev == NO_EVENT:
            return x + vx * dt, y + vy * dt, vx, vy, inside, 0, hit
        x = x + vx * dt
        y = y + vy * dt
        t = t - dt
        if ev == WALL:
            y = y_hi if vy > 0.0 else y_lo
            vy = -vy
        elif ev == BOUNDARY:
            x = xb
            r = 1.0 / ratio if inside else ratio
            vx, vy, through = refract(vx, vy, r)
            if through:
                inside = not inside
        elif ev == PADDLE:
            x = xp
            right = vx > 0.0
            off = (y - (right_y if right else left_y)) / reach
            if -1.0 <= off <= 1.0:
                speed = math.sqrt(vx * vx + vy * vy) * speedup
                cap = vmax * ratio if inside else vmax
                speed = speed if speed < cap else cap
                vx, vy = bounce_velocity(off, speed, -1.0 if right else 1.0, max_angle)
                hit = HIT_AGENT if right else HIT_OPPONENT
        else:  # GOAL
            return xp, y, vx, vy, inside, (-1 if vx > 0.0 else 1), hit
    return x, y, vx, vy, inside, 0, hit


EVENT_EPS = 1e-9  # margin of the free-flight test (positions are O(1), rounding O(1e-16))
SCALAR_EVENT_LIMIT = 48  # up to this many balls with events in a call: scalar loop, else passes


def advance_balls(
    x: np.ndarray,
    y: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    inside: np.ndarray,
    ratio: np.ndarray | float,
    left_y: np.ndarray,
    right_y: np.ndarray,
    g: tuple[float, ...],
    t: float = 1.0,
    scalar_limit: int = SCALAR_EVENT_LIMIT,
) -> tuple[np.ndarray, ...]:
    """``advance_ball`` for K balls at once (arrays of shape ``(K,)``; inputs are not modified).

    Returns the same seven values as ``advance_ball``, as arrays. Most balls meet nothing in a
    step, so a conservative free-flight test (the straight segment stays ``EVENT_EPS`` away from
    every wall, boundary and contact line) moves those with one vectorized ``x + vx * t``, the
    very expression the scalar code ends with. The few others go through ``advance_ball`` itself
    (at most ``scalar_limit`` of them) or through vectorized event passes
    (``advance_balls_passes``); both give the scalar result bit for bit.
    """
    y_lo, y_hi, lc, rc, x0, x1 = g[:6]
    ratio = np.broadcast_to(np.asarray(ratio, dtype=np.float64), x.shape)
    nx = x + vx * t
    ny = y + vy * t
    lo_x = np.minimum(x, nx)
    hi_x = np.maximum(x, nx)
    lo_y = np.minimum(y, ny)
    hi_y = np.maximum(y, ny)
    eps = EVENT_EPS
    near = (
        (lo_y <= y_lo + eps)
        | (hi_y >= y_hi - eps)
        | (lo_x <= lc + eps)
        | (hi_x >= rc - eps)
        | ((lo_x <= x0 + eps) & (hi_x >= x0 - eps))
        | ((lo_x <= x1 + eps) & (hi_x >= x1 - eps))
    )
    outcome = np.zeros(x.shape, dtype=np.int8)
    hit = np.zeros(x.shape, dtype=np.int8)
    inside = inside.copy()
    nvx = vx.copy()
    nvy = vy.copy()
    idx = np.flatnonzero(near)
    if idx.size == 0:
        return nx, ny, nvx, nvy, inside, outcome, hit
    if idx.size <= scalar_limit:
        rows = zip(
            x[idx].tolist(),
            y[idx].tolist(),
            vx[idx].tolist(),
            vy[idx].tolist(),
            inside[idx].tolist(),
            ratio[idx].tolist(),
            left_y[idx].tolist(),
            right_y[idx].tolist(),
        )
        out = list(zip(*[advance_ball(*row, g, t) for row in rows]))
    else:
        out = advance_balls_passes(
            x[idx], y[idx], vx[idx], vy[idx], inside[idx], ratio[idx], left_y[idx], right_y[idx], g, t
        )
    nx[idx], ny[idx], nvx[idx], nvy[idx], inside[idx], outcome[idx], hit[idx] = out
    return nx, ny, nvx, nvy, inside, outcome, hit


def advance_balls_passes(
    x: np.ndarray,
    y: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    inside: np.ndarray,
    ratio: np.ndarray,
    left_y: np.ndarray,
    right_y: np.ndarray,
    g: tuple[float, ...],
    t: float = 1.0,
) -> tuple[np.ndarray, ...]:
    """``advance_ball`` for K balls in vectorized event passes (no scalar code per ball).

    Every pass finds each ball's next event; balls whose time is used up sit still. Passes after
    the first work on the balls that still have time left only.
    """
    y_lo, y_hi, lc, rc, x0, x1, reach, max_angle, speedup, vmax = g
    n = x.shape[0]
    x = x.astype(np.float64, copy=True)
    y = y.astype(np.float64, copy=True)
    vx = vx.astype(np.float64, copy=True)
    vy = vy.astype(np.float64, copy=True)
    inside = inside.astype(bool, copy=True)
    ratio = np.broadcast_to(np.asarray(ratio, dtype=np.float64), (n,))
    outcome = np.zeros(n, dtype=np.int8)
    hit = np.zeros(n, dtype=np.int8)
    idx = np.arange(n)  # the balls still moving, as indices into the full arrays
    rem = np.full(n, float(t))
    # Work on compacted copies; write back after each pass.
    bx, by, bvx, bvy, bin_ = x, y, vx, vy, inside
    br, bl, bri = ratio, left_y, right_y
    with np.errstate(divide="ignore", invalid="ignore"):
        for _ in range(MAX_EVENTS):
            dt = rem.copy()
            ev = np.zeros(idx.shape[0], dtype=np.int8)
            # walls
            tt = np.where(bvy > 0.0, (y_hi - by) / bvy, (y_lo - by) / bvy)
            m = (bvy != 0.0) & (tt < dt)
            dt = np.where(m, tt, dt)
            ev[m] = WALL
            # layer boundaries
            pos = bvx > 0.0
            neg = bvx < 0.0
            xb = np.where(
                pos,
                np.where(bin_, x1, np.where(bx <= x0, x0, -1.0)),
                np.where(bin_, x0, np.where(bx >= x1, x1, -1.0)),
            )
            tt = (xb - bx) / bvx
            m = (pos | neg) & (xb >= 0.0) & (tt < dt)
            dt = np.where(m, tt, dt)
            ev[m] = BOUNDARY
            # paddle contact lines or goal lines
            before = np.where(pos, bx < rc, bx > lc)
            xp = np.where(pos, np.where(before, rc, 1.0), np.where(before, lc, 0.0))
            tt = (xp - bx) / bvx
            m = (pos | neg) & (tt < dt)
            dt = np.where(m, tt, dt)
            ev[m] = np.where(before[m], PADDLE, GOAL)
            # move everyone by its dt
            nx = bx + bvx * dt
            ny = by + bvy * dt
            rem = rem - dt
            # walls
            m = ev == WALL
            ny = np.where(m, np.where(bvy > 0.0, y_hi, y_lo), ny)
            nvy = np.where(m, -bvy, bvy)
            nvx = bvx
            # boundaries
            m = ev == BOUNDARY
            if m.any():
                nx = np.where(m, xb, nx)
                r = np.where(bin_, 1.0 / br, br)
                rvx, rvy, through = refract_batch(nvx, nvy, r)
                nvx = np.where(m, rvx, nvx)
                nvy = np.where(m, rvy, nvy)
                bin_ = bin_ ^ (m & through)
            # paddles
            m = ev == PADDLE
            if m.any():
                nx = np.where(m, xp, nx)
                off = (ny - np.where(pos, bri, bl)) / reach
                hm = np.flatnonzero(m & (off >= -1.0) & (off <= 1.0))
                if hm.size:
                    speed = np.sqrt(nvx[hm] * nvx[hm] + nvy[hm] * nvy[hm]) * speedup
                    cap = np.where(bin_[hm], vmax * br[hm], vmax)
                    speed = np.where(speed < cap, speed, cap)
                    right = pos[hm]
                    direction = np.where(right, -1.0, 1.0)
                    # math.cos/sin (as the scalar code) so both paths agree to the bit
                    out = [
                        bounce_velocity(o, s, d, max_angle)
                        for o, s, d in zip(off[hm].tolist(), speed.tolist(), direction.tolist())
                    ]
                    nvx = nvx.copy()
                    nvx[hm] = [o[0] for o in out]
                    nvy[hm] = [o[1] for o in out]
                    hit[idx[hm]] = np.where(right, HIT_AGENT, HIT_OPPONENT)
            # goals
            m = ev == GOAL
            if m.any():
                nx = np.where(m, xp, nx)
                outcome[idx[m]] = np.where(pos[m], -1, 1)
                rem = np.where(m, 0.0, rem)
            x[idx], y[idx], vx[idx], vy[idx], inside[idx] = nx, ny, nvx, nvy, bin_
            keep = np.flatnonzero((ev != NO_EVENT) & (rem > 0.0))
            if keep.size == 0:
                break
            idx = idx[keep]
            bx, by, bvx, bvy, bin_ = nx[keep], ny[keep], nvx[keep], nvy[keep], bin_[keep]
            br, bl, bri, rem = br[keep], bl[keep], bri[keep], rem[keep]
    return x, y, vx, vy, inside, outcome, hit


SERVE_SPREAD = 0.5  # serve angle = clip(SERVE_SPREAD * z, +-SERVE_LIMIT) * max_angle, z ~ N(0, 1)
SERVE_LIMIT = 0.8


def serve_velocity(z: float, speed: float, max_angle: float) -> tuple[float, float]:
    """A serve towards the agent (+x) at a random angle drawn from the standard normal ``z``."""
    c = SERVE_SPREAD * z
    c = -SERVE_LIMIT if c < -SERVE_LIMIT else (SERVE_LIMIT if c > SERVE_LIMIT else c)
    return bounce_velocity(c, speed, 1.0, max_angle)

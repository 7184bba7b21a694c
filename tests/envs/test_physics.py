"""Physics tables: refraction by Snell's law, total reflection, step-size independence, and the
scalar/batched twins agreeing bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from apex_pong.envs.params import Geometry, make_params
from apex_pong.envs.physics import (
    HIT_AGENT,
    HIT_NONE,
    HIT_OPPONENT,
    advance_ball,
    advance_balls,
    advance_balls_passes,
    refract,
)

GEO = Geometry.from_params(make_params(layer=(0.4, 0.6)))
G = GEO.as_tuple()
FAR = -10.0  # a paddle centre nowhere near the ball: every contact is a miss


def _velocity(speed: float, deg: float, direction: float = 1.0) -> tuple[float, float]:
    a = math.radians(deg)
    return direction * speed * math.cos(a), speed * math.sin(a)


@pytest.mark.parametrize("ratio", [0.5, 0.8, 1.0, 1.5, 2.0])
def test_normal_incidence_keeps_direction_and_scales_speed(ratio):
    # starts 0.1 left of the layer at 0.02 per step: crosses after 5 steps, then 1 step inside
    x, _y, vx, vy, inside, outcome, _ = advance_ball(0.3, 0.375, 0.02, 0.0, False, ratio, FAR, FAR, G, t=6.0)
    assert inside and outcome == 0
    assert vy == 0.0
    assert vx == pytest.approx(0.02 * ratio, rel=1e-12)
    assert x == pytest.approx(0.4 + 0.02 * ratio, rel=1e-12)


@pytest.mark.parametrize(
    ("ratio", "deg"),
    [(0.5, 10.0), (0.5, 45.0), (0.8, 30.0), (1.5, 20.0), (2.0, 25.0), (1.9, 31.0)],
)
def test_oblique_entry_obeys_snell(ratio, deg):
    vx, vy = _velocity(0.02, deg)
    # from x = 0.39 the boundary is reached in 0.5 steps; stop 0.1 steps later
    _x, _y, vx2, vy2, inside, _, _ = advance_ball(
        0.39, 0.3, vx, vy, False, ratio, FAR, FAR, G, t=0.01 / vx + 0.1
    )
    assert inside
    speed2 = math.hypot(vx2, vy2)
    assert speed2 == pytest.approx(0.02 * ratio, rel=1e-12)
    sin1, sin2 = math.sin(math.radians(deg)), abs(vy2) / speed2
    assert sin2 == pytest.approx(sin1 * ratio, rel=1e-12)
    assert vx2 > 0 and vy2 > 0  # still moving on, same side of the normal


@pytest.mark.parametrize(("ratio", "deg"), [(0.5, 20.0), (0.5, 29.0), (0.8, 50.0), (2.0, 10.0), (1.5, 35.0)])
def test_oblique_exit_obeys_snell(ratio, deg):
    """Inside the layer (speed ratio ``ratio``), leaving through x1 the ratio is 1 / ratio."""
    vx, vy = _velocity(0.02 * ratio, deg)
    _x, _y, vx2, vy2, inside, _, _ = advance_ball(
        0.59, 0.3, vx, vy, True, ratio, FAR, FAR, G, t=0.01 / vx + 0.1
    )
    assert not inside
    speed2 = math.hypot(vx2, vy2)
    assert speed2 == pytest.approx(0.02, rel=1e-12)
    assert abs(vy2) / speed2 == pytest.approx(math.sin(math.radians(deg)) / ratio, rel=1e-12)


@pytest.mark.parametrize(
    ("start_inside", "ratio", "deg"),
    [(False, 2.0, 40.0), (False, 1.5, 50.0), (True, 0.5, 40.0), (True, 0.8, 60.0)],
)
def test_total_internal_reflection(start_inside, ratio, deg):
    """sin(t1) * v2 / v1 > 1: the ball bounces off the boundary, speed and angle unchanged."""
    speed = 0.02 * (ratio if start_inside else 1.0)
    vx, vy = _velocity(speed, deg)
    x_start = 0.59 if start_inside else 0.39
    x, _y, vx2, vy2, inside, _, _ = advance_ball(
        x_start, 0.3, vx, vy, start_inside, ratio, FAR, FAR, G, t=0.01 / vx + 0.1
    )
    assert inside == start_inside
    assert vx2 == -vx and vy2 == vy
    assert x == pytest.approx((0.6 if start_inside else 0.4) - 0.1 * vx, rel=1e-9)


def test_refract_round_trip_and_grazing():
    vx, vy, ok = refract(0.01, 0.01, 0.7)
    back_x, back_y, ok2 = refract(vx, vy, 1 / 0.7)
    assert ok and ok2
    assert (back_x, back_y) == pytest.approx((0.01, 0.01), rel=1e-12)
    # sin t2 == 1 exactly (45 degrees, ratio sqrt 2) counts as total reflection
    assert refract(1.0, 1.0, math.sqrt(2.0) * (1 + 1e-12))[2] is False


# (x, y, vx, vy, inside, ratio, left_y, right_y, T): long steps with several events in them
LONG_STEP_CASES = [
    (0.3, 0.1, 0.03, 0.02, False, 0.5, FAR, FAR, 8.0),  # wall, boundary, boundary
    (0.2, 0.6, 0.025, -0.03, False, 2.0, FAR, FAR, 10.0),  # TIR at the layer, walls
    (0.5, 0.375, 0.02, 0.015, True, 1.3, FAR, 0.4, 30.0),  # exit, agent's paddle hit, back in
    (0.8, 0.2, -0.035, 0.01, False, 0.7, 0.3, FAR, 30.0),  # through the layer, opponent hits
    (0.7, 0.05, 0.03, -0.02, False, 1.0, FAR, FAR, 12.0),  # miss and goal
]


@pytest.mark.parametrize("case", LONG_STEP_CASES)
def test_one_long_step_equals_four_quarter_steps(case):
    x, y, vx, vy, inside, ratio, ly, ry, t = case
    long = advance_ball(x, y, vx, vy, inside, ratio, ly, ry, G, t=t)
    s = (x, y, vx, vy, inside)
    for _ in range(4):
        *s5, outcome, _ = advance_ball(*s, ratio, ly, ry, G, t=t / 4)
        s = tuple(s5)
        if outcome:
            break
    assert s[4] == long[4]
    assert np.allclose(s[:4], long[:4], rtol=0, atol=1e-12)
    assert outcome == long[5]


def test_paddle_hit_sets_angle_from_offset():
    g = GEO
    for offset, side in [(0.0, "right"), (0.5, "right"), (-0.999, "right"), (0.25, "left")]:
        if side == "right":
            py = 0.4 - offset * g.reach
            _, _, vx, vy, _, _, hit = advance_ball(
                g.right_contact - 0.01, 0.4, 0.02, 0.0, False, 1.0, FAR, py, G, t=0.5 + 1e-9
            )
            assert hit == HIT_AGENT and vx < 0
        else:
            py = 0.4 - offset * g.reach
            _, _, vx, vy, _, _, hit = advance_ball(
                g.left_contact + 0.01, 0.4, -0.02, 0.0, False, 1.0, py, FAR, G, t=0.5 + 1e-9
            )
            assert hit == HIT_OPPONENT and vx > 0
        speed = math.hypot(vx, vy)
        assert speed == pytest.approx(min(0.02 * g.speedup, g.vmax))
        assert math.atan2(vy, abs(vx)) == pytest.approx(offset * g.max_angle, abs=1e-9)


def test_speed_is_capped_after_many_hits():
    g = GEO
    _x, _y, vx, vy, _, _, hit = advance_ball(
        g.right_contact - 0.01, 0.4, g.vmax, 0.0, False, 1.0, FAR, 0.4, G, t=0.01 / g.vmax + 0.1
    )
    assert hit == HIT_AGENT and math.hypot(vx, vy) == pytest.approx(g.vmax)


@pytest.mark.parametrize(("vx", "outcome"), [(0.03, -1), (-0.03, 1)])
def test_goal_outcome(vx, outcome):
    *_, out, hit = advance_ball(0.5, 0.375, vx, 0.0, True, 1.0, FAR, FAR, G, t=100.0)
    assert out == outcome and hit == HIT_NONE


@pytest.mark.parametrize(
    "batched_fn",
    [
        pytest.param(lambda *a, t: advance_balls(*a, t=t), id="free-flight+scalar"),
        pytest.param(lambda *a, t: advance_balls(*a, t=t, scalar_limit=0), id="free-flight+passes"),
        pytest.param(lambda *a, t: advance_balls_passes(*a, t=t), id="passes"),
    ],
)
def test_batched_physics_equals_scalar_bit_for_bit(batched_fn):
    rng = np.random.default_rng(7)
    n = 400
    x = rng.uniform(0.0, 1.0, n)
    y = rng.uniform(GEO.y_lo, GEO.y_hi, n)
    speed = rng.uniform(0.005, 0.06, n)
    ang = rng.uniform(-np.pi, np.pi, n)
    vx, vy = speed * np.cos(ang), speed * np.sin(ang)
    vx[:10] = 0.0
    vy[10:20] = 0.0
    inside = (x > GEO.x0) & (x < GEO.x1)
    ratio = rng.choice([0.5, 0.9, 1.0, 1.7, 2.0], n)
    ly = rng.uniform(GEO.paddle_lo, GEO.paddle_hi, n)
    ry = rng.uniform(GEO.paddle_lo, GEO.paddle_hi, n)
    for t in (1.0, 7.5):
        batched = batched_fn(x, y, vx, vy, inside, ratio, ly, ry, G, t=t)
        rows = zip(
            x.tolist(),
            y.tolist(),
            vx.tolist(),
            vy.tolist(),
            inside.tolist(),
            ratio.tolist(),
            ly.tolist(),
            ry.tolist(),
        )
        scalar = [advance_ball(*args, G, t=t) for args in rows]
        for j, column in enumerate(zip(*scalar)):
            assert np.array_equal(batched[j], np.array(column, dtype=batched[j].dtype)), j

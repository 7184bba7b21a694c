"""Media: random walk bounds and step std, schedules, an externally driven medium."""

from __future__ import annotations

import numpy as np
import pytest

from apex_pong.envs import Medium, RandomWalkMedium, RefractivePongEnv, ScheduleMedium
from apex_pong.envs.medium import random_walk_step, random_walk_step_batch


@pytest.mark.parametrize(("rs", "sigma"), [(1.0, 0.01), (0.5, 0.005), (2.0, 0.02)])
def test_env_random_walk_bounds_and_step_std(rs, sigma):
    env = RefractivePongEnv(
        obs_type="state",
        refraction_speed=rs,
        medium="random_walk",
        medium_sigma=sigma,
        max_episode_steps=None,
        points_to_win=1000,
    )
    env.reset(seed=0)
    speeds = [env.step(0)[4]["medium_speed"] for _ in range(4000)]
    s = np.array(speeds)
    assert s.min() >= 0.5 * rs and s.max() <= 2.0 * rs
    d = np.diff(s)
    free = (s[:-1] > 0.5 * rs + 5 * sigma) & (s[:-1] < 2.0 * rs - 5 * sigma)
    assert free.sum() > 1500  # enough unclipped steps to measure the std
    assert d[free].std() == pytest.approx(sigma, rel=0.06)


def test_random_walk_clips_and_restarts():
    m = RandomWalkMedium(1.0, sigma=0.5, low=0.5, high=2.0)
    rng = np.random.default_rng(0)
    s = np.array([m.step(rng) for _ in range(2000)])
    assert s.min() == 0.5 and s.max() == 2.0  # clipped, and it reaches both bounds
    m.reset()
    assert m.speed == 1.0
    z = np.random.default_rng(1).standard_normal(100)
    speeds = np.random.default_rng(2).uniform(0.5, 2.0, 100)
    batch = random_walk_step_batch(speeds, z, 0.3, 0.5, 2.0)
    assert np.array_equal(batch, [random_walk_step(a, b, 0.3, 0.5, 2.0) for a, b in zip(speeds, z)])


def test_env_random_walk_restarts_each_episode():
    env = RefractivePongEnv(obs_type="state", medium="random_walk", medium_sigma=0.1)
    env.reset(seed=0)
    for _ in range(50):
        env.step(0)
    assert env.reset()[1]["medium_speed"] == 1.0


@pytest.mark.parametrize(
    ("schedule", "expected"),
    [
        ([(0, 1.0)], {0: 1.0, 1: 1.0, 500: 1.0}),
        ([(0, 1.0), (10, 2.0)], {1: 1.0, 9: 1.0, 10: 2.0, 100: 2.0}),
        ([(0, 0.5), (3, 1.0), (6, 2.0)], {2: 0.5, 3: 1.0, 5: 1.0, 6: 2.0}),
    ],
)
def test_schedule_speed_per_step_range(schedule, expected):
    env = RefractivePongEnv(obs_type="state", medium=schedule, points_to_win=1)
    env.reset(seed=0)
    seen = {}
    for t in range(1, max(expected) + 1):
        _, _, te, tr, info = env.step(0)
        seen[t] = info["medium_speed"]
        if te or tr:  # the schedule counts env steps over episodes
            env.reset()
    for t, v in expected.items():
        if t:
            assert seen[t] == v, t
    m = ScheduleMedium(schedule)
    assert m.speed == schedule[0][1]


class Driven(Medium):
    """An externally driven medium: the test sets its speed."""

    def __init__(self) -> None:
        super().__init__(1.0)
        self.steps = 0

    def step(self, rng):
        self.steps += 1
        return self.speed


def test_external_medium_is_stepped_not_reset():
    m = Driven()
    env = RefractivePongEnv(obs_type="state", medium=m)
    env.reset(seed=0)
    m.speed = 1.7
    assert env.step(0)[4]["medium_speed"] == 1.7
    env.reset()
    assert m.speed == 1.7 and m.steps == 1
    assert env.observation_space.high[2] == np.inf  # no known bound on the speed

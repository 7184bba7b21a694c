"""Exploration schedules (tables) and the actor Policy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from agents_batches import make_batch

from apex_pong.agents import Policy, apex_epsilons, exp_epsilon, linear_epsilon


@pytest.mark.parametrize(
    ("t", "eps0", "k", "floor", "expected"),
    [
        (0, 1.0, 1000.0, 0.0, 1.0),
        (1000, 1.0, 1000.0, 0.0, math.exp(-1)),
        (2000, 0.5, 1000.0, 0.0, 0.5 * math.exp(-2)),
        (10_000, 1.0, 1000.0, 0.01, 0.01),  # floor
        (1_000_000, 1.0, 1_000_000.0, 0.01, math.exp(-1)),  # default k
    ],
)
def test_exp_epsilon_table(t: float, eps0: float, k: float, floor: float, expected: float) -> None:
    assert exp_epsilon(t, eps0, k, floor) == pytest.approx(expected)


def test_exp_epsilon_defaults() -> None:
    assert exp_epsilon(0) == 1.0
    assert exp_epsilon(1_000_000) == pytest.approx(math.exp(-1))
    assert exp_epsilon(1e9) == 0.01


@pytest.mark.parametrize(("t", "expected"), [(0, 1.0), (50, 0.55), (100, 0.1), (1000, 0.1)])
def test_linear_epsilon_table(t: float, expected: float) -> None:
    assert linear_epsilon(t, start=1.0, end=0.1, decay_steps=100) == pytest.approx(expected)


@pytest.mark.parametrize(
    ("n", "expected"),
    [
        (1, [0.4]),
        (2, [0.4, 0.4**8]),
        (3, [0.4, 0.4**4.5, 0.4**8]),
        (8, [0.4 ** (1 + 7 * i / 7) for i in range(8)]),
    ],
)
def test_apex_epsilons_table(n: int, expected: list[float]) -> None:
    np.testing.assert_allclose(apex_epsilons(n), expected)


@pytest.mark.parametrize(
    ("fn", "kwargs", "name"),
    [
        (exp_epsilon, {"t": -1}, "t=-1"),
        (exp_epsilon, {"t": 0, "k": 0}, "k=0"),
        (exp_epsilon, {"t": 0, "eps0": 1.5}, "eps0=1.5"),
        (exp_epsilon, {"t": 0, "floor": -0.1}, "floor=-0.1"),
        (linear_epsilon, {"t": 0, "decay_steps": 0}, "decay_steps=0"),
        (linear_epsilon, {"t": 0, "end": 2}, "end=2"),
        (apex_epsilons, {"num_actors": 0}, "num_actors=0"),
        (apex_epsilons, {"num_actors": 2.5}, "num_actors=2.5"),
        (apex_epsilons, {"num_actors": 4, "base": 1.0}, "base=1.0"),
        (apex_epsilons, {"num_actors": 4, "alpha": -1}, "alpha=-1"),
    ],
)
def test_schedule_validation(fn, kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match="allowed") as err:
        fn(**kwargs)
    assert name in str(err.value)


def test_act_epsilon_one_is_uniform_and_zero_is_greedy() -> None:
    policy = Policy((6,), 3, hidden=(16,), seed=0)
    obs = make_batch((6,), 3000)["obs"]
    greedy = policy.act(obs, 0.0)
    assert greedy.dtype == np.int64 and greedy.shape == (3000,)
    random = policy.act(obs, 1.0)
    counts = np.bincount(random, minlength=3)
    assert counts.min() > 850  # ~1000 each
    per_row = np.where(np.arange(3000) < 1500, 0.0, 1.0)
    mixed = policy.act(obs, per_row)
    assert np.array_equal(mixed[:1500], greedy[:1500])


def test_act_validates_epsilon() -> None:
    policy = Policy((6,), 3, hidden=(16,))
    obs = make_batch((6,), 4)["obs"]
    with pytest.raises(ValueError, match="allowed"):
        policy.act(obs, 1.5)
    with pytest.raises(ValueError, match="allowed"):
        policy.act(obs, np.zeros(3))


def test_noisy_policy_resamples_noise_per_call() -> None:
    policy = Policy((6,), 3, noisy=True, hidden=(16,), seed=0)
    obs = make_batch((6,), 8)["obs"]
    q1, q2 = policy.greedy_q(obs), policy.greedy_q(obs)
    assert not np.allclose(q1, q2)
    assert policy.act(obs, 0.9).shape == (8,)  # epsilon ignored


def test_initial_priorities_accepts_wire_format() -> None:
    policy = Policy((2, 84, 84), 3, seed=0)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (5, 84, 84), dtype=np.uint8)
    obs_idx = np.array([[0, 1], [1, 2], [2, 3]], dtype=np.int32)
    next_obs_idx = obs_idx + 1
    wire = {
        "frames": frames,
        "obs_idx": obs_idx,
        "next_obs_idx": next_obs_idx,
        "action": np.array([0, 1, 2]),
        "reward": np.array([1.0, 0.0, -1.0], dtype=np.float32),
        "discount": np.array([0.9, 0.9, 0.0], dtype=np.float32),
    }
    full = dict(wire, obs=frames[obs_idx], next_obs=frames[next_obs_idx])
    for k in ("frames", "obs_idx", "next_obs_idx"):
        full.pop(k)
    p = policy.initial_priorities(wire)
    assert p.shape == (3,) and p.dtype == np.float32
    np.testing.assert_array_equal(p, policy.initial_priorities(full))

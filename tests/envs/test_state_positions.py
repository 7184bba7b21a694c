"""``obs_type="state-positions"``: positions only (no velocity), ``frame_stack`` of them, oldest
first; the ball's speed, inside the layer or out, is left for the agent to infer over time."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import apex_pong  # noqa: F401  (registers the env)
from apex_pong.envs import ENV_ID, POSITIONS_LAYOUT, STATE_LAYOUT, RefractivePongEnv
from apex_pong.envs.vector import RefractivePongVectorEnv

#: The state vector's entries that are positions (the velocities dropped).
POSITION_COLUMNS = [STATE_LAYOUT.index(name) for name in POSITIONS_LAYOUT]


def test_layout_is_the_state_layout_without_velocities():
    assert POSITIONS_LAYOUT == ("ball_x", "ball_y", "agent_y", "opponent_y")
    assert not any("v" in name.split("_")[1] for name in POSITIONS_LAYOUT)


@pytest.mark.parametrize("medium", ["static", "random_walk"])
@pytest.mark.parametrize("frame_stack", [1, 4])
def test_check_env(medium, frame_stack):
    env = RefractivePongEnv(obs_type="state-positions", frame_stack=frame_stack, medium=medium)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*alternative render modes.*")
        check_env(env)


@pytest.mark.parametrize("frame_stack", [1, 2, 4])
def test_shape_dtype_and_space(frame_stack):
    env = gym.make(ENV_ID, obs_type="state-positions", frame_stack=frame_stack)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.shape == (4 * frame_stack,)
    assert obs.shape == (4 * frame_stack,) and obs.dtype == np.float32 and obs.ndim == 1
    assert env.observation_space.contains(obs)
    for _ in range(300):
        obs, *_ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)


def test_state_ignores_frame_stack_as_before():
    env = RefractivePongEnv(obs_type="state", frame_stack=3)
    assert env.observation_space.shape == (6,)
    assert env.reset(seed=0)[0].shape == (6,)


def _twins(frame_stack: int, **kwargs):
    positions = RefractivePongEnv(obs_type="state-positions", frame_stack=frame_stack, **kwargs)
    state = RefractivePongEnv(obs_type="state", **kwargs)
    return positions, state


def test_the_observation_is_the_state_without_its_velocities():
    """The same game seen both ways: positions-only equals the state's position entries."""
    positions, state = _twins(1, points_to_win=2, refraction_speed=0.5)
    p, _ = positions.reset(seed=3)
    s, _ = state.reset(seed=3)
    np.testing.assert_array_equal(p, s[POSITION_COLUMNS])
    rng = np.random.default_rng(0)
    for _ in range(1500):
        a = int(rng.integers(3))
        p, _, pt, ptr, _ = positions.step(a)
        s, _, st, str_, _ = state.step(a)
        np.testing.assert_array_equal(p, s[POSITION_COLUMNS])
        assert (pt, ptr) == (st, str_)
        if pt or ptr:
            p, _ = positions.reset()
            s, _ = state.reset()


def test_velocity_is_only_the_difference_of_two_positions():
    """Two steps of the ball in flight: the obs holds no velocity, yet the positions' difference
    is the ball's displacement (its velocity per step, in the obs' scaling)."""
    env = RefractivePongEnv(obs_type="state-positions", frame_stack=1)
    g = env.geometry
    first, info0 = env.reset(seed=11)
    second, _, _, _, info1 = env.step(0)
    vx, vy = info1["ball_vel"]  # the serve's velocity: no event in the first step after it
    assert vx > 0 and first.shape == (4,)
    np.testing.assert_allclose(second[0] - first[0], 2.0 * vx, rtol=1e-4)
    np.testing.assert_allclose(second[1] - first[1], 2.0 / g.height * vy, rtol=1e-4, atol=1e-7)
    # and nothing in either observation is that velocity
    kv = 1.0 / g.vmax
    for obs in (first, second):
        assert not np.isclose(obs, kv * vx, atol=1e-6).any()
    assert np.isclose(first[0], 2.0 * info0["ball_pos"][0] - 1.0)


def test_stack_is_oldest_first_and_reset_fills_it_with_the_first_observation():
    k = 4
    stacked = RefractivePongEnv(obs_type="state-positions", frame_stack=k, points_to_win=1)
    single = RefractivePongEnv(obs_type="state-positions", frame_stack=1, points_to_win=1)
    obs, _ = stacked.reset(seed=5)
    one, _ = single.reset(seed=5)
    assert np.array_equal(obs.reshape(k, 4), np.tile(one, (k, 1)))  # reset fill
    history = [one] * k
    rng = np.random.default_rng(2)
    ended = False
    for _ in range(400):
        a = int(rng.integers(3))
        prev = obs
        obs, _, term, trunc, _ = stacked.step(a)
        one, _, term1, trunc1, _ = single.step(a)
        assert (term, trunc) == (term1, trunc1)
        history = [*history[1:], one]
        assert np.array_equal(obs, np.concatenate(history))  # oldest first, newest last
        assert np.array_equal(obs[:-4], prev[4:])
        assert not np.shares_memory(obs, prev)
        if term or trunc:
            ended = True
            obs, _ = stacked.reset()
            one, _ = single.reset()
            history = [one] * k
            assert np.array_equal(obs, np.concatenate(history))
    assert ended


def test_writing_into_an_observation_does_not_change_the_next():
    env = RefractivePongEnv(obs_type="state-positions", frame_stack=3)
    obs, _ = env.reset(seed=0)
    keep = obs.copy()
    obs[:] = 99.0
    nxt, *_ = env.step(0)
    assert np.array_equal(nxt[:-4], keep[4:])


def test_vector_env_stacks_and_autoresets_like_the_single_env():
    k, stack = 3, 4
    vec = RefractivePongVectorEnv(k, obs_type="state-positions", frame_stack=stack, points_to_win=1)
    assert vec.single_observation_space.shape == (4 * stack,)
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (k, 4 * stack) and obs.dtype == np.float32
    assert np.array_equal(obs.reshape(k, stack, 4), np.repeat(obs[:, None, -4:], stack, axis=1))
    for _ in range(500):
        prev = obs
        obs, _, term, trunc, info = vec.step(np.zeros(k, dtype=np.int64))
        assert not np.shares_memory(prev, obs)
        live = ~(term | trunc)
        assert np.array_equal(obs[live, :-4], prev[live, 4:])
        if term.any():
            break
    i = int(np.flatnonzero(term)[0])
    fresh = obs[i].reshape(stack, 4)
    assert np.array_equal(fresh, np.tile(fresh[-1], (stack, 1)))  # a fresh stack: first obs repeated
    assert np.array_equal(info["final_obs"][i][:-4], prev[i, 4:])


def test_bad_obs_type_names_every_allowed_value():
    with pytest.raises(ValueError, match=r"obs_type='positions' is not one of \[.*'state-positions'"):
        RefractivePongEnv(obs_type="positions")

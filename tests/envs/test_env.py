"""The single env: gymnasium's checker, registration, determinism, rewards and episode end,
and the opponent's strength against scripted policies."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import apex_pong  # noqa: F401  (registers the env)
from apex_pong.envs import ENV_ID, ENV_PRESETS, STATE_LAYOUT, RefractivePongEnv, make_env_kwargs
from apex_pong.envs.params import DEFAULTS

INFO_KEYS = {"ball_pos", "ball_vel", "medium_speed", "score"}


@pytest.mark.parametrize("obs_type", ["pixels", "state"])
@pytest.mark.parametrize("medium", ["static", "random_walk"])
def test_check_env(obs_type, medium):
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*alternative render modes.*")
        check_env(RefractivePongEnv(obs_type=obs_type, medium=medium, render_mode="rgb_array"))


@pytest.mark.parametrize("obs_type", ["pixels", "state"])
def test_make_and_spaces(obs_type):
    env = gym.make(ENV_ID, obs_type=obs_type)
    obs, info = env.reset(seed=0)
    assert isinstance(env.unwrapped, RefractivePongEnv)
    assert env.action_space == gym.spaces.Discrete(3)
    assert env.observation_space.contains(obs)
    if obs_type == "pixels":
        assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
    else:
        assert obs.shape == (len(STATE_LAYOUT),) and obs.dtype == np.float32
    assert set(info) == INFO_KEYS
    obs, _r, _te, _tr, info = env.step(1)
    assert set(info) == INFO_KEYS and info["score"] == (0, 0) and info["medium_speed"] == 1.0


def test_signature_defaults_match_params():
    import inspect

    sig = inspect.signature(RefractivePongEnv.__init__)
    assert {k: v.default for k, v in sig.parameters.items() if k != "self"} == DEFAULTS


@pytest.mark.parametrize("obs_type", ["pixels", "state"])
@pytest.mark.parametrize("preset", sorted(ENV_PRESETS))
def test_same_seed_same_rollout(obs_type, preset):
    def rollout(seed):
        env = RefractivePongEnv(**make_env_kwargs(preset, obs_type=obs_type, points_to_win=3))
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(1)
        out = [obs]
        for _ in range(400):
            obs, r, te, tr, info = env.step(int(rng.integers(3)))
            out.append(obs)
            out.append(np.array([r, info["medium_speed"], *info["ball_pos"]]))
            if te or tr:
                obs, _ = env.reset()
                out.append(obs)
        return out

    a, b, c = rollout(5), rollout(5), rollout(6)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_pixels_show_no_layer_and_obs_are_fresh():
    env = RefractivePongEnv(refraction_speed=0.5)
    obs, _ = env.reset(seed=0)
    assert set(np.unique(obs)) <= {0, 170, 255}
    assert (obs[-1] == 255).sum() > 0 and (obs[-1] == 170).sum() > 0
    nxt = env.step(0)[0]
    assert not np.shares_memory(obs, nxt)
    assert np.array_equal(nxt[:-1], obs[1:])  # oldest first, shifted by one frame
    # frames look the same for any refraction speed (only the ball's path differs)
    other = RefractivePongEnv(refraction_speed=2.0)
    assert np.array_equal(other.reset(seed=0)[0], obs)


def test_render_rgb_array():
    env = RefractivePongEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (300, 400, 3) and frame.dtype == np.uint8
    assert RefractivePongEnv().render() is None


def test_rewards_follow_score_and_episode_ends_at_points_to_win():
    env = RefractivePongEnv(obs_type="state", points_to_win=3, max_episode_steps=None)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    prev = (0, 0)
    rewards = []
    for _ in range(20_000):
        _, r, te, tr, info = env.step(int(rng.integers(3)))
        assert not tr
        a, o = info["score"]
        assert r == (a - prev[0]) - (o - prev[1])
        if r:
            rewards.append(r)
        prev = (a, o)
        if te:
            break
    assert te and max(prev) == 3 and min(prev) < 3
    assert set(rewards) <= {1.0, -1.0} and sum(rewards) == prev[0] - prev[1]
    with pytest.raises(RuntimeError):
        env.step(0)


def test_truncation():
    env = RefractivePongEnv(obs_type="state", max_episode_steps=25)
    env.reset(seed=0)
    flags = [env.step(0)[2:4] for _ in range(25)]
    assert flags[-1] == (False, True) and all(f == (False, False) for f in flags[:-1])


def test_agent_scores_plus_one_and_opponent_scores_minus_one():
    env = RefractivePongEnv(obs_type="state")
    env.reset(seed=0)
    g = env.geometry
    # the ball about to cross the opponent's goal line, its paddle far away
    env._bx, env._by, env._bvx, env._bvy, env._inside = 0.01, 0.05, -0.03, 0.0, False
    env._ly = g.paddle_hi
    _, r, *_, info = env.step(0)
    assert r == 1.0 and info["score"] == (1, 0)
    env._bx, env._by, env._bvx, env._bvy, env._inside = 0.99, 0.05, 0.03, 0.0, False
    env._ry = g.paddle_hi
    _, r, *_, info = env.step(0)
    assert r == -1.0 and info["score"] == (1, 1)
    assert info["ball_pos"][0] == pytest.approx(g.left_contact)  # the next serve
    assert info["ball_vel"][0] > 0


def _track(env: RefractivePongEnv) -> int:
    d = env._by - env._ry
    return 1 if d < -0.01 else (2 if d > 0.01 else 0)


def _play(policy: str, seed: int) -> tuple[float, int]:
    env = RefractivePongEnv(obs_type="state")
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    total, steps = 0.0, 0
    while True:
        a = _track(env) if policy == "track" else int(rng.integers(3))
        _, r, te, tr, _ = env.step(a)
        total += r
        steps += 1
        if te or tr:
            return total, steps


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tracking_policy_beats_opponent_and_random_loses(seed):
    track, _track_steps = _play("track", seed)
    rand, rand_steps = _play("random", seed)
    assert track >= 15, track
    assert rand <= -15, rand
    # points are short: a missed serve costs about one field crossing
    assert rand_steps / 20 < 120


def test_ball_inside_layer_follows_medium_speed():
    env = RefractivePongEnv(obs_type="state", medium="random_walk", medium_sigma=0.05)
    env.reset(seed=0)
    env._bx, env._by, env._bvx, env._bvy, env._inside = 0.45, 0.375, 0.001, 0.0, True
    before = env._speed
    _, _, _, _, info = env.step(0)
    assert info["ball_vel"][0] == pytest.approx(0.001 * info["medium_speed"] / before, rel=1e-12)


def test_bad_action():
    env = RefractivePongEnv()
    env.reset(seed=0)
    for bad in (3, -1, "up"):
        with pytest.raises(ValueError, match=r"action=.*\[0, 1, 2\]"):
            env.step(bad)
    env.step(np.int64(2))  # numpy integers are fine

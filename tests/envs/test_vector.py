"""The vector env: K vector games equal K single games with the same seeds; same-step autoreset."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from apex_pong.envs import ENV_ID, RefractivePongEnv
from apex_pong.envs.vector import RefractivePongVectorEnv

CASES = [
    {"obs_type": "state"},
    {"obs_type": "pixels"},
    {"obs_type": "pixels", "frame_stack": 1, "points_to_win": 2},
    {"obs_type": "state", "medium": "random_walk", "medium_sigma": 0.1, "points_to_win": 3},
    {"obs_type": "pixels", "refraction_speed": 2.0, "points_to_win": 2, "max_episode_steps": 300},
    {"obs_type": "state", "refraction_speed": 0.5, "layer": (0.2, 0.9), "points_to_win": 2},
    {"obs_type": "state", "medium": [(0, 1.0), (50, 0.5), (120, 2.0)], "points_to_win": 2},
    {"obs_type": "state-positions"},
    {"obs_type": "state-positions", "frame_stack": 1, "points_to_win": 2},
    {"obs_type": "state-positions", "frame_stack": 3, "medium": "random_walk", "points_to_win": 2},
]


@pytest.mark.parametrize("kwargs", CASES)
def test_vector_equals_single_envs(kwargs):
    k, seed, steps = 4, 10, 1500
    vec = RefractivePongVectorEnv(k, **kwargs)
    singles = [RefractivePongEnv(**kwargs) for _ in range(k)]
    vobs, vinfo = vec.reset(seed=seed)
    for i, env in enumerate(singles):
        obs, info = env.reset(seed=seed + i)
        assert np.array_equal(vobs[i], obs)
        assert vinfo["score"][i].tolist() == list(info["score"])
    rng = np.random.default_rng(0)
    ends = 0
    for t in range(steps):
        actions = rng.integers(0, 3, k)
        vobs, vrew, vterm, vtrunc, vinfo = vec.step(actions)
        for i, env in enumerate(singles):
            obs, r, term, trunc, info = env.step(int(actions[i]))
            assert (r, term, trunc) == (vrew[i], vterm[i], vtrunc[i]), (t, i)
            if term or trunc:
                ends += 1
                assert vinfo["_final_obs"][i]
                assert np.array_equal(vinfo["final_obs"][i], obs)
                assert vinfo["final_info"]["score"][i].tolist() == list(info["score"])
                obs, info = env.reset()
            else:
                assert vinfo["final_obs"][i] is None if "final_obs" in vinfo else True
            assert np.array_equal(vobs[i], obs), (t, i)
            assert vinfo["ball_pos"][i].tolist() == list(info["ball_pos"])
            assert vinfo["medium_speed"][i] == info["medium_speed"]
    assert ends > 0 or kwargs.get("points_to_win", 20) == 20


def test_autoreset_contract_and_shapes():
    k = 3
    vec = RefractivePongVectorEnv(k, obs_type="pixels", points_to_win=1)
    assert vec.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    obs, info = vec.reset(seed=0)
    assert obs.shape == (k, 4, 84, 84) and obs.dtype == np.uint8
    assert vec.observation_space.contains(obs)
    assert info["ball_pos"].shape == (k, 2) and info["score"].shape == (k, 2)
    assert info["medium_speed"].shape == (k,)
    for _ in range(500):
        prev = obs
        obs, rew, term, _trunc, info = vec.step(np.zeros(k, dtype=np.int64))
        assert not np.shares_memory(prev, obs)
        if term.any():
            break
    i = int(np.flatnonzero(term)[0])
    assert rew[i] == -1.0 and rew.dtype == np.float32
    assert info["final_info"]["score"][i].tolist() == [0, 1]
    assert info["score"][i].tolist() == [0, 0]  # already the next game
    assert np.array_equal(obs[i, 0], obs[i, -1])  # a fresh stack: first frame repeated
    assert not np.array_equal(info["final_obs"][i], obs[i])


def test_make_vec_uses_vector_entry_point():
    vec = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", obs_type="state")
    assert isinstance(vec.unwrapped, RefractivePongVectorEnv)
    obs, _ = vec.reset(seed=1)
    assert obs.shape == (2, 6)
    vec.step(np.array([1, 2]))


def test_vector_render_and_bad_actions():
    vec = RefractivePongVectorEnv(2, render_mode="rgb_array")
    vec.reset(seed=0)
    frames = vec.render()
    assert len(frames) == 2 and frames[0].shape == (300, 400, 3)
    for bad in ([0, 3], [0], [[0, 1]], [0.5, 1.0]):
        with pytest.raises(ValueError, match=r"actions=.*2 integers in \[0, 2\]"):
            vec.step(np.array(bad))

"""Every parameter is validated: a ValueError naming the value and the allowed range."""

from __future__ import annotations

import pytest

from apex_pong.envs import RefractivePongEnv, make_env_kwargs
from apex_pong.envs.vector import RefractivePongVectorEnv

BAD = [
    ({"refraction_speed": 0}, r"refraction_speed=0 .*\(0\.0, 10\.0\]"),
    ({"refraction_speed": -1.5}, r"refraction_speed=-1\.5 .*\(0\.0, 10\.0\]"),
    ({"refraction_speed": float("nan")}, r"refraction_speed=nan"),
    ({"refraction_speed": True}, r"refraction_speed=True is not a number"),
    ({"layer": (0.6, 0.4)}, r"layer=\(0\.6, 0\.4\) has x0 >= x1; allowed: 0 <= x0 < x1 <= 1"),
    ({"layer": (0.5, 0.5)}, r"x0 >= x1"),
    ({"layer": (-0.1, 0.5)}, r"layer x0=-0\.1 .*\[0\.0, 1\.0\]"),
    ({"layer": (0.2, 1.5)}, r"layer x1=1\.5 .*\[0\.0, 1\.0\]"),
    ({"layer": 0.4}, r"layer=0\.4 is not a pair"),
    ({"frame_stack": 0}, r"frame_stack=0 .*\[1, 32\]"),
    ({"frame_stack": 2.5}, r"frame_stack=2\.5 is not an integer"),
    ({"obs_type": "rgb"}, r"obs_type='rgb' is not one of \['pixels', 'state', 'state-positions'\]"),
    ({"medium": "wavy"}, r"medium='wavy' is not one of \['static', 'random_walk'\]"),
    ({"medium": [(5, 1.0)]}, r"is not a schedule"),
    ({"medium": [(0, 1.0), (0, 2.0)]}, r"is not a schedule"),
    ({"medium": [(0, -1.0)]}, r"medium\[0\] speed=-1\.0 .*\(0\.0, inf\)"),
    ({"medium": 3}, r"medium=3 is not a schedule"),
    ({"medium_sigma": -0.1}, r"medium_sigma=-0\.1 .*\[0\.0, 1\.0\]"),
    ({"points_to_win": 0}, r"points_to_win=0 .*\[1, 1000\]"),
    ({"opponent_speed": 0}, r"opponent_speed=0 .*\(0\.0, 1\.0\]"),
    ({"opponent_noise": -1}, r"opponent_noise=-1 .*\[0\.0, 10\.0\]"),
    ({"max_episode_steps": 0}, r"max_episode_steps=0 .*\[1, inf\]"),
    ({"render_mode": "human"}, r"render_mode='human' is not one of \['rgb_array'\]"),
    ({"aspect_ratio": 5}, r"aspect_ratio=5 .*\[0\.25, 2\.0\]"),
    ({"ball_speed": 0}, r"ball_speed=0 .*\(0\.0, 0\.2\]"),
    ({"ball_speed": 0.03, "max_ball_speed": 0.02}, r"max_ball_speed=0\.02 .*\[0\.03, 0\.3\]"),
    ({"paddle_speed": 0}, r"paddle_speed=0 .*\(0\.0, 1\.0\]"),
    ({"paddle_height": 0.5}, r"paddle_height=0\.5 .*\[0\.02, 0\.375\]"),
    ({"max_bounce_angle": 90}, r"max_bounce_angle=90 .*\(0\.0, 80\.0\]"),
    ({"hit_speedup": 0.9}, r"hit_speedup=0\.9 .*\[1\.0, 2\.0\]"),
]


@pytest.mark.parametrize(("kwargs", "message"), BAD)
def test_bad_parameter_raises_value_error(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RefractivePongEnv(**kwargs)
    with pytest.raises(ValueError, match=message):
        RefractivePongVectorEnv(2, **kwargs)
    with pytest.raises(ValueError, match=message):
        make_env_kwargs("baseline", **kwargs)


@pytest.mark.parametrize("num_envs", [0, -3, 2.0, True])
def test_bad_num_envs(num_envs):
    with pytest.raises(ValueError, match=r"num_envs=.* allowed: an integer >= 1"):
        RefractivePongVectorEnv(num_envs)


def test_unknown_preset_and_kwarg():
    with pytest.raises(ValueError, match=r"preset='fast' is not one of \['baseline', 'changing'"):
        make_env_kwargs("fast")
    with pytest.raises(TypeError, match="unknown keyword"):
        RefractivePongVectorEnv(2, speed=1.0)


@pytest.mark.parametrize(
    ("preset", "expected"),
    [("baseline", 1.0), ("half-speed", 0.5), ("double-speed", 2.0), ("changing", 1.0)],
)
def test_presets(preset, expected):
    kwargs = make_env_kwargs(preset, obs_type="state")
    assert kwargs["refraction_speed"] == expected and kwargs["obs_type"] == "state"
    assert kwargs["medium"] == ("random_walk" if preset == "changing" else "static")
    assert RefractivePongEnv(**kwargs).reset(seed=0)[1]["medium_speed"] == expected

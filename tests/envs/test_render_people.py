"""The picture for people marks the agent (right paddle, label AGENT); observations do not change."""

from __future__ import annotations

import numpy as np

from apex_pong.envs import RefractivePongEnv
from apex_pong.envs.render import AGENT_COLOR, OPPONENT_COLOR


def test_the_picture_labels_the_agent_on_the_right():
    env = RefractivePongEnv(obs_type="state", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    env.close()
    h, w, _ = img.shape
    agent = np.all(img == AGENT_COLOR, axis=2)
    opponent = np.all(img == OPPONENT_COLOR, axis=2)
    top = agent[: h // 8]
    # the label sits in the top right quarter, beside the agent's score
    assert top[:, 3 * w // 4 :].sum() > 40
    assert np.flatnonzero(agent.any(axis=0)).min() > w // 2  # everything green is on the right
    assert np.flatnonzero(opponent.any(axis=0)).max() < w // 2


def test_rendering_for_people_leaves_the_observations_alone():
    for obs_type in ("state", "pixels"):
        plain = RefractivePongEnv(obs_type=obs_type)
        drawn = RefractivePongEnv(obs_type=obs_type, render_mode="rgb_array")
        a, _ = plain.reset(seed=3)
        b, _ = drawn.reset(seed=3)
        for t in range(200):
            drawn.render()
            np.testing.assert_array_equal(a, b)
            a, *_ = plain.step(t % 3)
            b, *_ = drawn.step(t % 3)
        plain.close()
        drawn.close()

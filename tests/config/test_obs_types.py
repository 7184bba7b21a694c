"""The observation types' vocabulary: which are one vector (an MLP, the replay's vector storage),
and the settings' help that names them."""

from __future__ import annotations

import pytest

from apex_pong.config import OBS_TYPES, TrainConfig
from apex_pong.config.constants import VECTOR_OBS_TYPES, is_vector_obs, replay_obs_type


def test_state_positions_is_an_observation_type_and_a_vector_one():
    assert OBS_TYPES == ("state", "state-positions", "pixels")
    assert VECTOR_OBS_TYPES == ("state", "state-positions")
    assert [is_vector_obs(o) for o in OBS_TYPES] == [True, True, False]
    assert [replay_obs_type(o) for o in OBS_TYPES] == ["state", "state", "pixels"]


def test_an_unknown_type_is_refused_naming_the_allowed_ones():
    with pytest.raises(ValueError, match=r"obs='positions' is not allowed; allowed: state, state-positions"):
        replay_obs_type("positions")
    assert not is_vector_obs("positions")


def test_settings_take_state_positions_and_pass_the_stack_to_the_env():
    cfg = TrainConfig(obs="state-positions", frame_stack=1).validate()
    kwargs = cfg.env_kwargs()
    assert kwargs["obs_type"] == "state-positions" and kwargs["frame_stack"] == 1


def test_help_names_every_type_and_what_the_stack_applies_to():
    from dataclasses import fields

    helps = {f.name: f.metadata.get("help", "") for f in fields(TrainConfig)}
    assert all(o in helps["obs"] for o in OBS_TYPES)
    assert "state-positions" in helps["frame_stack"]

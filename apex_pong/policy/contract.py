"""What a receiver of a run's greedy policy must feed it, and the files it can get it as.

:func:`observation_contract` is a JSON-able dict: obs type, shape, dtype, scaling, the state
vector's layout, the frame stack's order, the action meanings and which paddle the policy moves
(the right one); for ``state-positions`` also each input entry's name and frame, what the
observation hides and how an episode's first stack is filled; for a recurrent policy (r2d2) its
state inputs and outputs and how to carry them.
:class:`~apex_pong.policy.greedy.GreedyPolicy` carries it, and
:mod:`apex_pong.policy.export` writes it beside the exported file. Nothing here imports torch.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["ACTION_MEANINGS", "CONTRACT_VERSION", "FORMATS", "observation_contract"]

ACTION_MEANINGS = ("NOOP", "UP", "DOWN")  # apex_pong.envs.pong: NOOP, UP, DOWN = 0, 1, 2
CONTRACT_VERSION = 1
#: The file formats :func:`apex_pong.policy.export.export_policy` writes.
FORMATS = ("onnx", "torchscript")


def observation_contract(
    config: Mapping[str, Any], obs_shape: tuple[int, ...], state_size: int = 0
) -> dict[str, Any]:
    """What a consumer of the policy must feed it and what its outputs mean (a JSON-able dict).

    ``state_size`` > 0: a recurrent policy (r2d2), which takes its LSTM state ``h, c`` beside the
    observation and returns the next one (``recurrent_state`` says how)."""
    from apex_pong.envs.pong import POSITIONS_DIM, POSITIONS_LAYOUT, STATE_LAYOUT

    obs_type = str(config.get("obs", "state"))
    contract: dict[str, Any] = {
        "contract_version": CONTRACT_VERSION,
        "env_id": "apex_pong/RefractivePong-v0",
        "obs_type": obs_type,
        "input_name": "obs",
        "input_shape": ["batch", *[int(d) for d in obs_shape]],
        "outputs": {
            "action": "int64 [batch]: argmax of q_values",
            "q_values": f"float32 [batch, {len(ACTION_MEANINGS)}]",
        },
        "action_meanings": list(ACTION_MEANINGS),
        "agent_paddle": "right",
        "greedy": True,
        "algo": config.get("algo"),
        "trained_on": {
            "env_preset": config.get("env_preset"),
            "points_to_win": config.get("points_to_win"),
            "refraction_speed": config.get("refraction_speed"),
        },
    }
    if state_size:
        h = int(state_size)
        contract["inputs"] = {
            "obs": f"the observation, [batch, {', '.join(str(int(d)) for d in obs_shape)}]",
            "h": f"float32 [batch, {h}]: the LSTM's hidden state entering this step",
            "c": f"float32 [batch, {h}]: the LSTM's cell state entering this step",
        }
        contract["outputs"].update(
            h_next=f"float32 [batch, {h}]: h after this step; feed it back with the next observation",
            c_next=f"float32 [batch, {h}]: c after this step; feed it back with the next observation",
        )
        contract["recurrent_state"] = {
            "size": h,
            "initial": "zeros at every game's first observation (also after a game ends)",
            "carry": "each step's h_next, c_next are the next step's h, c, per row of the batch",
        }
    if obs_type == "pixels":
        contract.update(
            dtype="uint8",
            scaling="raw 0..255 grey levels; the network divides by 255 itself",
            frame_stack=int(obs_shape[0]),
            frame_order="oldest frame first",
            frame_size=[int(obs_shape[1]), int(obs_shape[2])],
            frame_content="ball 255, both paddles 170, black background; the layer is not drawn",
        )
    elif obs_type == "state-positions":
        d = POSITIONS_DIM
        stack = int(obs_shape[0]) // d
        contract.update(
            dtype="float32",
            scaling="positions 2x-1 and 2y/aspect_ratio-1 (about [-1, 1]), as the env returns them",
            state_layout=list(POSITIONS_LAYOUT),
            frame_stack=stack,
            frame_order=(
                f"oldest frame first: entries [{d}j, {d}j+{d}) are frame j of {stack}, the last {d} "
                "the newest"
            ),
            input_layout=[
                f"{name}[t{'' if j == stack - 1 else f'-{stack - 1 - j}'}]"
                for j in range(stack)
                for name in POSITIONS_LAYOUT
            ],
            hidden=(
                "the ball's velocity and the medium's speed: "
                + (
                    "one frame, so the input never shows them"
                    if stack == 1
                    else "the policy infers them from the positions' change over the stacked frames"
                )
            ),
            episode_start="every frame of the stack is the episode's first observation",
        )
    else:
        contract.update(
            dtype="float32",
            scaling=(
                "positions 2x-1 and 2y/aspect_ratio-1 (about [-1, 1]); velocities per step "
                "divided by max_ball_speed, as the env returns them"
            ),
            state_layout=list(STATE_LAYOUT),
            frame_stack=1,
        )
    return contract

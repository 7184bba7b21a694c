"""Observations that hide what the paper hides, end to end: ``--obs state-positions`` (positions
only, ``--frame-stack`` of them) and ``--obs pixels --frame-stack 1`` train, evaluate and export,
and the exported contract describes the layout and the stack."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

import apex_pong  # noqa: F401  (registers the env)
from apex_pong import TrainConfig, load_policy, train
from apex_pong.cli import main
from apex_pong.config import tomllib
from apex_pong.envs import POSITIONS_LAYOUT
from apex_pong.run.rundir import load_checkpoint

TINY = [
    "--envs", "4", "--points-to-win", "2", "--learning-starts", "64", "--batch-size", "16",
    "--replay-capacity", "2000", "--eval-episodes", "1", "--metrics-port", "0",
    "--checkpoint-interval", "1000", "--no-progress", "--samples-per-insert", "4", "--hidden", "32,32",
]  # fmt: skip


def _observations(n: int = 300, seed: int = 7, **kwargs) -> np.ndarray:
    env = gym.make("apex_pong/RefractivePong-v0", points_to_win=3, **kwargs)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = []
    while len(out) < n:
        out.append(obs)
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(3)))
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return np.stack(out)


@pytest.fixture(scope="module")
def positions_run(tmp_path_factory) -> str:
    """``apex-pong train --obs state-positions --frame-stack 4 --env-steps 2000`` (sequential)."""
    run_dir = tmp_path_factory.mktemp("positions") / "run"
    argv = ["train", "--algo", "dqn", "--obs", "state-positions", "--frame-stack", "4"]
    assert main([*argv, "--env-steps", "2000", "--run-dir", str(run_dir), *TINY]) == 0
    return str(run_dir)


def test_positions_run_trains_on_the_stacked_positions(positions_run):
    from pathlib import Path

    summary = json.loads((Path(positions_run) / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["env_steps"] >= 2000
    assert summary["learner_updates"] > 100
    config = tomllib.loads((Path(positions_run) / "config.toml").read_text())
    assert config["env"]["obs"] == "state-positions" and config["env"]["frame_stack"] == 4
    network = load_checkpoint(positions_run)["learner"]["network"]
    assert tuple(network["obs_shape"]) == (16,)


def test_positions_policy_acts_on_the_envs_observations(positions_run):
    policy = load_policy(positions_run)
    assert policy.obs_type == "state-positions" and policy.obs_shape == (16,)
    obs = _observations(obs_type="state-positions", frame_stack=4)
    actions = policy.act(obs)
    assert actions.shape == (len(obs),) and set(actions) <= {0, 1, 2}
    with pytest.raises(ValueError, match=r"allowed: \(16,\)"):
        policy.act(np.zeros(6, np.float32))  # a full state vector is not this policy's input


def test_positions_run_evaluates(positions_run, capsys):
    capsys.readouterr()
    assert main(["eval", "--checkpoint", positions_run, "--episodes", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["episodes"] == 1 and len(result["rewards"]) == 1


def test_positions_export_contract_describes_the_layout_and_the_stack(positions_run, tmp_path):
    out = tmp_path / "positions.pt"
    assert main(["export", "--checkpoint", positions_run, "--format", "torchscript", "--out", str(out)]) == 0
    contract = json.loads(out.with_name("positions.pt.json").read_text())
    assert contract["obs_type"] == "state-positions"
    assert contract["input_shape"] == ["batch", 16] and contract["dtype"] == "float32"
    assert contract["state_layout"] == list(POSITIONS_LAYOUT) and contract["frame_stack"] == 4
    assert "oldest" in contract["frame_order"]
    assert contract["input_layout"][:4] == ["ball_x[t-3]", "ball_y[t-3]", "agent_y[t-3]", "opponent_y[t-3]"]
    assert contract["input_layout"][-1] == "opponent_y[t]" and len(contract["input_layout"]) == 16
    assert "velocit" in contract["hidden"] and "first observation" in contract["episode_start"]
    assert "velocit" not in contract["scaling"].split(";")[0]
    obs = _observations(obs_type="state-positions", frame_stack=4)
    actions = torch.jit.load(str(out))(torch.as_tensor(obs))[0].numpy()
    expected = load_policy(positions_run).q_values(obs)
    gaps = expected[np.arange(len(obs)), expected.argmax(1)] - expected[np.arange(len(obs)), actions]
    assert np.all(gaps < 1e-5)


@pytest.mark.slow  # about 12 s: the bench exports the policy to ONNX
def test_bench_policy_times_a_positions_checkpoint(positions_run, capsys):
    from apex_pong.bench.policy_bench import main as bench_main

    capsys.readouterr()
    assert bench_main(["--checkpoint", positions_run, "--repeats", "5", "--warmup", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    timed = result["state-positions"]
    assert timed["obs_shape"] == [16] and timed["target_us"] == 50.0
    assert timed["torch_module"]["median_us"] > 0


def test_one_positions_frame_contract_says_the_speed_is_never_shown():
    from apex_pong.policy.contract import observation_contract

    contract = observation_contract({"obs": "state-positions", "frame_stack": 1}, (4,))
    assert contract["frame_stack"] == 1 and contract["input_layout"] == [f"{n}[t]" for n in POSITIONS_LAYOUT]
    assert "never" in contract["hidden"]


def test_state_contract_is_unchanged_by_the_new_type():
    from apex_pong.envs import STATE_LAYOUT
    from apex_pong.policy.contract import observation_contract

    contract = observation_contract({"obs": "state", "frame_stack": 4}, (6,))
    assert contract["state_layout"] == list(STATE_LAYOUT) and contract["frame_stack"] == 1
    assert "input_layout" not in contract and "hidden" not in contract


def test_bad_obs_is_one_line_naming_the_allowed_values(capsys):
    try:
        code = main(["train", "--obs", "positions", "--env-steps", "10"])
    except SystemExit as exc:
        code = exc.code
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "state-positions" in lines[0], lines
    with pytest.raises(ValueError, match=r"obs='positions'.*state-positions"):
        TrainConfig(obs="positions").validate()


@pytest.mark.slow
def test_pixels_with_one_frame_train_evaluate_and_export(tmp_path):
    """``--obs pixels --frame-stack 1``: one frame, the ball's speed nowhere in it."""
    from apex_pong.policy.evaluate import evaluate_checkpoint

    run_dir = tmp_path / "run"
    cfg = TrainConfig(
        algo="dqn", obs="pixels", frame_stack=1, env_steps=400, run_dir=str(run_dir), envs=4,
        points_to_win=2, learning_starts=64, batch_size=16, replay_capacity=2000, eval_episodes=1,
        metrics_port=0, checkpoint_interval=200, progress=False, samples_per_insert=4.0,
        max_episode_steps=150,
    )  # fmt: skip
    summary = train(cfg)
    assert summary["status"] == "finished" and summary["learner_updates"] > 0
    assert tuple(load_checkpoint(run_dir)["learner"]["network"]["obs_shape"]) == (1, 84, 84)
    result = evaluate_checkpoint(run_dir, episodes=1, device="cpu")
    assert result["episodes"] == 1
    out = tmp_path / "one-frame.pt"
    assert main(["export", "--checkpoint", str(run_dir), "--format", "torchscript", "--out", str(out)]) == 0
    contract = json.loads(out.with_name("one-frame.pt.json").read_text())
    assert contract["obs_type"] == "pixels" and contract["frame_stack"] == 1
    assert contract["input_shape"] == ["batch", 1, 84, 84] and contract["dtype"] == "uint8"
    obs = _observations(100, obs_type="pixels", frame_stack=1)
    actions = torch.jit.load(str(out))(torch.as_tensor(obs))[0].numpy()
    assert np.array_equal(actions, load_policy(run_dir).act(obs))

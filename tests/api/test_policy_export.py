"""load_policy (greedy, batch or single obs) and `apex-pong export`: the exported file picks the same
actions as the checkpoint on 1,000 recorded observations (onnxruntime for ONNX, torch.jit for TorchScript)."""

from __future__ import annotations

import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

import apex_pong
from apex_pong import TrainConfig, load_policy, train
from apex_pong.cli import main
from apex_pong.policy.greedy import greedy_network
from apex_pong.run.rundir import load_checkpoint

TINY = dict(
    envs=4, points_to_win=2, learning_starts=64, batch_size=16, replay_capacity=2000, eval_episodes=1,
    metrics_port=0, checkpoint_interval=200, progress=False, samples_per_insert=4.0, hidden=[32, 32],
)  # fmt: skip


def _train(tmp_path_factory, algo: str, obs: str, steps: int) -> str:
    run_dir = tmp_path_factory.mktemp(f"{algo}-{obs}") / "run"
    extra = {"max_episode_steps": 150} if obs == "pixels" else {}
    train(TrainConfig(algo=algo, obs=obs, env_steps=steps, run_dir=str(run_dir), **TINY, **extra))
    return str(run_dir)


@pytest.fixture(scope="module")
def noisy_state_run(tmp_path_factory) -> str:
    return _train(tmp_path_factory, "noisy", "state", 600)


def recorded_observations(obs_type: str, n: int = 1000, seed: int = 7) -> np.ndarray:
    """n observations of real games (random play, so the states vary)."""
    env = gym.make("apex_pong/RefractivePong-v0", obs_type=obs_type, points_to_win=3)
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


def assert_same_actions(expected_q: np.ndarray, actions: np.ndarray) -> None:
    """Equal actions, except where the two best Q-values tie to within float rounding."""
    best = expected_q.argmax(axis=1)
    differ = np.flatnonzero(best != actions)
    gaps = expected_q[differ, best[differ]] - expected_q[differ, actions[differ]]
    assert np.all(gaps < 1e-5), f"{len(differ)} of {len(best)} actions differ, Q gaps {gaps[:5]}"
    assert len(differ) <= 2


def test_load_policy_acts_greedily_on_one_or_a_batch(noisy_state_run):
    policy = load_policy(noisy_state_run)
    obs = recorded_observations("state", 64)
    batch = policy.act(obs)
    assert batch.shape == (64,) and batch.dtype == np.int64 and set(batch) <= {0, 1, 2}
    assert [policy.act(o) for o in obs] == list(batch)
    assert isinstance(policy.act(obs[0]), int)
    # the same as the checkpoint's noisy network in eval mode (its mean weights)
    from apex_pong.agents.learner import DQNLearnerCore

    noisy_net = DQNLearnerCore.network_from_state_dict(load_checkpoint(noisy_state_run)["learner"])
    with torch.no_grad():
        q = noisy_net(torch.as_tensor(obs)).numpy()
    np.testing.assert_allclose(policy.q_values(obs), q, rtol=1e-5, atol=1e-6)
    assert policy.contract["agent_paddle"] == "right" and policy.contract["action_meanings"][1] == "UP"
    assert load_policy(f"{noisy_state_run}/checkpoint.pt").act(obs[0]) == batch[0]


def test_load_policy_bad_input(noisy_state_run, tmp_path):
    policy = load_policy(noisy_state_run)
    with pytest.raises(ValueError, match=r"obs shape \(5,\) is invalid; allowed: \(6,\)"):
        policy.act(np.zeros(5, np.float32))
    with pytest.raises(ValueError, match="does not exist"):
        load_policy(tmp_path / "nothing")
    with pytest.raises(ValueError, match="device='tpu'"):
        load_policy(noisy_state_run, device="tpu")


def test_greedy_network_drops_the_noise_and_keeps_the_mean(noisy_state_run):
    state = load_checkpoint(noisy_state_run)["learner"]
    net = greedy_network(state)
    assert not any("sigma" in k for k in net.state_dict())
    assert sum(p.numel() for p in net.parameters()) * 2 == pytest.approx(
        sum(v.numel() for v in state["online"].values()), rel=0.05
    )


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_export_picks_the_checkpoints_actions(noisy_state_run, tmp_path, capsys, fmt):
    out = tmp_path / f"policy.{'onnx' if fmt == 'onnx' else 'pt'}"
    assert main(["export", "--checkpoint", noisy_state_run, "--format", fmt, "--out", str(out)]) == 0
    assert "its contract" in capsys.readouterr().out
    contract = json.loads(out.with_name(out.name + ".json").read_text())
    assert contract["obs_type"] == "state" and contract["input_shape"] == ["batch", 6]
    assert contract["dtype"] == "float32" and contract["agent_paddle"] == "right"
    assert contract["action_meanings"] == ["NOOP", "UP", "DOWN"] and contract["format"] == fmt
    obs = recorded_observations("state")
    expected_q = load_policy(noisy_state_run).q_values(obs)
    if fmt == "onnx":
        import onnxruntime as ort

        session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
        actions, q = session.run(["action", "q_values"], {"obs": obs})
        single = session.run(["action"], {"obs": obs[:1]})[0]
    else:
        module = torch.jit.load(str(out))
        actions, q = (t.numpy() for t in module(torch.as_tensor(obs)))
        single = module(torch.as_tensor(obs[:1]))[0].numpy()
    assert actions.shape == (1000,) and single.shape == (1,)
    assert_same_actions(expected_q, actions)
    np.testing.assert_allclose(q, expected_q, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_export_pixels_onnx_picks_the_checkpoints_actions(tmp_path_factory, tmp_path):
    import onnxruntime as ort

    run_dir = _train(tmp_path_factory, "dqn", "pixels", 400)
    out = tmp_path / "pixels.onnx"
    assert main(["export", "--checkpoint", run_dir, "--format", "onnx", "--out", str(out)]) == 0
    contract = json.loads(out.with_name("pixels.onnx.json").read_text())
    assert contract["dtype"] == "uint8" and contract["frame_stack"] == 4
    assert contract["input_shape"] == ["batch", 4, 84, 84]
    obs = recorded_observations("pixels")
    expected_q = load_policy(run_dir).q_values(obs)
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    actions = session.run(["action"], {"obs": obs})[0]
    assert_same_actions(expected_q, actions)


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "apex_pong.cli", *args], capture_output=True, text=True, timeout=300
    )


def run_in_process(capsys, *args: str) -> tuple[int, str]:
    try:
        code = main(list(args))
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    return code, capsys.readouterr().err


def test_export_bad_input_is_one_line_and_exit_2(noisy_state_run, tmp_path, capsys):
    existing = tmp_path / "taken.onnx"
    existing.write_bytes(b"keep me")
    cases = [
        (["--checkpoint", str(tmp_path / "none"), "--format", "onnx", "--out", str(tmp_path / "a.onnx")],
         "does not exist"),
        (["--checkpoint", noisy_state_run, "--format", "tflite", "--out", str(tmp_path / "a")],
         "invalid choice"),
        (["--checkpoint", noisy_state_run, "--format", "onnx", "--out", str(existing)], "already exists"),
        (["--checkpoint", noisy_state_run, "--format", "onnx", "--out", str(tmp_path / "no" / "a.onnx")],
         "does not exist"),
        (["--checkpoint", noisy_state_run, "--format", "onnx"], "--out"),
    ]  # fmt: skip
    for args, message in cases:
        code, err = run_in_process(capsys, "export", *args)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and message in lines[0], err
    proc = run_cli("export", *cases[0][0])  # the installed entry point, in a process of its own
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert existing.read_bytes() == b"keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken.onnx"]


def test_the_env_is_registered_on_import():
    assert apex_pong.load_policy is load_policy
    env = gym.make("apex_pong/RefractivePong-v0", obs_type="state")
    assert env.observation_space.shape == (6,) and env.action_space.n == 3
    env.close()


def test_bench_policy_reports_batch_1_latency_beside_pytorch(noisy_state_run, capsys):
    from apex_pong.bench.policy_bench import main as bench_main

    assert bench_main(["--checkpoint", noisy_state_run, "--repeats", "20", "--warmup", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["benchmark"] == "policy_latency" and result["batch"] == 1 and result["threads"] == 1
    state = result["state"]
    for name in ("torch_module", "load_policy_act", "torchscript", "onnxruntime"):
        assert 0 < state[name]["min_us"] <= state[name]["median_us"] <= state[name]["p90_us"]
    assert state["target_us"] == 50.0 and isinstance(state["meets_target"], bool)
    assert "pixels" not in result


@pytest.mark.parametrize(
    ("args", "message"),
    [(["--repeats", "0"], "repeats=0"), (["--cpu", "4096"], "cpu=4096"), (["--obs", "rgb"], "invalid choice"),
     (["--checkpoint", "/nonexistent/run"], "does not exist")],
)  # fmt: skip
def test_bench_policy_bad_input(capsys, args, message):
    code, err = run_in_process(capsys, "bench", "policy", *args)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and message in lines[0], err

"""`apex-pong train --algo r2d2` in one process, end to end: settings and their checks, a short run,
its resume, `eval` and `export` (the exported policy takes and returns its LSTM state)."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
import torch

from apex_pong.cli import main
from apex_pong.config import TrainConfig
from apex_pong.run.plan import identity_settings
from apex_pong.run.rundir import load_checkpoint

RUN = [
    "--algo", "r2d2", "--num-actors", "0", "--obs", "state-positions", "--frame-stack", "1",
    "--envs", "4", "--points-to-win", "3", "--hidden", "32,32", "--lstm-size", "16",
    "--learning-starts", "400", "--sequence-batch", "8", "--eval-interval", "2000", "--eval-episodes", "2",
    "--checkpoint-interval", "2000", "--metrics-port", "0", "--no-progress", "--seed", "3",
]  # fmt: skip


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ({"burn_in": -1}, r"burn_in=-1 is out of range; allowed: an integer >= 0"),
        ({"unroll": 0}, r"unroll=0 is out of range; allowed: an integer >= 1"),
        ({"period": 0}, r"period=0 is out of range; allowed: an integer >= 1"),
        ({"period": 21}, r"period=21 is out of range; allowed: an integer in 1..unroll=20"),
        ({"lstm_size": -1}, r"lstm_size=-1 is out of range; allowed: an integer >= 0"),
        ({"lstm_size": 10**6}, r"lstm_size=1000000 is out of range; allowed: at most 65536"),
        ({"priority_eta": 1.5}, r"priority_eta=1.5 is out of range; allowed: \[0.0, 1.0\]"),
        (
            {"num_actors": 2, "replay_shards": 2, "replay_capacity": 200, "learning_starts": 100},
            r"replay_capacity=200 is out of range; allowed: an integer >= 320 \(each of the 2 replay shards",
        ),
        ({"compile_learner": True}, r"compile_learner=True is not allowed with algo='r2d2'; allowed: false"),
        ({"sequence_batch": 64, "replay_capacity": 500}, r"replay_capacity=500 is out of range.*>= 2000"),
    ],
)
def test_r2d2_settings_are_checked(setting, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(algo="r2d2", **setting).validate()


def test_r2d2_settings_and_noisy():
    TrainConfig(algo="r2d2", noisy=True).validate()  # a noisy R2D2
    assert TrainConfig(algo="r2d2", noisy=True).noisy_net
    assert not TrainConfig(algo="r2d2").noisy_net and TrainConfig(algo="noisy").noisy_net
    with pytest.raises(ValueError, match=r"noisy=True is not allowed with algo='dqn'; allowed: algo='r2d2'"):
        TrainConfig(algo="dqn", noisy=True).validate()
    assert TrainConfig(algo="r2d2", replay_capacity=100_000, period=20, unroll=40).replay_slots() == 5000
    # The sequence settings are an r2d2 run's identity, and no part of a DQN run's.
    assert identity_settings(TrainConfig(algo="r2d2"))["unroll"] == 20
    assert "unroll" not in identity_settings(TrainConfig(algo="dqn"))


def test_r2d2_trains_resumes_evaluates_and_exports(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", *RUN, "--env-steps", "3000", "--run-dir", str(run)]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["env_steps"] >= 3000 and summary["learner_updates"] > 0
    assert summary["eval"]["episodes"] == 2
    evals = (run / "evals.csv").read_text().splitlines()
    assert len(evals) >= 2  # the periodic one at 2,000 env steps and the final one
    payload = load_checkpoint(run)
    network = payload["learner"]["network"]
    assert network["kind"] == "recurrent" and network["lstm_size"] == 16 and network["obs_shape"] == [4]
    capsys.readouterr()

    assert main(["train", "--resume", str(run), "--env-steps", "5000", "--no-progress"]) == 0
    resumed = json.loads((run / "summary.json").read_text())
    assert resumed["env_steps"] >= 5000 and resumed["learner_updates"] > summary["learner_updates"]
    capsys.readouterr()
    # Another LSTM or sequence is another run: refused on --resume, before anything is touched.
    for flag, value in (("--lstm-size", "32"), ("--unroll", "30")):
        code = main(["train", "--resume", str(run), "--env-steps", "6000", flag, value, "--no-progress"])
        assert code == 2
        assert flag.removeprefix("--").replace("-", "_") in capsys.readouterr().err

    assert main(["eval", "--checkpoint", str(run), "--episodes", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["algo"] == "r2d2" and len(result["rewards"]) == 2

    from apex_pong.policy.greedy import load_policy

    policy = load_policy(run)
    assert policy.recurrent and policy.state_size == 16
    obs = np.random.default_rng(0).normal(size=(5, 3, 4)).astype(np.float32)  # 5 steps of 3 games
    formats = ["torchscript"] + (["onnx"] if importlib.util.find_spec("onnxscript") else [])
    for fmt in formats:
        out = tmp_path / f"policy.{fmt}"
        assert main(["export", "--checkpoint", str(run), "--format", fmt, "--out", str(out)]) == 0
        contract = json.loads(out.with_name(out.name + ".json").read_text())
        assert contract["recurrent_state"]["size"] == 16
        assert set(contract["outputs"]) == {"action", "q_values", "h_next", "c_next"}
        assert set(contract["inputs"]) == {"obs", "h", "c"}
        state = policy.initial_state(3)
        run_state = tuple(s.copy() for s in state)
        if fmt == "torchscript":
            module = torch.jit.load(str(out))

            def step(x, h, c, module=module):
                return [t.numpy() for t in module(*(torch.from_numpy(a) for a in (x, h, c)))]
        else:
            import onnxruntime as ort

            session = ort.InferenceSession(str(out))

            def step(x, h, c, session=session):
                return session.run(None, {"obs": x, "h": h, "c": c})

        for t in range(5):  # the state carried through the exported file, as through the policy
            action, q, state = policy.step(obs[t], state)
            got_action, got_q, h, c = step(obs[t], *run_state)
            run_state = (h, c)
            np.testing.assert_allclose(got_q, q, rtol=1e-4, atol=1e-5)
            np.testing.assert_allclose(h, state[0], rtol=1e-4, atol=1e-5)
            np.testing.assert_array_equal(got_action, action)
    # act() carries the state itself; reset() starts a new game.
    policy.reset()
    first = [policy.act(obs[t]) for t in range(2)]
    policy.reset()
    np.testing.assert_array_equal(policy.act(obs[0]), first[0])


def test_r2d2_on_pixels_trains_its_lstm_over_the_nature_cnn_and_plays(tmp_path):
    """`--algo r2d2 --obs pixels` on 4 stacked frames: the LSTM on top of the Nature CNN,
    sequences of frames in replay (each frame kept once), a learner update, a checkpoint recording
    the recurrent pixel network, and greedy games that carry its state. (One frame, the POMDP
    setting, runs on two actors in tests/integration/test_apex_r2d2.py.)"""
    frame_stack = 4
    run = tmp_path / "run"
    argv = [
        "train", "--algo", "r2d2", "--num-actors", "0", "--obs", "pixels", "--frame-stack", str(frame_stack),
        "--envs", "2", "--points-to-win", "1", "--lstm-size", "16", "--burn-in", "2", "--unroll", "4",
        "--period", "2", "--learning-starts", "200", "--sequence-batch", "4", "--replay-capacity", "2000",
        "--env-steps", "400", "--eval-interval", "0", "--eval-episodes", "1", "--metrics-port", "0",
        "--no-progress", "--seed", "2", "--run-dir", str(run),
    ]  # fmt: skip
    assert main(argv) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["error"] is None and summary["learner_updates"] > 0
    assert summary["eval"]["episodes"] == 1
    network = load_checkpoint(run)["learner"]["network"]
    assert network["kind"] == "recurrent" and network["obs_shape"] == [frame_stack, 84, 84]
    assert network["lstm_size"] == 16

    from apex_pong.policy.greedy import load_policy

    policy = load_policy(run)
    frames = np.zeros((3, frame_stack, 84, 84), np.uint8)
    action, q, state = policy.step(frames, policy.initial_state(3))
    assert action.shape == (3,) and q.shape[0] == 3 and state[0].shape == (3, 16)

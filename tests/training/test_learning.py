"""Learning tests: a fixed env-step budget and seed must beat the scripted opponent.

The sequential DQN baseline trains on state observations of the baseline medium; the greedy
evaluation after the budget must win on average (mean reward > 0) and lie far above a random
policy evaluated on the same games. Noisy-net learning is checked distributed
(``tests/integration/test_apex.py::test_distributed_noisy_net_beats_the_scripted_opponent``: the
same learner core and policy, fed by two Ray actors); a sequential noisy run of this budget took
another 3-6 minutes of CI for the same learner code. The sequential R2D2 (``--algo r2d2``) must
win its greedy games by +15 or more on one frame of positions (78 s here).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from apex_pong.cli import main
from apex_pong.config import TrainConfig
from apex_pong.envs.vector import RefractivePongVectorEnv

EVAL_EPISODES = 5
EVAL_SEED = 10_000  # the trainer evaluates on seed + 10_000 with seed 0


def random_policy_mean(episodes: int, seed: int) -> float:
    venv = RefractivePongVectorEnv(episodes, **TrainConfig().env_kwargs())
    rng = np.random.default_rng(seed)
    venv.reset(seed=seed)
    total = np.zeros(episodes)
    done = np.zeros(episodes, dtype=bool)
    while not done.all():
        _, reward, terminated, truncated, _ = venv.step(rng.integers(0, 3, size=episodes))
        total[~done] += reward[~done]
        done |= terminated | truncated
    return float(total.mean())


@pytest.mark.slow
@pytest.mark.parametrize(("algo", "budget"), [("dqn", 80_000)])
def test_sequential_agent_beats_the_opponent(tmp_path, capsys, algo, budget):
    run_dir = tmp_path / algo
    args = [
        "train", "--algo", algo, "--num-actors", "0", "--obs", "state", "--env-preset", "baseline",
        "--env-steps", str(budget), "--seed", "0", "--run-dir", str(run_dir), "--metrics-port", "0",
        "--eval-interval", "0", "--eval-episodes", str(EVAL_EPISODES), "--no-progress",
        # The defaults (16 samples per insert, a learning rate of 1e-3, a target copy every 100
        # updates): 20,000 updates in 80,000 env steps, where fig4's DQN runs reached a training
        # average of +10 at 84,640-90,064 env steps, exploring; the greedy games win sooner.
    ]  # fmt: skip
    assert main(args) == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["env_steps"] >= budget
    random_mean = random_policy_mean(EVAL_EPISODES, EVAL_SEED)
    assert random_mean < -10, random_mean
    assert summary["eval"]["mean_reward"] > 0, summary
    assert summary["eval"]["mean_reward"] > random_mean + 15, (summary, random_mean)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("obs", "frame_stack", "budget"),
    [
        # R2D2's defaults (sequences of 10 + 20 steps every 10, 16 a batch, an LSTM of 64, n = 3,
        # 16 samples per insert counted in transitions), seed 0. The budget sets the IS-weight
        # annealing (beta reaches 1 at it), so each budget is its own run; these exact runs, with
        # greedy games every 10,000 env steps (which do not change them), went: state -15.6 at
        # 40,000, +10.6 at 50,000, +15.2 at 80,000, +18.8 at 90,000, +19 at 100,000 (4,904
        # updates); state-positions with one frame (the ball's velocity never in the input: the
        # LSTM infers it) -15.6 at 50,000, +15.2, +19.6, +20, +14 at 60,000-90,000, +20 at
        # 100,000. Greedy scores swing before they settle (a 120,000 state-positions run:
        # +16.6, -13.4, +18.4, -9.8 at 60,000-90,000, then +12.8, +20, +20), so a budget that
        # stops earlier is not a safe test. The state run (+19 at 100,000, seed 0; +19.8 seed 1)
        # is in docs/reference.md: CI runs the hidden case only, the one the agent is for.
        ("state-positions", 1, 100_000),
    ],
)
def test_sequential_r2d2_beats_the_opponent(tmp_path, capsys, obs, frame_stack, budget):
    run_dir = tmp_path / f"r2d2-{obs}"
    args = [
        "train", "--algo", "r2d2", "--num-actors", "0", "--obs", obs, "--frame-stack", str(frame_stack),
        "--env-preset", "baseline", "--env-steps", str(budget), "--seed", "0", "--run-dir", str(run_dir),
        "--metrics-port", "0", "--eval-interval", "0", "--eval-episodes", str(EVAL_EPISODES),
        "--no-progress",
    ]  # fmt: skip
    assert main(args) == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["env_steps"] >= budget
    assert summary["eval"]["mean_reward"] >= 15, summary

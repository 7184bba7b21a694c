"""`apex-pong eval` of a distributed run on another env: the run's distribution is not checked.

Evaluation is one process playing greedy games: how the run was distributed (``num_actors``,
``medium_sync = "shared"``, Ray and Redis settings) does not apply to it, and is not validated
against the evaluation's env (a shared medium needs a changing one: ``--env-preset baseline``
was refused as "medium_sync='shared' needs a changing medium").
"""

from __future__ import annotations

import json

import pytest

from apex_pong.agents.build import make_learner
from apex_pong.cli import main
from apex_pong.config import TrainConfig
from apex_pong.envs import RefractivePongEnv
from apex_pong.run.records import checkpoint_payload
from apex_pong.run.rundir import save_checkpoint


@pytest.fixture(scope="module")
def shared_medium_run(tmp_path_factory):
    cfg = TrainConfig(
        medium_sync="shared",
        env_preset="changing",
        num_actors=2,
        samples_per_insert=0.0,
        obs="state",
        hidden=[16],
        envs=2,
        points_to_win=1,
        max_episode_steps=300,
        device="cpu",
        ray_address="127.0.0.1:6379",
        redis_url="redis://127.0.0.1:6399/0",
    ).validate()
    probe = RefractivePongEnv(**cfg.env_kwargs())
    learner = make_learner(cfg, tuple(probe.observation_space.shape), int(probe.action_space.n))
    probe.close()
    payload = checkpoint_payload(cfg, learner.state_dict(), {"env_steps": 0, "learner_updates": 0})
    # A setting of the run that evaluation never uses, saved by an older release that checked
    # it less: still no reason to refuse the evaluation.
    payload["config"]["redis_url"] = "redis://127.0.0.1:6399/not-a-db"
    run = tmp_path_factory.mktemp("shared") / "run"
    run.mkdir()
    save_checkpoint(run / "checkpoint.pt", payload)
    return run


@pytest.mark.parametrize("preset", ["baseline", "half-speed", None])
def test_eval_of_a_shared_medium_run_on_any_preset(shared_medium_run, preset, capsys):
    argv = ["eval", "--checkpoint", str(shared_medium_run), "--episodes", "1", "--device", "cpu", "--json"]
    if preset is not None:
        argv += ["--env-preset", preset]
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 0, captured.err
    result = json.loads(captured.out)
    assert result["env_preset"] == (preset or "changing") and result["episodes"] == 1


def test_eval_still_refuses_a_bad_preset(shared_medium_run, capsys):
    argv = ["eval", "--checkpoint", str(shared_medium_run), "--env-preset", "murky", "--episodes", "1"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "env_preset='murky' is not allowed" in err[0]


def test_the_policy_of_a_shared_medium_run_loads(shared_medium_run):
    from apex_pong.policy.greedy import load_policy

    policy = load_policy(shared_medium_run)
    assert policy.contract["trained_on"]["env_preset"] == "changing"
    assert policy.act(RefractivePongEnv(obs_type="state").reset(seed=0)[0]) in (0, 1, 2)

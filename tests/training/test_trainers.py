"""Both trainers share one learning rule and one record: replay ratio, episode rows, seeds.

Sequential runs here are tiny (a few thousand env steps, short games); the distributed twins of
these checks run on a real Ray in tests/integration/test_apex.py.
"""

from __future__ import annotations

import json

import pytest

from apex_pong.api import prepare_run, run_training
from apex_pong.config import TrainConfig, config_from_dict


def tiny(tmp_path, name="run", **kw) -> TrainConfig:
    base = {
        "obs": "state",
        "envs": 4,
        "points_to_win": 2,
        "hidden": [32, 32],
        "env_steps": 2000,
        "learning_starts": 200,
        "batch_size": 16,
        "replay_capacity": 5000,
        "eval_episodes": 0,
        "eval_interval": 0,
        "checkpoint_interval": 100_000,
        "metrics_port": 0,
        "progress": False,
        "run_dir": str(tmp_path / name),
    }
    base.update(kw)
    return TrainConfig(**base)


def train(cfg: TrainConfig) -> dict:
    cfg, run, payload = prepare_run(cfg)
    return run_training(cfg, run, payload)


# ---------------------------------------------------------------- 0b: one replay ratio
@pytest.mark.parametrize("spi", [2.0, 8.0])
def test_sequential_trainer_samples_per_insert(tmp_path, spi):
    cfg = tiny(tmp_path, samples_per_insert=spi)
    summary = train(cfg)
    assert summary["samples_per_insert"] == spi
    learning_inserts = summary["replay_inserts"] - cfg.learning_starts
    ratio = summary["learner_updates"] * cfg.batch_size / learning_inserts
    assert ratio == pytest.approx(spi, rel=0.05), summary
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert on_disk["samples_per_insert"] == spi


def test_sequential_trainer_refuses_samples_per_insert_zero():
    with pytest.raises(ValueError, match=r"samples_per_insert=0.0 .*num_actors=0.*> 0"):
        TrainConfig(num_actors=0, samples_per_insert=0.0).validate()
    TrainConfig(num_actors=2, samples_per_insert=0.0).validate()  # Ape-X: 0 turns the limiter off


def test_old_sequential_config_with_train_freq_keeps_its_ratio():
    cfg = config_from_dict({"train_freq": 2.0, "batch_size": 64, "samples_per_insert": 8.0})
    assert cfg.samples_per_insert == pytest.approx(32.0)  # one update of 64 per 2 env steps
    cfg = config_from_dict({"train_freq": 1.0, "num_actors": 2, "samples_per_insert": 8.0})
    assert cfg.samples_per_insert == pytest.approx(8.0)  # Ape-X never used train_freq


# ---------------------------------------------------------------- 0c: independent noise streams
def test_sequential_acting_noise_is_not_the_learners_noise():
    import torch

    from apex_pong.training.sequential import make_acting_policy, make_learner

    cfg = TrainConfig(algo="noisy", obs="state", hidden=[16], seed=3)
    learner = make_learner(cfg, (6,), 3)
    policy = make_acting_policy(cfg, learner)
    acting = torch.randn(64, generator=policy._torch_gen)
    learning = torch.randn(64, generator=learner._gen)
    assert not torch.equal(acting, learning)
    assert float(torch.corrcoef(torch.stack([acting, learning]))[0, 1]) < 0.5
    # Still reproducible: the same seed gives the same acting stream.
    again = make_acting_policy(cfg, make_learner(cfg, (6,), 3))
    assert torch.equal(torch.randn(64, generator=again._torch_gen), acting)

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
    return run_training(prepare_run(cfg))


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

    from apex_pong.agents.build import make_learner
    from apex_pong.training.sequential import make_acting_policy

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


# ---------------------------------------------------------------- 0a: the ended game's medium speed
def test_sequential_episodes_log_the_ended_games_medium_speed(tmp_path):
    cfg = tiny(tmp_path, env_preset="changing", medium_sigma=0.2, env_steps=3000)
    train(cfg)
    from apex_pong.run.rundir import read_episodes

    speeds = [row["medium_speed"] for row in read_episodes(tmp_path / "run")]
    assert len(speeds) >= 4
    # Every new game restarts the walk at 1.0: a speed read after the autoreset is always 1.0.
    assert sum(s != 1.0 for s in speeds) >= len(speeds) - 1, speeds
    assert all(0.5 <= s <= 2.0 for s in speeds)


# ---------------------------------------------------------------- 1: fine-tuning (--init-from)
def _weights(run_dir):
    from apex_pong.run.rundir import load_checkpoint

    learner = load_checkpoint(run_dir)["learner"]
    return learner["online"], learner["target"], learner["num_updates"]


def test_init_from_starts_from_the_sources_online_and_target_weights(tmp_path):
    import torch

    from apex_pong.config import tomllib

    source = train(tiny(tmp_path, "source", env_steps=1600, target_update_interval=7))
    assert source["learner_updates"] > 0
    # No learner update in the new run (replay never reaches learning_starts): its final
    # weights are exactly the ones it started from.
    cfg = tiny(
        tmp_path, "tuned", init_from=str(tmp_path / "source"), env_preset="double-speed",
        env_steps=400, learning_starts=5000,
    )  # fmt: skip
    tuned = train(cfg)
    assert tuned["learner_updates"] == 0
    online, target, updates = _weights(tmp_path / "tuned")
    src_online, src_target, _ = _weights(tmp_path / "source")
    assert updates == 0
    for key in src_online:
        assert torch.equal(online[key], src_online[key])
        assert torch.equal(target[key], src_target[key])
    assert any(not torch.equal(src_online[k], src_target[k]) for k in src_online)  # both were taken
    recorded = tomllib.loads((tmp_path / "tuned" / "config.toml").read_text())
    checkpoint = str((tmp_path / "source" / "checkpoint.pt").resolve())
    assert recorded["run"]["init_from"] == checkpoint
    assert recorded["init_from_source"] == {
        "checkpoint": checkpoint, "env_steps": source["env_steps"],
        "learner_updates": source["learner_updates"], "env_preset": "baseline", "algo": "dqn",
    }  # fmt: skip
    assert tuned["init_from"] == checkpoint
    # Resuming the fine-tuned run continues from its own checkpoint and keeps the record.
    run_training(prepare_run(resume=tmp_path / "tuned", overrides={"env_steps": 800}))
    again = tomllib.loads((tmp_path / "tuned" / "config.toml").read_text())
    assert again["init_from_source"] == recorded["init_from_source"]


@pytest.mark.parametrize(
    ("change", "named"),
    [({"hidden": [64, 64]}, "hidden"), ({"algo": "noisy"}, "algo"), ({"obs": "pixels"}, "obs"),
     ({"dueling": False}, "dueling")],
)  # fmt: skip
def test_init_from_a_mismatched_run_is_refused_before_anything_is_written(tmp_path, change, named):
    train(tiny(tmp_path, "source", env_steps=400))
    cfg = tiny(tmp_path, "tuned", init_from=str(tmp_path / "source"), **change)
    with pytest.raises(ValueError, match=rf"init_from=.*does not match this run: .*{named}"):
        prepare_run(cfg)
    assert not (tmp_path / "tuned").exists()


def test_init_from_cli_mismatch_and_missing_are_one_line_exit_2(tmp_path, capsys):
    from apex_pong.cli import main

    train(tiny(tmp_path, "source", env_steps=400))
    for source, named in ((tmp_path / "source", "does not match"), (tmp_path / "nowhere", "does not exist")):
        code = main(
            ["train", "--init-from", str(source), "--obs", "state", "--hidden", "16", "--no-progress",
             "--metrics-port", "0", "--run-dir", str(tmp_path / "tuned")]
        )  # fmt: skip
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and named in err[0] and "init_from" in err[0], err
        assert not (tmp_path / "tuned").exists()


# ---------------------------------------------------------------- Ctrl-C after the last env step
def test_ctrl_c_during_the_final_evaluation_still_writes_checkpoint_and_summary(tmp_path, monkeypatch):
    """Training is over, the final greedy evaluation runs and Ctrl-C comes: the run must still
    end as a finished run (its checkpoint and summary written), as a Ctrl-C during training ends
    it as a cut-off one; only a second Ctrl-C aborts."""
    import os
    import signal

    from apex_pong.run import evaluate as evaluate_mod

    real = evaluate_mod.evaluate
    calls = []

    def evaluate_then_ctrl_c(*args, **kwargs):
        calls.append(1)
        result = real(*args, **kwargs)
        os.kill(os.getpid(), signal.SIGINT)
        return result

    monkeypatch.setattr(evaluate_mod, "evaluate", evaluate_then_ctrl_c)
    cfg = tiny(tmp_path, env_steps=800, eval_episodes=1, eval_interval=0)
    summary = train(cfg)
    assert calls == [1]
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert on_disk["env_steps"] >= 800 and not on_disk["interrupted"]
    assert summary["env_steps"] == on_disk["env_steps"]
    assert (tmp_path / "run" / "checkpoint.pt").is_file()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler

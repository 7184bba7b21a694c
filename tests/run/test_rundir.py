"""Run directory: refusal to overwrite, atomic files, safe checkpoint loading."""

from __future__ import annotations

import json

import pytest
import torch

from apex_pong.config import TrainConfig
from apex_pong.run.rundir import RunDir, load_checkpoint, read_episodes, save_checkpoint


def test_create_writes_config_and_header(tmp_path):
    run = RunDir.create(TrainConfig(run_dir=str(tmp_path / "r")))
    run.log_episode(0, -3.0, 120, 120, 0, 1.0, 15, 0.5)
    run.flush()
    rows = read_episodes(run.path)
    assert rows == [
        {
            "episode": 1,
            "actor": 0,
            "reward": -3.0,
            "length": 120,
            "env_steps": 120,
            "learner_updates": 0,
            "medium_speed": 1.0,
            "medium_step": 15,
            "wall_time_s": 0.5,
        }
    ]
    assert 'algo = "dqn"' in (run.path / "config.toml").read_text()
    run.close()


def test_refuses_an_existing_run(tmp_path):
    run = RunDir.create(TrainConfig(run_dir=str(tmp_path / "r")))
    run.close()
    before = (tmp_path / "r" / "episodes.csv").read_bytes()
    with pytest.raises(ValueError, match="already holds a run"):
        RunDir.create(TrainConfig(run_dir=str(tmp_path / "r")))
    assert (tmp_path / "r" / "episodes.csv").read_bytes() == before


def test_checkpoint_roundtrip_is_weights_only(tmp_path):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(
        path, {"config": {"algo": "dqn"}, "learner": {"w": torch.ones(3)}, "counters": {"env_steps": 7}}
    )
    payload = load_checkpoint(path)
    assert payload["counters"]["env_steps"] == 7
    assert torch.equal(payload["learner"]["w"], torch.ones(3))
    assert not list(tmp_path.glob(".*tmp"))  # no temporary file left behind


def test_checkpoint_errors(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt"):
        load_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(1)}, other)
    with pytest.raises(ValueError, match="not an apex-pong checkpoint"):
        load_checkpoint(other)


def test_summary_is_atomic_json(tmp_path):
    run = RunDir.create(TrainConfig(run_dir=str(tmp_path / "r")))
    run.write_summary({"env_steps": 10})
    assert json.loads(run.summary_path.read_text()) == {"env_steps": 10}
    run.close()


def test_resume_upgrades_an_older_episodes_csv(tmp_path):
    import csv

    from apex_pong.run.rundir import EPISODE_FIELDS, save_checkpoint

    run = RunDir.create(TrainConfig(run_dir=str(tmp_path / "r")))
    run.close()
    old = (
        "episode,actor,reward,length,env_steps,learner_updates,medium_speed,wall_time_s\n"
        "1,0,-2,90,90,0,1,0.25\n"
    )
    (run.path / "episodes.csv").write_text(old)
    save_checkpoint(run.checkpoint_path, {"config": TrainConfig().to_dict(), "learner": {}, "counters": {}})
    again, _, _ = RunDir.open_for_resume(run.path)
    again.log_episode(1, 1.0, 50, 140, 3, 1.2, 35, 0.5)
    again.close()
    with open(run.path / "episodes.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == EPISODE_FIELDS
    assert rows[0]["medium_step"] == "" and rows[0]["reward"] == "-2"
    assert rows[1]["medium_step"] == "35"
    assert [r["episode"] for r in read_episodes(run.path)] == [1, 2]

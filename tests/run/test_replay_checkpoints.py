"""``--checkpoint-replay``: the replay is written beside every checkpoint, and a resumed run
starts from the buffer as it was (priorities included), so it learns on at once.

The proof that the old transitions are sampled: the resumed budget (80 env steps) is far below
``learning_starts`` (300), so a resume whose replay starts empty makes no update at all, while
one that restored the buffer updates from its first steps.
"""

from __future__ import annotations

import numpy as np
import pytest

from apex_pong.cli import main
from apex_pong.replay.snapshot import read_replay_header
from apex_pong.run.rundir import load_checkpoint

TINY = [
    "--env-steps", "400", "--envs", "4", "--points-to-win", "2", "--learning-starts", "300",
    "--batch-size", "16", "--replay-capacity", "2000", "--eval-episodes", "1", "--metrics-port", "0",
    "--checkpoint-interval", "200", "--no-progress", "--samples-per-insert", "4", "--hidden", "32,32",
    "--eval-interval", "0", "--checkpoint-replay",
]  # fmt: skip


def _updates(run) -> int:
    return int(load_checkpoint(run)["counters"]["learner_updates"])


@pytest.fixture
def trained(tmp_path):
    run = tmp_path / "run"
    assert main(["train", "--run-dir", str(run), *TINY]) == 0
    return run


def test_the_replay_is_written_beside_every_checkpoint(trained):
    header = read_replay_header(trained / "replay.npz")
    assert header["meta"]["env_steps"] == load_checkpoint(trained)["counters"]["env_steps"] == 400
    assert header["meta"]["run_id"] == load_checkpoint(trained)["identity"]["run_id"]
    with np.load(trained / "replay.npz", allow_pickle=False) as npz:  # no pickle anywhere
        assert len(npz.files) > 1


def test_a_resume_learns_on_from_the_restored_buffer(trained, capsys):
    before = _updates(trained)
    assert main(["train", "--resume", str(trained), "--env-steps", "480"]) == 0
    err = capsys.readouterr().err
    assert "replay restored from replay.npz" in err
    assert _updates(trained) > before  # learning went on with 80 new env steps < learning_starts


def test_without_the_snapshot_the_replay_starts_empty_and_says_so(trained, capsys):
    before = _updates(trained)
    (trained / "replay.npz").unlink()
    assert main(["train", "--resume", str(trained), "--env-steps", "480"]) == 0
    assert "the replay starts empty" in capsys.readouterr().err
    assert _updates(trained) == before


def test_a_snapshot_that_is_not_the_checkpoints_is_set_aside(trained, capsys):
    """A snapshot newer than the checkpoint (the run died between the two writes) is not mixed
    in: it is kept as .stale and the resumed replay starts empty."""
    from apex_pong.replay import make_replay
    from apex_pong.replay.snapshot import save_replay

    other = make_replay(obs_type="state", capacity=2000, obs_shape=(6,), prioritized=True)
    save_replay(trained / "replay.npz", other, meta={"env_steps": 600, "run_id": "elsewhere"})
    assert main(["train", "--resume", str(trained), "--env-steps", "480"]) == 0
    assert "kept as replay.npz.stale" in capsys.readouterr().err
    assert (trained / "replay.npz.stale").exists()
    assert read_replay_header(trained / "replay.npz")["meta"]["env_steps"] == 480

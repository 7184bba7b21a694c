"""R2D2LearnerCore: one update on replayed sequences (priorities back), its checkpoint and network
record, and the sequential trainer's replay ratio counted in transitions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from apex_pong.agents.learner import DQNLearnerCore
from apex_pong.agents.r2d2_learner import RECURRENT, R2D2LearnerCore, network_from_record
from apex_pong.agents.recurrent import RecurrentQNetwork
from apex_pong.policy.greedy import greedy_network
from apex_pong.replay import SequenceAdder, make_sequence_replay


def sequences(core: R2D2LearnerCore, count: int = 12, seed: int = 0) -> dict[str, np.ndarray]:
    """``count`` sequences of random play (3 games, 4-float observations) through the adder."""
    rng = np.random.default_rng(seed)
    adder = SequenceAdder(3, burn_in=2, unroll=4, period=2)
    adder.reset(rng.normal(size=(3, 4)).astype(np.float32))
    h = np.zeros((3, core.online.lstm_size), np.float32)
    out: list[dict[str, np.ndarray]] = []
    while sum(len(b["action"]) for b in out) < count:
        ended = rng.random(3) < 0.05
        batch = adder.add(
            rng.integers(0, 3, 3), rng.choice([-1.0, 0.0, 1.0], 3), ended, np.zeros(3, bool),
            rng.normal(size=(3, 4)).astype(np.float32), rng.normal(size=(3, 4)).astype(np.float32),
            state=(h + rng.normal(size=h.shape).astype(np.float32), h),
        )  # fmt: skip
        if batch is not None:
            out.append(batch)
    return {k: np.concatenate([b[k] for b in out])[:count] for k in out[0]}


@pytest.mark.parametrize("noisy", [False, True])
def test_one_update_returns_sequence_priorities(noisy):
    core = R2D2LearnerCore((4,), 3, hidden=(16,), lstm_size=8, burn_in=2, n=3, gamma=0.99, noisy=noisy,
                           lr=1e-3, device="cpu", seed=0)  # fmt: skip
    replay = make_sequence_replay("state", 64, 6, (4,), 8, seed=0)
    replay.add(sequences(core))
    sample = replay.sample(8)
    before = [p.detach().clone() for p in core.online.parameters()]
    stats = core.update(sample)
    assert stats["priorities"].shape == (8,) and np.isfinite(stats["priorities"]).all()
    assert (stats["priorities"] >= 0).all() and np.isfinite([stats["loss"], stats["grad_norm"]]).all()
    replay.update_priorities(sample["indices"], stats["priorities"])
    assert any(not torch.equal(a, b) for a, b in zip(before, core.online.parameters()))
    assert core.num_updates == 1
    if noisy:
        assert core.noisy_sigma_mean() is not None


def test_checkpoint_round_trip_and_network_record():
    core = R2D2LearnerCore((4,), 3, hidden=(16,), lstm_size=8, burn_in=2, device="cpu", seed=0,
                           target_update_interval=1)  # fmt: skip
    core.update(_sampled(core))
    state = core.state_dict()
    assert state["network"]["kind"] == RECURRENT and state["network"]["lstm_size"] == 8
    other = R2D2LearnerCore((4,), 3, hidden=(16,), lstm_size=8, burn_in=2, device="cpu", seed=1)
    other.load_state_dict(state)
    assert other.num_updates == 1
    for a, b in zip(core.online.parameters(), other.online.parameters()):
        assert torch.equal(a, b)
    net = DQNLearnerCore.network_from_state_dict(state)
    assert isinstance(net, RecurrentQNetwork) and not net.training
    assert isinstance(network_from_record(state["network"]), RecurrentQNetwork)
    wrong = R2D2LearnerCore((4,), 3, hidden=(16,), lstm_size=16, burn_in=2, device="cpu")
    with pytest.raises(ValueError, match=r"lstm_size=8 is invalid for this learner; allowed: 16"):
        wrong.load_state_dict(state)


def test_greedy_network_of_a_noisy_r2d2_is_its_mean():
    core = R2D2LearnerCore((4,), 3, hidden=(16,), lstm_size=8, noisy=True, device="cpu", seed=0)
    plain = greedy_network(core.state_dict())
    assert isinstance(plain, RecurrentQNetwork) and not plain.noisy
    x = torch.randn(5, 2, 4)
    core.online.eval()
    with torch.no_grad():
        np.testing.assert_allclose(plain(x)[0].numpy(), core.online(x)[0].numpy(), rtol=1e-5, atol=1e-6)


def _sampled(core: R2D2LearnerCore) -> dict[str, np.ndarray]:
    replay = make_sequence_replay("state", 64, 6, (4,), 8, seed=0)
    replay.add(sequences(core))
    return replay.sample(4)


def test_sequential_replay_ratio_counts_transitions(tmp_path):
    from apex_pong.api import prepare_run, run_training
    from apex_pong.config import TrainConfig

    cfg = TrainConfig(
        algo="r2d2", obs="state", envs=4, points_to_win=2, hidden=[16], lstm_size=8, burn_in=2,
        unroll=4, period=2, sequence_batch=4, samples_per_insert=4.0, env_steps=1200,
        learning_starts=100, replay_capacity=2000, eval_episodes=0, eval_interval=0,
        metrics_port=0, progress=False, run_dir=str(tmp_path / "run"),
    )  # fmt: skip
    summary = run_training(prepare_run(cfg))
    learning_inserts = summary["replay_inserts"] - 50  # updates start at 100 / period sequences
    # Transitions sampled (updates x 4 sequences x unroll 4) per transition inserted (period 2).
    ratio = summary["learner_updates"] * 4 * 4 / (learning_inserts * 2)
    assert ratio == pytest.approx(4.0, rel=0.1), summary


def test_acting_policy_initial_priorities_are_the_loss_priorities_of_one_network():
    from apex_pong.agents.r2d2_loss import r2d2_loss, sequence_tensors
    from apex_pong.agents.recurrent_policy import RecurrentPolicy

    core = R2D2LearnerCore((4,), 3, hidden=(16,), lstm_size=8, burn_in=2, noisy=True, device="cpu", seed=0)
    batch = sequences(core, count=6)
    policy = RecurrentPolicy(core.online, 3, seed=0)
    got = policy.initial_priorities(batch, burn_in=2, n=3, gamma=0.99)
    assert got.shape == (6,) and got.dtype == np.float32 and core.online.training  # mode restored
    core.online.eval()
    with torch.no_grad():
        want = r2d2_loss(core.online, core.online, sequence_tensors(batch), burn_in=2, n=3, gamma=0.99)
    np.testing.assert_allclose(got, want.priorities.numpy(), rtol=1e-5, atol=1e-7)

"""The recurrent acting policy (r2d2): each game's LSTM state carried, zeroed when its episode ends,
epsilons per game; the acting loop hands the sequence adder the state entering each step."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from apex_pong.agents.acting import ActingLoop
from apex_pong.agents.recurrent import RecurrentQNetwork
from apex_pong.agents.recurrent_policy import GreedyStepper, RecurrentPolicy, is_recurrent
from apex_pong.replay.sequence import SequenceAdder

K, D = 3, 4


def net(noisy: bool = False) -> RecurrentQNetwork:
    torch.manual_seed(0)
    return RecurrentQNetwork((D,), 3, hidden=(16,), lstm_size=8, noisy=noisy)


def obs(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(K, D)).astype(np.float32)


def test_the_state_is_carried_from_step_to_step():
    network = net()
    policy = RecurrentPolicy(network, K, seed=0)
    h0, c0 = policy.state
    assert h0.shape == (K, 8) and not h0.any() and not c0.any()  # games start from zeros
    q1 = policy.greedy_q(obs(1))
    h1, c1 = policy.state
    assert h1.any() and c1.any()
    q2 = policy.greedy_q(obs(1))  # the same observation again, from another state
    assert not np.allclose(q1, q2)
    with torch.no_grad():  # what the network computes for the two steps as one sequence
        x = torch.from_numpy(np.stack([obs(1), obs(1)]))
        q, (h, _) = network(x)
    np.testing.assert_allclose(q2, q[1].numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(policy.state[0], h.numpy(), rtol=1e-5, atol=1e-6)
    state = policy.state
    state[0][:] = 7.0  # a copy: the caller cannot change the policy's state
    assert not (policy.state[0] == 7.0).any()


def test_episodes_ended_zeroes_only_those_games():
    policy = RecurrentPolicy(net(), K, seed=0)
    policy.act(obs(1), 0.0)
    before = policy.state[0]
    policy.episodes_ended(np.array([False, True, False]))
    h, c = policy.state
    assert not h[1].any() and not c[1].any()
    np.testing.assert_array_equal(h[[0, 2]], before[[0, 2]])
    # Game 1 now acts as a fresh policy's game 1 would.
    fresh = RecurrentPolicy(net(), K, seed=0)
    np.testing.assert_allclose(policy.greedy_q(obs(2))[1], fresh.greedy_q(obs(2))[1], rtol=1e-5)
    with pytest.raises(ValueError, match=r"done has shape \(2,\); allowed: \(3,\)"):
        policy.episodes_ended(np.zeros(2, dtype=bool))


def test_per_game_epsilons():
    policy = RecurrentPolicy(net(), K, seed=0)
    greedy = []
    actions = []
    for step in range(200):
        policy.reset_state()
        greedy.append(policy.greedy_q(obs(step)).argmax(axis=1))
        policy.reset_state()
        actions.append(policy.act(obs(step), np.array([0.0, 1.0, 0.0])))
    greedy, actions = np.array(greedy), np.array(actions)
    assert actions.dtype == np.int64 and actions.shape == (200, K)
    np.testing.assert_array_equal(actions[:, [0, 2]], greedy[:, [0, 2]])  # epsilon 0: greedy
    assert 0.45 < (actions[:, 1] != greedy[:, 1]).mean() < 0.85  # epsilon 1: uniform (2/3 differ)


def test_noisy_policy_ignores_epsilon_and_resamples_noise():
    policy = RecurrentPolicy(net(noisy=True), K, seed=0)
    network = policy.net
    network.train()
    a = policy.act(obs(1), 1.0)
    policy.reset_state()
    q1 = policy.greedy_q(obs(1))
    policy.reset_state()
    q2 = policy.greedy_q(obs(1))
    assert a.shape == (K,)
    assert not np.allclose(q1, q2)  # new noise each call


def test_acting_loop_gives_the_adder_the_state_entering_each_step():
    from apex_pong.config import TrainConfig
    from apex_pong.envs.vector import RefractivePongVectorEnv

    cfg = TrainConfig(obs="state", points_to_win=1)
    venv = RefractivePongVectorEnv(2, **cfg.env_kwargs())
    network = RecurrentQNetwork((6,), 3, hidden=(16,), lstm_size=8)
    policy = RecurrentPolicy(network, 2, seed=1)
    seen: list[tuple[np.ndarray, np.ndarray]] = []
    adder = SequenceAdder(2, burn_in=2, unroll=4, period=2)
    real_add = adder.add

    def add(*args, state, **kw):
        seen.append((state[0].copy(), policy.state[0].copy()))
        return real_add(*args, state=state, **kw)

    adder.add = add
    loop = ActingLoop(venv, policy, adder, seed=0)
    sequences = 0
    try:
        while loop.episodes == 0:
            batch = loop.step(np.array([0.5, 0.5]))
            sequences += 0 if batch is None else len(batch["action"])
    finally:
        loop.close()
    assert not seen[0][0].any()  # the first step enters from zeros
    # Until the first game ended (the loop stops there), each step enters from the state the
    # step before it left.
    for (_, after), (entering, _) in itertools.pairwise(seen):
        np.testing.assert_array_equal(entering, after)
    assert sequences > 0
    ended = np.zeros(2, dtype=bool)
    ended[[i for i in range(2) if loop.ep_length[i] == 0]] = True
    assert ended.any()
    h_now = policy.state[0]
    assert not h_now[ended].any()  # the ended game starts its next episode from zeros
    assert h_now[~ended].any()


def test_greedy_stepper_carries_the_state_and_resets():
    network = net().eval()
    stepper = GreedyStepper(network, K)
    assert is_recurrent(network)
    first = stepper.actions(obs(1))
    stepper.actions(obs(2))
    again = stepper.actions(obs(1), reset=np.ones(K, dtype=bool))  # every game restarts
    np.testing.assert_array_equal(first, again)

"""NumpyMLPPolicy: the torch Policy's state network, in numpy (what state actors act with).

The same weights give the same Q-values, the same noisy-net function for the same noise, the
same initial priorities and the same state-dict keys as the torch :class:`Policy`; and a state
actor's process never imports torch.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from agents_batches import make_batch

from apex_pong.agents import NoisyLinear, Policy
from apex_pong.agents.numpy_policy import NumpyMLPPolicy

NETS = [
    {"noisy": False, "dueling": False},
    {"noisy": False, "dueling": True},
    {"noisy": True, "dueling": False},
    {"noisy": True, "dueling": True},
]


def _pair(noisy: bool, dueling: bool, hidden=(32, 16), seed=0):
    torch_policy = Policy((6,), 3, noisy=noisy, dueling=dueling, hidden=hidden, seed=seed)
    np_policy = NumpyMLPPolicy(
        (6,), 3, noisy=noisy, dueling=dueling, hidden=hidden, sigma_0=0.5, seed=seed + 1
    )
    np_policy.set_weights(torch_policy.get_weights(), 5)
    return torch_policy, np_policy


@pytest.mark.parametrize("kind", NETS)
def test_the_same_weights_under_the_same_keys(kind):
    torch_policy = Policy((6,), 3, hidden=(32, 16), seed=0, **kind)
    np_policy = NumpyMLPPolicy((6,), 3, hidden=(32, 16), sigma_0=0.5, seed=0, **kind)
    theirs, ours = torch_policy.get_weights(), np_policy.get_weights()
    assert sorted(theirs) == sorted(ours)
    assert all(theirs[k].shape == ours[k].shape and ours[k].dtype == np.float32 for k in ours)
    np_policy.set_weights(theirs, 3)
    assert np_policy.version == 3
    for k, v in np_policy.get_weights().items():
        np.testing.assert_array_equal(v, theirs[k])


@pytest.mark.parametrize("kind", NETS)
def test_initial_priorities_match_the_torch_policy(kind):
    torch_policy, np_policy = _pair(**kind)
    batch = make_batch((6,), 300, seed=1)
    np.testing.assert_allclose(
        np_policy.initial_priorities(batch), torch_policy.initial_priorities(batch), rtol=1e-4, atol=1e-5
    )


@pytest.mark.parametrize("dueling", [False, True])
def test_plain_q_values_and_greedy_actions_match(dueling):
    torch_policy, np_policy = _pair(noisy=False, dueling=dueling)
    obs = make_batch((6,), 500, seed=2)["obs"]
    q_torch, q_np = torch_policy.greedy_q(obs), np_policy.greedy_q(obs)
    np.testing.assert_allclose(q_np, q_torch, rtol=1e-4, atol=1e-5)
    clear = np.sort(q_torch, axis=1)[:, -1] - np.sort(q_torch, axis=1)[:, -2] > 1e-4  # no near-ties
    np.testing.assert_array_equal(np_policy.act(obs, 0.0)[clear], torch_policy.act(obs, 0.0)[clear])


@pytest.mark.parametrize("dueling", [False, True])
def test_noisy_q_values_match_for_the_same_noise(dueling):
    """Give torch's noisy layers the numpy policy's noise draw: the two networks agree."""
    torch_policy, np_policy = _pair(noisy=True, dueling=dueling)
    obs = make_batch((6,), 64, seed=3)["obs"].astype(np.float32)
    noise = np_policy._draw_noise()
    layers = [m for m in torch_policy.net.modules() if isinstance(m, NoisyLinear)]
    assert len(layers) == len(noise)
    with torch.no_grad():
        for m, (eps_out, eps_in) in zip(layers, noise, strict=True):
            m.eps_out.copy_(torch.from_numpy(eps_out))
            m.eps_in.copy_(torch.from_numpy(eps_in))
        q_torch = torch_policy.net(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(np_policy._q(obs, noise), q_torch, rtol=1e-4, atol=1e-5)
    assert not np.allclose(np_policy._q(obs, noise), np_policy._q(obs, None))  # the noise matters


def test_noise_is_resampled_per_call_and_seeded():
    a = NumpyMLPPolicy((6,), 3, noisy=True, hidden=(16,), sigma_0=0.5, seed=4)
    b = NumpyMLPPolicy((6,), 3, noisy=True, hidden=(16,), sigma_0=0.5, seed=4)
    obs = make_batch((6,), 8, seed=5)["obs"]
    q1, q2 = a.greedy_q(obs), a.greedy_q(obs)
    assert not np.allclose(q1, q2)
    np.testing.assert_array_equal(b.greedy_q(obs), q1)  # same seed, same weights and noise
    eps_out, eps_in = a._draw_noise()[0]
    assert eps_out.shape == (16,) and eps_in.shape == (6,) and eps_out.dtype == np.float32


def test_epsilon_greedy_like_the_torch_policy():
    policy = NumpyMLPPolicy((6,), 3, hidden=(16,), sigma_0=0.5, seed=0)
    obs = make_batch((6,), 3000)["obs"]
    counts = np.bincount(policy.act(obs, 1.0), minlength=3)
    assert counts.min() > 850  # uniform
    np.testing.assert_array_equal(policy.act(obs, 0.0), policy.greedy_q(obs).argmax(axis=1))
    per_row = np.zeros(3000)
    per_row[:10] = 1.0
    np.testing.assert_array_equal(policy.act(obs, per_row)[10:], policy.act(obs, 0.0)[10:])
    with pytest.raises(ValueError, match="epsilon"):
        policy.act(obs, 1.5)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"obs_shape": (4, 84, 84)}, "obs_shape"),
        ({"num_actions": 0}, "num_actions=0"),
        ({"hidden": (0,)}, "hidden"),
        ({"sigma_0": 0.0}, "sigma_0=0.0"),
    ],
)
def test_bad_arguments_name_the_value_and_the_range(kwargs, name):
    args = {"obs_shape": (6,), "num_actions": 3, "hidden": (16,), "sigma_0": 0.5, **kwargs}
    with pytest.raises(ValueError, match="allowed") as err:
        NumpyMLPPolicy(**args)
    assert name in str(err.value)


def test_weights_of_another_network_are_refused_and_change_nothing():
    policy = NumpyMLPPolicy((6,), 3, dueling=True, hidden=(16,), sigma_0=0.5, seed=0)
    before = policy.get_weights()
    other = Policy((6,), 3, dueling=False, hidden=(16,)).get_weights()
    with pytest.raises(ValueError, match="missing"):
        policy.set_weights(other, 1)
    wrong = dict(before)
    wrong["head.value.weight"] = np.zeros((1, 17), np.float32)
    with pytest.raises(ValueError, match="shape"):
        policy.set_weights(wrong, 1)
    assert policy.version == -1
    for k, v in policy.get_weights().items():
        np.testing.assert_array_equal(v, before[k])


def test_a_state_actor_plays_and_scores_its_transitions_without_torch():
    """The actor module, its core on state observations and a whole chunk of games: no torch
    in the process (it would cost 1.3-1.8 s of CPU and ~200 MB in every actor)."""
    code = (
        "import sys\n"
        "import apex_pong.apex.actor\n"
        "from apex_pong.apex.actor_core import ActorCore\n"
        "from apex_pong.config import TrainConfig\n"
        "cfg = TrainConfig(obs='state', algo='noisy', envs=4, hidden=[32, 32], actor_batch=50,\n"
        "                  weight_sync_interval=100, num_actors=2)\n"
        "core = ActorCore(cfg, 0, 2)\n"
        "from apex_pong.apex.replay_actor import ReplayShard\n"
        "from tests.apex.conftest import LocalShardTransport, WeightServer\n"
        "shard = ReplayShard(cfg, (6,))\n"
        "t = LocalShardTransport(shard, WeightServer(core.policy.get_weights(), version=0))\n"
        "res = core.run_chunk(400, t)\n"
        "assert res['env_steps'] == 400 and shard.replay.inserts == res['transitions_sent'] > 0\n"
        "assert all(b['priority'].min() >= 0 for b in t.sent)\n"
        "assert type(core.policy).__name__ == 'NumpyMLPPolicy'\n"
        "assert 'torch' not in sys.modules, [m for m in sys.modules if m.startswith('apex_pong')]\n"
        "print('ok')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-3000:]

"""RecurrentQNetwork: shapes, the reset mask, one step at a time, the shared torso, noisy layers."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from apex_pong.agents.networks import DuelingHead, MLPTorso, NatureEncoder, QHead, QNetwork
from apex_pong.agents.noisy import NoisyLinear
from apex_pong.agents.recurrent import (
    DEFAULT_LSTM_PIXELS,
    DEFAULT_LSTM_STATE,
    RecurrentQNetwork,
)

PIXELS = (2, 36, 36)  # the smallest frames the Nature CNN takes: a cheap pixel network


def state_net(**kw) -> RecurrentQNetwork:
    torch.manual_seed(0)
    kw.setdefault("hidden", (16,))
    kw.setdefault("lstm_size", 8)
    return RecurrentQNetwork((5,), 3, **kw).eval()


def reference_unroll(net: RecurrentQNetwork, obs, state, reset):
    """One LSTM step at a time, the state zeroed by hand where ``reset``: what forward must equal."""
    h, c = state
    qs = []
    for t in range(obs.shape[0]):
        keep = (~reset[t]).float()[:, None]
        h, c = h * keep, c * keep
        q, (h, c) = net(obs[t : t + 1], (h, c))
        qs.append(q[0])
    return torch.stack(qs), (h, c)


def test_default_lstm_sizes() -> None:
    assert DEFAULT_LSTM_PIXELS == 512  # Kapturowski et al. 2019 (Atari)
    assert RecurrentQNetwork((5,), 3).lstm_size == DEFAULT_LSTM_STATE == 64
    assert RecurrentQNetwork(PIXELS, 3).lstm_size == 512


def test_shapes_state_and_pixels() -> None:
    net = state_net()
    q, (h, c) = net(torch.randn(7, 4, 5), net.initial_state(4))
    assert q.shape == (7, 4, 3) and q.dtype == torch.float32
    assert h.shape == c.shape == (4, 8)
    pix = RecurrentQNetwork(PIXELS, 3, lstm_size=16).eval()
    obs = torch.randint(0, 256, (3, 2, *PIXELS), dtype=torch.uint8)
    q, (h, c) = pix(obs)
    assert q.shape == (3, 2, 3) and h.shape == (2, 16)
    # uint8 pixels are scaled by 1/255 in the network, as QNetwork does
    q2, _ = pix.q_from_scaled(obs.float() / 255.0, pix.initial_state(2))
    torch.testing.assert_close(q, q2)


def test_initial_state_is_zeros_and_none_means_it() -> None:
    net = state_net()
    h, c = net.initial_state(3)
    assert h.eq(0).all() and c.eq(0).all() and h.dtype == torch.float32
    obs = torch.randn(4, 3, 5)
    q_none, s_none = net(obs)
    q_zero, s_zero = net(obs, (h, c))
    torch.testing.assert_close(q_none, q_zero)
    torch.testing.assert_close(s_none, s_zero)


def test_a_sequence_equals_its_steps_chained() -> None:
    net = state_net()
    obs = torch.randn(6, 2, 5)
    state0 = (torch.randn(2, 8), torch.randn(2, 8))
    q_seq, state_seq = net(obs, state0)
    state = state0
    for t in range(6):
        q_t, state = net.step(obs[t], state)
        torch.testing.assert_close(q_t, q_seq[t], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(state, state_seq, rtol=1e-5, atol=1e-6)


def test_reset_zeroes_the_state_where_an_episode_starts() -> None:
    net = state_net()
    t_len, b = 8, 4
    obs = torch.randn(t_len, b, 5)
    state0 = (torch.randn(b, 8), torch.randn(b, 8))
    reset = torch.zeros(t_len, b, dtype=torch.bool)
    reset[0, 0] = True  # row 0 starts an episode at once: the stored state is ignored
    reset[3, 1] = True
    reset[3, 2] = True
    reset[5, 2] = True  # two resets in one row
    q, state = net(obs, state0, reset)
    q_ref, state_ref = reference_unroll(net, obs, state0, reset)
    torch.testing.assert_close(q, q_ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(state, state_ref, rtol=1e-5, atol=1e-6)
    # row 1 from step 3 on is the same as a fresh unroll of its steps 3.. from zeros
    q_fresh, _ = net(obs[3:, 1:2])
    torch.testing.assert_close(q[3:, 1:2], q_fresh, rtol=1e-5, atol=1e-6)
    # row 3 never resets: exactly the plain unroll
    q_plain, _ = net(obs[:, 3:4], (state0[0][3:4], state0[1][3:4]))
    torch.testing.assert_close(q[:, 3:4], q_plain, rtol=1e-5, atol=1e-6)


def test_step_reset_for_acting() -> None:
    net = state_net()
    obs = torch.randn(3, 5)
    state = (torch.randn(3, 8), torch.randn(3, 8))
    q, _ = net.step(obs, state, reset=torch.tensor([True, False, True]))
    q0, _ = net.step(obs[[0, 2]])
    torch.testing.assert_close(q[[0, 2]], q0)
    q1, _ = net.step(obs[1:2], (state[0][1:2], state[1][1:2]))
    torch.testing.assert_close(q[1:2], q1)


def test_the_lstm_carries_information_across_time() -> None:
    net = state_net()
    obs = torch.randn(5, 2, 5, requires_grad=True)
    q, _ = net(obs)
    q[-1].sum().backward()
    assert obs.grad[0].abs().sum() > 0  # the last Q depends on the first observation
    # and a reset cuts it
    obs.grad = None
    reset = torch.zeros(5, 2, dtype=torch.bool)
    reset[2] = True
    q, _ = net(obs, None, reset)
    q[-1].sum().backward()
    assert obs.grad[:2].abs().sum() == 0
    assert obs.grad[2:].abs().sum() > 0


def test_the_torso_is_qnetworks_so_a_dqn_torso_loads() -> None:
    for obs_shape in ((5,), PIXELS):
        rnet = RecurrentQNetwork(obs_shape, 3, hidden=(16, 16), lstm_size=8)
        qnet = QNetwork(obs_shape, 3, hidden=(16, 16), dueling=True)
        assert isinstance(rnet.torso, MLPTorso)
        if len(obs_shape) == 3:
            assert isinstance(rnet.encoder, NatureEncoder)
            assert rnet.torso.out_features == 512
        torso = {k: v for k, v in qnet.state_dict().items() if k.startswith(("encoder.", "torso."))}
        mine = {k: v for k, v in rnet.state_dict().items() if k.startswith(("encoder.", "torso."))}
        assert {k: v.shape for k, v in torso.items()} == {k: v.shape for k, v in mine.items()}
        missing, unexpected = rnet.load_state_dict(torso, strict=False)
        assert not unexpected and all(k.startswith(("lstm.", "head.")) for k in missing)
        for k, v in torso.items():
            assert torch.equal(rnet.state_dict()[k], v)


def test_heads() -> None:
    assert isinstance(RecurrentQNetwork((5,), 3).head, DuelingHead)  # R2D2 is dueling by default
    assert isinstance(RecurrentQNetwork((5,), 3, dueling=False).head, QHead)
    assert RecurrentQNetwork((5,), 3, lstm_size=8).head.advantage.in_features == 8


def test_noisy_layers_after_the_lstm_and_in_the_torso_only() -> None:
    net = state_net(noisy=True).train()
    noisy = [name for name, m in net.named_modules() if isinstance(m, NoisyLinear)]
    assert noisy and all(name.startswith(("torso.", "head.")) for name in noisy)
    assert not any(isinstance(m, nn.Linear) for m in net.modules())
    assert isinstance(net.lstm, nn.LSTM)
    obs = torch.randn(3, 2, 5)
    gen = torch.Generator().manual_seed(1)
    q1, _ = net(obs)
    net.reset_noise(gen)
    q2, _ = net(obs)
    assert not torch.allclose(q1, q2)
    net.eval()  # the mean weights: noise no longer matters
    q3, _ = net(obs)
    net.reset_noise(gen)
    q4, _ = net(obs)
    torch.testing.assert_close(q3, q4)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"obs_shape": (2, 3)}, "obs_shape"),
        ({"obs_shape": (2, 20, 20)}, "obs_shape"),
        ({"num_actions": 0}, "num_actions"),
        ({"hidden": (0,)}, "hidden"),
        ({"lstm_size": 0}, "lstm_size"),
        ({"lstm_size": 2.5}, "lstm_size"),
        ({"lstm_size": True}, "lstm_size"),
    ],
)
def test_bad_arguments(kwargs, match) -> None:
    args = {"obs_shape": (5,), "num_actions": 3, **kwargs}
    with pytest.raises(ValueError, match=rf"{match}=.*allowed"):
        RecurrentQNetwork(args.pop("obs_shape"), args.pop("num_actions"), **args)


def test_bad_inputs() -> None:
    net = state_net()
    with pytest.raises(ValueError, match=r"obs has shape .*allowed: \(T, B, 5\)"):
        net(torch.randn(4, 5))
    with pytest.raises(ValueError, match=r"obs has shape .*allowed: \(B, 5\)"):
        net.step(torch.randn(2, 1, 5))
    with pytest.raises(ValueError, match=r"state.*allowed: two tensors \(2, 8\)"):
        net(torch.randn(4, 2, 5), (torch.zeros(2, 7), torch.zeros(2, 7)))
    with pytest.raises(ValueError, match=r"state.*allowed"):
        net(torch.randn(4, 2, 5), torch.zeros(2, 8))
    with pytest.raises(ValueError, match=r"reset has shape .*allowed: \(4, 2\)"):
        net(torch.randn(4, 2, 5), None, torch.zeros(4, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"batch=-1 is invalid"):
        net.initial_state(-1)

"""Q-network shapes, the dueling head, CNN vs MLP selection and input validation."""

from __future__ import annotations

import pytest
import torch

from apex_pong.agents import DuelingHead, NatureEncoder, QNetwork


@pytest.mark.parametrize("noisy", [False, True])
@pytest.mark.parametrize("dueling", [False, True])
def test_cnn_output_shape(noisy: bool, dueling: bool) -> None:
    net = QNetwork((4, 84, 84), 3, noisy=noisy, dueling=dueling)
    assert net.pixels
    assert isinstance(net.encoder, NatureEncoder) and net.encoder.out_features == 3136  # 64 x 7 x 7
    q = net(torch.randint(0, 256, (5, 4, 84, 84), dtype=torch.uint8))
    assert q.shape == (5, 3) and q.dtype == torch.float32


def test_cnn_parameter_count_matches_nature_dqn() -> None:
    # docs/reference.md, peer figures: the Nature DQN network has 1.69 M parameters (3 actions, plain head).
    n = sum(p.numel() for p in QNetwork((4, 84, 84), 3).parameters())
    assert 1.68e6 < n < 1.70e6


def test_cnn_scales_uint8_inside() -> None:
    net = QNetwork((4, 84, 84), 3).eval()
    x = torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8)
    assert torch.allclose(net(x), net(x.float()), atol=1e-6)


@pytest.mark.parametrize("hidden", [(256, 256), (32,), (16, 8, 4)])
def test_mlp_output_shape(hidden: tuple[int, ...]) -> None:
    net = QNetwork((6,), 3, hidden=hidden)
    assert not net.pixels
    linears = [m for m in net.torso.modules() if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in linears] == list(hidden)
    assert net(torch.randn(7, 6)).shape == (7, 3)


def test_dueling_head_advantage_mean_zero() -> None:
    torch.manual_seed(0)
    head = DuelingHead(10, 4, noisy=False, sigma_0=0.5)
    h = torch.randn(6, 10)
    q = head(h)
    v = head.value(h)
    # Q - V is A - mean(A): zero mean over actions.
    assert torch.allclose((q - v).mean(dim=1), torch.zeros(6), atol=1e-6)
    a = head.advantage(h)
    assert torch.allclose(q, v + a - a.mean(dim=1, keepdim=True))


def test_channels_last_same_output() -> None:
    net = QNetwork((4, 84, 84), 3).eval()
    x = torch.randint(0, 256, (3, 4, 84, 84), dtype=torch.uint8)
    y = net(x)
    net.to_channels_last()
    assert torch.allclose(net(x), y, atol=1e-5)


@pytest.mark.parametrize(
    ("obs_shape", "num_actions", "hidden"),
    [((4, 84), 3, (8,)), ((0,), 3, (8,)), ((6,), 0, (8,)), ((6,), 3, (0,)), ((4, 20, 20), 3, (8,))],
)
def test_bad_arguments(obs_shape: tuple, num_actions: int, hidden: tuple) -> None:
    with pytest.raises(ValueError, match="allowed"):
        QNetwork(obs_shape, num_actions, hidden=hidden)

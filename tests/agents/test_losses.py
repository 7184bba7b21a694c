"""The n-step double-Q loss against values computed by hand."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from apex_pong.agents import double_q_loss


class TableQ(nn.Module):
    """Q(s, .) read from a table: obs is the row index (a float), so values are set by hand."""

    def __init__(self, table: list[list[float]]) -> None:
        super().__init__()
        self.table = nn.Parameter(torch.tensor(table))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.table[obs.long()]


def huber(x: float) -> float:
    return 0.5 * x * x if abs(x) <= 1 else abs(x) - 0.5


def test_double_q_by_hand() -> None:
    # States 0 and 1 are current states, 2 and 3 next states.
    online = TableQ([[1.0, 2.0, 0.0], [0.5, 0.0, 0.2], [0.0, 3.0, 1.0], [4.0, 0.0, 1.0]])
    target = TableQ([[9.0, 9.0, 9.0], [9.0, 9.0, 9.0], [10.0, 0.5, 7.0], [2.0, 6.0, 1.0]])
    obs = torch.tensor([0.0, 1.0])
    next_obs = torch.tensor([2.0, 3.0])
    action = torch.tensor([1, 2])
    reward = torch.tensor([1.0, -0.5])
    discount = torch.tensor([0.9, 0.0])  # row 1 terminated: no bootstrap
    weights = torch.tensor([1.0, 0.5])
    out = double_q_loss(online, target, obs, action, reward, discount, next_obs, weights)
    # Row 0: online argmax at s'=2 is action 1 (3.0); target evaluates it: 0.5 (not its own max 10).
    y0 = 1.0 + 0.9 * 0.5
    d0 = y0 - 2.0  # Q_online(0, 1) = 2.0
    # Row 1: terminal, y = reward.
    d1 = -0.5 - 0.2
    assert out.td_abs.tolist() == pytest.approx([abs(d0), abs(d1)])
    assert out.loss.item() == pytest.approx((1.0 * huber(d0) + 0.5 * huber(d1)) / 2)
    assert float(out.q_mean) == pytest.approx((2.0 + 0.2) / 2)


def test_max_target_by_hand_when_double_q_is_off() -> None:
    online = TableQ([[1.0, 2.0, 0.0], [0.0, 3.0, 1.0]])
    target = TableQ([[9.0, 9.0, 9.0], [10.0, 0.5, 7.0]])
    obs, next_obs = torch.tensor([0.0]), torch.tensor([1.0])
    action, reward, discount = torch.tensor([1]), torch.tensor([1.0]), torch.tensor([0.9])
    double = double_q_loss(online, target, obs, action, reward, discount, next_obs)
    plain = double_q_loss(online, target, obs, action, reward, discount, next_obs, double=False)
    # Double Q: the target evaluates the online argmax (action 1): 0.5. Max target: 10.0.
    assert double.td_abs.tolist() == pytest.approx([abs(1.0 + 0.9 * 0.5 - 2.0)])
    assert plain.td_abs.tolist() == pytest.approx([abs(1.0 + 0.9 * 10.0 - 2.0)])
    assert plain.loss.item() == pytest.approx(huber(1.0 + 0.9 * 10.0 - 2.0))


def test_is_weights_scale_loss_and_huber_is_linear_for_large_errors() -> None:
    online = TableQ([[0.0, 0.0], [0.0, 0.0]])
    args = (
        torch.tensor([0.0]),
        torch.tensor([0]),
        torch.tensor([5.0]),
        torch.tensor([0.0]),
        torch.tensor([1.0]),
    )
    base = double_q_loss(online, online, *args, weights=torch.tensor([1.0]))
    scaled = double_q_loss(online, online, *args, weights=torch.tensor([0.25]))
    none = double_q_loss(online, online, *args)
    assert base.loss.item() == pytest.approx(4.5)  # |delta| = 5 > 1: 5 - 0.5
    assert scaled.loss.item() == pytest.approx(0.25 * 4.5)
    assert none.loss.item() == pytest.approx(4.5)


def test_gradient_flows_only_to_online_q_sa() -> None:
    online = TableQ([[1.0, 2.0], [0.0, 3.0]])
    target = TableQ([[0.0, 0.0], [0.0, 1.0]])
    obs, action, reward, discount, next_obs = (
        torch.tensor([0.0]),
        torch.tensor([0]),
        torch.tensor([0.5]),
        torch.tensor([1.0]),
        torch.tensor([1.0]),
    )
    out = double_q_loss(online, target, obs, action, reward, discount, next_obs)
    out.loss.backward()
    # y = 0.5 + target(1, argmax_a online(1, a) = 1) = 1.5; delta = 0.5; d huber / d Q(0, 0) = -delta.
    assert target.table.grad is None
    assert torch.allclose(online.table.grad, torch.tensor([[-0.5, 0.0], [0.0, 0.0]]))

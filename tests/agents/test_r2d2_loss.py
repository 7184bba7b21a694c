"""The R2D2 loss against values computed by hand: n-step double-Q targets through h, masks, terminal
and truncated ends, burn-in without gradient, IS weights, and the max/mean priority mix."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from apex_pong.agents.r2d2_loss import (
    DEFAULT_PRIORITY_ETA,
    r2d2_loss,
    r2d2_td,
    sequence_priorities,
    sequence_tensors,
)
from apex_pong.agents.recurrent import RecurrentQNetwork
from apex_pong.replay import PrioritizedReplay, SequenceStorage, concat_batches
from apex_pong.replay.sequence import SequenceAdder

EPS = 1e-3


def h(x: float) -> float:
    return math.copysign(math.sqrt(abs(x) + 1.0) - 1.0, x) + EPS * x


def h_inv(x: float) -> float:
    root = (math.sqrt(1.0 + 4.0 * EPS * (abs(x) + 1.0 + EPS)) - 1.0) / (2.0 * EPS)
    return math.copysign(root * root - 1.0, x)


class TableQ(nn.Module):
    """A recurrent-network stand-in: Q(obs, .) read from a table (obs is the row index), the state
    passed through untouched, and every call recorded."""

    def __init__(self, table: list[list[float]]) -> None:
        super().__init__()
        self.table = nn.Parameter(torch.tensor(table))
        self.calls: list[tuple[int, bool]] = []

    def forward(self, obs, state=None, reset=None):
        self.calls.append((int(obs.shape[0]), torch.is_grad_enabled()))
        return self.table[obs.long()], state


def make_batch(obs, action, reward, mask=None, terminated=None, episode_start=None, weights=None):
    """Time-major tensors of one or more sequences: obs (L+1, B), the others (L, B)."""
    obs = torch.tensor(obs, dtype=torch.float32)
    action = torch.tensor(action)
    reward = torch.tensor(reward, dtype=torch.float32)
    shape = action.shape
    b = {
        "obs": obs,
        "action": action,
        "reward": reward,
        "mask": torch.ones(shape, dtype=torch.bool) if mask is None else torch.tensor(mask),
        "terminated": torch.tensor(terminated) if terminated is not None else torch.zeros(shape, dtype=bool),
        "episode_start": torch.zeros(shape, dtype=bool)
        if episode_start is None
        else torch.tensor(episode_start),
        "state_h": torch.zeros(shape[1], 1),
        "state_c": torch.zeros(shape[1], 1),
    }
    if weights is not None:
        b["weights"] = torch.tensor(weights)
    return b


# Q tables: rows are observations 0..3.
ONLINE = [[1.0, 2.0, 0.0], [0.0, 3.0, 1.0], [4.0, 0.0, 1.0], [0.5, 0.5, 2.0]]
TARGET = [[9.0, 9.0, 9.0], [10.0, 0.5, 7.0], [2.0, 6.0, 1.0], [1.0, 1.0, 1.0]]
G = 0.5


def test_eta_default_is_the_papers() -> None:
    assert DEFAULT_PRIORITY_ETA == 0.9


def test_two_steps_one_step_targets_by_hand() -> None:
    online, target = TableQ(ONLINE), TableQ(TARGET)
    # one sequence: obs 0, 1, then the bootstrap obs 2; actions 1, 2; rewards 1, -2
    batch = make_batch([[0], [1], [2]], [[1], [2]], [[1.0], [-2.0]])
    out = r2d2_loss(online, target, batch, burn_in=0, n=1, gamma=G)
    # t = 0: online argmax at obs 1 is action 1 (3.0); the target evaluates it: 0.5 (not its max 10)
    y0 = h(1.0 + G * h_inv(0.5))
    d0 = y0 - 2.0  # Q_online(0, 1)
    # t = 1: online argmax at obs 2 is action 0 (4.0); target: 2.0
    y1 = h(-2.0 + G * h_inv(2.0))
    d1 = y1 - 1.0  # Q_online(1, 2)
    assert out.td_abs[:, 0].tolist() == pytest.approx([abs(d0), abs(d1)], rel=1e-5)
    assert out.loss.item() == pytest.approx((0.5 * d0**2 + 0.5 * d1**2) / 2, rel=1e-5)
    p = 0.9 * max(abs(d0), abs(d1)) + 0.1 * (abs(d0) + abs(d1)) / 2
    assert out.priorities.tolist() == pytest.approx([p], rel=1e-5)
    assert out.q_mean.item() == pytest.approx((2.0 + 1.0) / 2)


def test_n_step_returns_truncate_at_the_sequence_end_and_bootstrap_there() -> None:
    online, target = TableQ(ONLINE), TableQ(TARGET)
    batch = make_batch([[0], [1], [2]], [[1], [2]], [[1.0], [-2.0]])
    delta, q_sa, mask = r2d2_td(online, target, batch, burn_in=0, n=2, gamma=G)
    v2 = h_inv(2.0)  # Q_target(2, argmax Q_online(2)) = Q_target(2, 0)
    y0 = h(1.0 + G * -2.0 + G**2 * v2)  # two steps, then the bootstrap obs
    y1 = h(-2.0 + G * v2)  # one step left in the sequence: bootstraps after it with gamma^1
    assert delta[:, 0].tolist() == pytest.approx([y0 - 2.0, y1 - 1.0], rel=1e-5)
    assert mask.all() and q_sa[:, 0].tolist() == [2.0, 1.0]


def test_terminal_stops_the_return_and_the_bootstrap() -> None:
    online, target = TableQ(ONLINE), TableQ(TARGET)
    batch = make_batch([[0], [1], [2]], [[1], [2]], [[1.0], [-2.0]], terminated=[[False], [True]])
    d_n2, _, _ = r2d2_td(online, target, batch, burn_in=0, n=2, gamma=G)
    assert d_n2[:, 0].tolist() == pytest.approx([h(1.0 + G * -2.0) - 2.0, h(-2.0) - 1.0], rel=1e-5)
    d_n1, _, _ = r2d2_td(online, target, batch, burn_in=0, n=1, gamma=G)
    # n = 1: step 0 still bootstraps from obs 1 (the episode goes on there)
    assert d_n1[:, 0].tolist() == pytest.approx([h(1.0 + G * h_inv(0.5)) - 2.0, h(-2.0) - 1.0], rel=1e-5)


def test_truncated_tail_bootstraps_from_the_obs_after_its_last_valid_step() -> None:
    # A tail of 1 valid step: obs 0, then its final obs 3, then padding (obs 0, action 0, reward 99).
    online, target = TableQ(ONLINE), TableQ(TARGET)
    batch = make_batch([[0], [3], [0]], [[1], [0]], [[1.0], [99.0]], mask=[[True], [False]])
    out = r2d2_loss(online, target, batch, burn_in=0, n=3, gamma=G)
    v3 = h_inv(1.0)  # argmax Q_online(3) = 2; Q_target(3, 2) = 1
    d0 = h(1.0 + G * v3) - 2.0
    assert out.td_abs[:, 0].tolist() == pytest.approx([abs(d0), 0.0], rel=1e-5)
    assert out.priorities.tolist() == pytest.approx([abs(d0)], rel=1e-5)  # max = mean over 1 step
    # padded steps count as zero, the sum over the unroll is divided by its length (2)
    assert out.loss.item() == pytest.approx(0.5 * d0**2 / 2, rel=1e-5)
    assert out.q_mean.item() == pytest.approx(2.0)
    # whatever the padding holds
    junk = make_batch([[0], [3], [2]], [[1], [1]], [[1.0], [-7.0]], mask=[[True], [False]])
    again = r2d2_loss(online, target, junk, burn_in=0, n=3, gamma=G)
    assert again.loss.item() == pytest.approx(out.loss.item())
    assert again.priorities.tolist() == pytest.approx(out.priorities.tolist())


def test_burn_in_runs_both_nets_without_gradient_and_trains_only_the_unroll() -> None:
    online, target = TableQ(ONLINE), TableQ(TARGET)
    # burn-in 1: step 0 (obs 3) only rebuilds the state; the unroll is steps 1, 2 (obs 0, 1; bootstrap 2)
    batch = make_batch([[3], [0], [1], [2]], [[0], [1], [2]], [[50.0], [1.0], [-2.0]])
    out = r2d2_loss(online, target, batch, burn_in=1, n=1, gamma=G)
    plain = r2d2_loss(
        online, target, make_batch([[0], [1], [2]], [[1], [2]], [[1.0], [-2.0]]), burn_in=0, n=1, gamma=G
    )
    assert out.loss.item() == pytest.approx(plain.loss.item())
    assert out.td_abs.shape == (2, 1)
    assert (1, False) in online.calls and (1, False) in target.calls  # the burn-in, no grad
    assert (3, True) in online.calls and (3, False) in target.calls  # the unroll + bootstrap obs
    out.loss.backward()
    assert target.table.grad is None
    grad = online.table.grad
    # only Q_online(s_t, a_t) of the unroll steps: (obs 0, action 1) and (obs 1, action 2)
    nonzero = {tuple(ix) for ix in torch.nonzero(grad).tolist()}
    assert nonzero == {(0, 1), (1, 2)}


def small_net(seed: int = 0) -> RecurrentQNetwork:
    torch.manual_seed(seed)
    return RecurrentQNetwork((3,), 2, hidden=(8,), lstm_size=4)


def random_batch(length: int, b: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "obs": torch.randn(length + 1, b, 3, generator=g),
        "action": torch.randint(0, 2, (length, b), generator=g),
        "reward": torch.randn(length, b, generator=g),
        "mask": torch.ones(length, b, dtype=torch.bool),
        "terminated": torch.zeros(length, b, dtype=torch.bool),
        "episode_start": torch.zeros(length, b, dtype=torch.bool),
        "state_h": torch.randn(b, 4, generator=g),
        "state_c": torch.randn(b, 4, generator=g),
    }


def test_burn_in_gives_no_gradient_to_burn_in_steps_or_the_stored_state() -> None:
    online, target = small_net(0), small_net(1)
    batch = random_batch(6, 3)
    batch["obs"].requires_grad_(True)
    batch["state_h"].requires_grad_(True)
    out = r2d2_loss(online, target, batch, burn_in=3, n=2, gamma=0.9)
    out.loss.backward()
    g = batch["obs"].grad
    assert g[:3].abs().sum() == 0  # burn-in observations
    assert g[3:6].abs().sum() > 0  # the unroll's
    assert batch["state_h"].grad is None or batch["state_h"].grad.abs().sum() == 0
    assert all(p.grad is None for p in target.parameters())


def test_burn_in_is_the_state_it_produces() -> None:
    # One network as online and target: burn-in 2 from the stored state equals no burn-in from the
    # state the network reaches over those 2 steps; the burn-in's rewards and actions do not matter.
    net = small_net(0)
    batch = random_batch(5, 2)
    out = r2d2_loss(net, net, batch, burn_in=2, n=3, gamma=0.9)
    with torch.no_grad():
        _, (hh, cc) = net(batch["obs"][:2], (batch["state_h"], batch["state_c"]))
    tail = {k: (v[2:] if k not in ("state_h", "state_c") else v) for k, v in batch.items()}
    tail["state_h"], tail["state_c"] = hh, cc
    ref = r2d2_loss(net, net, tail, burn_in=0, n=3, gamma=0.9)
    assert out.loss.item() == pytest.approx(ref.loss.item(), rel=1e-5)
    torch.testing.assert_close(out.priorities, ref.priorities, rtol=1e-5, atol=1e-6)
    changed = dict(batch)
    changed["reward"] = batch["reward"].clone()
    changed["reward"][:2] = 100.0
    changed["action"] = batch["action"].clone()
    changed["action"][:2] = 1 - batch["action"][:2]
    again = r2d2_loss(net, net, changed, burn_in=2, n=3, gamma=0.9)
    assert again.loss.item() == pytest.approx(out.loss.item(), rel=1e-6)
    # the burn-in's observations do matter (through the state)
    moved = dict(batch)
    moved["obs"] = batch["obs"].clone()
    moved["obs"][:2] += 1.0
    assert r2d2_loss(net, net, moved, burn_in=2, n=3, gamma=0.9).loss.item() != pytest.approx(out.loss.item())


def test_an_episode_start_in_the_sequence_resets_the_state() -> None:
    # A front-padded sequence: the burn-in is padding, the unroll starts the episode from zeros,
    # so neither the padding's observations nor the stored state change anything.
    net = small_net(0)
    batch = random_batch(5, 2)
    batch["mask"][:2] = False
    batch["episode_start"][2] = True
    out = r2d2_loss(net, net, batch, burn_in=2, n=2, gamma=0.9)
    other = dict(batch)
    other["obs"] = batch["obs"].clone()
    other["obs"][:2] = 7.0
    other["state_h"] = batch["state_h"] + 3.0
    again = r2d2_loss(net, net, other, burn_in=2, n=2, gamma=0.9)
    assert again.loss.item() == pytest.approx(out.loss.item(), rel=1e-6)


def test_importance_weights_scale_each_sequence() -> None:
    online, target = TableQ(ONLINE), TableQ(TARGET)
    obs, act, rew = [[0, 1], [1, 2], [2, 3]], [[1, 0], [2, 1]], [[1.0, 0.0], [-2.0, 3.0]]

    def column(rows: list, i: int) -> list:
        return [[row[i]] for row in rows]

    each = [
        r2d2_loss(
            online,
            target,
            make_batch(column(obs, i), column(act, i), column(rew, i)),
            burn_in=0,
            n=1,
            gamma=G,
        )
        for i in range(2)
    ]
    each = [e.loss.item() for e in each]
    batch = make_batch(obs, act, rew, weights=[1.0, 0.25])
    weighted = r2d2_loss(online, target, batch, burn_in=0, n=1, gamma=G)
    assert weighted.loss.item() == pytest.approx((each[0] + 0.25 * each[1]) / 2, rel=1e-5)
    none = r2d2_loss(online, target, make_batch(obs, act, rew), burn_in=0, n=1, gamma=G)
    assert none.loss.item() == pytest.approx((each[0] + each[1]) / 2, rel=1e-5)
    assert none.priorities.shape == (2,)


def test_huber_option() -> None:
    online = TableQ([[0.0, 0.0], [0.0, 0.0]])
    batch = make_batch([[0], [1]], [[0]], [[40.0]], terminated=[[True]])
    d = h(40.0)  # 5.4, well above 1
    sq = r2d2_loss(online, online, batch, burn_in=0, n=1, gamma=G)
    hub = r2d2_loss(online, online, batch, burn_in=0, n=1, gamma=G, huber_delta=1.0)
    assert sq.loss.item() == pytest.approx(0.5 * d * d, rel=1e-5)
    assert hub.loss.item() == pytest.approx(d - 0.5, rel=1e-5)


def test_priority_mix_by_hand() -> None:
    td = torch.tensor([[1.0, 0.5, 9.0], [3.0, 0.5, 9.0], [0.0, 2.0, 9.0], [2.0, 0.0, 9.0]])
    t_, f_ = True, False
    mask = torch.tensor([[t_, t_, f_], [t_, t_, f_], [t_, f_, f_], [t_, f_, f_]])
    p = sequence_priorities(td, mask)
    assert p.tolist() == pytest.approx([0.9 * 3.0 + 0.1 * 1.5, 0.9 * 0.5 + 0.1 * 0.5, 0.0])
    assert sequence_priorities(td, mask, eta=0.0).tolist() == pytest.approx([1.5, 0.5, 0.0])
    assert sequence_priorities(td, mask, eta=1.0).tolist() == pytest.approx([3.0, 0.5, 0.0])


def test_from_the_adder_through_the_network() -> None:
    adder = SequenceAdder(2, burn_in=2, unroll=3, period=2)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(2, 3)).astype(np.float32)
    adder.reset(obs)
    net, tgt = small_net(0), small_net(1)
    state = net.initial_state(2)
    batches = []
    for t in range(12):
        with torch.no_grad():
            q, new_state = net.step(torch.from_numpy(obs), state)
        actions = q.argmax(1).numpy()
        obs = rng.normal(size=(2, 3)).astype(np.float32)
        term = np.array([t == 7, False])
        numpy_state = [s.numpy() for s in state]
        b = adder.add(actions, rng.normal(size=2), term, [False, False], obs, obs, state=numpy_state)
        state = tuple(torch.where(torch.from_numpy(term)[:, None], 0.0, s) for s in new_state)
        if b is not None:
            batches.append(b)
    batch = concat_batches(batches)
    m = batch["action"].shape[0]
    batch["weights"] = np.linspace(0.5, 1.0, m).astype(np.float32)
    t = sequence_tensors(batch)
    assert t["obs"].shape == (6, m, 3) and t["action"].shape == (5, m) and t["weights"].shape == (m,)
    out = r2d2_loss(net, tgt, t, burn_in=2, n=2, gamma=0.99)
    out.loss.backward()
    assert out.priorities.shape == (m,) and torch.isfinite(out.priorities).all()
    assert all(p.grad is not None for p in net.parameters())


def test_pixel_sequences_to_tensors() -> None:
    frames = np.arange(2 * 6 * 2 * 3, dtype=np.uint8).reshape(2, 6, 2, 3)  # M=2, L+S=6 (L=4, S=2)
    batch = {
        "obs_frames": frames,
        "action": np.zeros((2, 4), dtype=np.int64),
        "reward": np.zeros((2, 4), dtype=np.float32),
        "terminated": np.zeros((2, 4), dtype=bool),
        "mask": np.ones((2, 4), dtype=bool),
        "episode_start": np.zeros((2, 4), dtype=bool),
        "state_h": np.zeros((2, 3), dtype=np.float32),
        "state_c": np.zeros((2, 3), dtype=np.float32),
    }
    t = sequence_tensors(batch, frame_stack=2)
    assert t["obs"].shape == (5, 2, 2, 2, 3) and t["obs"].dtype == torch.uint8
    for j in range(5):
        for m in range(2):
            assert torch.equal(t["obs"][j, m], torch.from_numpy(frames[m, j : j + 2]))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"burn_in": -1}, "burn_in=-1"),
        ({"burn_in": 2}, "burn_in=2"),  # no unroll left of a 2-step sequence
        ({"n": 0}, "n=0"),
        ({"gamma": 1.5}, "gamma=1.5"),
        ({"eta": -0.1}, "eta=-0.1"),
        ({"huber_delta": 0.0}, "huber_delta=0.0"),
    ],
)
def test_bad_arguments(kwargs, match) -> None:
    online = TableQ(ONLINE)
    batch = make_batch([[0], [1], [2]], [[1], [2]], [[1.0], [-2.0]])
    args = {"burn_in": 0, "n": 1, "gamma": G, **kwargs}
    with pytest.raises(ValueError, match=rf"{match}.*allowed"):
        r2d2_loss(online, online, batch, **args)


def test_bad_batches() -> None:
    online = TableQ(ONLINE)
    batch = make_batch([[0], [1], [2]], [[1], [2]], [[1.0], [-2.0]])
    del batch["mask"]
    with pytest.raises(ValueError, match=r"batch lacks 'mask'.*allowed"):
        r2d2_loss(online, online, batch, burn_in=0, n=1, gamma=G)
    batch = make_batch([[0], [1]], [[1], [2]], [[1.0], [-2.0]])
    with pytest.raises(ValueError, match=r"obs has 2 steps.*allowed: 3"):
        r2d2_loss(online, online, batch, burn_in=0, n=1, gamma=G)
    with pytest.raises(ValueError, match=r"sequence batch lacks 'obs'.*allowed"):
        sequence_tensors({"action": np.zeros((1, 2))})


def test_one_update_through_the_prioritized_replay() -> None:
    """Adder -> PrioritizedReplay of SequenceStorage -> sample -> loss -> new priorities back."""
    adder = SequenceAdder(2, burn_in=2, unroll=3, period=2)
    net, tgt = small_net(0), small_net(1)
    replay = PrioritizedReplay(
        SequenceStorage(16, adder.sequence_length, (3,), net.lstm_size), alpha=0.9, seed=0
    )
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(2, 3)).astype(np.float32)
    adder.reset(obs)
    state = net.initial_state(2)
    for t in range(20):
        with torch.no_grad():
            _, new_state = net.step(torch.from_numpy(obs), state)
        obs = rng.normal(size=(2, 3)).astype(np.float32)
        term = np.array([t == 9, False])
        b = adder.add(rng.integers(0, 2, 2), rng.normal(size=2), term, [False, False], obs, obs, state=state)
        state = tuple(torch.where(torch.from_numpy(term)[:, None], 0.0, s) for s in new_state)
        if b is not None:
            replay.add(b)
    sample = replay.sample(4)
    out = r2d2_loss(net, tgt, sequence_tensors(sample), burn_in=adder.burn_in, n=2, gamma=0.99)
    out.loss.backward()
    assert replay.update_priorities(sample["indices"], out.priorities.numpy()) == 4

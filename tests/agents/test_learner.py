"""DQNLearnerCore: learning on a fixed batch, target sync, checkpoints, weights, validation."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from agents_batches import make_batch

from apex_pong.agents import DQNLearnerCore, Policy, batch_tensors, double_q_loss

STATE = (6,)
PIXELS = (4, 84, 84)


def small_learner(**kw) -> DQNLearnerCore:
    args = {"hidden": (32, 32), "device": "cpu", "seed": 0, "lr": 1e-3}
    args.update(kw)
    return DQNLearnerCore(STATE, 3, **args)


@pytest.mark.parametrize("noisy", [False, True])
@pytest.mark.parametrize("dueling", [False, True])
def test_update_reduces_loss_on_fixed_batch(noisy: bool, dueling: bool) -> None:
    learner = small_learner(noisy=noisy, dueling=dueling, target_update_interval=10_000, lr=3e-3)
    batch = make_batch(STATE, 64)
    first = learner.update(batch)
    losses = [learner.update(batch)["loss"] for _ in range(150)]
    assert np.mean(losses[-10:]) < 0.5 * first["loss"]
    assert learner.num_updates == 151
    assert first["priorities"].dtype == np.float32 and first["priorities"].shape == (64,)
    for key in ("loss", "q_mean", "grad_norm"):
        assert isinstance(first[key], float)


def test_pixel_update_fp32_and_bf16() -> None:
    batch = make_batch(PIXELS, 4)
    for precision in ("fp32", "bf16"):
        learner = DQNLearnerCore(PIXELS, 3, dueling=True, device="cpu", precision=precision, seed=1)
        out = learner.update(batch)
        assert np.isfinite(out["loss"]) and out["priorities"].shape == (4,)
        # Master weights stay fp32 under bf16 autocast.
        assert all(p.dtype == torch.float32 for p in learner.online.parameters())


def test_target_sync_every_interval() -> None:
    learner = small_learner(target_update_interval=3)
    batch = make_batch(STATE, 16)

    def same() -> bool:
        return all(
            torch.equal(a, b) for a, b in zip(learner.online.parameters(), learner.target.parameters())
        )

    assert same()
    for i in range(1, 8):
        learner.update(batch)
        assert same() == (i % 3 == 0), f"after update {i}"


def test_grad_clip_matches_torch_clip_grad_norm() -> None:
    batch = make_batch(STATE, 16)
    batch["reward"] *= 100
    learner = small_learner(grad_clip=1e-3)
    reference = small_learner(grad_clip=1e-3)
    t = batch_tensors(batch)
    out = double_q_loss(
        reference.online,
        reference.target,
        t["obs"],
        t["action"],
        t["reward"],
        t["discount"],
        t["next_obs"],
        t["weights"],
    )
    out.loss.backward()
    expected_norm = torch.nn.utils.clip_grad_norm_(reference.online.parameters(), 1e-3)
    clipped = [p.grad.clone() for p in reference.online.parameters()]
    # Stop right after clipping: compare grads, not the Adam step.
    learner.optimizer.step = lambda: None
    got = learner.update(batch)
    assert got["grad_norm"] == pytest.approx(float(expected_norm), rel=1e-5)
    assert got["grad_norm"] > 1e-3
    for p, c in zip(learner.online.parameters(), clipped):
        assert torch.allclose(p.grad, c, rtol=1e-5, atol=1e-9)


def test_state_dict_round_trip_weights_only() -> None:
    batch = make_batch(STATE, 32)
    a = small_learner(noisy=True, dueling=True, target_update_interval=4)
    for _ in range(6):
        a.update(batch)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    b = small_learner(noisy=True, dueling=True, target_update_interval=4, seed=123)
    b.load_state_dict(state)
    assert b.num_updates == 6
    obs = torch.from_numpy(batch["obs"])
    for net_a, net_b in ((a.online, b.online), (a.target, b.target)):
        net_a.eval(), net_b.eval()
        assert torch.equal(net_a(obs), net_b(obs))
        net_a.train(), net_b.train()
    opt_a, opt_b = a.optimizer.state_dict(), b.optimizer.state_dict()
    assert opt_a["param_groups"] == opt_b["param_groups"]
    for i, s in opt_a["state"].items():
        for k, v in s.items():
            assert torch.equal(v, opt_b["state"][i][k]), (i, k)
    # Identical noise from here on gives identical updates (state fully restored).
    gen = torch.Generator().manual_seed(7)
    a._gen, b._gen = gen, torch.Generator().manual_seed(7)
    assert a.update(batch)["loss"] == b.update(batch)["loss"]


def test_load_state_dict_rejects_other_network() -> None:
    state = small_learner().state_dict()
    with pytest.raises(ValueError, match="hidden"):
        small_learner(hidden=(16,)).load_state_dict(state)
    with pytest.raises(ValueError, match="format"):
        small_learner().load_state_dict({"format": 99})


def test_network_from_state_dict() -> None:
    learner = small_learner(dueling=True)
    net = DQNLearnerCore.network_from_state_dict(learner.state_dict())
    obs = torch.randn(4, 6)
    assert torch.equal(net(obs), learner.online(obs))


def test_get_weights_to_policy_gives_same_greedy_actions() -> None:
    learner = DQNLearnerCore(PIXELS, 3, dueling=True, device="cpu", seed=0)
    learner.update(make_batch(PIXELS, 4))
    weights = learner.get_weights()
    assert all(isinstance(v, np.ndarray) and v.flags.c_contiguous for v in weights.values())
    assert learner.get_weights() is weights  # cached per version
    policy = Policy(**learner.policy_kwargs(), seed=0)
    policy.set_weights(weights, learner.weights_version)
    assert policy.version == 1
    obs = make_batch(PIXELS, 8, seed=3)["obs"]
    with torch.no_grad():
        expected = learner.online(torch.from_numpy(obs)).argmax(1).numpy()
    assert np.array_equal(policy.act(obs, 0.0), expected)


def test_weights_round_trip_through_msgpack_like_bytes() -> None:
    learner = small_learner(noisy=True)
    weights = learner.get_weights()
    decoded = {k: np.frombuffer(v.tobytes(), dtype=v.dtype).reshape(v.shape) for k, v in weights.items()}
    policy = Policy(**learner.policy_kwargs())
    policy.set_weights(decoded, 5)
    for k, v in policy.get_weights().items():
        assert np.array_equal(v, weights[k])


def test_initial_priorities_equal_learner_td() -> None:
    learner = small_learner(dueling=True)  # target == online at init
    batch = make_batch(STATE, 32)
    policy = Policy(**learner.policy_kwargs())
    policy.set_weights(learner.get_weights(), learner.weights_version)
    expected = policy.initial_priorities(batch)
    got = learner.update(batch)["priorities"]
    assert expected.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)


def test_bf16_weights_are_plain_contiguous_for_policy() -> None:
    learner = DQNLearnerCore(PIXELS, 3, device="cpu", precision="bf16", seed=0)
    policy = Policy(**learner.policy_kwargs())
    policy.set_weights(learner.get_weights(), 0)
    obs = make_batch(PIXELS, 2)["obs"]
    learner.online.eval()
    with torch.no_grad():
        expected = learner.online(torch.from_numpy(obs))
    assert torch.allclose(torch.from_numpy(policy.greedy_q(obs)), expected, atol=1e-5)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"lr": 0.0},
        {"adam_eps": -1.0},
        {"grad_clip": 0.0},
        {"target_update_interval": 0},
        {"precision": "fp16"},
        {"device": "tpu"},
    ],
)
def test_bad_arguments(kwargs: dict) -> None:
    with pytest.raises(ValueError, match="allowed"):
        small_learner(**kwargs)


def test_auto_device_resolves() -> None:
    assert small_learner(device="auto").device.type in ("cpu", "cuda")


def test_pixel_update_scales_each_observation_batch_once_and_learns_as_the_plain_loss() -> None:
    """The CNN learner (channels-last on a CPU) scales obs and next_obs once each for its three
    forwards, and its loss and priorities are those of double_q_loss on the networks' own
    forward (the NCHW layout), before the step."""
    import copy

    from apex_pong.agents.networks import QNetwork

    batch = make_batch(PIXELS, 8)
    learner = DQNLearnerCore(PIXELS, 3, dueling=True, seed=0, device="cpu")
    assert learner.online.channels_last
    online = copy.deepcopy(learner.online).to_channels_first()
    target = copy.deepcopy(learner.target).to_channels_first()
    t = batch_tensors(batch)
    expected = double_q_loss(
        online, target, t["obs"], t["action"], t["reward"], t["discount"], t["next_obs"], weights=t["weights"]
    )
    calls = []
    scale = QNetwork.scale

    def counting(self, obs):
        calls.append(obs.dtype)
        return scale(self, obs)

    QNetwork.scale = counting  # restored below; a monkeypatch fixture would do the same
    try:
        out = learner.update(batch)
    finally:
        QNetwork.scale = scale
    assert calls == [torch.uint8, torch.uint8]
    assert out["loss"] == pytest.approx(float(expected.loss), rel=1e-4)
    np.testing.assert_allclose(out["priorities"], expected.td_abs.numpy(), rtol=1e-4, atol=1e-5)

"""The hand-written MLP update equals the autograd update: losses, priorities, parameters, Adam."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from apex_pong.agents import DQNLearnerCore
from apex_pong.agents.fused_mlp import FusedMLPUpdate
from apex_pong.agents.networks import QNetwork


def _batch(rng, n=32, dim=6, weights=True):
    batch = {
        "obs": rng.standard_normal((n, dim)).astype(np.float32),
        "next_obs": rng.standard_normal((n, dim)).astype(np.float32),
        "action": rng.integers(0, 3, n),
        "reward": (3 * rng.standard_normal(n)).astype(np.float32),  # |TD| on both sides of 1
        "discount": np.where(rng.random(n) < 0.2, 0.0, 0.97).astype(np.float32),
    }
    if weights:
        batch["weights"] = rng.uniform(0.2, 1.0, n).astype(np.float32)
    return batch


def _train_both(fused, plain, rng, updates):
    """The same batches through both learners."""
    for _ in range(updates):
        batch = _batch(rng)
        fused.update(batch)
        plain.update(batch)


def _pair(**kw):
    common = dict(hidden=(32, 16), device="cpu", seed=3, lr=1e-3, target_update_interval=4, **kw)
    fused = DQNLearnerCore((6,), 3, fused_mlp=True, **common)
    plain = DQNLearnerCore((6,), 3, fused_mlp=False, **common)
    assert fused._fused is not None and plain._fused is None
    return fused, plain


@pytest.mark.parametrize("noisy", [False, True])
@pytest.mark.parametrize("dueling", [True, False])
@pytest.mark.parametrize("double_q", [True, False])
@pytest.mark.parametrize("weights", [True, False])
def test_ten_updates_match_autograd(noisy, dueling, double_q, weights):
    # Noisy nets: both learners draw the same noise (same seed), resampled before every batch.
    fused, plain = _pair(noisy=noisy, dueling=dueling, double_q=double_q, grad_clip=0.1)  # clipping active
    rng = np.random.default_rng(0)
    norms = []
    for _ in range(10):  # crosses two target syncs
        batch = _batch(rng, weights=weights)
        a, b = fused.update(batch), plain.update(batch)
        np.testing.assert_allclose(a["priorities"], b["priorities"], rtol=1e-4, atol=1e-5)
        for key in ("loss", "q_mean", "grad_norm"):
            assert a[key] == pytest.approx(b[key], rel=1e-4, abs=1e-6), key
        norms.append(a["grad_norm"])
    assert max(norms) > 0.1  # the clip did act
    for (name, p), q in zip(fused.online.named_parameters(), plain.online.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-6, msg=name)
    for p, q in zip(fused.target.parameters(), plain.target.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-6)
    sa, sb = fused.optimizer.state_dict()["state"], plain.optimizer.state_dict()["state"]
    for i in sa:
        assert float(sa[i]["step"]) == float(sb[i]["step"]) == 10
        torch.testing.assert_close(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"], rtol=1e-3, atol=1e-9)


@pytest.mark.parametrize("noisy", [False, True])
def test_checkpoint_round_trip_keeps_training_identically(noisy):
    fused, plain = _pair(dueling=True, noisy=noisy)
    rng = np.random.default_rng(1)
    _train_both(fused, plain, rng, 3)
    resumed = DQNLearnerCore(
        (6,), 3, hidden=(32, 16), device="cpu", seed=3, lr=1e-3, dueling=True, noisy=noisy
    )
    resumed.load_state_dict(fused.state_dict())  # new Adam state tensors: the fast path must follow
    if noisy:  # the same noise stream as the learner that did not stop
        resumed._gen.set_state(plain._gen.get_state())
    batch = _batch(rng)
    a, b = resumed.update(batch), plain.update(batch)
    np.testing.assert_allclose(a["priorities"], b["priorities"], rtol=1e-4, atol=1e-5)
    for p, q in zip(resumed.online.parameters(), plain.online.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-6)


def test_only_fp32_mlps_take_the_fast_path():
    assert FusedMLPUpdate.supports(QNetwork((6,), 3, hidden=(8,)))
    assert FusedMLPUpdate.supports(QNetwork((6,), 3, hidden=(8,), noisy=True, dueling=True))
    assert not FusedMLPUpdate.supports(QNetwork((4, 84, 84), 3))
    bf16 = DQNLearnerCore((6,), 3, hidden=(8,), device="cpu", precision="bf16")
    noisy = DQNLearnerCore((6,), 3, hidden=(8,), device="cpu", noisy=True)
    assert bf16._fused is None and noisy._fused is not None
    cnn = QNetwork((4, 84, 84), 3)
    with pytest.raises(ValueError, match="MLP QNetwork"):
        FusedMLPUpdate(cnn, cnn, None, 10.0, 1.0, True)


def test_fallback_to_the_optimizer_gives_the_same_update():
    fused, plain = _pair(dueling=False)
    fused._fused._kernel = None  # as on a torch without the fused kernel
    rng = np.random.default_rng(2)
    _train_both(fused, plain, rng, 4)
    for p, q in zip(fused.online.parameters(), plain.online.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("noisy", [False, True])
@pytest.mark.parametrize("dueling", [True, False])
def test_plain_forward_equals_the_module(dueling, noisy):
    from apex_pong.agents import Policy
    from apex_pong.agents.fused_mlp import plain_mlp_q

    net = QNetwork((6,), 3, hidden=(16, 8), dueling=dueling, noisy=noisy)
    x = torch.randn(40, 6)
    for mode in (True, False):  # noisy: the current noise in train mode, the means in eval mode
        net.train(mode)
        torch.testing.assert_close(plain_mlp_q(net, x), net(x), rtol=0, atol=0)  # same ops, same order
    net.train()
    policy = Policy.sharing(net, seed=0)
    q = policy.greedy_q(x.numpy())  # noisy: resamples the noise, which stays in the net after
    np.testing.assert_array_equal(q, net(x).detach().numpy())


def _storages(net):
    return {p.untyped_storage().data_ptr() for p in net.parameters()}


@pytest.mark.parametrize("noisy", [False, True])
def test_parameters_grads_and_adam_state_live_in_one_buffer_each(noisy):
    """The layout that makes one op per network of the weight build, the sigma gradients, the
    norm, the clip and Adam (see _FlatMLP)."""
    fused, _ = _pair(dueling=True, noisy=noisy)
    rng = np.random.default_rng(4)
    for _ in range(3):
        fused.update(_batch(rng))
    for net in (fused.online, fused.target):
        assert len(_storages(net)) == 1
    assert len({p.grad.untyped_storage().data_ptr() for p in fused.online.parameters()}) == 1
    state = fused.optimizer.state
    for key in ("exp_avg", "exp_avg_sq"):
        assert len({state[p][key].untyped_storage().data_ptr() for p in fused.online.parameters()}) == 1
    if noisy:  # the built weights are mu + sigma * (eps_out eps_in^T), with the current noise
        from apex_pong.agents.fused_mlp import _flat_of

        layers, head = _flat_of(fused.online).weights()
        for m, used in zip(
            [*fused.online.torso.layers[0::2], fused.online.head.value, fused.online.head.advantage],
            [*layers, *head],
        ):
            expected = torch.addcmul(m.weight_mu, m.weight_sigma, torch.outer(m.eps_out, m.eps_in))
            torch.testing.assert_close(used.w, expected, rtol=0, atol=0)
            bias = torch.addcmul(m.bias_mu, m.bias_sigma, m.eps_out)
            torch.testing.assert_close(used.b, bias, rtol=0, atol=0)


@pytest.mark.parametrize("noisy", [False, True])
def test_replaced_tensors_are_taken_back_into_the_layout(noisy):
    """A parameter replaced (as ``.to()`` another device does), gradients set to None, a loaded
    optimizer state, noise buffers replaced: the next update rebuilds the layout from the current
    values and still equals the autograd update."""
    fused, plain = _pair(dueling=True, noisy=noisy)
    rng = np.random.default_rng(5)
    _train_both(fused, plain, rng, 2)
    with torch.no_grad():
        first = next(fused.online.parameters())
        first.data = first.data.clone()
        last = list(fused.target.parameters())[-1]
        last.data = last.data.clone()
    fused.optimizer.zero_grad(set_to_none=True)
    fused.optimizer.load_state_dict(fused.optimizer.state_dict())
    if noisy:
        layer = fused.online.torso.layers[0]
        layer.eps_out = layer.eps_out.clone()
    for _ in range(3):
        batch = _batch(rng)
        a, b = fused.update(batch), plain.update(batch)
        np.testing.assert_allclose(a["priorities"], b["priorities"], rtol=1e-4, atol=1e-5)
    for p, q in zip(fused.online.parameters(), plain.online.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-6)
    assert len(_storages(fused.online)) == 1


def test_a_policy_sharing_the_learners_network_acts_on_the_same_weights():
    """The sequential trainer acts with the learner's own online network: acting and updating
    share its one layout."""
    from apex_pong.agents import Policy

    learner = DQNLearnerCore((6,), 3, hidden=(32, 16), device="cpu", seed=0, noisy=True, dueling=True)
    policy = Policy.sharing(learner.online, seed=1)
    rng = np.random.default_rng(6)
    x = rng.standard_normal((8, 6)).astype(np.float32)
    for _ in range(3):
        policy.act(x)
        learner.update(_batch(rng))
        q = policy.greedy_q(x)
        np.testing.assert_allclose(
            q, learner.online(torch.from_numpy(x)).detach().numpy(), rtol=1e-6, atol=1e-6
        )


class _AtenCount(torch.utils._python_dispatch.TorchDispatchMode):
    """Counts the aten operators run inside it (per-op overhead dominates a small MLP's update)."""

    def __init__(self):
        super().__init__()
        self.ops: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops.append(str(func))
        return func(*args, **(kwargs or {}))


def _noisy_net(seed=0):
    torch.manual_seed(seed)
    return QNetwork((6,), 3, hidden=(32, 16), noisy=True, dueling=True)


def test_a_flat_noisy_network_draws_the_same_noise_in_four_ops():
    """A network laid out flat draws its noise straight into one contiguous buffer (randn, abs,
    sqrt, copysign) and gets the numbers the generic draw gives a network that is not flat."""
    from apex_pong.agents.fused_mlp import _flat_of
    from apex_pong.agents.noisy import NoisyLinear

    flat_net, plain_net = _noisy_net(), _noisy_net()
    flat = _flat_of(flat_net)
    assert "_flat_mlp" not in plain_net.__dict__
    g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    with _AtenCount() as count:
        flat_net.reset_noise(g1)
    plain_net.reset_noise(g2)
    assert len(count.ops) <= 4, count.ops
    layers = [m for m in flat_net.modules() if isinstance(m, NoisyLinear)]
    others = [m for m in plain_net.modules() if isinstance(m, NoisyLinear)]
    for a, b in zip(layers, others):
        assert torch.equal(a.eps_in, b.eps_in) and torch.equal(a.eps_out, b.eps_out)
        assert a.eps_in.abs().max() > 0 and a.eps_out.abs().max() > 0
    # The draw lands in the buffers the forward pass and the weights use.
    layers_w, head_w = flat.weights()
    for m, w in zip(layers, [*layers_w, *head_w]):
        expected = torch.addcmul(m.weight_mu, m.weight_sigma, torch.outer(m.eps_out, m.eps_in))
        torch.testing.assert_close(w.w, expected)
    # A replaced buffer leaves the layout: the generic draw then fills the layer's own buffers.
    layers[0].eps_in = layers[0].eps_in.clone()
    before = layers[0].eps_in.clone()
    flat_net.reset_noise(g1)
    assert not torch.equal(layers[0].eps_in, before)


class _WritesTo(torch.utils._python_dispatch.TorchDispatchMode):
    """Records the aten operators that write into (or read) a given storage."""

    def __init__(self, tensor):
        super().__init__()
        self.ptr = tensor.untyped_storage().data_ptr()
        self.ops: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        flat_args = torch.utils._pytree.tree_leaves((args, kwargs or {}))
        if any(isinstance(a, torch.Tensor) and a.untyped_storage().data_ptr() == self.ptr for a in flat_args):
            self.ops.append(str(func))
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("noisy", [False, True])
def test_the_clip_rides_in_the_adam_kernel_not_a_pass_of_its_own(noisy):
    """Clipping scales the gradient inside the fused Adam kernel (its ``grad_scale``), so the flat
    gradient buffer is not read and written once more just to be scaled: one pass fewer over all
    parameters (twice as many for noisy nets). The clipped update is the same maths."""
    fused, _ = _pair(noisy=noisy, dueling=True, double_q=True, grad_clip=0.01)
    rng = np.random.default_rng(0)
    for _ in range(2):  # Adam's state exists after the first update: the kernel path from here
        fused.update(_batch(rng))
    flat = fused._fused._layout()
    with _WritesTo(flat.grad) as seen:
        out = fused.update(_batch(rng))
    assert out["grad_norm"] > 0.01  # the clip acted
    assert not [op for op in seen.ops if op.startswith("aten.mul_.Tensor")], seen.ops
    assert any("_fused_adam_" in op for op in seen.ops)


_NO_DYNAMO = """
import sys, tempfile
import numpy as np
import torch
from apex_pong.agents import DQNLearnerCore
from apex_pong.config import TrainConfig
from apex_pong.api import prepare_run, run_training

rng = np.random.default_rng(0)
def batch(n=32):
    return {"obs": rng.standard_normal((n, 6), dtype=np.float32),
            "action": rng.integers(0, 3, n), "reward": rng.standard_normal(n, dtype=np.float32),
            "next_obs": rng.standard_normal((n, 6), dtype=np.float32),
            "discount": np.full(n, 0.97, np.float32), "weights": np.ones(n, np.float32)}
for noisy in (False, True):
    core = DQNLearnerCore(obs_shape=(6,), num_actions=3, noisy=noisy, seed=0)
    for _ in range(3):
        core.update(batch())
    other = DQNLearnerCore(obs_shape=(6,), num_actions=3, noisy=noisy, seed=1)
    other.load_state_dict(core.state_dict())
    other.update(batch())
with tempfile.TemporaryDirectory() as tmp:
    cfg = TrainConfig(obs="state", env_steps=800, learning_starts=400, metrics_port=0, eval_episodes=1,
                      checkpoint_interval=400, progress=False, run_dir=tmp + "/run").validate()
    assert run_training(prepare_run(cfg))["learner_updates"] > 0
print("torch._dynamo" in sys.modules)
"""


def test_the_fused_path_trains_saves_and_loads_without_importing_torch_dynamo():
    """torch.optim's wrappers import torch._dynamo on their first call (1.4-1.7 s here, in each
    learner process); the fused update's learners never load it: not to make Adam, nor for its
    first step, a checkpoint, a load or a short sequential run with its evaluation."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _NO_DYNAMO], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "False"


def test_a_new_optimizer_takes_its_first_step_in_the_kernel_like_adam_does():
    """The state the fused update gives a new optimizer is Adam's own (same keys, dtypes and
    values after the first step as ``optimizer.step()`` makes them)."""
    rng = np.random.default_rng(3)
    fused, plain = _pair(noisy=True)
    t = _batch(rng)
    fused.update(t)
    plain.update(t)
    states = (fused.optimizer.state_dict()["state"], plain.optimizer.state_dict()["state"])
    for a, b in zip(*(s.values() for s in states)):
        assert set(a) == set(b) == {"step", "exp_avg", "exp_avg_sq"}
        assert a["step"].dtype == b["step"].dtype and float(a["step"]) == float(b["step"]) == 1.0
        torch.testing.assert_close(a["exp_avg"], b["exp_avg"], rtol=1e-5, atol=1e-7)
        torch.testing.assert_close(a["exp_avg_sq"], b["exp_avg_sq"], rtol=1e-5, atol=1e-9)

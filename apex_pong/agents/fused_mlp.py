"""One DQN update of an MLP Q-network with the gradients written out by hand (no autograd).

This module owns :class:`FusedMLPUpdate`, the learner's fast path for state observations: the
same maths as :func:`~apex_pong.agents.losses.double_q_loss` followed by ``backward()``, global
norm clipping and Adam, in about half the time. On a small MLP the CPU time of an update is
mostly per-operation overhead (module calls, the autograd graph and engine, the optimizer's
Python), not arithmetic: for the (256, 256) MLP at batch 32 the matrix products are ~0.25 ms of a
1.0 ms autograd step on this machine, and this path takes ~0.55 ms. It is used for MLP networks
of ``nn.Linear`` or :class:`~apex_pong.agents.NoisyLinear` layers (plain or dueling head,
double-Q or max target, fp32) and is checked against the autograd path to float rounding in
``tests/agents/test_fused_mlp.py``. The CNN and bf16 keep the autograd path.

The maths, for a batch of B transitions with TD error delta = y - Q(s, a) (y has no gradient):

- loss = mean_i w_i huber(delta_i), so dloss/dQ(s_i, a_i) = -w_i clamp(delta_i, -k, k) / B (k: the
  Huber threshold) and dloss/dQ(s_i, a) = 0 for the other actions;
- dueling head Q = V + A - mean_a A: dV = sum_a dQ and dA = dQ - mean_a dQ;
- a linear layer z = h W^T + b: dW = dz^T h, db = sum_i dz, dh = dz W; a ReLU passes dz where
  its output is positive;
- a noisy layer uses W = mu + sigma * (eps_out eps_in^T) and b = mu_b + sigma_b * eps_out for the
  whole batch (its noise drawn before the update): dmu = dW, dsigma = dW * (eps_out eps_in^T),
  and the same for the bias.

The online network runs once on ``[s; s']`` (2B rows) when double Q needs its argmax at s'; only
the first B rows carry gradient. Adam: the optimizer's own state (so checkpoints and
``load_state_dict`` are unchanged) updated by PyTorch's fused Adam kernel called directly, which
skips ``Optimizer.step``'s per-call Python (~0.1 ms); where that kernel is missing or refuses the
call, ``optimizer.step()`` does the same update.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import nn

from apex_pong.agents.noisy import NoisyLinear

__all__ = ["FusedMLPUpdate", "plain_mlp_q"]


def _layer_ok(m: nn.Module) -> bool:
    return type(m) is nn.Linear or type(m) is NoisyLinear


def _plain_linears(module: nn.Module) -> list[nn.Module] | None:
    """The linear layers (plain or noisy) of an MLP torso (Linear, ReLU, ...), or None."""
    layers = list(getattr(module, "layers", []))
    if not layers or len(layers) % 2:
        return None
    linears = layers[0::2]
    if not all(_layer_ok(m) for m in linears) or any(type(m) is not nn.ReLU for m in layers[1::2]):
        return None
    return linears


def _head_linears(head: nn.Module) -> tuple[nn.Module, ...] | None:
    """``(q,)`` for a plain head, ``(value, advantage)`` for a dueling head, else None."""
    names = ("value", "advantage") if hasattr(head, "advantage") else ("q",)
    found = tuple(getattr(head, n, None) for n in names)
    return found if all(m is not None and _layer_ok(m) for m in found) else None


class _Weights(NamedTuple):
    """A layer's weight and bias as used by its forward (noisy: mu + sigma * eps), and its noise."""

    w: torch.Tensor
    b: torch.Tensor
    noise: torch.Tensor | None  # the q x p factorised weight noise of a noisy layer in train mode


def _weights(layer: nn.Module) -> _Weights:
    """The same tensors :class:`NoisyLinear` / ``nn.Linear`` build in their forward."""
    if type(layer) is nn.Linear:
        return _Weights(layer.weight, layer.bias, None)
    if not layer.training:
        return _Weights(layer.weight_mu, layer.bias_mu, None)
    noise = torch.outer(layer.eps_out, layer.eps_in)
    w = torch.addcmul(layer.weight_mu, layer.weight_sigma, noise)
    return _Weights(w, torch.addcmul(layer.bias_mu, layer.bias_sigma, layer.eps_out), noise)


def _forward(
    layers: list[_Weights], head: list[_Weights], x: torch.Tensor, acts: list[torch.Tensor] | None
) -> torch.Tensor:
    """Q-values of an MLP QNetwork, the same operations in the same order as its ``forward``;
    the hidden layers' outputs are appended to ``acts`` when it is a list."""
    h = x
    for layer in layers:
        h = torch.addmm(layer.b, h, layer.w.t()).relu_()
        if acts is not None:
            acts.append(h)
    if len(head) == 1:
        return torch.addmm(head[0].b, h, head[0].w.t())
    value, advantage = head
    a = torch.addmm(advantage.b, h, advantage.w.t())
    mean = a.mean(dim=1, keepdim=True)
    return a.add_(torch.addmm(value.b, h, value.w.t())).sub_(mean)  # (V + A) - mean A


def _write_grads(layer: nn.Module, used: _Weights, dz: torch.Tensor, h: torch.Tensor) -> None:
    """dloss/dparams of one layer from the gradient ``dz`` at its output and its input ``h``."""
    if type(layer) is nn.Linear:
        torch.mm(dz.t(), h, out=layer.weight.grad)
        torch.sum(dz, 0, out=layer.bias.grad)
        return
    torch.mm(dz.t(), h, out=layer.weight_mu.grad)
    torch.sum(dz, 0, out=layer.bias_mu.grad)
    if used.noise is None:  # eval mode: mu only, sigma gets no gradient
        layer.weight_sigma.grad.zero_()
        layer.bias_sigma.grad.zero_()
        return
    # W = mu + sigma * noise: dsigma = dW * noise; b = mu_b + sigma_b * eps_out likewise.
    torch.mul(layer.weight_mu.grad, used.noise, out=layer.weight_sigma.grad)
    torch.mul(layer.bias_mu.grad, layer.eps_out, out=layer.bias_sigma.grad)


def plain_mlp_q(net: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``net(x)`` for a network :meth:`FusedMLPUpdate.supports`, without the module calls
    (half the time of a K = 8 acting forward). No gradient is recorded."""
    with torch.no_grad():
        layers = [_weights(m) for m in _plain_linears(net.torso)]
        head = [_weights(m) for m in _head_linears(net.head)]
        return _forward(layers, head, x.float(), None)


class FusedMLPUpdate:
    """The update of :class:`~apex_pong.agents.DQNLearnerCore` for plain MLP Q-networks.

    Args:
        online, target: :class:`~apex_pong.agents.QNetwork` MLPs of the same shape.
        optimizer: the learner's Adam over ``online``'s parameters.
        grad_clip: max global gradient norm.
        huber_delta: Huber threshold.
        double: double-Q targets (False: the max target).
    """

    def __init__(
        self,
        online: nn.Module,
        target: nn.Module,
        optimizer: torch.optim.Optimizer,
        grad_clip: float,
        huber_delta: float,
        double: bool,
    ) -> None:
        if not self.supports(online):
            raise ValueError("online is not an MLP QNetwork; allowed: state obs, linear or noisy layers")
        self.online_layers = _plain_linears(online.torso)
        self.target_layers = _plain_linears(target.torso)
        self.online_head = _head_linears(online.head)
        self.target_head = _head_linears(target.head)
        self.dueling = len(self.online_head) == 2
        self.optimizer = optimizer
        self.grad_clip = float(grad_clip)
        self.huber_delta = float(huber_delta)
        self.double = bool(double)
        self.params = [p for p in online.parameters()]
        # Gradients live in fixed buffers (``p.grad``) that the backward pass overwrites.
        for p in self.params:
            p.grad = torch.zeros_like(p)
        self.grads = [p.grad for p in self.params]
        self._kernel = getattr(torch, "_fused_adam_", None)
        group = optimizer.param_groups[0] if len(optimizer.param_groups) == 1 else {}
        if not (
            group.get("fused")
            and not group.get("amsgrad")
            and not group.get("maximize")
            and group.get("weight_decay", 0) == 0
            and len(group.get("params", [])) == len(self.params)
        ):
            self._kernel = None

    @staticmethod
    def supports(net: nn.Module) -> bool:
        """Whether ``net`` is an MLP QNetwork (linear or noisy layers) this path can train."""
        if getattr(net, "pixels", True) or not hasattr(net, "torso") or not hasattr(net, "head"):
            return False
        return _plain_linears(net.torso) is not None and _head_linears(net.head) is not None

    # ------------------------------------------------------------------ the update
    @torch.no_grad()
    def __call__(self, t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """One update on a batch of tensors (:func:`~apex_pong.agents.losses.batch_tensors`).

        Returns ``(loss, q_mean, grad_norm, td_abs)`` as tensors, like the autograd path.
        """
        obs, next_obs = t["obs"].float(), t["next_obs"].float()
        n = obs.shape[0]
        action = t["action"].long().view(-1, 1)
        x = torch.cat([obs, next_obs]) if self.double else obs
        acts: list[torch.Tensor] = [x]
        # Noisy layers: this batch's weights, built once and used forward and backward.
        online = [_weights(m) for m in self.online_layers]
        online_head = [_weights(m) for m in self.online_head]
        target = [_weights(m) for m in self.target_layers]
        target_head = [_weights(m) for m in self.target_head]
        q_all = _forward(online, online_head, x, acts)
        q_next_target = _forward(target, target_head, next_obs, None)
        if self.double:
            a_star = q_all[n:].argmax(dim=1, keepdim=True)
            q_next = q_next_target.gather(1, a_star).squeeze(1)
        else:
            q_next = q_next_target.amax(dim=1)
        y = torch.addcmul(t["reward"].float(), t["discount"].float(), q_next)
        q = q_all[:n]
        q_sa = q.gather(1, action).squeeze(1)
        delta = y - q_sa
        td_abs = delta.abs()
        k = self.huber_delta
        per_sample = torch.where(td_abs <= k, 0.5 * delta * delta, k * (td_abs - 0.5 * k))
        weights = t.get("weights")
        g_qsa = delta.clamp(-k, k).mul_(-1.0 / n)
        if weights is not None:
            w = weights.float()
            per_sample = per_sample * w
            g_qsa.mul_(w)
        loss = per_sample.mean()
        dq = torch.zeros_like(q).scatter_(1, action, g_qsa.view(-1, 1))
        self._backward(dq, [a[:n] for a in acts], online, online_head)
        norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(self.grads)))
        torch._foreach_mul_(self.grads, torch.clamp(self.grad_clip / (norm + 1e-6), max=1.0))
        self._adam()
        return loss, q_sa.mean(), norm, td_abs

    def _backward(
        self, dq: torch.Tensor, acts: list[torch.Tensor], used: list[_Weights], used_head: list[_Weights]
    ) -> None:
        """Write dloss/dparams into the ``p.grad`` buffers (``acts``: layer inputs and outputs;
        ``used``: the weights the forward pass used)."""
        h = acts[-1]
        if self.dueling:
            (value, advantage), (v_used, a_used) = self.online_head, used_head
            dv = dq.sum(dim=1, keepdim=True)
            da = dq - dq.mean(dim=1, keepdim=True)
            _write_grads(value, v_used, dv, h)
            _write_grads(advantage, a_used, da, h)
            dh = torch.addmm(torch.mm(da, a_used.w), dv, v_used.w)
        else:
            _write_grads(self.online_head[0], used_head[0], dq, h)
            dh = torch.mm(dq, used_head[0].w)
        for i in range(len(self.online_layers) - 1, -1, -1):
            dh = dh.mul_(acts[i + 1] > 0)  # through the ReLU after layer i
            _write_grads(self.online_layers[i], used[i], dh, acts[i])
            if i:
                dh = torch.mm(dh, used[i].w)

    def _adam(self) -> None:
        opt = self.optimizer
        state = [opt.state.get(p) for p in self.params]
        if self._kernel is None or not all(s and "exp_avg" in s for s in state):
            opt.step()  # the first step creates the state; elsewhere the fallback
            return
        group: dict[str, Any] = opt.param_groups[0]
        steps = [s["step"] for s in state]
        beta1, beta2 = group["betas"]
        try:
            torch._foreach_add_(steps, 1)
            self._kernel(
                self.params,
                self.grads,
                [s["exp_avg"] for s in state],
                [s["exp_avg_sq"] for s in state],
                [],
                steps,
                amsgrad=False,
                lr=float(group["lr"]),
                beta1=float(beta1),
                beta2=float(beta2),
                weight_decay=0.0,
                eps=float(group["eps"]),
                maximize=False,
            )
        except (TypeError, RuntimeError):  # another torch's kernel signature: use the optimizer
            torch._foreach_sub_(steps, 1)
            self._kernel = None
            opt.step()

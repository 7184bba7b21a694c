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

__all__ = ["FusedMLPUpdate", "plain_mlp_q", "skip_dynamo_import_of_optimizer_methods"]

# The methods of torch.optim.Optimizer that PyTorch wraps with torch._disable_dynamo.
_DYNAMO_WRAPPED = ("add_param_group", "state_dict", "load_state_dict", "zero_grad")


def skip_dynamo_import_of_optimizer_methods() -> bool:
    """Let this process make, save and load torch optimizers without importing ``torch._dynamo``.

    PyTorch wraps ``Optimizer.add_param_group`` (called by every optimizer's constructor),
    ``state_dict``, ``load_state_dict`` and ``zero_grad`` so that ``torch.compile`` does not trace
    them; the wrapper imports ``torch._dynamo`` on its first call, which took 1.4-1.7 s on the
    2-core VM of ``benchmarks/README.md`` (about as long as ``import torch``), in every process
    that trains: a learner actor's start, a sequential run's. The wrapper keeps the function it
    will call in an attribute of the wrapped one, filled on that first call; this fills it with
    the plain function, so nothing is imported. Only :class:`FusedMLPUpdate`'s callers use it:
    they never call ``optimizer.step()`` (which imports ``torch._dynamo`` itself) and compile
    nothing. Once ``torch._dynamo`` is loaded (``torch.compile`` anywhere in the process) it does
    nothing; a method whose wrapper differs (another PyTorch) is left alone. Returns whether every
    method is now served without the import.
    """
    import sys

    if "torch._dynamo" in sys.modules:
        return False
    done = True
    for name in _DYNAMO_WRAPPED:
        wrapped = getattr(getattr(torch.optim.Optimizer, name, None), "__wrapped__", None)
        if wrapped is None or not callable(wrapped):
            done = False
            continue
        if getattr(wrapped, "__dynamo_disable", None) is None:
            setattr(wrapped, "__dynamo_disable", wrapped)
    return done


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


class _FlatMLP:
    """The linear layers of one MLP QNetwork with their parameters in one flat buffer.

    On a small MLP an update's time is mostly per-op overhead, and a noisy net has twice the
    parameter tensors of a plain one plus a weight to build per layer: here every parameter is a
    view into ``param`` (all layers' weights in order, then all their biases; noisy nets: that
    layout twice, all ``mu`` then all ``sigma``), so a noisy net's weights are built in one
    ``addcmul`` over the whole network (after one ``outer`` per layer into ``noise``), its sigma
    gradients are one ``mul``, and the gradient norm and Adam each run once over one tensor
    instead of once per parameter (the clip rides in the Adam kernel as its ``grad_scale``).

    ``noise`` (noisy nets) is laid out like ``mu`` with the layers' ``eps_in`` appended: its bias
    part is the layers' ``eps_out`` buffers themselves, and the factorised noise of the whole
    network (all ``eps_out``, then all ``eps_in``) is one contiguous tail, drawn by
    :meth:`reset_noise` in one ``normal_`` and three elementwise ops, in the order
    :func:`~apex_pong.agents.noisy.reset_noise` draws it for any network.

    The module keeps working as before (its parameters are still ``nn.Parameter``, ``state_dict``
    and ``load_state_dict`` copy values). Anything that replaces a parameter tensor (``.to()`` to
    another device, assigning ``.data``) breaks the layout; :meth:`valid` notices and the caller
    builds a new one. One network has one layout (:func:`_flat_of`), shared by its users.
    """

    def __init__(self, net: nn.Module) -> None:
        self.linears = [*_plain_linears(net.torso), *_head_linears(net.head)]
        kinds = {type(m) for m in self.linears}
        if kinds not in ({nn.Linear}, {NoisyLinear}):
            raise ValueError(
                f"layers of types {sorted(k.__name__ for k in kinds)}; allowed: all plain or all noisy"
            )
        self.noisy = kinds == {NoisyLinear}
        first = self.linears[0].weight_mu if self.noisy else self.linears[0].weight
        shapes = [(m.out_features, m.in_features) for m in self.linears]
        w_total = sum(q * p for q, p in shapes)
        self.size = total = w_total + sum(q for q, _ in shapes)
        opts = {"dtype": first.dtype, "device": first.device}
        self.param = torch.empty(2 * total if self.noisy else total, **opts)
        self.mu = self.param[:total]
        self.sigma = self.param[total:] if self.noisy else None
        self.noise = torch.empty(total + sum(p for _, p in shapes), **opts) if self.noisy else None
        self.eps = self.noise[w_total:] if self.noisy else None  # every eps_out, then every eps_in
        self.built = torch.empty(total, **opts) if self.noisy else None
        self.grad: torch.Tensor | None = None  # set by the update that trains this network
        self._homes: list[tuple[nn.Parameter, torch.Tensor]] = []
        self._eps: list[tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]] = []
        self._outer: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
        train, mean = [], []
        w_off, b_off, in_off = 0, w_total, total
        for m, (q, p) in zip(self.linears, shapes):
            w_at, b_at = slice(w_off, w_off + q * p), slice(b_off, b_off + q)
            if self.noisy:
                for tensor, region in ((m.weight_mu, self.mu), (m.weight_sigma, self.sigma)):
                    self._home(tensor, region[w_at].view(q, p))
                for tensor, region in ((m.bias_mu, self.mu), (m.bias_sigma, self.sigma)):
                    self._home(tensor, region[b_at])
                eps_out, eps_in = self.noise[b_at], self.noise[in_off : in_off + p]
                eps_out.copy_(m.eps_out)
                eps_in.copy_(m.eps_in)
                m.eps_out, m.eps_in = eps_out, eps_in  # the bias noise is eps_out itself: no copy
                self._eps.append((m._buffers, eps_out, eps_in))
                w_noise = self.noise[w_at].view(q, p)
                self._outer.append((eps_out, eps_in, w_noise))
                train.append(_Weights(self.built[w_at].view(q, p), self.built[b_at], w_noise))
                mean.append(_Weights(m.weight_mu, m.bias_mu, None))
            else:
                self._home(m.weight, self.mu[w_at].view(q, p))
                self._home(m.bias, self.mu[b_at])
                train.append(_Weights(m.weight, m.bias, None))
            w_off, b_off, in_off = w_off + q * p, b_off + q, in_off + p
        self._train = train
        self._mean = mean or train
        self._n_torso = len(self.linears) - len(_head_linears(net.head))
        net.__dict__.pop("_noisy_buffers", None)  # reset_noise looks the (new) eps buffers up again

    def _home(self, p: nn.Parameter, view: torch.Tensor) -> None:
        with torch.no_grad():
            view.copy_(p)
        p.data = view
        self._homes.append((p, view))

    def noise_in_place(self) -> bool:
        """Whether every noisy layer's ``eps_in`` and ``eps_out`` are still this layout's views."""
        return all(b.get("eps_out") is e_out and b.get("eps_in") is e_in for b, e_out, e_in in self._eps)

    def valid(self) -> bool:
        """Whether every parameter (and noise buffer) still lives in this layout."""
        if any(p.data_ptr() != v.data_ptr() for p, v in self._homes):
            return False
        return self.noise_in_place()

    @torch.no_grad()
    def reset_noise(self, generator: torch.Generator | None = None) -> None:
        """New factorised noise for every layer: f(x) = sgn(x) sqrt(|x|) of one ``randn`` drawn
        into the contiguous ``eps`` tail (the caller checks :meth:`noise_in_place` first)."""
        eps = self.eps
        eps.normal_(generator=generator)  # what randn draws, without randn(out=)'s resize
        torch.copysign(eps.abs().sqrt_(), eps, out=eps)

    def view_like(self, buffer: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """The part of ``buffer`` (laid out like ``param``) that corresponds to parameter ``p``."""
        start = (p.data_ptr() - self.param.data_ptr()) // self.param.element_size()
        return buffer[start : start + p.numel()].view(p.shape)

    def weights(self) -> tuple[list[_Weights], list[_Weights]]:
        """The (torso, head) weights the forward pass uses: a noisy net in train mode builds
        ``mu + sigma * noise`` for all layers with the current noise, else the parameters."""
        if self.noisy and self.linears[0].training:
            for eps_out, eps_in, w_noise in self._outer:
                torch.outer(eps_out, eps_in, out=w_noise)
            torch.addcmul(self.mu, self.sigma, self.noise[: self.size], out=self.built)
            used = self._train
        else:
            used = self._mean
        return used[: self._n_torso], used[self._n_torso :]


def _flat_of(net: nn.Module) -> _FlatMLP:
    """``net``'s flat layout, made on first use and remade when it was broken (``net`` must be
    a network :meth:`FusedMLPUpdate.supports`)."""
    flat = net.__dict__.get("_flat_mlp")
    if flat is None or not flat.valid():
        flat = net.__dict__["_flat_mlp"] = _FlatMLP(net)
    return flat


def _write_grads(layer: nn.Module, dz: torch.Tensor, h: torch.Tensor) -> None:
    """dloss/dparams of one layer's weight and bias (noisy: their ``mu``) from the gradient ``dz``
    at its output and its input ``h``: dW = dz^T h, db = sum_i dz."""
    if type(layer) is nn.Linear:
        torch.mm(dz.t(), h, out=layer.weight.grad)
        torch.sum(dz, 0, out=layer.bias.grad)
        return
    torch.mm(dz.t(), h, out=layer.weight_mu.grad)
    torch.sum(dz, 0, out=layer.bias_mu.grad)


def plain_mlp_q(net: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``net(x)`` for a network :meth:`FusedMLPUpdate.supports`, without the module calls
    (half the time of a K = 8 acting forward). No gradient is recorded."""
    with torch.no_grad():
        layers, head = _flat_of(net).weights()
        return _forward(layers, head, x.float(), None)


class FusedMLPUpdate:
    """The update of :class:`~apex_pong.agents.DQNLearnerCore` for plain MLP Q-networks.

    Args:
        online, target: :class:`~apex_pong.agents.QNetwork` MLPs of the same shape.
        optimizer: the learner's Adam over ``online``'s parameters.
        grad_clip: max global gradient norm.
        huber_delta: Huber threshold.
        double: double-Q targets (False: the max target).

    Both networks' parameters move into flat buffers (:class:`_FlatMLP`) on first use.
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
        self.online, self.target = online, target
        self.online_layers = _plain_linears(online.torso)
        self.online_head = _head_linears(online.head)
        self.dueling = len(self.online_head) == 2
        self.optimizer = optimizer
        self.grad_clip = float(grad_clip)
        self.huber_delta = float(huber_delta)
        self.double = bool(double)
        self.params = [p for p in online.parameters()]
        self._flat: _FlatMLP | None = None
        self._grads: list[torch.Tensor] = []
        self._adam_views: list[tuple[torch.Tensor, torch.Tensor]] = []
        self._adam_flat: tuple[torch.Tensor, torch.Tensor] | None = None
        self._layout()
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
        """Whether ``net`` is an MLP QNetwork (all linear or all noisy layers) this path can train."""
        if getattr(net, "pixels", True) or not hasattr(net, "torso") or not hasattr(net, "head"):
            return False
        torso, head = _plain_linears(net.torso), _head_linears(net.head)
        if torso is None or head is None:
            return False
        kinds = {type(m) for m in (*torso, *head)}
        return len(kinds) == 1 and sum(p.numel() for p in net.parameters()) == sum(
            p.numel() for m in (*torso, *head) for p in m.parameters()
        )

    def _layout(self) -> _FlatMLP:
        """The online network's flat layout with its gradient buffer in place (remade if either
        was replaced: ``.to()``, ``zero_grad(set_to_none=True)``, a loaded optimizer state)."""
        flat = _flat_of(self.online)
        if (
            flat is not self._flat
            or flat.grad is None
            or any(p.grad is not g for p, g in zip(self.params, self._grads))
        ):
            flat.grad = torch.zeros_like(flat.param)
            self._grads = [flat.view_like(flat.grad, p) for p in self.params]
            for p, g in zip(self.params, self._grads):
                p.grad = g
            self._flat = flat
            self._adam_flat = None
        return flat

    # ------------------------------------------------------------------ the update
    @torch.no_grad()
    def __call__(self, t: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """One update on a batch of tensors (:func:`~apex_pong.agents.losses.batch_tensors`).

        Returns ``(loss, q_mean, grad_norm, td_abs)`` as tensors, like the autograd path.
        """
        flat = self._layout()
        target_flat = _flat_of(self.target)
        obs, next_obs = t["obs"].float(), t["next_obs"].float()
        n = obs.shape[0]
        action = t["action"].long().view(-1, 1)
        x = torch.cat([obs, next_obs]) if self.double else obs
        acts: list[torch.Tensor] = [x]
        # Noisy layers: this batch's weights, built once (one op per network) and used forward and backward.
        online, online_head = flat.weights()
        target, target_head = target_flat.weights()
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
        if flat.noisy:
            # W = mu + sigma * noise, b = mu_b + sigma_b * eps_out: dsigma = dmu * noise, all at once.
            g_mu, g_sigma = flat.grad[: flat.size], flat.grad[flat.size :]
            if online[0].noise is None:  # eval mode: mu only, sigma gets no gradient
                g_sigma.zero_()
            else:
                torch.mul(g_mu, flat.noise[: flat.size], out=g_sigma)
        norm = torch.linalg.vector_norm(flat.grad)
        # The clip (coef = min(1, clip / (norm + 1e-6)), as the autograd path) divides the
        # gradient by 1 / coef inside the Adam kernel: one pass fewer over the buffer.
        self._adam(flat, torch.clamp((norm + 1e-6) / self.grad_clip, min=1.0))
        return loss, q_sa.mean(), norm, td_abs

    def _backward(
        self, dq: torch.Tensor, acts: list[torch.Tensor], used: list[_Weights], used_head: list[_Weights]
    ) -> None:
        """Write dloss/dparams into the ``p.grad`` buffers (``acts``: layer inputs and outputs;
        ``used``: the weights the forward pass used); noisy layers' sigma gradients are left to
        the caller."""
        h = acts[-1]
        if self.dueling:
            (value, advantage), (v_used, a_used) = self.online_head, used_head
            dv = dq.sum(dim=1, keepdim=True)
            da = dq - dq.mean(dim=1, keepdim=True)
            _write_grads(value, dv, h)
            _write_grads(advantage, da, h)
            dh = torch.addmm(torch.mm(da, a_used.w), dv, v_used.w)
        else:
            _write_grads(self.online_head[0], dq, h)
            dh = torch.mm(dq, used_head[0].w)
        for i in range(len(self.online_layers) - 1, -1, -1):
            dh = dh.mul_(acts[i + 1] > 0)  # through the ReLU after layer i
            _write_grads(self.online_layers[i], dh, acts[i])
            if i:
                dh = torch.mm(dh, used[i].w)

    def _adam(self, flat: _FlatMLP, grad_scale: torch.Tensor) -> None:
        """Adam on the gradient divided by ``grad_scale`` (a float32 scalar tensor >= 1)."""
        opt = self.optimizer
        state = [opt.state.get(p) for p in self.params]
        if self._kernel is not None and not any(state):
            state = [self._new_adam_state(p) for p in self.params]
        if self._kernel is None or not all(s and "exp_avg" in s for s in state):
            flat.grad.div_(grad_scale)
            opt.step()  # no kernel here, or a state this path did not make: the optimizer's own step
            return
        if self._adam_flat is None or any(
            s["exp_avg"] is not m or s["exp_avg_sq"] is not v for s, (m, v) in zip(state, self._adam_views)
        ):
            self._home_adam_state(flat, state)
        group: dict[str, Any] = opt.param_groups[0]
        steps = [s["step"] for s in state]
        beta1, beta2 = group["betas"]
        exp_avg, exp_avg_sq = self._adam_flat
        try:
            torch._foreach_add_(steps, 1)
            # Every parameter has taken the same steps: one step count serves the whole buffer.
            self._kernel(
                [flat.param],
                [flat.grad],
                [exp_avg],
                [exp_avg_sq],
                [],
                steps[:1],
                amsgrad=False,
                lr=float(group["lr"]),
                beta1=float(beta1),
                beta2=float(beta2),
                weight_decay=0.0,
                eps=float(group["eps"]),
                maximize=False,
                grad_scale=grad_scale,
            )
        except (TypeError, RuntimeError):  # another torch's kernel signature: use the optimizer
            torch._foreach_sub_(steps, 1)
            self._kernel = None
            flat.grad.div_(grad_scale)
            opt.step()

    def _new_adam_state(self, p: torch.Tensor) -> dict[str, Any]:
        """A new optimizer's state of ``p``, as fused Adam's first ``step()`` makes it (a float32
        step count on ``p``'s device, zero moments): the kernel then takes that first step, and
        ``optimizer.step()``, which would import ``torch._dynamo``, is never called."""
        state = self.optimizer.state[p]
        state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
        state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        return state

    def _home_adam_state(self, flat: _FlatMLP, state: list[dict[str, Any]]) -> None:
        """Move Adam's moments into buffers laid out like the parameters (the optimizer keeps
        them, as views, under its usual keys, so its state_dict is unchanged)."""
        steps = {float(s["step"]) for s in state}
        if len(steps) != 1:
            raise RuntimeError(f"Adam states at different steps {sorted(steps)}; the flat update needs one")
        exp_avg, exp_avg_sq = torch.zeros_like(flat.param), torch.zeros_like(flat.param)
        views = []
        for p, s in zip(self.params, state):
            m, v = flat.view_like(exp_avg, p), flat.view_like(exp_avg_sq, p)
            m.copy_(s["exp_avg"])
            v.copy_(s["exp_avg_sq"])
            s["exp_avg"], s["exp_avg_sq"] = m, v
            views.append((m, v))
        self._adam_views = views
        self._adam_flat = (exp_avg, exp_avg_sq)

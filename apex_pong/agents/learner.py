"""DQNLearnerCore: online and target networks, the optimizer, one update per sampled batch.

This module owns :class:`DQNLearnerCore`, the learner without any transport: the sequential trainer
calls it directly and the Ape-X learner actor (``apex/``) wraps it. It takes a sampled batch (numpy,
docs/internals.md), returns new priorities and stats, and serves weights and checkpoints.

Choices and departures:

- Loss: n-step double Q-learning with a Huber loss and importance-sampling weights
  (:mod:`apex_pong.agents.losses`); the paper (section 4.2) writes the one-step update.
- Optimizer: Adam (the paper does not name one; Ape-X used centred RMSProp). This class's defaults:
  lr 1e-4 (SB3's DQN default) and eps 1.5e-4 (Rainbow, Hessel et al. 2018). Gradient-norm clipping
  at 10 (Wang et al. 2016 clip dueling nets at 10; Ape-X clips at 40).
- Target network copied every ``target_update_interval`` updates (Ape-X: 2,500 batches; this
  class's default). The trainers pass ``TrainConfig``'s values instead (lr 1e-3, a copy every 100
  updates, measured on this project's Pong; see ``apex_pong/config.py``).
- Noisy nets: online and target noise resampled before every batch (Fortunato et al. 2017, NoisyNet-DQN).
- ``precision='bf16'``: the forward passes run under a bfloat16 autocast (master weights, gradients
  and Adam state stay fp32); on CPU the CNN is also stored and fed channels-last (oneDNN's fast path).
- fp32 MLPs (state observations; plain or noisy layers) are trained by
  :class:`~apex_pong.agents.fused_mlp.FusedMLPUpdate`, the same update with its gradients written
  by hand (about half the CPU time); the CNN and bf16 by autograd.
- Host syncs: one ``.cpu()`` per update (priorities, loss, q_mean and grad norm in one tensor).
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from apex_pong.agents.fused_mlp import FusedMLPUpdate, skip_dynamo_import_of_optimizer_methods
from apex_pong.agents.losses import batch_tensors, double_q_loss
from apex_pong.agents.networks import DEFAULT_HIDDEN, QNetwork
from apex_pong.agents.noisy import DEFAULT_SIGMA_0, noisy_sigma_mean

__all__ = ["DEVICES", "PRECISIONS", "DQNLearnerCore", "flush_denormals", "resolve_device"]

DEVICES = ("auto", "cpu", "cuda")
PRECISIONS = ("fp32", "bf16")
_CHECKPOINT_FORMAT = 1


class _FromScaled(torch.nn.Module):
    """``net``'s Q-values from an input ``net.scale`` made (see ``DQNLearnerCore._autograd_update``)."""

    def __init__(self, net: QNetwork) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.q_from_scaled(x)


def flush_denormals() -> bool:
    """Treat subnormal floats as zero in this thread's CPU arithmetic (True if the CPU can).

    Adam's second moment of a unit that stops getting gradient (a dead ReLU) decays by beta2 each
    update until it is subnormal, and x86 CPUs handle subnormals in microcode: with them the fused
    Adam step of the state MLP took 185 us instead of 53 us in a 12k-step trainer profile here.
    Values below 1.2e-38 become 0, far below anything the losses resolve. The setting belongs to
    the calling thread, so learners call this in the thread that trains.
    """
    return bool(torch.set_flush_denormal(True))


def resolve_device(device: str) -> torch.device:
    """'auto' -> 'cuda' if available else 'cpu'; 'cuda' without a GPU raises ValueError."""
    if device not in DEVICES and not str(device).startswith("cuda:"):
        raise ValueError(f"device={device!r} is invalid; allowed: {', '.join(DEVICES)} (or cuda:N)")
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={device!r} is invalid here: no CUDA device; allowed: auto, cpu")
    return torch.device(device)


class DQNLearnerCore:
    """Online + target Q-networks, Adam, gradient clipping and target sync.

    Args:
        obs_shape: ``(frame_stack, 84, 84)`` (CNN) or ``(D,)`` (MLP); see :class:`QNetwork`.
        num_actions: number of actions (3 for Pong).
        noisy: noisy-net layers (``--algo noisy``).
        dueling: dueling head.
        hidden: MLP hidden sizes (state observations only).
        sigma_0: NoisyLinear sigma_0 (Fortunato et al. 2017: 0.5).
        lr: Adam learning rate (> 0).
        adam_eps: Adam epsilon (> 0).
        grad_clip: max global gradient norm (> 0).
        target_update_interval: updates between target copies (>= 1).
        huber_delta: Huber threshold (> 0).
        double_q: double Q-learning targets (False: the max target of plain DQN).
        fused_mlp: train plain fp32 MLPs with :class:`~apex_pong.agents.fused_mlp.FusedMLPUpdate`
            (False: always autograd).
        device: 'auto', 'cpu' or 'cuda'.
        precision: 'fp32' or 'bf16'.
        compile: run the autograd update's forwards through ``torch.compile`` (the networks
            compiled once, on the first update; the fused MLP path is not affected).
        seed: seeds the network init and the noise (None: torch's global RNG).
    """

    def __init__(
        self,
        obs_shape: Sequence[int],
        num_actions: int,
        *,
        noisy: bool = False,
        dueling: bool = False,
        hidden: Sequence[int] = DEFAULT_HIDDEN,
        sigma_0: float = DEFAULT_SIGMA_0,
        lr: float = 1e-4,
        adam_eps: float = 1.5e-4,
        grad_clip: float = 10.0,
        target_update_interval: int = 2500,
        huber_delta: float = 1.0,
        double_q: bool = True,
        fused_mlp: bool = True,
        device: str = "auto",
        precision: str = "fp32",
        compile: bool = False,
        seed: int | None = None,
    ) -> None:
        for name, value in (
            ("lr", lr),
            ("adam_eps", adam_eps),
            ("grad_clip", grad_clip),
            ("huber_delta", huber_delta),
        ):
            if not value > 0:
                raise ValueError(f"{name}={value} is invalid; allowed: > 0")
        if int(target_update_interval) != target_update_interval or target_update_interval < 1:
            raise ValueError(
                f"target_update_interval={target_update_interval} is invalid; allowed: an integer >= 1"
            )
        if precision not in PRECISIONS:
            raise ValueError(f"precision={precision!r} is invalid; allowed: {', '.join(PRECISIONS)}")
        self.device = resolve_device(device)
        self.precision = precision
        self.lr = float(lr)
        self.adam_eps = float(adam_eps)
        self.grad_clip = float(grad_clip)
        self.target_update_interval = int(target_update_interval)
        self.huber_delta = float(huber_delta)
        self.double_q = bool(double_q)
        self._net_kwargs: dict[str, Any] = {
            "obs_shape": [int(d) for d in obs_shape],
            "num_actions": int(num_actions),
            "noisy": bool(noisy),
            "dueling": bool(dueling),
            "hidden": [int(h) for h in hidden],
            "sigma_0": float(sigma_0),
        }
        self._gen: torch.Generator | None = None
        # Network init draws from torch's global RNG; with a seed, fork it (the caller's stream stays).
        with torch.random.fork_rng(devices=[], enabled=seed is not None):
            if seed is not None:
                torch.manual_seed(int(seed))
            self.online = QNetwork(**self._net_kwargs).to(self.device)
            self.target = QNetwork(**self._net_kwargs).to(self.device)
        if seed is not None:
            self._gen = torch.Generator(device=self.device)
            self._gen.manual_seed(int(seed) + 1)
        if self.device.type == "cpu":  # the CNN's oneDNN kernels run faster NHWC, fp32 and bf16
            self.online.to_channels_last()  # (apex-pong bench learner --peak); no-op for an MLP
            self.target.to_channels_last()
        self.target.load_state_dict(self.online.state_dict())
        self.target.requires_grad_(False)
        # Noisy target nets keep train mode so their noise is used (Fortunato et al.).
        self.online.train()
        self.target.train()
        self._params = [p for p in self.online.parameters()]
        # MLPs of plain layers in fp32 take the hand-written update (same maths, half the time).
        fused = bool(fused_mlp) and self.precision == "fp32" and FusedMLPUpdate.supports(self.online)
        if fused:  # it never calls optimizer.step(), the one Adam method that needs torch._dynamo
            skip_dynamo_import_of_optimizer_methods()
        self.optimizer = torch.optim.Adam(self._params, lr=self.lr, eps=self.adam_eps, **self._adam_impl())
        self._fused: FusedMLPUpdate | None = None
        if fused:
            self._fused = FusedMLPUpdate(
                self.online, self.target, self.optimizer, self.grad_clip, self.huber_delta, self.double_q
            )
        # The autograd update's views of the networks (same parameters): from inputs scaled once
        # per batch (QNetwork.scale), torch.compile'd with ``compile``.
        self._fwd_online: torch.nn.Module = _FromScaled(self.online)
        self._fwd_target: torch.nn.Module = _FromScaled(self.target)
        self.compiled = bool(compile) and self._fused is None
        if self.compiled:
            self._fwd_online = torch.compile(self._fwd_online, dynamic=False)
            self._fwd_target = torch.compile(self._fwd_target, dynamic=False)
        self.num_updates = 0
        self._weights_cache: tuple[int, dict[str, np.ndarray]] | None = None

    def _adam_impl(self) -> dict[str, bool]:
        # The fused kernel (one pass over all parameters) exists for CPU and CUDA in torch >= 2.4.
        return {"fused": True} if self.device.type in ("cpu", "cuda") else {}

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.precision == "bf16":
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    # ------------------------------------------------------------------ training
    def update(self, batch: Mapping[str, np.ndarray]) -> dict[str, Any]:
        """One gradient step on a sampled batch (docs/internals.md: obs, next_obs, action, reward,
        discount, weights). Returns ``priorities`` (np.float32 |TD| per sample, computed before the
        step), ``loss``, ``q_mean`` and ``grad_norm`` (floats; grad norm before clipping)."""
        t = batch_tensors(batch, self.device)
        if self._net_kwargs["noisy"]:
            self.online.reset_noise(self._gen)
            self.target.reset_noise(self._gen)
        if self._fused is not None:
            loss, q_mean, grad_norm, td_abs = self._fused(t)
        else:
            loss, q_mean, grad_norm, td_abs = self._autograd_update(t)
        self.num_updates += 1
        if self.num_updates % self.target_update_interval == 0:
            self.sync_target()
        # One device-to-host copy for everything the caller needs.
        stats = (
            torch.cat(
                [
                    loss.detach().float().view(1),
                    q_mean.view(1),
                    grad_norm.float().view(1),
                    td_abs,
                ]
            )
            .cpu()
            .numpy()
        )
        return {
            "priorities": stats[3:].astype(np.float32, copy=True),
            "loss": float(stats[0]),
            "q_mean": float(stats[1]),
            "grad_norm": float(stats[2]),
        }

    def _autograd_update(self, t: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """Loss, backward, clipping and Adam with autograd: ``(loss, q_mean, grad_norm, td_abs)``."""
        with self._autocast():
            # Each observation batch scaled once: next_obs feeds both the online and target nets.
            obs, next_obs = self.online.scale(t["obs"]), self.online.scale(t["next_obs"])
            out = double_q_loss(
                self._fwd_online,
                self._fwd_target,
                obs,
                t["action"],
                t["reward"],
                t["discount"],
                next_obs,
                weights=t.get("weights"),
                huber_delta=self.huber_delta,
                double=self.double_q,
            )
        self.optimizer.zero_grad(set_to_none=True)
        out.loss.backward()
        grad_norm = self._clip_grad_norm()
        self.optimizer.step()
        return out.loss, out.q_mean, grad_norm, out.td_abs

    @torch.no_grad()
    def _clip_grad_norm(self) -> torch.Tensor:
        """Global-norm clipping like ``torch.nn.utils.clip_grad_norm_`` in four foreach ops.

        Same maths (coef = max_norm / (norm + 1e-6), capped at 1), without its per-call grouping,
        which costs about 0.1 ms: 5-10% of a state-MLP step. Returns the norm before clipping.
        """
        grads = [p.grad for p in self._params if p.grad is not None]
        norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
        coef = torch.clamp(self.grad_clip / (norm + 1e-6), max=1.0)
        torch._foreach_mul_(grads, coef)
        return norm

    @torch.no_grad()
    def sync_target(self) -> None:
        """Copy the online weights into the target network."""
        torch._foreach_copy_(list(self.target.parameters()), list(self.online.parameters()))

    # ------------------------------------------------------------------ weights and metrics
    @property
    def weights_version(self) -> int:
        """Version of the online weights: the number of updates applied so far."""
        return self.num_updates

    def get_weights(self) -> dict[str, np.ndarray]:
        """Online weights as read-only, contiguous CPU numpy arrays by parameter name (msgpack-able).

        Cached per :attr:`weights_version`: repeated calls between updates return the same arrays.
        """
        if self._weights_cache is not None and self._weights_cache[0] == self.num_updates:
            return self._weights_cache[1]
        weights = {}
        for k, v in self.online.state_dict().items():
            a = np.ascontiguousarray(v.detach().to("cpu", copy=True).contiguous().numpy())
            a.flags.writeable = False
            weights[k] = a
        self._weights_cache = (self.num_updates, weights)
        return weights

    def policy_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for a matching :class:`~apex_pong.agents.policy.Policy` (or QNetwork)."""
        kw = dict(self._net_kwargs)
        kw["obs_shape"] = tuple(kw["obs_shape"])
        kw["hidden"] = tuple(kw["hidden"])
        return kw

    def noisy_sigma_mean(self) -> float | None:
        """Mean |sigma| of the online noisy layers (metric ``apex_noisy_sigma_mean``); None if not noisy."""
        return noisy_sigma_mean(self.online)

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Checkpoint content: only tensors (CPU), numbers, strings, bools, lists and dicts, so that
        ``torch.load(path, weights_only=True)`` loads it. Keys: ``format``, ``network`` (the QNetwork
        kwargs), ``hyperparameters``, ``num_updates``, ``online``, ``target``, ``optimizer``."""

        def cpu(sd: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
            return {k: v.detach().to("cpu", copy=True).contiguous() for k, v in sd.items()}

        opt = self.optimizer.state_dict()
        opt_state = {
            int(i): {k: (v.detach().to("cpu", copy=True) if torch.is_tensor(v) else v) for k, v in s.items()}
            for i, s in opt["state"].items()
        }
        return {
            "format": _CHECKPOINT_FORMAT,
            "network": {
                k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in self._net_kwargs.items()
            },
            "hyperparameters": {
                "lr": self.lr,
                "adam_eps": self.adam_eps,
                "grad_clip": self.grad_clip,
                "target_update_interval": self.target_update_interval,
                "huber_delta": self.huber_delta,
                "double_q": self.double_q,
                "precision": self.precision,
            },
            "num_updates": int(self.num_updates),
            "online": cpu(self.online.state_dict()),
            "target": cpu(self.target.state_dict()),
            "optimizer": {"state": opt_state, "param_groups": opt["param_groups"]},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict` (networks, optimizer, update counter); network kwargs must match."""
        if not isinstance(state, Mapping) or state.get("format") != _CHECKPOINT_FORMAT:
            raise ValueError(
                f"checkpoint format={state.get('format') if isinstance(state, Mapping) else type(state)!r} "
                f"is invalid; allowed: {_CHECKPOINT_FORMAT}"
            )
        self._check_network(state)
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_updates = int(state["num_updates"])
        self._weights_cache = None

    def _check_network(self, state: Mapping[str, Any], skip: tuple[str, ...] = ()) -> None:
        net = dict(state["network"])
        mine = self._net_kwargs
        for key in mine:
            if key in skip:
                continue
            theirs = net.get(key)
            if isinstance(theirs, (list, tuple)):
                theirs = [type(x)(x) for x in theirs]
            if theirs != mine[key]:
                raise ValueError(
                    f"checkpoint network {key}={theirs!r} is invalid for this learner; allowed: {mine[key]!r}"
                )

    def load_weights(self, state: Mapping[str, Any]) -> None:
        """Take only the online and target networks of a :meth:`state_dict` (fine-tuning: the
        optimizer and the update counter stay this learner's); the network must match, except
        noisy layers' initial sigma_0, which only shaped the source's initialisation."""
        if not isinstance(state, Mapping) or state.get("format") != _CHECKPOINT_FORMAT:
            raise ValueError(f"checkpoint format is invalid; allowed: {_CHECKPOINT_FORMAT}")
        self._check_network(state, skip=("sigma_0",))
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self._weights_cache = None

    @classmethod
    def network_from_state_dict(cls, state: Mapping[str, Any], device: str = "cpu") -> torch.nn.Module:
        """A QNetwork or RecurrentQNetwork (eval mode) with the checkpoint's online weights, e.g.
        for greedy evaluation."""
        from apex_pong.agents.recurrent import network_from_record

        net = network_from_record(state["network"])  # a QNetwork, or RecurrentQNetwork for r2d2
        net.load_state_dict(state["online"])
        return net.to(resolve_device(device)).eval()

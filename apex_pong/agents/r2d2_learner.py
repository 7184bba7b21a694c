"""R2D2LearnerCore: the recurrent learner, one update per batch of replayed sequences.

This module owns :class:`R2D2LearnerCore`, :class:`~apex_pong.agents.learner.DQNLearnerCore`'s
counterpart for ``--algo r2d2`` (Kapturowski et al. 2019): online and target
:class:`~apex_pong.agents.recurrent.RecurrentQNetwork`, Adam, gradient clipping and target copies
are the DQN core's (inherited: weights, checkpoints, target sync, the clipping); the update is
:func:`~apex_pong.agents.r2d2_loss.r2d2_loss` over a batch of
:class:`~apex_pong.replay.sequence.SequenceAdder` sequences on the autograd path (the fused MLP
update and the scaled-input wrappers are the feed-forward network's and do not apply).

The checkpoint's ``network`` record holds ``kind = "recurrent"`` and ``lstm_size`` beside
QNetwork's keys; :func:`network_from_record` builds either network from such a record.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from apex_pong.agents.learner import PRECISIONS, DQNLearnerCore, resolve_device
from apex_pong.agents.networks import DEFAULT_HIDDEN
from apex_pong.agents.noisy import DEFAULT_SIGMA_0
from apex_pong.agents.r2d2_loss import DEFAULT_PRIORITY_ETA, r2d2_loss, sequence_tensors
from apex_pong.agents.recurrent import RECURRENT, network_from_record
from apex_pong.config.constants import lstm_size_of
from apex_pong.replay.sequence import DEFAULT_BURN_IN

__all__ = ["RECURRENT", "R2D2LearnerCore", "network_from_record", "resolve_lstm_size"]

#: The ``kind`` of a recurrent network's record (a feed-forward record has no ``kind``).


def resolve_lstm_size(lstm_size: int, obs_shape: Sequence[int]) -> int:
    """``lstm_size``, or for 0 the default of the observation (512 for pixels, 64 for state):
    :func:`apex_pong.config.lstm_size_of` for an observation of shape ``obs_shape``."""
    return lstm_size_of(lstm_size, "pixels" if len(obs_shape) == 3 else "state")


class R2D2LearnerCore(DQNLearnerCore):
    """Online + target recurrent Q-networks trained on sequences (see the module docstring).

    Args: as :class:`DQNLearnerCore` (no ``fused_mlp``, ``compile`` or ``huber_delta``: the loss
    is R2D2's squared TD error), plus ``lstm_size`` (0: the observation's default), ``burn_in``,
    ``n`` (n-step), ``gamma`` and ``eta`` (the priorities' max/mean mix).
    """

    def __init__(
        self,
        obs_shape: Sequence[int],
        num_actions: int,
        *,
        noisy: bool = False,
        dueling: bool = True,
        hidden: Sequence[int] = DEFAULT_HIDDEN,
        sigma_0: float = DEFAULT_SIGMA_0,
        lstm_size: int = 0,
        burn_in: int = DEFAULT_BURN_IN,
        n: int = 5,
        gamma: float = 0.997,
        eta: float = DEFAULT_PRIORITY_ETA,
        lr: float = 1e-4,
        adam_eps: float = 1e-3,
        grad_clip: float = 40.0,
        target_update_interval: int = 2500,
        device: str = "auto",
        precision: str = "fp32",
        seed: int | None = None,
    ) -> None:
        for name, value in (("lr", lr), ("adam_eps", adam_eps), ("grad_clip", grad_clip)):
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
        self.lr, self.adam_eps, self.grad_clip = float(lr), float(adam_eps), float(grad_clip)
        self.target_update_interval = int(target_update_interval)
        self.huber_delta = 0.0  # recorded in the checkpoint's hyperparameters: the squared loss
        self.double_q = True
        self.burn_in, self.n, self.gamma, self.eta = int(burn_in), int(n), float(gamma), float(eta)
        shape = [int(d) for d in obs_shape]
        self.frame_stack = shape[0] if len(shape) == 3 else 1
        self._net_kwargs: dict[str, Any] = {
            "kind": RECURRENT,
            "obs_shape": shape,
            "num_actions": int(num_actions),
            "noisy": bool(noisy),
            "dueling": bool(dueling),
            "hidden": [int(h) for h in hidden],
            "sigma_0": float(sigma_0),
            "lstm_size": resolve_lstm_size(lstm_size, shape),
        }
        self._gen: torch.Generator | None = None
        with torch.random.fork_rng(devices=[], enabled=seed is not None):
            if seed is not None:
                torch.manual_seed(int(seed))
            self.online = network_from_record(self._net_kwargs).to(self.device)
            self.target = network_from_record(self._net_kwargs).to(self.device)
        if seed is not None:
            self._gen = torch.Generator(device=self.device)
            self._gen.manual_seed(int(seed) + 1)
        self.target.load_state_dict(self.online.state_dict())
        self.target.requires_grad_(False)
        self.online.train()
        self.target.train()
        self._params = list(self.online.parameters())
        self.optimizer = torch.optim.Adam(self._params, lr=self.lr, eps=self.adam_eps, **self._adam_impl())
        self._fused = None
        self.compiled = False
        self.num_updates = 0
        self._weights_cache: tuple[int, dict[str, np.ndarray]] | None = None

    # ------------------------------------------------------------------ training
    def update(self, batch: Mapping[str, np.ndarray]) -> dict[str, Any]:
        """One gradient step on a batch of sampled sequences (the replay's keys, ``(B, ...)``, with
        ``weights``). Returns ``priorities`` (np.float32 ``(B,)``, R2D2's eta-mix of |TD| before
        the step), ``loss``, ``q_mean`` and ``grad_norm`` (floats; the norm before clipping)."""
        t = sequence_tensors(batch, self.device, self.frame_stack)
        if self._net_kwargs["noisy"]:
            self.online.reset_noise(self._gen)
            self.target.reset_noise(self._gen)
        with self._autocast():
            out = r2d2_loss(
                self.online, self.target, t, burn_in=self.burn_in, n=self.n, gamma=self.gamma, eta=self.eta
            )
        self.optimizer.zero_grad(set_to_none=True)
        out.loss.backward()
        grad_norm = self._clip_grad_norm()
        self.optimizer.step()
        self.num_updates += 1
        if self.num_updates % self.target_update_interval == 0:
            self.sync_target()
        stats = (
            torch.cat(
                [
                    out.loss.detach().float().view(1),
                    out.q_mean.float().view(1),
                    grad_norm.float().view(1),
                    out.priorities.float(),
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

"""A trained run's greedy policy, without the trainer: ``load_policy``, its observation contract.

``load_policy("runs/<run>")`` (or a ``checkpoint.pt``) gives a :class:`GreedyPolicy` whose
``act(obs)`` returns the action with the highest Q-value: one int for one observation, an int64
array for a batch. It is what ``apex-pong eval`` plays and what ``apex-pong export`` writes out.

Noisy nets act on their mean weights (the noise is for exploration during training; Fortunato et
al. 2017 evaluate the same way). The policy holds a plain :class:`QNetwork` whose linear layers
carry the noisy layers' ``mu`` (``weight_mu`` -> ``weight``): the same function as the noisy net
in eval mode, with half the parameters and no noise buffers, so an exported file is small.

Every policy carries its observation contract (:mod:`apex_pong.policy.contract`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from apex_pong.agents.networks import QNetwork
from apex_pong.config.constants import VECTOR_OBS_TYPES
from apex_pong.policy.contract import observation_contract

__all__ = ["GreedyPolicy", "greedy_network", "load_policy"]


def _mean_weights(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A noisy net's online state dict as a plain net's: ``*_mu`` kept and renamed, sigmas dropped."""
    out = {}
    for key, value in state.items():
        if key.endswith(("_sigma", ".eps_in", ".eps_out")):
            continue
        out[key.removesuffix("_mu")] = value
    return out


def greedy_network(learner_state: Mapping[str, Any]) -> QNetwork:
    """A plain QNetwork (eval mode, CPU) computing the checkpoint's greedy Q-values."""
    kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in learner_state["network"].items()}
    kwargs["noisy"] = False
    net = QNetwork(**kwargs)
    net.load_state_dict(_mean_weights(learner_state["online"]))
    return net.eval()


class GreedyPolicy:
    """Greedy actions of a trained Q-network (``act``), its Q-values (``q_values``) and contract."""

    def __init__(
        self,
        network: QNetwork,
        config: Mapping[str, Any],
        device: str | torch.device = "cpu",
        source: str = "",
    ) -> None:
        self.device = torch.device(device)
        self.network = network.to(self.device).eval()
        self.config = dict(config)
        self.obs_shape = tuple(int(d) for d in network.obs_shape)
        self.num_actions = int(network.num_actions)
        saved = str(self.config.get("obs", "state"))
        self.obs_type = "pixels" if network.pixels else (saved if saved in VECTOR_OBS_TYPES else "state")
        self.dtype = np.uint8 if network.pixels else np.float32
        self.source = source
        self.contract = observation_contract(self.config, self.obs_shape)

    def _batch(self, obs: Any) -> tuple[torch.Tensor, bool]:
        arr = np.asarray(obs)
        if arr.shape == self.obs_shape:
            arr, single = arr[None], True
        elif arr.ndim == len(self.obs_shape) + 1 and arr.shape[1:] == self.obs_shape:
            single = False
        else:
            raise ValueError(
                f"obs shape {arr.shape} is invalid; allowed: {self.obs_shape} (one observation) "
                f"or (N, {', '.join(str(d) for d in self.obs_shape)}) (a batch)"
            )
        if arr.dtype != self.dtype:
            if self.dtype == np.uint8 and not np.issubdtype(arr.dtype, np.integer):
                raise ValueError(f"obs dtype {arr.dtype} is invalid; allowed: uint8 pixels (0..255)")
            arr = arr.astype(self.dtype)
        return torch.as_tensor(np.ascontiguousarray(arr), device=self.device), single

    @torch.inference_mode()
    def q_values(self, obs: Any) -> np.ndarray:
        """Q-values, ``(num_actions,)`` for one observation or ``(N, num_actions)`` for a batch."""
        x, single = self._batch(obs)
        q = self.network(x).float().cpu().numpy()
        return q[0] if single else q

    @torch.inference_mode()
    def act(self, obs: Any) -> int | np.ndarray:
        """The greedy action: an int for one observation, an int64 array ``(N,)`` for a batch."""
        x, single = self._batch(obs)
        actions = self.network(x).argmax(dim=1).cpu().numpy().astype(np.int64)
        return int(actions[0]) if single else actions

    def __call__(self, obs: Any) -> int | np.ndarray:
        return self.act(obs)

    def __repr__(self) -> str:
        return (
            f"GreedyPolicy(algo={self.config.get('algo')!r}, obs_type={self.obs_type!r}, "
            f"obs_shape={self.obs_shape}, source={self.source!r})"
        )


def load_policy(run_dir_or_checkpoint: str | Path, device: str = "cpu") -> GreedyPolicy:
    """The greedy policy of a run directory or ``checkpoint.pt`` (loaded with ``weights_only=True``).

    ``device``: ``cpu`` (default), ``cuda`` or ``auto``. A missing or foreign file, or a device
    that is not there, raises ValueError.
    """
    from apex_pong.agents import resolve_device
    from apex_pong.run.rundir import load_checkpoint

    where = resolve_device(device)  # a bad or absent device: ValueError before any file is read
    payload = load_checkpoint(run_dir_or_checkpoint)
    try:
        network = greedy_network(payload["learner"])
    except (KeyError, TypeError, RuntimeError) as exc:
        raise ValueError(
            f"checkpoint {str(run_dir_or_checkpoint)!r} holds no usable network: {str(exc).splitlines()[0]}"
        ) from None
    return GreedyPolicy(network, payload["config"], device=where, source=str(run_dir_or_checkpoint))

"""A trained run's greedy policy, without the trainer: ``load_policy``, its observation contract.

``load_policy("runs/<run>")`` (or a ``checkpoint.pt``) gives a :class:`GreedyPolicy` whose
``act(obs)`` returns the action with the highest Q-value: one int for one observation, an int64
array for a batch. It is what ``apex-pong eval`` plays and what ``apex-pong export`` writes out.

Noisy nets act on their mean weights (the noise is for exploration during training; Fortunato et
al. 2017 evaluate the same way). The policy holds a plain :class:`QNetwork` whose linear layers
carry the noisy layers' ``mu`` (``weight_mu`` -> ``weight``): the same function as the noisy net
in eval mode, with half the parameters and no noise buffers, so an exported file is small.

Every policy carries its observation contract (:mod:`apex_pong.policy.contract`).

An r2d2 run's policy is recurrent (``recurrent`` True): :meth:`GreedyPolicy.step` takes the LSTM
state ``(h, c)`` with the observation and returns the next one (zeros at a game's start, from
:meth:`GreedyPolicy.initial_state`); :meth:`GreedyPolicy.act` carries it between calls itself
(:meth:`GreedyPolicy.reset` at a new game).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from apex_pong.agents.recurrent_policy import is_recurrent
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


def greedy_network(learner_state: Mapping[str, Any]) -> torch.nn.Module:
    """A plain QNetwork, or for r2d2 a RecurrentQNetwork (eval mode, CPU, no noisy layers)
    computing the checkpoint's greedy Q-values."""
    from apex_pong.agents.r2d2_learner import network_from_record

    net = network_from_record({**dict(learner_state["network"]), "noisy": False})
    net.load_state_dict(_mean_weights(learner_state["online"]))
    return net.eval()


class GreedyPolicy:
    """Greedy actions of a trained Q-network (``act``), its Q-values (``q_values``) and contract."""

    def __init__(
        self,
        network: torch.nn.Module,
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
        #: A recurrent network (r2d2) takes its LSTM state with each observation (:meth:`step`).
        self.recurrent = is_recurrent(network)
        self.state_size = int(network.lstm_size) if self.recurrent else 0
        self.contract = observation_contract(self.config, self.obs_shape, self.state_size)
        self._state: tuple[torch.Tensor, torch.Tensor] | None = None  # act()'s carried state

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

    # ------------------------------------------------------------------ recurrent state
    def initial_state(self, batch: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """A recurrent policy's state at a game's start: zeros ``(h, c)``, each float32
        ``(batch, state_size)``."""
        if not self.recurrent:
            raise ValueError("this policy is not recurrent; allowed: initial_state() of an r2d2 policy")
        zeros = np.zeros((int(batch), self.state_size), dtype=np.float32)
        return zeros, zeros.copy()

    def reset(self) -> None:
        """Start :meth:`act`'s carried state again from zeros (a new game)."""
        self._state = None

    def _state_tensors(self, state: Any, rows: int) -> tuple[torch.Tensor, torch.Tensor]:
        if state is None:
            return self.network.initial_state(rows, self.device)
        h, c = (np.asarray(s, dtype=np.float32).reshape(rows, self.state_size) for s in state)
        return torch.as_tensor(h, device=self.device), torch.as_tensor(c, device=self.device)

    @torch.inference_mode()
    def step(self, obs: Any, state: Any = None) -> tuple[Any, np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """A recurrent policy's greedy step: ``(action, q_values, (h, c))`` for ``obs`` and the state
        entering it (``(h, c)``, each ``(N, state_size)``, or ``(state_size,)`` for one
        observation; None: a game's first step, zeros). Feed the returned state back next step."""
        if not self.recurrent:
            raise ValueError("this policy is not recurrent; allowed: step() of an r2d2 policy (else act())")
        x, single = self._batch(obs)
        q, (h, c) = self.network.step(x, self._state_tensors(state, int(x.shape[0])))
        qn = q.float().cpu().numpy()
        actions = qn.argmax(axis=1).astype(np.int64)
        hn, cn = h.cpu().numpy(), c.cpu().numpy()
        if single:
            return int(actions[0]), qn[0], (hn[0], cn[0])
        return actions, qn, (hn, cn)

    def _carried(self, x: torch.Tensor, advance: bool) -> torch.Tensor:
        rows = int(x.shape[0])
        if self._state is None or int(self._state[0].shape[0]) != rows:
            self._state = self.network.initial_state(rows, self.device)
        q, state = self.network.step(x, self._state)
        if advance:
            self._state = state
        return q

    # ------------------------------------------------------------------ greedy actions
    @torch.inference_mode()
    def q_values(self, obs: Any) -> np.ndarray:
        """Q-values, ``(num_actions,)`` for one observation or ``(N, num_actions)`` for a batch (a
        recurrent policy's from :meth:`act`'s carried state, which this call does not advance)."""
        x, single = self._batch(obs)
        q = self._carried(x, advance=False) if self.recurrent else self.network(x)
        q = q.float().cpu().numpy()
        return q[0] if single else q

    @torch.inference_mode()
    def act(self, obs: Any) -> int | np.ndarray:
        """The greedy action: an int for one observation, an int64 array ``(N,)`` for a batch.

        A recurrent policy carries its state from call to call (zeros at the first call, after
        :meth:`reset` and when the batch size changes): call :meth:`reset` when a game starts, or
        use :meth:`step`, which takes and returns the state."""
        x, single = self._batch(obs)
        q = self._carried(x, advance=True) if self.recurrent else self.network(x)
        actions = q.argmax(dim=1).cpu().numpy().astype(np.int64)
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

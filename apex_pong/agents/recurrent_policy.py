"""The recurrent agent's acting policy: K games' LSTM states, epsilon-greedy or noisy actions.

:class:`RecurrentPolicy` is :class:`~apex_pong.agents.policy.Policy`'s counterpart for
``--algo r2d2``: it steps a :class:`~apex_pong.agents.recurrent.RecurrentQNetwork` one
observation per game and keeps each game's recurrent state ``(h, c)`` between calls.

- :attr:`RecurrentPolicy.state` is the state entering the next :meth:`act` (numpy ``(K, H)``
  copies): what the acting loop hands the sequence adder with the step's action.
- :meth:`RecurrentPolicy.episodes_ended` zeroes the state of the games that ended (R2D2 starts
  every episode from the zero state); the acting loop calls it after each step.
- Actions: epsilon-greedy with one epsilon for all games or one per game (as Ape-X's actors), or,
  for a noisy net, greedy on the noisy net with the noise resampled every call (epsilon ignored).
- :meth:`RecurrentPolicy.initial_priorities`: the priorities an Ape-X R2D2 actor sends with its
  sequences (:func:`apex_pong.apex.actor_setup.actor_priorities` binds the run's settings).

:class:`GreedyStepper` is the greedy counterpart for evaluation: a network in eval mode, its state
carried across the steps of K games (``reset`` on a game's first step).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from apex_pong.agents.exploration import epsilon_greedy
from apex_pong.agents.policy import load_numpy_weights
from apex_pong.agents.r2d2_loss import DEFAULT_PRIORITY_ETA, r2d2_td, sequence_priorities, sequence_tensors

__all__ = ["GreedyStepper", "RecurrentPolicy", "is_recurrent"]


def is_recurrent(network: torch.nn.Module) -> bool:
    """True for a network that steps with a recurrent state (``step``, ``initial_state``)."""
    return hasattr(network, "initial_state") and hasattr(network, "step")


class RecurrentPolicy:
    """Acting with a recurrent Q-network over K games (see the module docstring).

    Args:
        net: a :class:`~apex_pong.agents.recurrent.RecurrentQNetwork` (shared with the learner in
            one process: acting reads its current weights).
        num_envs: K, the games (rows) every :meth:`act` call gets.
        seed: seeds the epsilon draws and the noise (None: fresh entropy).
    """

    recurrent = True

    def __init__(self, net: torch.nn.Module, num_envs: int, seed: int | None = None) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} is invalid; allowed: an integer >= 1")
        self.net = net
        self.device = next(net.parameters()).device
        self.num_envs = num_envs
        self.num_actions = int(net.num_actions)
        self.noisy = bool(net.noisy)
        self._rng = np.random.default_rng(seed)
        self._torch_gen: torch.Generator | None = None
        if seed is not None:
            self._torch_gen = torch.Generator(device=self.device)
            self._torch_gen.manual_seed(int(seed))
        self._version = -1
        self.reset_state()

    @property
    def version(self) -> int:
        """Version of the weights last given to :meth:`set_weights` (-1: as built)."""
        return self._version

    def set_weights(self, weights: Mapping[str, np.ndarray], version: int) -> None:
        """Load weights from a learner's ``get_weights()`` (numpy arrays by parameter name)."""
        load_numpy_weights(self.net, weights)
        self._version = int(version)

    # ------------------------------------------------------------------ state
    def reset_state(self) -> None:
        """Every game from the zero state."""
        self._h, self._c = self.net.initial_state(self.num_envs, self.device)

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """``(h, c)``, each float32 ``(K, H)``: the state entering the next :meth:`act` (copies)."""
        return self._h.cpu().numpy().copy(), self._c.cpu().numpy().copy()

    def episodes_ended(self, done: np.ndarray) -> None:
        """Zero the state of the games where ``done`` (bool ``(K,)``) is True."""
        done = np.asarray(done, dtype=bool)
        if done.shape != (self.num_envs,):
            raise ValueError(f"done has shape {done.shape}; allowed: ({self.num_envs},)")
        if done.any():
            with torch.inference_mode():
                self._zero(done)

    def _zero(self, done: np.ndarray) -> None:
        keep = torch.from_numpy(~done).to(self.device, self._h.dtype).view(-1, 1)
        self._h, self._c = self._h * keep, self._c * keep

    # ------------------------------------------------------------------ acting
    def greedy_q(self, obs: np.ndarray) -> np.ndarray:
        """Q-values ``(K, A)`` float32 from the current states; advances them (noise resampled if noisy)."""
        arr = np.ascontiguousarray(obs)
        if arr.shape[0] != self.num_envs:
            raise ValueError(f"obs has {arr.shape[0]} rows; allowed: {self.num_envs} (one per game)")
        with torch.inference_mode():
            if self.noisy:
                self.net.reset_noise(self._torch_gen)
            q, (self._h, self._c) = self.net.step(torch.from_numpy(arr).to(self.device), (self._h, self._c))
            return q.float().cpu().numpy()

    def act(self, obs: np.ndarray, epsilon: float | np.ndarray = 0.0) -> np.ndarray:
        """Actions int64 ``(K,)``: epsilon-greedy with a scalar or per-game ``epsilon`` (noisy nets:
        greedy on the noisy net, epsilon ignored). Steps every game's state."""
        greedy = self.greedy_q(np.asarray(obs)).argmax(axis=1).astype(np.int64)
        if self.noisy:
            return greedy
        return epsilon_greedy(greedy, epsilon, self._rng, self.num_actions)

    def initial_priorities(
        self,
        batch: Mapping[str, np.ndarray],
        *,
        burn_in: int,
        n: int,
        gamma: float,
        eta: float = DEFAULT_PRIORITY_ETA,
        frame_stack: int = 4,
    ) -> np.ndarray:
        """Priorities float32 ``(M,)`` of a batch of the adder's sequences with this policy's
        network as online and target network (noisy layers on their mean weights): R2D2's
        eta-mix of the unroll's |TD| (:func:`~apex_pong.agents.r2d2_loss.r2d2_td`), what an Ape-X
        actor sends its shard with the sequences."""
        t = sequence_tensors(batch, self.device, frame_stack)
        was_training = self.net.training
        self.net.eval()
        try:
            with torch.inference_mode():
                delta, _, mask = r2d2_td(self.net, self.net, t, burn_in=burn_in, n=n, gamma=gamma)
                return sequence_priorities(delta.abs(), mask, eta).cpu().numpy().astype(np.float32)
        finally:
            self.net.train(was_training)


class GreedyStepper:
    """Greedy actions of a recurrent ``network`` over K games, its state carried across calls.

    ``actions(obs, reset)``: ``reset (K,)`` bool marks the games whose observation is their
    episode's first (their state is zeroed before the step). The caller puts the network in
    eval mode (noisy layers on their mean weights)."""

    def __init__(self, network: torch.nn.Module, num_envs: int, device: torch.device | str = "cpu") -> None:
        self.network = network
        self.device = torch.device(device)
        self.state = network.initial_state(int(num_envs), self.device)

    @torch.no_grad()
    def actions(self, obs: np.ndarray, reset: np.ndarray | None = None) -> np.ndarray:
        x = torch.as_tensor(np.ascontiguousarray(obs), device=self.device)
        flags = None if reset is None else torch.as_tensor(np.asarray(reset, dtype=bool), device=self.device)
        q, self.state = self.network.step(x, self.state, flags)
        return q.argmax(dim=1).cpu().numpy()

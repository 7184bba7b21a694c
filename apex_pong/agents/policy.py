"""The actor-side :class:`Policy` (acting and Ape-X initial priorities), and the schedules.

- :class:`Policy`: a CPU (or GPU) copy of the Q-network for actors: epsilon-greedy or noisy-greedy
  actions for a batch of K observations, weight updates with a version, and the initial priorities
  |TD| of a transition batch computed with the same formula as the learner (:mod:`losses`).
- ``exp_epsilon``, ``linear_epsilon``, ``apex_epsilons``: the exploration schedules, defined in
  :mod:`apex_pong.agents.exploration` (no torch there) and importable from here as before.
- State observations have a torch-free twin of :class:`Policy`,
  :class:`apex_pong.agents.numpy_policy.NumpyMLPPolicy`: the Ape-X actors use it.

Departures from the paper:

- The paper's decay constant "k=1000k" is read as 1,000,000 env steps (see :mod:`exploration`).
  ``t`` is whatever env-step counter the caller owns (all games of the sequential trainer summed).
  A floor (default 0.01) keeps some exploration; the paper lets eps go to 0.
- Noisy nets act greedily on the noisy network with the noise resampled on every ``act`` call (one
  noise sample for all K rows of the call); epsilon is ignored (paper section 4.7).
- Initial priorities use the policy's single network as both online and target network (actors
  hold no target network), with the noise-free mean weights for noisy nets.

Threads: :class:`Policy` never calls ``torch.set_num_threads``. An actor process should call
``torch.set_num_threads(1)`` itself (many actors share the cores; batch-K inference is small).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from apex_pong.agents.exploration import apex_epsilons, epsilon_greedy, exp_epsilon, linear_epsilon
from apex_pong.agents.fused_mlp import FusedMLPUpdate, plain_mlp_q
from apex_pong.agents.losses import batch_tensors, double_q_td
from apex_pong.agents.networks import DEFAULT_HIDDEN, QNetwork
from apex_pong.agents.noisy import DEFAULT_SIGMA_0

__all__ = ["Policy", "apex_epsilons", "exp_epsilon", "linear_epsilon", "load_numpy_weights"]


def load_numpy_weights(net: torch.nn.Module, weights: Mapping[str, np.ndarray]) -> None:
    """Load numpy arrays by parameter name (a learner's ``get_weights()``) into ``net``, strictly."""
    with warnings.catch_warnings():
        # Arrays decoded from msgpack are read-only; load_state_dict only reads them (it copies).
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        state = {k: torch.from_numpy(np.asarray(v)) for k, v in weights.items()}
        net.load_state_dict(state, strict=True)


class Policy:
    """The actor's copy of the Q-network.

    Args:
        obs_shape, num_actions, noisy, dueling, hidden, sigma_0: as :class:`QNetwork` (as the learner's).
        device: where inference runs ('cpu' for actors; 'cuda' is accepted).
        seed: seeds the epsilon-greedy draws and the noise (None: fresh entropy).
    """

    def __init__(
        self,
        obs_shape: Sequence[int],
        num_actions: int,
        noisy: bool = False,
        dueling: bool = False,
        hidden: Sequence[int] = DEFAULT_HIDDEN,
        device: str = "cpu",
        sigma_0: float = DEFAULT_SIGMA_0,
        seed: int | None = None,
    ) -> None:
        self.device = torch.device(device)
        self.net = QNetwork(
            obs_shape, num_actions, noisy=noisy, dueling=dueling, hidden=hidden, sigma_0=sigma_0
        )
        self.net.to(self.device).requires_grad_(False)
        # Plain nets act in eval mode; noisy nets stay in train mode so that their noise is used.
        self.net.train(self.net.noisy)
        self.num_actions = int(num_actions)
        self.noisy = bool(noisy)
        self._rng = np.random.default_rng(seed)
        self._torch_gen: torch.Generator | None = None
        if seed is not None:
            self._torch_gen = torch.Generator(device=self.device)
            self._torch_gen.manual_seed(int(seed))
        self._version = -1
        # MLPs act through the same addmm chain without module calls (bit for bit net(x)).
        self._plain_mlp = FusedMLPUpdate.supports(self.net)

    @classmethod
    def sharing(cls, net: QNetwork, seed: int | None = None) -> Policy:
        """A policy that acts with `net` itself (no copy): the sequential trainer acts with the
        learner's online network, as one process needs no weight transfers."""
        policy = cls.__new__(cls)
        policy.device = next(net.parameters()).device
        policy.net = net
        policy.num_actions = int(net.num_actions)
        policy.noisy = bool(net.noisy)
        policy._rng = np.random.default_rng(seed)
        policy._torch_gen = None
        if seed is not None:
            policy._torch_gen = torch.Generator(device=policy.device)
            policy._torch_gen.manual_seed(int(seed))
        policy._version = -1
        policy._plain_mlp = FusedMLPUpdate.supports(net)
        return policy

    @property
    def version(self) -> int:
        """Version of the weights last given to :meth:`set_weights` (-1: still the random init)."""
        return self._version

    def set_weights(self, weights: Mapping[str, np.ndarray], version: int) -> None:
        """Load weights from ``DQNLearnerCore.get_weights()`` (numpy arrays by parameter name)."""
        load_numpy_weights(self.net, weights)
        self._version = int(version)

    def get_weights(self) -> dict[str, np.ndarray]:
        """The policy's weights as CPU numpy copies (same keys as the learner's)."""
        return {k: v.detach().cpu().numpy().copy() for k, v in self.net.state_dict().items()}

    def greedy_q(self, obs: np.ndarray) -> np.ndarray:
        """Q-values ``(K, A)`` float32 of the network as used for acting (noise resampled if noisy)."""
        with torch.inference_mode():
            if self.noisy:
                self.net.reset_noise(self._torch_gen)
            x = torch.from_numpy(np.ascontiguousarray(obs)).to(self.device)
            q = plain_mlp_q(self.net, x) if self._plain_mlp else self.net(x)
            return q.float().cpu().numpy()

    def act(self, obs: np.ndarray, epsilon: float | np.ndarray = 0.0) -> np.ndarray:
        """Actions int64 ``(K,)`` for a batch of K observations ``(K, *obs_shape)``.

        Epsilon-greedy (paper eq. 15: with probability epsilon a uniformly random action) with a
        scalar or per-row ``epsilon`` in [0, 1]. Noisy nets: greedy on the noisy net, epsilon ignored.
        """
        greedy = self.greedy_q(np.asarray(obs)).argmax(axis=1).astype(np.int64)
        if self.noisy:
            return greedy
        return epsilon_greedy(greedy, epsilon, self._rng, self.num_actions)

    def initial_priorities(self, batch: Mapping[str, np.ndarray]) -> np.ndarray:
        """Ape-X initial priorities |TD| float32 ``(B,)`` of a transition batch, with this policy's weights.

        ``batch`` holds ``obs``, ``next_obs``, ``action``, ``reward``, ``discount`` (sampled format) or the
        pixel wire format (``frames``, ``obs_idx``, ``next_obs_idx``). The network serves as both online
        and target network; noisy layers use their mean weights. Same TD code as the learner's loss.
        """
        t = batch_tensors(batch, self.device)
        was_training = self.net.training
        self.net.eval()
        try:
            with torch.inference_mode():
                delta, _ = double_q_td(
                    self.net, self.net, t["obs"], t["action"], t["reward"], t["discount"], t["next_obs"]
                )
                return delta.abs().cpu().numpy().astype(np.float32, copy=False)
        finally:
            self.net.train(was_training)

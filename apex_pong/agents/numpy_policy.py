"""The actor's policy for state observations, in numpy: :class:`Policy`'s MLP without torch.

An Ape-X actor on state observations acts on a batch of K games (8 by default) through an MLP
of two hidden layers, and scores its transitions' initial priorities with the same network. None of
that needs torch, whose import alone costs 1.3-1.8 s of CPU and about 200 MB of memory in each
actor process, at the moment the learner (which does need it) starts beside them.
:class:`NumpyMLPPolicy` is that network in numpy:

- the same parameters under the same names as the learner's ``QNetwork`` (``torso.layers.0.weight``,
  ``head.value.weight_mu``, ...), so ``set_weights`` takes what ``DQNLearnerCore.get_weights()``
  publishes and ``get_weights`` gives the same keys back;
- the same function: ReLU layers, a plain or dueling head (Q = V + A - mean A), noisy layers as
  ``mu + sigma * (eps_out outer eps_in)`` with factorised noise ``f(x) = sgn(x) sqrt(|x|)``
  (Fortunato et al. 2017, eq. 11), resampled on every ``act`` / ``greedy_q`` call;
- the same initial priorities: |y - Q(s, a)| with ``y = R + d * Q(s', argmax Q(s', .))``, the one
  network serving as online and target network, noisy layers on their mean weights.

The random numbers are numpy's (``numpy.random.Generator``), so a seeded actor draws other noise
and epsilon coins than a torch :class:`Policy` with the same seed would; the distributions are
the same. Float32 throughout; the sums may round differently from torch's in the last bits.
Pixels keep the torch :class:`Policy` (a CNN).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from apex_pong.agents.exploration import epsilon_greedy

__all__ = ["NumpyMLPPolicy"]


class _Layer:
    """One fully connected layer's parameters (float32), plain or noisy."""

    __slots__ = ("bias_mu", "bias_sigma", "in_features", "name", "out_features", "weight_mu", "weight_sigma")

    def __init__(self, name: str, in_features: int, out_features: int, noisy: bool) -> None:
        self.name = name
        self.in_features = int(in_features)
        self.out_features = int(out_features)
        self.weight_mu = np.zeros((out_features, in_features), np.float32)
        self.bias_mu = np.zeros(out_features, np.float32)
        self.weight_sigma = np.zeros((out_features, in_features), np.float32) if noisy else None
        self.bias_sigma = np.zeros(out_features, np.float32) if noisy else None

    def keys(self) -> dict[str, str]:
        """State-dict key -> attribute, as QNetwork names them."""
        if self.weight_sigma is None:
            return {f"{self.name}.weight": "weight_mu", f"{self.name}.bias": "bias_mu"}
        names = ("weight_mu", "weight_sigma", "bias_mu", "bias_sigma")
        return {f"{self.name}.{attr}": attr for attr in names}

    def forward(self, x: np.ndarray, eps: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
        y = x @ self.weight_mu.T
        y += self.bias_mu
        if eps is not None and self.weight_sigma is not None:
            # (mu + sigma * outer(eps_out, eps_in)) x = mu x + eps_out * (sigma (eps_in * x)): for
            # K of 8 rows, two matmuls cost less than building the q x p noisy weight first.
            eps_out, eps_in = eps
            y += eps_out * ((x * eps_in) @ self.weight_sigma.T + self.bias_sigma)
        return y


class NumpyMLPPolicy:
    """The actor's copy of a state-observation Q-network, in numpy (see the module docstring).

    Args:
        obs_shape: ``(D,)``, the state vector's size.
        num_actions, noisy, dueling, hidden, sigma_0: as :class:`~apex_pong.agents.QNetwork`;
            ``hidden`` and ``sigma_0`` have no defaults here: the caller passes its run's
            (``TrainConfig.hidden``, ``TrainConfig.noisy_sigma0``), so no second copy of the
            network's defaults can drift from the learner's.
        seed: seeds the initial weights, the epsilon-greedy draws and the noise (None: fresh entropy).

    The same interface as :class:`~apex_pong.agents.Policy`: ``act``, ``greedy_q``,
    ``initial_priorities``, ``set_weights`` / ``get_weights`` and ``version``.
    """

    def __init__(
        self,
        obs_shape: Sequence[int],
        num_actions: int,
        noisy: bool = False,
        dueling: bool = False,
        *,
        hidden: Sequence[int],
        sigma_0: float,
        seed: int | None = None,
    ) -> None:
        obs_shape = tuple(int(d) for d in obs_shape)
        if len(obs_shape) != 1 or obs_shape[0] < 1:
            raise ValueError(f"obs_shape={obs_shape} is invalid; allowed: (D,) with D >= 1 (state vectors)")
        if num_actions < 1:
            raise ValueError(f"num_actions={num_actions} is invalid; allowed: >= 1")
        hidden = tuple(int(h) for h in hidden)
        if any(h < 1 for h in hidden):
            raise ValueError(f"hidden={hidden} is invalid; allowed: sizes >= 1")
        if not sigma_0 > 0:
            raise ValueError(f"sigma_0={sigma_0} is invalid; allowed: > 0")
        self.obs_shape = obs_shape
        self.num_actions = int(num_actions)
        self.noisy = bool(noisy)
        self.dueling = bool(dueling)
        self.sigma_0 = float(sigma_0)
        self._rng = np.random.default_rng(seed)
        self._noise_rng = np.random.default_rng(None if seed is None else [int(seed), 1])
        self.torso: list[_Layer] = []
        last = obs_shape[0]
        for i, h in enumerate(hidden):
            self.torso.append(_Layer(f"torso.layers.{2 * i}", last, h, self.noisy))  # ReLUs between
            last = h
        if self.dueling:
            self.head = [
                _Layer("head.value", last, 1, self.noisy),
                _Layer("head.advantage", last, self.num_actions, self.noisy),
            ]
        else:
            self.head = [_Layer("head.q", last, self.num_actions, self.noisy)]
        self.layers = self.torso + self.head  # QNetwork's module order (the noise draw's order)
        sizes = [m.out_features for m in self.layers] + [m.in_features for m in self.layers]
        self._noise_size = sum(sizes)
        self._noise_splits = np.cumsum(sizes)[:-1]  # once: _draw_noise runs on every act
        self._init_weights(np.random.default_rng(None if seed is None else [int(seed), 2]))
        self._version = -1

    def _init_weights(self, rng: np.random.Generator) -> None:
        """QNetwork's initialisations: nn.Linear's U(+-1/sqrt(p)) for weights and biases (noisy:
        the mu, and sigma = sigma_0 / sqrt(p), Fortunato et al. 2017, section 3.2)."""
        for m in self.layers:
            bound = 1.0 / math.sqrt(m.in_features)
            m.weight_mu[...] = rng.uniform(-bound, bound, m.weight_mu.shape)
            m.bias_mu[...] = rng.uniform(-bound, bound, m.bias_mu.shape)
            if m.weight_sigma is not None:
                m.weight_sigma.fill(self.sigma_0 * bound)
                m.bias_sigma.fill(self.sigma_0 * bound)

    # ------------------------------------------------------------------ weights
    @property
    def version(self) -> int:
        """Version of the weights last given to :meth:`set_weights` (-1: still the random init)."""
        return self._version

    def set_weights(self, weights: Mapping[str, np.ndarray], version: int) -> None:
        """Load weights from ``DQNLearnerCore.get_weights()`` (numpy arrays by parameter name);
        every key of this network is needed, and no other (as ``load_state_dict(strict=True)``)."""
        expected = {key: (m, attr) for m in self.layers for key, attr in m.keys().items()}
        if set(weights) != set(expected):
            missing = sorted(set(expected) - set(weights))
            unexpected = sorted(set(weights) - set(expected))
            raise ValueError(f"weights do not fit this network: missing {missing}, unexpected {unexpected}")
        loaded = {}
        for key, (m, attr) in expected.items():
            value = np.asarray(weights[key], dtype=np.float32)
            if value.shape != getattr(m, attr).shape:
                raise ValueError(
                    f"weights[{key!r}] has shape {value.shape}; allowed: {getattr(m, attr).shape}"
                )
            loaded[(m, attr)] = value
        for (m, attr), value in loaded.items():  # all checked first: a bad dict changes nothing
            getattr(m, attr)[...] = value
        self._version = int(version)

    def get_weights(self) -> dict[str, np.ndarray]:
        """The policy's weights as numpy copies (the learner's keys)."""
        return {key: getattr(m, attr).copy() for m in self.layers for key, attr in m.keys().items()}

    # ------------------------------------------------------------------ acting
    def _draw_noise(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """One draw for the whole network: every layer's eps_out (in module order), then every
        layer's eps_in, each f(x) = sgn(x) sqrt(|x|) of x ~ N(0, 1)."""
        x = self._noise_rng.standard_normal(self._noise_size, dtype=np.float32)
        x = np.copysign(np.sqrt(np.abs(x)), x)
        parts = np.split(x, self._noise_splits)
        n = len(self.layers)
        return list(zip(parts[:n], parts[n:], strict=True))

    def _q(self, obs: np.ndarray, noise: list[tuple[np.ndarray, np.ndarray]] | None) -> np.ndarray:
        h = np.asarray(obs, dtype=np.float32)
        if h.ndim != 2 or h.shape[1] != self.obs_shape[0]:
            raise ValueError(f"obs of shape {h.shape} is invalid; allowed: (K, {self.obs_shape[0]})")
        for i, m in enumerate(self.torso):
            h = m.forward(h, None if noise is None else noise[i])
            np.maximum(h, 0.0, out=h)
        t = len(self.torso)
        if self.dueling:
            v = self.head[0].forward(h, None if noise is None else noise[t])
            a = self.head[1].forward(h, None if noise is None else noise[t + 1])
            return v + a - a.mean(axis=1, keepdims=True)
        return self.head[0].forward(h, None if noise is None else noise[t])

    def greedy_q(self, obs: np.ndarray) -> np.ndarray:
        """Q-values ``(K, A)`` float32 of the network as used for acting (noise resampled if noisy)."""
        return self._q(obs, self._draw_noise() if self.noisy else None)

    def act(self, obs: np.ndarray, epsilon: float | np.ndarray = 0.0) -> np.ndarray:
        """Actions int64 ``(K,)`` for K observations ``(K, D)``: epsilon-greedy with a scalar or
        per-row ``epsilon`` in [0, 1]; noisy nets act greedily on the noisy net, epsilon ignored."""
        greedy = self.greedy_q(obs).argmax(axis=1).astype(np.int64)
        if self.noisy:
            return greedy
        return epsilon_greedy(greedy, epsilon, self._rng, self.num_actions)

    def initial_priorities(self, batch: Mapping[str, np.ndarray]) -> np.ndarray:
        """Ape-X initial priorities |TD| float32 ``(B,)`` of a state transition batch (``obs``,
        ``next_obs``, ``action``, ``reward``, ``discount``): this network as online and target
        network, noisy layers on their mean weights (as :meth:`Policy.initial_priorities`)."""
        if "obs" not in batch:
            raise ValueError(f"batch keys {sorted(batch)} are invalid; allowed: 'obs'/'next_obs' (state)")
        q_next = self._q(batch["next_obs"], None)
        # Double Q with one network: the online argmax, valued by the same network (its max).
        discount = np.asarray(batch["discount"], np.float32)
        y = np.asarray(batch["reward"], np.float32) + discount * q_next.max(axis=1)
        q = self._q(batch["obs"], None)
        action = np.asarray(batch["action"]).astype(np.int64).reshape(-1)
        q_sa = q[np.arange(q.shape[0]), action]
        return np.abs(y - q_sa).astype(np.float32, copy=False)

"""Exploration schedules and the epsilon-greedy draw, without torch (actors import them).

- ``exp_epsilon(t, eps0, k, floor)``: the paper's eps = eps0 * exp(-t / k) (section 4.4), with a floor;
- ``linear_epsilon(t, start, end, decay_steps)``: the common linear decay (Mnih et al. 2015);
- ``apex_epsilons(num_actors, base, alpha)``: Ape-X's per-actor eps_i = base^(1 + alpha i/(N-1))
  (Horgan et al. 2018, section 4.1: base 0.4, alpha 7);
- ``epsilon_greedy(greedy, epsilon, rng, num_actions)``: with probability epsilon (a scalar or one
  per row) a uniformly random action instead of the greedy one (paper eq. 15).

The paper's decay constant "k=1000k" is ambiguous (1,000 or 1,000 x 1,000 steps). Here ``k`` is
counted in env steps (one step of one game), default 1,000,000 (reading "1000k" as 1000
thousand); pass ``k=1000`` for the other reading.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["apex_epsilons", "epsilon_greedy", "exp_epsilon", "linear_epsilon"]


def _check_unit(name: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name}={value} is invalid; allowed: 0 <= {name} <= 1")


def exp_epsilon(t: float, eps0: float = 1.0, k: float = 1_000_000.0, floor: float = 0.01) -> float:
    """The paper's schedule, ``max(floor, eps0 * exp(-t / k))`` (section 4.4: eps0 = 1.0, "k=1000k").

    ``t`` and ``k`` are in env steps; see the module docstring for the reading of "1000k".
    """
    if t < 0:
        raise ValueError(f"t={t} is invalid; allowed: t >= 0 (env steps)")
    if not k > 0:
        raise ValueError(f"k={k} is invalid; allowed: k > 0 (env steps)")
    _check_unit("eps0", eps0)
    _check_unit("floor", floor)
    return max(float(floor), float(eps0) * math.exp(-float(t) / float(k)))


def linear_epsilon(t: float, start: float = 1.0, end: float = 0.01, decay_steps: float = 100_000.0) -> float:
    """Linear decay from ``start`` to ``end`` over ``decay_steps`` env steps, then ``end``.

    The Nature DQN's schedule (Mnih et al. 2015: 1.0 -> 0.1 over 1M frames); defaults are this project's.
    """
    if t < 0:
        raise ValueError(f"t={t} is invalid; allowed: t >= 0 (env steps)")
    if not decay_steps > 0:
        raise ValueError(f"decay_steps={decay_steps} is invalid; allowed: decay_steps > 0 (env steps)")
    _check_unit("start", start)
    _check_unit("end", end)
    frac = min(1.0, float(t) / float(decay_steps))
    return float(start) + frac * (float(end) - float(start))


def apex_epsilons(num_actors: int, base: float = 0.4, alpha: float = 7.0) -> np.ndarray:
    """Ape-X per-actor epsilons ``eps_i = base^(1 + alpha * i / (N - 1))``, i = 0..N-1; N = 1 gives base.

    Horgan et al. 2018, section 4.1 (Atari): base 0.4, alpha 7. Returns float64 ``(num_actors,)``.
    """
    if int(num_actors) != num_actors or num_actors < 1:
        raise ValueError(f"num_actors={num_actors} is invalid; allowed: an integer >= 1")
    if not 0.0 < base < 1.0:
        raise ValueError(f"base={base} is invalid; allowed: 0 < base < 1")
    if alpha < 0:
        raise ValueError(f"alpha={alpha} is invalid; allowed: alpha >= 0")
    n = int(num_actors)
    if n == 1:
        return np.array([float(base)])
    i = np.arange(n, dtype=np.float64)
    return float(base) ** (1.0 + float(alpha) * i / (n - 1))


def epsilon_greedy(
    greedy: np.ndarray, epsilon: float | np.ndarray, rng: np.random.Generator, num_actions: int
) -> np.ndarray:
    """``greedy`` int64 ``(K,)`` with each row replaced, with probability ``epsilon`` (a scalar or
    ``(K,)``, each in [0, 1]), by a uniformly random action of ``num_actions``."""
    k = greedy.shape[0]
    eps = np.asarray(epsilon, dtype=np.float64)
    if eps.ndim not in (0, 1) or (eps.ndim == 1 and eps.shape[0] != k):
        raise ValueError(f"epsilon of shape {eps.shape} is invalid; allowed: a scalar or shape ({k},)")
    if np.any(eps < 0) or np.any(eps > 1):
        raise ValueError(f"epsilon={epsilon} is invalid; allowed: 0 <= epsilon <= 1")
    if not np.any(eps > 0):
        return greedy
    explore = rng.random(k) < eps
    random_actions = rng.integers(0, num_actions, size=k, dtype=np.int64)
    return np.where(explore, random_actions, greedy)

"""A scripted frame-stacking vector env for the replay tests (same-step autoreset)."""

from __future__ import annotations

import numpy as np


class FakeVectorEnv:
    """Scripted K-env rollout with same-step autoreset; records every episode for the reference.

    State obs are [env, episode, t]; pixel obs stack the last S frames of the episode's frame list
    (S random frames at reset, then one random frame per step), exactly as a frame-stacking env.
    """

    def __init__(self, k: int, pixels: bool, s: int, seed: int, p_end: float) -> None:
        self.k, self.pixels, self.s, self.p_end = k, pixels, s, p_end
        self.rng = np.random.default_rng(seed)
        self.episode = np.zeros(k, dtype=np.int64)
        self.t = np.zeros(k, dtype=np.int64)
        self.frames: list[list[np.ndarray]] = [[] for _ in range(k)]
        self.current: list[dict] = [{} for _ in range(k)]
        self.done_episodes: list[dict] = []
        self.frames_made = 0

    def _frame(self) -> np.ndarray:
        self.frames_made += 1
        return self.rng.integers(0, 256, (5, 6), dtype=np.uint8)

    def _obs(self, i: int) -> np.ndarray:
        if self.pixels:
            return np.stack(self.frames[i][-self.s :])
        return np.array([i, self.episode[i], self.t[i]], dtype=np.float32)

    def _start(self, i: int) -> np.ndarray:
        self.t[i] = 0
        if self.pixels:
            self.frames[i] = [self._frame() for _ in range(self.s)]
        obs = self._obs(i)
        self.current[i] = {"obs": [obs], "actions": [], "rewards": [], "end": None}
        return obs

    def reset(self) -> np.ndarray:
        return np.stack([self._start(i) for i in range(self.k)])

    def step(self, actions: np.ndarray):
        rewards = self.rng.normal(size=self.k).round(2)
        ends = self.rng.random(self.k) < self.p_end
        term = ends & (self.rng.random(self.k) < 0.5)
        trunc = ends & ~term
        nxt, final = (
            [],
            np.zeros((self.k, *self._obs(0).shape), dtype=np.uint8 if self.pixels else np.float32),
        )
        for i in range(self.k):
            self.t[i] += 1
            if self.pixels:
                self.frames[i].append(self._frame())
            obs = self._obs(i)
            ep = self.current[i]
            ep["actions"].append(int(actions[i]))
            ep["rewards"].append(float(rewards[i]))
            ep["obs"].append(obs)
            if ends[i]:
                ep["end"] = "terminated" if term[i] else "truncated"
                self.done_episodes.append(ep)
                final[i] = obs
                self.episode[i] += 1
                obs = self._start(i)
            nxt.append(obs)
        return np.stack(nxt), rewards, term, trunc, final

    def reference(self, n: int, gamma: float) -> list[tuple]:
        """Every transition the adder must have emitted: finished episodes fully, running ones'
        full windows only."""
        out = []
        for ep in [*self.done_episodes, *self.current]:
            length = len(ep["rewards"])
            for t in range(length):
                k = min(n, length - t)
                if k < n and ep["end"] is None:
                    continue
                ret = sum(gamma**j * ep["rewards"][t + j] for j in range(k))
                hits_end = t + k == length and ep["end"] is not None
                disc = 0.0 if hits_end and ep["end"] == "terminated" else gamma**k
                out.append(transition_key(ep["obs"][t], ep["actions"][t], ret, disc, ep["obs"][t + k]))
        return out


def transition_key(
    obs: np.ndarray, action: int, reward: float, discount: float, next_obs: np.ndarray
) -> tuple:
    """Exact identity first (observations, action), then the numbers (compared with a tolerance)."""
    return (obs.tobytes(), next_obs.tobytes(), int(action), float(reward), float(discount))

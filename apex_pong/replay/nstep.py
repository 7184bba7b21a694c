"""The n-step adder: turns K parallel env steps into n-step transitions in the replay wire format.

This module owns the accumulation between the vector env and replay: per env the last n
rewards, actions and observations (or, for pixels, the last ``n + S`` frames), and the rule
for what an n-step transition is (``docs/internals.md``, transition batches):

- ``reward = sum_{k < m} gamma^k r_{t+k}`` over the ``m <= n`` steps taken inside the episode;
- ``discount = gamma^m``, or 0.0 when the episode *terminated* within those steps; a
  *truncated* episode keeps ``gamma^m`` and bootstraps from its final observation;
- at an episode's end the shorter tail transitions (``m = n - 1, ..., 1``) are emitted too (as
  Acme's adders do; CleanRL-style buffers drop them), so every step of every episode starts
  exactly one transition, and no transition spans two episodes.

The vector env autoresets in the same step: for an env that ended, ``next_obs[i]`` is already
the first observation of its next episode, and ``final_obs[i]`` the last one of the finished
episode; the adder bootstraps from the latter and starts the next episode from the former.

Pixels: the adder keeps each env's frames once (the ``S`` frames of the episode's first
observation, then the newest frame of every step) and emits each batch self-contained: its
``frames`` are the distinct frames its transitions need, ``obs_idx`` / ``next_obs_idx`` index
them. ``frame_ids`` (this adder's frame counter) and ``stream`` (a random id per adder) let the
replay keep a frame that several batches carry only once.

Everything is vectorised over the K envs; the only Python work per step is a handful of numpy
calls (the tail transitions of envs that ended are built by the same masked arithmetic).
"""

from __future__ import annotations

import secrets
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["NStepAdder", "final_obs_rows", "pixel_obs"]


def _int_at_least(name: str, value: object, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name}={value!r} is invalid; allowed: an integer >= {low}")
    return int(value)


def pixel_obs(obs: npt.ArrayLike, num_envs: int, frame_stack: int) -> np.ndarray:
    """``obs`` as K stacks of pixel frames, uint8 ``(K, frame_stack, H, W)``; ValueError otherwise."""
    arr = np.asarray(obs)
    if arr.ndim != 4 or arr.shape[:2] != (num_envs, frame_stack) or arr.dtype != np.uint8:
        raise ValueError(
            f"obs is {arr.dtype} {arr.shape}; allowed: uint8 ({num_envs}, {frame_stack}, H, W) for pixels"
        )
    return arr


class NStepAdder:
    """n-step transitions from ``num_envs`` envs stepped together.

    Use::

        adder = NStepAdder(num_envs=K, n=3, gamma=0.99, obs_type="state")
        obs, _ = venv.reset(seed=0)
        adder.reset(obs)
        while ...:
            obs, reward, terminated, truncated, info = venv.step(actions)
            batch = adder.add(actions, reward, terminated, truncated, obs, info.get("final_obs"))
            if batch is not None:
                replay.add(batch)

    ``final_obs`` may be the env's full ``(K, *obs_shape)`` array (rows of envs that did not end are
    ignored), an object array / list of K entries, or just the rows of the envs that ended, in env
    order. Transitions in a batch are ordered by env, then by start step.
    """

    def __init__(
        self,
        num_envs: int,
        n: int,
        gamma: float,
        obs_type: str = "state",
        frame_stack: int = 4,
        *,
        stream_id: int | None = None,
    ) -> None:
        self.num_envs = _int_at_least("num_envs", num_envs, 1)
        self.n = _int_at_least("n", n, 1)
        gamma = float(gamma)
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma={gamma!r} is invalid; allowed: 0 <= gamma <= 1")
        self.gamma = gamma
        if obs_type not in ("state", "pixels"):
            raise ValueError(f"obs_type={obs_type!r} is invalid; allowed: 'state', 'pixels'")
        self.obs_type = obs_type
        self.frame_stack = _int_at_least("frame_stack", frame_stack, 1)
        self.stream_id = secrets.randbits(62) if stream_id is None else int(stream_id)
        n_ = self.n
        # _returns[s, j]: weight of aligned reward column s in the return of a transition starting
        # at column j (gamma^(s - j) for s >= j). Column n - 1 is always the newest step.
        diff = np.arange(n_)[:, None] - np.arange(n_)[None, :]
        self._returns = np.where(diff >= 0, gamma ** np.maximum(diff, 0), 0.0)
        self._discounts = gamma ** (n_ - np.arange(n_, dtype=np.float64))  # gamma^k for column j
        self._cols = np.arange(n_)
        self._env = np.arange(self.num_envs)
        self._obs_shape: tuple[int, ...] | None = None
        self._next_frame_id = 0  # never restarts (see reset)
        self.transitions = 0  # emitted so far

    # ------------------------------------------------------------------------------------------
    @property
    def obs_shape(self) -> tuple[int, ...] | None:
        """The per-env observation shape, known after :meth:`reset`."""
        return self._obs_shape

    def reset(self, obs: npt.ArrayLike) -> None:
        """Start all K episodes from ``obs`` ``(K, *obs_shape)``; drops anything pending."""
        k, n = self.num_envs, self.n
        if self.obs_type == "pixels":
            arr = pixel_obs(obs, k, self.frame_stack)
            self._obs_shape = tuple(arr.shape[1:])
            s = self.frame_stack
            self._window = s + n  # frames a pending transition can need: its obs .. the newest obs
            self._frames = np.zeros((k, self._window, *arr.shape[2:]), dtype=np.uint8)
            self._frame_ids = np.zeros((k, self._window), dtype=np.int64)
            # Frame ids keep counting across resets: with the same stream id, restarting them
            # would make the replay take a new episode's frames for old ones it still holds.
            self._frames[:, :s] = arr
            self._frame_ids[:, :s] = self._new_ids(k * s).reshape(k, s)
            self._stack = np.arange(s)
        else:
            arr = np.asarray(obs, dtype=np.float32)
            if arr.ndim < 2 or arr.shape[0] != k:
                raise ValueError(f"obs has shape {arr.shape}; allowed: ({k}, D) for state observations")
            self._obs_shape = tuple(arr.shape[1:])
            self._obs_hist = np.zeros((k, n, *self._obs_shape), dtype=np.float32)
            self._cur_obs = arr.copy()
        self._actions = np.zeros((k, n), dtype=np.int64)
        self._rewards = np.zeros((k, n), dtype=np.float64)
        self._length = np.zeros(k, dtype=np.int64)  # steps taken in each env's current episode
        self._t = 0  # vector steps since reset: column t % n holds step t

    def _new_ids(self, count: int) -> np.ndarray:
        ids = np.arange(self._next_frame_id, self._next_frame_id + count, dtype=np.int64)
        self._next_frame_id += count
        return ids

    # ------------------------------------------------------------------------------------------
    def add(
        self,
        action: npt.ArrayLike,
        reward: npt.ArrayLike,
        terminated: npt.ArrayLike,
        truncated: npt.ArrayLike,
        next_obs: npt.ArrayLike,
        final_obs: Any = None,
    ) -> dict[str, np.ndarray] | None:
        """Record one vector step; the transitions it completed as one batch, or None."""
        if self._obs_shape is None:
            raise RuntimeError("NStepAdder.add() before reset(obs); call reset with the first observations")
        k, n = self.num_envs, self.n
        action = self._per_env("action", action, np.int64)
        reward = self._per_env("reward", reward, np.float64)
        terminated = self._per_env("terminated", terminated, bool)
        truncated = self._per_env("truncated", truncated, bool)
        pixels = self.obs_type == "pixels"
        next_obs = np.asarray(next_obs) if pixels else np.asarray(next_obs, dtype=np.float32)
        if next_obs.shape != (k, *self._obs_shape) or (pixels and next_obs.dtype != np.uint8):
            raise ValueError(
                f"next_obs is {next_obs.dtype} {next_obs.shape}"
                f"; allowed: ({k}, {', '.join(map(str, self._obs_shape))})" + (" uint8" if pixels else "")
            )
        ended = terminated | truncated
        any_ended = bool(ended.any())
        final_rows = final_obs_rows(final_obs, ended, self._obs_shape, pixels) if any_ended else None

        col = self._t % n
        self._actions[:, col] = action
        self._rewards[:, col] = reward
        if not pixels:
            self._obs_hist[:, col] = self._cur_obs
        self._length += 1
        length = self._length

        if pixels:
            s = self.frame_stack
            newest = next_obs[:, -1]
            if any_ended:
                newest = newest.copy()
                newest[ended] = final_rows[:, -1]
            slot = (length + s - 1) % self._window
            self._frames[self._env, slot] = newest
            self._frame_ids[self._env, slot] = self._new_ids(k)

        # Which (env, start column) pairs complete now: a full n-step window inside the episode,
        # or, for an env whose episode ended, every start of that episode still pending.
        pending = np.minimum(length, n)
        emit = np.where(
            ended[:, None],
            self._cols[None, :] >= (n - pending)[:, None],
            (self._cols[None, :] == 0) & (length[:, None] >= n),
        )
        env, start = np.nonzero(emit)
        batch = None
        if env.size:
            batch = self._build(env, start, terminated, next_obs, final_rows, ended)

        self._t += 1
        if any_ended:
            self._length[ended] = 0
            if pixels:
                s = self.frame_stack
                idx = np.flatnonzero(ended)
                self._frames[idx, :s] = next_obs[idx]
                self._frame_ids[idx, :s] = self._new_ids(idx.size * s).reshape(idx.size, s)
        if not pixels:
            self._cur_obs[:] = next_obs  # for an env that ended: the first obs of its next episode
        return batch

    def _build(
        self,
        env: np.ndarray,
        start: np.ndarray,
        terminated: np.ndarray,
        next_obs: np.ndarray,
        final_rows: np.ndarray | None,
        ended: np.ndarray,
    ) -> dict[str, np.ndarray]:
        n = self.n
        order = (self._t + 1 + self._cols) % n  # aligned column c -> ring column
        ring_col = order[start]
        aligned = self._rewards[env][:, order]  # (B, n), column n - 1 = this step
        ret = np.einsum("bs,sb->b", aligned, self._returns[:, start])
        steps = n - start
        discount = self._discounts[start] * ~terminated[env]
        out: dict[str, np.ndarray] = {
            "action": self._actions[env, ring_col],
            "reward": ret.astype(np.float32),
            "discount": discount.astype(np.float32),
        }
        if self.obs_type == "pixels":
            out.update(self._pixel_refs(env, steps))
        else:
            out["obs"] = self._obs_hist[env, ring_col]
            nxt = next_obs[env]
            if final_rows is not None:
                # Rows of envs that ended bootstrap from their final observation.
                row_of_env = np.cumsum(ended) - 1
                done = ended[env]
                nxt[done] = final_rows[row_of_env[env[done]]]
            out["next_obs"] = nxt
        self.transitions += int(env.size)
        return out

    def _pixel_refs(self, env: np.ndarray, steps: np.ndarray) -> dict[str, np.ndarray]:
        """Frames of the transitions (each once) and their rows for obs / next_obs."""
        w = self._window
        length = self._length[env]
        obs_pos = (length - steps)[:, None] + self._stack  # episode frame numbers, oldest first
        next_pos = length[:, None] + self._stack
        keys = np.concatenate([env[:, None] * w + obs_pos % w, env[:, None] * w + next_pos % w])
        uniq, inverse = np.unique(keys, return_inverse=True)
        inverse = inverse.reshape(keys.shape).astype(np.int32)
        b = env.size
        fe, fs = uniq // w, uniq % w
        return {
            "frames": self._frames[fe, fs],
            "frame_ids": self._frame_ids[fe, fs],
            "stream": np.array([self.stream_id], dtype=np.int64),
            "obs_idx": inverse[:b],
            "next_obs_idx": inverse[b:],
        }

    # ------------------------------------------------------------------------------------------
    def _per_env(self, name: str, value: npt.ArrayLike, dtype: Any) -> np.ndarray:
        arr = np.asarray(value)
        if arr.shape != (self.num_envs,):
            raise ValueError(f"{name} has shape {arr.shape}; allowed: ({self.num_envs},)")
        return arr.astype(dtype, copy=False)


def final_obs_rows(final_obs: Any, ended: np.ndarray, obs_shape: tuple[int, ...], pixels: bool) -> np.ndarray:
    """The final observations of the envs that ended (``ended``, bool ``(K,)``) as ``(M, *obs_shape)``
    in env order, from the env's ``infos['final_obs']`` in any of the forms :class:`NStepAdder`
    accepts (``(K, *obs_shape)``, ``(M, *obs_shape)``, an object array or a list of K entries);
    ``ValueError`` for anything else. Shared with :class:`~apex_pong.replay.sequence.SequenceAdder`."""
    if final_obs is None:
        raise ValueError("final_obs is None while an env ended; allowed: the env's infos['final_obs']")
    num_envs = int(ended.shape[0])
    idx = np.flatnonzero(ended)
    dtype = np.uint8 if pixels else np.float32
    if isinstance(final_obs, Sequence) and not isinstance(final_obs, np.ndarray):
        if len(final_obs) != num_envs:
            raise ValueError(f"final_obs has {len(final_obs)} entries; allowed: {num_envs}")
        rows = np.stack([np.asarray(final_obs[i]) for i in idx])
    else:
        arr = np.asarray(final_obs)
        if arr.dtype == object:
            rows = np.stack([np.asarray(arr[i]) for i in idx])
        elif arr.shape[0] == num_envs and arr.shape[1:] == obs_shape:
            rows = arr[idx]
        elif arr.shape == (idx.size, *obs_shape):
            rows = arr
        else:
            raise ValueError(
                f"final_obs has shape {arr.shape}; allowed: ({num_envs}, *obs_shape) or "
                f"({idx.size}, *obs_shape) for the envs that ended"
            )
    if rows.shape != (idx.size, *obs_shape):
        raise ValueError(f"final_obs rows have shape {rows.shape[1:]}; allowed: {obs_shape}")
    if pixels and rows.dtype != np.uint8:
        raise ValueError(f"final_obs is {rows.dtype}; allowed: uint8 for pixels")
    return rows.astype(dtype, copy=False)

"""The sequence adder of R2D2 (Kapturowski et al. 2019): K parallel games into fixed-length sequences.

This module owns :class:`SequenceAdder`, the recurrent agent's counterpart of
:class:`~apex_pong.replay.nstep.NStepAdder` (same calls from the acting loop, plus the policy's
recurrent state), and :func:`sequence_obs`. Each emitted sequence is one replay item: a dict of
numpy arrays with a leading axis of sequences (``M``), ``L = burn_in + unroll`` steps each:

==================  ==========================  ==================================================
key                 shape, dtype                what
==================  ==========================  ==================================================
``obs``             ``(M, L+1, D)`` float32     state: the observation before each step, and the
                                                one after the last valid step (the bootstrap)
``obs_frames``      ``(M, L+S, H, W)`` uint8    pixels instead of ``obs``: each frame once; the
                                                observation at position j is frames ``j .. j+S-1``
                                                (:func:`sequence_obs` rebuilds the stacks)
``action``          ``(M, L)`` int64            the action taken at each step
``reward``          ``(M, L)`` float32          the reward that followed it
``terminated``      ``(M, L)`` bool             True at the episode's last step if it terminated
``mask``            ``(M, L)`` bool             True for real steps, False for padding
``episode_start``   ``(M, L)`` bool             True at an episode's first step: the network's
                                                ``reset`` (the state entering it is zeroed)
``state_h/state_c`` ``(M, H)`` float32          the actor's recurrent state entering position 0
``start``           ``(M,)`` int64              the episode step of position 0 (< 0: front padding)
==================  ==========================  ==================================================

Padded positions hold zeros. A truncated episode and a sequence cut at ``L`` steps look alike:
the last valid step bootstraps from the observation after it; only ``terminated`` stops that.

Which sequences (per game; episode steps ``0 .. e``): sequence ``k = 0, 1, ...`` covers steps
``k P - burn_in .. k P + unroll - 1`` (``P`` = ``period``); its burn-in is the first ``burn_in``
positions, its unroll (what the loss trains on) steps ``k P .. k P + unroll - 1``. A sequence is
emitted when its last step is taken, or when the episode ends first (the tail, padded at the back),
for every ``k`` with ``k P <= e``; so every step of an episode lies in the unroll of at least one
and at most ``ceil(unroll / P)`` sequences. Sequences never cross an episode boundary (as R2D2):
a new episode starts a new grid, and ``k = 0`` of every episode is padded at the front.

Defaults (:data:`DEFAULT_BURN_IN`, :data:`DEFAULT_UNROLL`, :data:`DEFAULT_PERIOD`): burn-in 20,
unroll 40, period 20: R2D2's Atari values (40, 80, 40) halved. The ball crosses this Pong's field
in about 25-40 steps (speed 0.025-0.04 per step over a width of 1), so an unroll holds about one
crossing and a return, and the burn-in half of one; episodes run to 20 points (thousands of
steps), so the padding at their ends is a small share of the sequences.

Departures from the paper:

- Front padding: R2D2's sequences start at episode step 0, ``P``, ``2P``, ..., so an episode's
  first ``burn_in`` steps are burn-in only and never trained (and an episode shorter than that
  is never trained at all). Here the grid is shifted by the burn-in: the first unroll starts at
  step 0, its burn-in is padding, and ``episode_start`` makes the network start that step from
  the zero state, which is the exact state there (the stored state of a sequence that begins at
  or before its episode's start is zeros whatever the actor passed).
- The tail of an episode is emitted with every pending sequence (R2D2 pads the last one), so
  steps near an episode's end are replayed as often as the others.
- Pixel sequences carry each frame once per sequence (``L + S`` frames, not ``(L + 1) S``);
  overlapping sequences still share no storage (each is self-contained, about ``unroll / P``
  times the frames of the episode), unlike the transition replay's frame-once storage.

Everything is vectorised over the K games except the tails of games that ended in a step.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from apex_pong.replay.nstep import final_obs_rows, pixel_obs

__all__ = [
    "DEFAULT_BURN_IN",
    "DEFAULT_PERIOD",
    "DEFAULT_UNROLL",
    "SequenceAdder",
    "sequence_obs",
]

# R2D2 (Atari): burn-in 40, unroll 80, a sequence every 40 steps; halved for this Pong (see above).
DEFAULT_BURN_IN = 20
DEFAULT_UNROLL = 40
DEFAULT_PERIOD = 20


def _int_at_least(name: str, value: object, low: int, note: str = "") -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name}={value!r} is invalid; allowed: an integer >= {low}{note}")
    return int(value)


def sequence_obs(batch: Mapping[str, np.ndarray], frame_stack: int) -> np.ndarray:
    """The observations ``(M, L+1, *obs_shape)`` of a sequence batch: ``obs`` as it is for state, the
    stacks ``(M, L+1, S, H, W)`` of ``obs_frames`` for pixels (a read-only view: nothing copied)."""
    if "obs" in batch:
        return batch["obs"]
    frames = np.asarray(batch["obs_frames"])
    s = _int_at_least("frame_stack", frame_stack, 1)
    if frames.ndim != 4 or frames.shape[1] < s:
        raise ValueError(f"obs_frames has shape {frames.shape}; allowed: (M, L + {s}, H, W)")
    windows = np.lib.stride_tricks.sliding_window_view(frames, s, axis=1)  # (M, L+1, H, W, S)
    return np.moveaxis(windows, -1, 2)


class SequenceAdder:
    """Fixed-length sequences with the actor's recurrent state from ``num_envs`` games stepped together.

    Use (as :class:`~apex_pong.replay.nstep.NStepAdder`, plus ``state``)::

        adder = SequenceAdder(num_envs=K)  # burn-in 20, unroll 40, period 20
        obs, _ = venv.reset(seed=0)
        adder.reset(obs)
        while ...:
            state = policy.state                  # (h, c), each (K, H): the state entering this step
            actions = policy.act(obs, ...)        # steps the policy's state
            obs, reward, terminated, truncated, info = venv.step(actions)
            batch = adder.add(actions, reward, terminated, truncated, obs, info.get("final_obs"),
                              state=state)
            if batch is not None:
                replay.add(batch)                 # one item per sequence

    ``final_obs`` takes the same forms as NStepAdder's. Sequences in a batch are ordered by game,
    then by start step.

    Args:
        num_envs: K, the games stepped together (>= 1).
        burn_in: steps that only rebuild the recurrent state before the unroll (>= 0).
        unroll: steps the loss trains on per sequence (>= 1).
        period: steps between the starts of a game's consecutive sequences (1 <= period <= unroll:
            a longer period would leave steps untrained); sequences overlap by ``burn_in + unroll - period``.
        obs_type: ``'state'`` (float32 vectors) or ``'pixels'`` (uint8 ``(S, H, W)`` stacks).
        frame_stack: S, frames per pixel observation (>= 1).
    """

    def __init__(
        self,
        num_envs: int,
        *,
        burn_in: int = DEFAULT_BURN_IN,
        unroll: int = DEFAULT_UNROLL,
        period: int = DEFAULT_PERIOD,
        obs_type: str = "state",
        frame_stack: int = 4,
    ) -> None:
        self.num_envs = _int_at_least("num_envs", num_envs, 1)
        self.burn_in = _int_at_least("burn_in", burn_in, 0)
        self.unroll = _int_at_least("unroll", unroll, 1)
        self.period = _int_at_least("period", period, 1)
        if self.period > self.unroll:
            raise ValueError(
                f"period={period!r} is invalid; allowed: 1 <= period <= unroll={self.unroll} "
                "(a longer period leaves steps that no sequence trains on)"
            )
        if obs_type not in ("state", "pixels"):
            raise ValueError(f"obs_type={obs_type!r} is invalid; allowed: 'state', 'pixels'")
        self.obs_type = obs_type
        self.frame_stack = _int_at_least("frame_stack", frame_stack, 1)
        self.sequence_length = self.burn_in + self.unroll
        self._obs_shape: tuple[int, ...] | None = None
        self._state_size: int | None = None
        self._env = np.arange(self.num_envs)
        self.sequences = 0  # emitted so far

    @property
    def obs_shape(self) -> tuple[int, ...] | None:
        """The per-game observation shape, known after :meth:`reset`."""
        return self._obs_shape

    @property
    def state_size(self) -> int | None:
        """H, the recurrent state's size, fixed by the first :meth:`add`."""
        return self._state_size

    # ------------------------------------------------------------------------------------------
    def reset(self, obs: npt.ArrayLike) -> None:
        """Start all K episodes from ``obs`` ``(K, *obs_shape)``; drops every pending sequence."""
        k, length = self.num_envs, self.sequence_length
        if self.obs_type == "pixels":
            arr = pixel_obs(obs, k, self.frame_stack)
            self._obs_shape = tuple(arr.shape[1:])
            # Frame number f of an episode at slot f % (L + S): obs of step u is frames u .. u + S - 1.
            self._frames = np.zeros((k, length + self.frame_stack, *arr.shape[2:]), dtype=np.uint8)
            self._frames[:, : self.frame_stack] = arr
        else:
            arr = np.asarray(obs, dtype=np.float32)
            if arr.ndim < 2 or arr.shape[0] != k:
                raise ValueError(f"obs has shape {arr.shape}; allowed: ({k}, D) for state observations")
            self._obs_shape = tuple(arr.shape[1:])
            # The obs before step u at slot u % (L + 1).
            self._obs = np.zeros((k, length + 1, *self._obs_shape), dtype=np.float32)
            self._obs[:, 0] = arr
        # Step u of an episode at slot u % L.
        self._actions = np.zeros((k, length), dtype=np.int64)
        self._rewards = np.zeros((k, length), dtype=np.float32)
        self._h: np.ndarray | None = None
        self._c: np.ndarray | None = None
        if self._state_size is not None:
            self._alloc_state(self._state_size)
        self._length = np.zeros(k, dtype=np.int64)  # steps taken in each game's current episode

    def _alloc_state(self, size: int) -> None:
        self._state_size = size
        self._h = np.zeros((self.num_envs, self.sequence_length, size), dtype=np.float32)
        self._c = np.zeros_like(self._h)

    # ------------------------------------------------------------------------------------------
    def add(
        self,
        action: npt.ArrayLike,
        reward: npt.ArrayLike,
        terminated: npt.ArrayLike,
        truncated: npt.ArrayLike,
        next_obs: npt.ArrayLike,
        final_obs: Any = None,
        *,
        state: Sequence[npt.ArrayLike],
    ) -> dict[str, np.ndarray] | None:
        """Record one vector step; the sequences it completed as one batch, or None.

        ``state`` is ``(h, c)``, each ``(K, H)``: the recurrent state the policy chose ``action``
        from (the state entering this step), before the step updated it.
        """
        if self._obs_shape is None:
            raise RuntimeError(
                "SequenceAdder.add() before reset(obs); call reset with the first observations"
            )
        k = self.num_envs
        action = self._per_env("action", action, np.int64)
        reward = self._per_env("reward", reward, np.float32)
        terminated = self._per_env("terminated", terminated, bool)
        truncated = self._per_env("truncated", truncated, bool)
        h, c = self._check_state(state)
        pixels = self.obs_type == "pixels"
        next_obs = np.asarray(next_obs) if pixels else np.asarray(next_obs, dtype=np.float32)
        if next_obs.shape != (k, *self._obs_shape) or (pixels and next_obs.dtype != np.uint8):
            raise ValueError(
                f"next_obs is {next_obs.dtype} {next_obs.shape}"
                f"; allowed: ({k}, {', '.join(map(str, self._obs_shape))})" + (" uint8" if pixels else "")
            )
        ended = terminated | truncated
        any_ended = bool(ended.any())
        after = next_obs  # the obs after this step in the same episode: the final obs where one ended
        if any_ended:
            after = next_obs.copy()
            after[ended] = final_obs_rows(final_obs, ended, self._obs_shape, pixels)

        t = self._length  # this step's number in each game's episode
        length = self.sequence_length
        slot = t % length
        self._actions[self._env, slot] = action
        self._rewards[self._env, slot] = reward
        self._h[self._env, slot] = h
        self._c[self._env, slot] = c
        if pixels:
            s = self.frame_stack
            self._frames[self._env, (t + s) % (length + s)] = after[:, -1]
        else:
            self._obs[self._env, (t + 1) % (length + 1)] = after

        env, start = self._due(t, ended)
        batch = self._build(env, start, terminated) if env.size else None

        self._length += 1
        if any_ended:  # the next episode starts from next_obs (same-step autoreset)
            idx = np.flatnonzero(ended)
            self._length[idx] = 0
            if pixels:
                self._frames[idx, : self.frame_stack] = next_obs[idx]
            else:
                self._obs[idx, 0] = next_obs[idx]
        return batch

    def _due(self, t: np.ndarray, ended: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(game, start step)`` of the sequences that complete with step ``t``, by game then start."""
        p, u = self.period, self.unroll
        q = t + 1 - u  # k P of a sequence whose last step is t
        full = ~ended & (q >= 0) & (q % p == 0)
        env = [np.flatnonzero(full)]
        kp = [q[full]]
        for i in np.flatnonzero(ended).tolist():  # every pending k: k P <= t < k P + U
            lo = max(0, -(-(int(t[i]) - u + 1) // p))
            ks = np.arange(lo, int(t[i]) // p + 1, dtype=np.int64)
            env.append(np.full(ks.size, i, dtype=np.int64))
            kp.append(ks * p)
        env_a, kp_a = np.concatenate(env), np.concatenate(kp)
        order = np.lexsort((kp_a, env_a))
        return env_a[order], kp_a[order] - self.burn_in

    def _build(self, env: np.ndarray, start: np.ndarray, terminated: np.ndarray) -> dict[str, np.ndarray]:
        length = self.sequence_length
        t = self._length[env][:, None]  # the step just taken: the last valid one of a tail
        u = start[:, None] + np.arange(length)  # (M, L) episode steps
        mask = (u >= 0) & (u <= t)
        slot = u % length
        out: dict[str, np.ndarray] = {
            "action": np.where(mask, self._actions[env[:, None], slot], 0),
            "reward": np.where(mask, self._rewards[env[:, None], slot], np.float32(0)),
            "terminated": (u == t) & terminated[env][:, None],
            "mask": mask,
            "episode_start": u == 0,
        }
        state_slot = np.maximum(start, 0) % length
        first = start <= 0  # begins at (or before) its episode's start: the zero state
        out["state_h"] = np.where(first[:, None], np.float32(0), self._h[env, state_slot])
        out["state_c"] = np.where(first[:, None], np.float32(0), self._c[env, state_slot])
        out["start"] = start.astype(np.int64)
        if self.obs_type == "pixels":
            s = self.frame_stack
            f = start[:, None] + np.arange(length + s)  # frame numbers
            valid = (f >= 0) & (f <= t + s)
            frames = self._frames[env[:, None], f % (length + s)]
            out["obs_frames"] = np.where(valid[:, :, None, None], frames, np.uint8(0))
        else:
            uo = start[:, None] + np.arange(length + 1)
            valid = (uo >= 0) & (uo <= t + 1)
            obs = self._obs[env[:, None], uo % (length + 1)]
            out["obs"] = np.where(valid.reshape(*valid.shape, *([1] * len(self._obs_shape))), obs, 0)
        self.sequences += int(env.size)
        return out

    # ------------------------------------------------------------------------------------------
    def _check_state(self, state: Any) -> tuple[np.ndarray, np.ndarray]:
        k = self.num_envs
        want = f"(h, c), each ({k}, {self._state_size if self._state_size is not None else 'H'})"
        if not isinstance(state, (tuple, list)) or len(state) != 2:
            raise ValueError(f"state is a {type(state).__name__}; allowed: {want}")
        h, c = (np.asarray(x, dtype=np.float32) for x in state)
        if (
            h.ndim != 2
            or h.shape[0] != k
            or h.shape != c.shape
            or (self._state_size is not None and h.shape[1] != self._state_size)
        ):
            raise ValueError(f"state has shapes {h.shape} and {c.shape}; allowed: {want}")
        if self._h is None:
            self._alloc_state(int(h.shape[1]))
        return h, c

    def _per_env(self, name: str, value: npt.ArrayLike, dtype: Any) -> np.ndarray:
        arr = np.asarray(value)
        if arr.shape != (self.num_envs,):
            raise ValueError(f"{name} has shape {arr.shape}; allowed: ({self.num_envs},)")
        return arr.astype(dtype, copy=False)

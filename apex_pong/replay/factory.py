"""Builds a replay buffer from run settings: :func:`make_replay` picks the storage and the buffer,
:func:`make_sequence_replay` the same buffers over R2D2's sequences."""

from __future__ import annotations

import numpy as np

from apex_pong.replay.buffer import ReplayBuffer
from apex_pong.replay.pixel_storage import PixelStorage
from apex_pong.replay.prioritized import PrioritizedReplay
from apex_pong.replay.sequence_storage import SequenceStorage
from apex_pong.replay.state_storage import StateStorage
from apex_pong.replay.storage import TransitionStorage
from apex_pong.replay.uniform import UniformReplay

__all__ = ["make_replay", "make_sequence_replay"]


def make_replay(
    obs_type: str,
    capacity: int,
    obs_shape: tuple[int, ...],
    prioritized: bool = True,
    alpha: float = 0.6,
    beta0: float = 0.4,
    beta_steps: int = 0,
    eps: float = 1e-6,
    seed: int | None = None,
    frame_stack: int = 4,
    *,
    frame_capacity: int | None = None,
) -> ReplayBuffer:
    """A replay buffer for ``obs_type`` ``"state"`` (``obs_shape`` ``(D,)``) or ``"pixels"``.

    For pixels ``obs_shape`` is the env's ``(frame_stack, H, W)`` (or just ``(H, W)``);
    ``frame_capacity`` sizes the frame ring (default 1.25 x ``capacity`` + 1024). ``beta_steps`` counts
    ``sample`` calls; 0 leaves beta at ``beta0`` until :meth:`~ReplayBuffer.set_beta_progress`.
    """
    shape = tuple(int(d) for d in np.atleast_1d(np.asarray(obs_shape, dtype=np.int64)))
    storage: TransitionStorage
    if obs_type == "state":
        if len(shape) != 1:
            raise ValueError(f"obs_shape={obs_shape!r} is invalid for state observations; allowed: (D,)")
        storage = StateStorage(capacity, shape)
    elif obs_type == "pixels":
        if len(shape) == 3:
            if shape[0] != frame_stack:
                raise ValueError(
                    f"obs_shape={obs_shape!r} stacks {shape[0]} frames but frame_stack={frame_stack}"
                    "; allowed: equal"
                )
            shape = shape[1:]
        if len(shape) != 2:
            raise ValueError(
                f"obs_shape={obs_shape!r} is invalid for pixels; allowed: (frame_stack, H, W) or (H, W)"
            )
        storage = PixelStorage(capacity, frame_stack, shape, frame_capacity=frame_capacity)
    else:
        raise ValueError(f"obs_type={obs_type!r} is invalid; allowed: 'state', 'pixels'")
    if prioritized:
        return PrioritizedReplay(storage, alpha=alpha, beta0=beta0, beta_steps=beta_steps, eps=eps, seed=seed)
    return UniformReplay(storage, seed=seed)


def make_sequence_replay(
    obs_type: str,
    capacity: int,
    sequence_length: int,
    obs_shape: tuple[int, ...],
    state_size: int,
    prioritized: bool = True,
    alpha: float = 0.9,
    beta0: float = 0.4,
    beta_steps: int = 0,
    eps: float = 1e-6,
    seed: int | None = None,
) -> ReplayBuffer:
    """A replay of ``capacity`` sequences (:class:`SequenceStorage`): prioritized (R2D2's
    exponent is 0.9) or uniform; the arguments as :func:`make_replay`'s."""
    storage = SequenceStorage(capacity, sequence_length, tuple(obs_shape), state_size, obs_type)
    if prioritized:
        return PrioritizedReplay(storage, alpha=alpha, beta0=beta0, beta_steps=beta_steps, eps=eps, seed=seed)
    return UniformReplay(storage, seed=seed)

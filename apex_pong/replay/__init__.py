"""Replay: n-step adder, transition storage, uniform and prioritized sampling (numpy only).

Layers, as in Dopamine: :class:`SumTree` (the priority sums) -> :class:`StateStorage` /
:class:`PixelStorage` (arrays; pixels keep each frame once) -> :class:`UniformReplay` /
:class:`PrioritizedReplay` (FIFO ring, sampling, IS weights; both are :class:`Replay`) built by
:func:`make_replay`; :class:`NStepAdder` turns vector-env steps into wire-format batches, which
:func:`pack_batch` / :func:`unpack_batch` carry as one bytes object. :func:`save_replay` /
:func:`load_replay` write a buffer to one ``.npz`` and read it back (``snapshot.py``).
No Ray and no torch here: the Ray replay actor in ``apex_pong.apex`` wraps these objects.
"""

from apex_pong.replay.batches import batch_size, concat_batches, decode_pixels
from apex_pong.replay.buffer import PrioritizedReplay, Replay, ReplayBuffer, UniformReplay, make_replay
from apex_pong.replay.nstep import NStepAdder
from apex_pong.replay.snapshot import load_replay, read_replay_header, save_replay
from apex_pong.replay.storage import PixelStorage, StateStorage, TransitionStorage
from apex_pong.replay.sum_tree import SumTree
from apex_pong.replay.wire import pack_batch, unpack_batch

__all__ = [
    "NStepAdder",
    "PixelStorage",
    "PrioritizedReplay",
    "Replay",
    "ReplayBuffer",
    "StateStorage",
    "SumTree",
    "TransitionStorage",
    "UniformReplay",
    "batch_size",
    "concat_batches",
    "decode_pixels",
    "load_replay",
    "make_replay",
    "pack_batch",
    "read_replay_header",
    "save_replay",
    "unpack_batch",
]

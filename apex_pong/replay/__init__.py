"""Replay: n-step adder, transition storage, uniform and prioritized sampling (numpy only).

Layers, as in Dopamine: :class:`SumTree` (the priority sums) -> :class:`StateStorage` /
:class:`PixelStorage` (arrays; pixels keep each frame once) -> :class:`ReplayBuffer` (FIFO ring,
sampling, snapshots) -> :class:`UniformReplay` / :class:`PrioritizedReplay` (the sampling
distribution, IS weights; both are :class:`Replay`) built by :func:`make_replay`;
:class:`NStepAdder` turns vector-env steps into wire-format batches, which :func:`pack_batch` /
:func:`unpack_batch` carry as one bytes object. :func:`save_replay` /
:func:`load_replay` write a buffer to one ``.npz`` and read it back (``snapshot.py``).
The recurrent agent's replay: :class:`SequenceAdder` turns the steps into fixed-length sequences
with the actor's recurrent state, and :class:`SequenceStorage` holds one in each slot of either buffer.
No Ray and no torch here: the Ray replay actor in ``apex_pong.apex`` wraps these objects.
"""

from apex_pong.replay.batches import batch_size, concat_batches, decode_pixels
from apex_pong.replay.buffer import Replay, ReplayBuffer
from apex_pong.replay.factory import make_replay, make_sequence_replay
from apex_pong.replay.nstep import NStepAdder
from apex_pong.replay.pixel_storage import PixelStorage
from apex_pong.replay.prioritized import PrioritizedReplay
from apex_pong.replay.sequence import SequenceAdder, sequence_obs
from apex_pong.replay.sequence_storage import SequenceStorage
from apex_pong.replay.snapshot import load_replay, read_replay_header, save_replay
from apex_pong.replay.state_storage import StateStorage
from apex_pong.replay.storage import TransitionStorage
from apex_pong.replay.sum_tree import SumTree
from apex_pong.replay.uniform import UniformReplay
from apex_pong.replay.wire import pack_batch, unpack_batch

__all__ = [
    "NStepAdder",
    "PixelStorage",
    "PrioritizedReplay",
    "Replay",
    "ReplayBuffer",
    "SequenceAdder",
    "SequenceStorage",
    "StateStorage",
    "SumTree",
    "TransitionStorage",
    "UniformReplay",
    "batch_size",
    "concat_batches",
    "decode_pixels",
    "load_replay",
    "make_replay",
    "make_sequence_replay",
    "pack_batch",
    "read_replay_header",
    "save_replay",
    "sequence_obs",
    "unpack_batch",
]

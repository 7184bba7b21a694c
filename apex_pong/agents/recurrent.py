"""The recurrent Q-network of R2D2 (Kapturowski et al. 2019): QNetwork's torso, an LSTM, a dueling head.

This module owns :class:`RecurrentQNetwork`, the network an R2D2 learner trains over replayed
sequences (:mod:`apex_pong.agents.r2d2_loss`) and an actor steps one observation at a time
(:meth:`RecurrentQNetwork.step`). The torso is :class:`~apex_pong.agents.networks.QNetwork`'s, built
by the same factory (:func:`~apex_pong.agents.networks.build_torso`): the Nature CNN and FC 512 for
pixels ``(frame_stack, H, W)`` (uint8, scaled by 1/255 here), the MLP of ``hidden`` for state
``(D,)``; its parameter names (``encoder.*``, ``torso.*``) are QNetwork's, so a DQN checkpoint's
torso loads into it (``load_state_dict(..., strict=False)``).

Shapes are time-major: ``forward(obs (T, B, *obs_shape), state, reset (T, B))`` returns
``(q (T, B, A), state)``, where ``state`` is ``(h, c)``, each ``(B, lstm_size)`` float32. ``reset[t, b]``
True means step ``t`` begins a new episode in row ``b``: the state entering it is zeroed (R2D2
starts every episode from the zero state). ``step(obs (B, *obs_shape), state, reset (B,))`` is the
``T = 1`` case, for acting.

Choices and departures from the paper (R2D2, section 2 and its appendix):

- LSTM size: 512 for pixels (the paper's, Atari); 64 for state observations (this project's
  choice: the MLP torso has 256 features and a state vector has a handful of numbers; a memory
  of 64 infers velocities from positions: the sequential trainer's state and state-positions
  runs learned with it, measured in docs/reference.md, "R2D2"; 128 cost about 1.4x the update
  time at 16 sequences of 60 steps for about the same progress per update).
  ``lstm_size`` overrides either.
- The LSTM reads the torso's features: for pixels FC 512 after the convs, as QNetwork (the paper
  feeds the conv stack's output), which keeps the torso QNetwork's and the LSTM's input 512 wide
  instead of 3136. The paper also feeds the LSTM the previous step's reward and one-hot action;
  this network does not (its input is the observation only); the sequences carry both
  (:mod:`apex_pong.replay.sequence`), so that can be added without a new replay format.
- Dueling head: QNetwork's :class:`~apex_pong.agents.networks.DuelingHead` (both streams linear
  on the LSTM output); the paper gives each stream a 512-unit hidden layer. ``dueling=False``
  gives a plain linear head.
- ``noisy``: the project's ``--algo noisy`` applied here too (R2D2 explores epsilon-greedily):
  every fully connected layer of the torso and the head is a :class:`NoisyLinear`; the convs and
  the LSTM stay deterministic (Fortunato et al. 2017 perturb fully connected layers only).
- A ``reset`` inside a sequence splits the LSTM call at the steps where some row resets (one
  fused LSTM call per segment, the rows that reset zeroed in between), never one call per step.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

from apex_pong.agents.networks import (
    DEFAULT_HIDDEN,
    DuelingHead,
    QHead,
    QNetwork,
    build_torso,
    check_network_args,
    scale_observation,
)
from apex_pong.agents.noisy import DEFAULT_SIGMA_0
from apex_pong.agents.noisy import reset_noise as _reset_noise

# Kapturowski et al. 2019 (Atari): an LSTM of 512 units after the conv stack; 64 for state
# vectors is this project's choice (see the module docstring). Defined in the config layer, which
# the replay shards read without torch.
from apex_pong.config.constants import DEFAULT_LSTM_PIXELS, DEFAULT_LSTM_STATE

__all__ = [
    "DEFAULT_LSTM_PIXELS",
    "DEFAULT_LSTM_STATE",
    "RECURRENT",
    "LSTMState",
    "RecurrentQNetwork",
    "network_from_record",
]


LSTMState = tuple[torch.Tensor, torch.Tensor]


class RecurrentQNetwork(nn.Module):
    """Q(history, .): torso, LSTM and a dueling (or plain) head; see the module docstring.

    Args:
        obs_shape: ``(frame_stack, H, W)`` (uint8 pixels, H and W >= 36) or ``(D,)`` (float32 state).
        num_actions: number of discrete actions (>= 1).
        noisy: NoisyLinear for the torso's and the head's fully connected layers.
        dueling: dueling head (R2D2's); False: one linear layer.
        hidden: MLP hidden sizes (state observations only; pixels have FC 512).
        lstm_size: LSTM units (>= 1); None: 512 for pixels, 64 for state.
        sigma_0: NoisyLinear sigma_0 (Fortunato et al. 2017: 0.5).
    """

    def __init__(
        self,
        obs_shape: Sequence[int],
        num_actions: int,
        *,
        noisy: bool = False,
        dueling: bool = True,
        hidden: Sequence[int] = DEFAULT_HIDDEN,
        lstm_size: int | None = None,
        sigma_0: float = DEFAULT_SIGMA_0,
    ) -> None:
        super().__init__()
        obs_shape, num_actions, hidden = check_network_args(obs_shape, num_actions, hidden)
        self.pixels = len(obs_shape) == 3
        if lstm_size is None:
            lstm_size = DEFAULT_LSTM_PIXELS if self.pixels else DEFAULT_LSTM_STATE
        if isinstance(lstm_size, bool) or not isinstance(lstm_size, int) or lstm_size < 1:
            raise ValueError(f"lstm_size={lstm_size!r} is invalid; allowed: an integer >= 1 (or None)")
        self.obs_shape = obs_shape
        self.num_actions = num_actions
        self.noisy = bool(noisy)
        self.dueling = bool(dueling)
        self.hidden = hidden
        self.lstm_size = int(lstm_size)
        self.sigma_0 = float(sigma_0)
        self.encoder, self.torso = build_torso(obs_shape, hidden, noisy, sigma_0)
        self.lstm = nn.LSTM(self.torso.out_features, self.lstm_size)
        head_cls = DuelingHead if dueling else QHead
        self.head = head_cls(self.lstm_size, num_actions, noisy, sigma_0)

    # ------------------------------------------------------------------ state
    def initial_state(self, batch: int, device: torch.device | str | None = None) -> LSTMState:
        """The zero state ``(h, c)``, each ``(batch, lstm_size)`` float32 (R2D2's episode start)."""
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 0:
            raise ValueError(f"batch={batch!r} is invalid; allowed: an integer >= 0")
        if device is None:
            device = next(self.parameters()).device
        zeros = torch.zeros(batch, self.lstm_size, device=device)
        return zeros, zeros.clone()

    # ------------------------------------------------------------------ forward
    def scale(self, obs: torch.Tensor) -> torch.Tensor:
        """The network's input from observations (any leading dims): uint8 pixels / 255, state as float."""
        return scale_observation(obs, self.pixels)

    def forward(
        self,
        obs: torch.Tensor,
        state: LSTMState | None = None,
        reset: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, LSTMState]:
        """``(q (T, B, A), (h, c))`` for observations ``(T, B, *obs_shape)`` from ``state`` (None:
        zeros); ``reset (T, B)`` bool zeroes the state entering the steps where it is True."""
        if obs.dim() != 2 + len(self.obs_shape) or tuple(obs.shape[2:]) != self.obs_shape:
            raise ValueError(
                f"obs has shape {tuple(obs.shape)}; allowed: (T, B, {', '.join(map(str, self.obs_shape))})"
            )
        return self.q_from_scaled(self.scale(obs), state, reset)

    def step(
        self,
        obs: torch.Tensor,
        state: LSTMState | None = None,
        reset: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, LSTMState]:
        """One step for acting: ``(q (B, A), (h, c))`` for ``obs (B, *obs_shape)``, ``reset (B,)``."""
        if obs.dim() != 1 + len(self.obs_shape) or tuple(obs.shape[1:]) != self.obs_shape:
            raise ValueError(
                f"obs has shape {tuple(obs.shape)}; allowed: (B, {', '.join(map(str, self.obs_shape))})"
            )
        q, state = self.forward(obs.unsqueeze(0), state, None if reset is None else reset.unsqueeze(0))
        return q[0], state

    def q_from_scaled(
        self,
        x: torch.Tensor,
        state: LSTMState | None = None,
        reset: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, LSTMState]:
        """:meth:`forward` from an input :meth:`scale` made (``(T, B, *obs_shape)`` float)."""
        t_len, batch = int(x.shape[0]), int(x.shape[1])
        h, c = self._check_state(state, batch, x.device)
        flat = x.reshape(t_len * batch, *x.shape[2:])
        feats = self.torso(self.encoder(flat) if self.pixels else flat).view(t_len, batch, -1)
        starts = [0]
        if reset is not None:
            if tuple(reset.shape) != (t_len, batch):
                raise ValueError(f"reset has shape {tuple(reset.shape)}; allowed: ({t_len}, {batch})")
            reset = reset.to(device=x.device, dtype=torch.bool)
            if t_len > 1:  # the later steps where some row resets (one host sync per call)
                starts += (torch.nonzero(reset[1:].any(dim=1)).flatten() + 1).tolist()
        outs = []
        h, c = h.unsqueeze(0), c.unsqueeze(0)
        for i, t0 in enumerate(starts):
            t1 = starts[i + 1] if i + 1 < len(starts) else t_len
            if reset is not None:
                keep = (~reset[t0]).to(h.dtype).view(1, batch, 1)
                h, c = h * keep, c * keep
            out, (h, c) = self.lstm(feats[t0:t1], (h, c))
            outs.append(out)
        out = outs[0] if len(outs) == 1 else torch.cat(outs)
        q = self.head(out.reshape(t_len * batch, -1)).view(t_len, batch, self.num_actions)
        return q, (h.squeeze(0), c.squeeze(0))

    def _check_state(self, state: LSTMState | None, batch: int, device: torch.device) -> LSTMState:
        if state is None:
            return self.initial_state(batch, device)
        want = (batch, self.lstm_size)
        if (
            not isinstance(state, (tuple, list))
            or len(state) != 2
            or any(not torch.is_tensor(s) or tuple(s.shape) != want for s in state)
        ):
            got = (
                [tuple(s.shape) if torch.is_tensor(s) else type(s).__name__ for s in state]
                if isinstance(state, (tuple, list))
                else type(state).__name__
            )
            raise ValueError(f"state is {got}; allowed: two tensors {want} (h, c), or None for zeros")
        return state[0], state[1]

    def reset_noise(self, generator: torch.Generator | None = None) -> None:
        """Resample the noise of every noisy layer (no-op for a plain network)."""
        _reset_noise(self, generator)


#: The ``kind`` of a recurrent network in a checkpoint's ``network`` record.
RECURRENT = "recurrent"


def network_from_record(record: Mapping[str, Any]) -> torch.nn.Module:
    """A fresh network of a checkpoint's ``network`` record: RecurrentQNetwork for ``kind =
    "recurrent"``, QNetwork otherwise (lists read as tuples)."""
    kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in record.items()}
    if kwargs.pop("kind", None) == RECURRENT:
        return RecurrentQNetwork(**kwargs)
    return QNetwork(**kwargs)

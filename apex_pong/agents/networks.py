"""Q-networks: the Nature DQN encoder for pixels, an MLP for state vectors, plain or dueling heads.

This module owns :class:`QNetwork` (what learners and actors build), :class:`NatureEncoder`,
:class:`MLPTorso`, :class:`QHead` and :class:`DuelingHead`, and the parts other Q-networks reuse
(the recurrent one, :mod:`apex_pong.agents.recurrent`): :func:`check_network_args`,
:func:`build_torso` and :func:`scale_observation`.

Which torso: ``obs_shape`` of length 3 ``(frame_stack, 84, 84)`` (uint8 pixels) builds the CNN,
length 1 ``(D,)`` (float32 state) builds the MLP. Nothing else is accepted.

Departures from the paper (section 4.3):

- The paper feeds a 400x300 image with 3 input channels; this project feeds ``frame_stack``
  stacked 84x84 grey frames (the paper's state is "a stack of 4 frames", section 4), as the
  Nature DQN does (Mnih et al. 2015). The conv stack is the paper's (and Nature's): 32x8 stride 4,
  64x4 stride 2, 64x3 stride 1, then FC 512 (3136 inputs at 84x84).
- Pixels arrive as uint8 and are scaled by 1/255 inside :meth:`QNetwork.forward`, so replay and
  the wire hold a quarter of the bytes.
- Dueling (Wang et al. 2016): ``Q = V + A - mean_a(A)``. Wang et al. give each stream its own
  512-unit hidden layer; here both streams are linear layers on the shared FC-512 (or MLP)
  features, which keeps the network's size close to the plain one.
- Noisy variant (paper section 4.7, Fortunato et al. 2017): every fully connected layer after the
  encoder (FC 512 or the MLP layers, and the head layers) is a :class:`NoisyLinear`; the convs
  stay deterministic, as in Fortunato et al.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from apex_pong.agents.noisy import DEFAULT_SIGMA_0, NoisyLinear
from apex_pong.agents.noisy import reset_noise as _reset_noise

__all__ = [
    "CNN_FC_UNITS",
    "DEFAULT_HIDDEN",
    "DuelingHead",
    "MLPTorso",
    "NatureEncoder",
    "QHead",
    "QNetwork",
    "build_torso",
    "check_network_args",
    "scale_observation",
]

# Paper section 4.3 / Mnih et al. 2015: FC 512 after the conv stack.
CNN_FC_UNITS = 512
# MLP hidden sizes for state observations (the project's choice; as the SB3 runs in docs/reference.md).
DEFAULT_HIDDEN: tuple[int, ...] = (256, 256)


def _linear(in_f: int, out_f: int, noisy: bool, sigma_0: float) -> nn.Module:
    return NoisyLinear(in_f, out_f, sigma_0) if noisy else nn.Linear(in_f, out_f)


class NatureEncoder(nn.Module):
    """Conv 32x8 s4, 64x4 s2, 64x3 s1 with ReLUs, flattened (paper section 4.3; Mnih et al. 2015).

    Input: float ``(B, C, H, W)`` already scaled to [0, 1]. Output: ``(B, out_features)``.
    """

    def __init__(self, in_channels: int, height: int = 84, width: int = 84) -> None:
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(in_channels, 32, kernel_size=8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=1),
            nn.ReLU(),
        )
        with torch.no_grad():
            self.out_features = int(self.convs(torch.zeros(1, in_channels, height, width)).numel())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.convs(x).flatten(1)


class MLPTorso(nn.Module):
    """Fully connected layers with ReLUs (plain or noisy)."""

    def __init__(self, in_features: int, hidden: Sequence[int], noisy: bool, sigma_0: float) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        last = in_features
        for h in hidden:
            layers += [_linear(last, h, noisy, sigma_0), nn.ReLU()]
            last = h
        self.layers = nn.Sequential(*layers)
        self.out_features = last

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class QHead(nn.Module):
    """Plain head: one linear layer to Q-values."""

    def __init__(self, in_features: int, num_actions: int, noisy: bool, sigma_0: float) -> None:
        super().__init__()
        self.q = _linear(in_features, num_actions, noisy, sigma_0)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.q(h)


class DuelingHead(nn.Module):
    """Dueling head (Wang et al. 2016, eq. 9): Q = V + A - mean_a(A)."""

    def __init__(self, in_features: int, num_actions: int, noisy: bool, sigma_0: float) -> None:
        super().__init__()
        self.value = _linear(in_features, 1, noisy, sigma_0)
        self.advantage = _linear(in_features, num_actions, noisy, sigma_0)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        a = self.advantage(h)
        return self.value(h) + a - a.mean(dim=1, keepdim=True)


def check_network_args(
    obs_shape: Sequence[int], num_actions: int, hidden: Sequence[int]
) -> tuple[tuple[int, ...], int, tuple[int, ...]]:
    """``(obs_shape, num_actions, hidden)`` as ints, or ``ValueError`` naming the bad one: what every
    Q-network here accepts (:class:`QNetwork`, the recurrent one in :mod:`apex_pong.agents.recurrent`)."""
    obs_shape = tuple(int(d) for d in obs_shape)
    if len(obs_shape) not in (1, 3) or any(d < 1 for d in obs_shape):
        raise ValueError(
            f"obs_shape={obs_shape} is invalid; allowed: (frame_stack, H, W) for pixels "
            "or (D,) for state, all sizes >= 1"
        )
    if num_actions < 1:
        raise ValueError(f"num_actions={num_actions} is invalid; allowed: >= 1")
    hidden = tuple(int(h) for h in hidden)
    if any(h < 1 for h in hidden):
        raise ValueError(f"hidden={hidden} is invalid; allowed: sizes >= 1")
    if len(obs_shape) == 3 and (obs_shape[1] < 36 or obs_shape[2] < 36):
        raise ValueError(f"obs_shape={obs_shape} is too small for the Nature CNN; allowed: H, W >= 36")
    return obs_shape, int(num_actions), hidden


def build_torso(
    obs_shape: Sequence[int], hidden: Sequence[int], noisy: bool, sigma_0: float
) -> tuple[nn.Module, MLPTorso]:
    """``(encoder, torso)`` of a Q-network: for pixels ``(C, H, W)`` the :class:`NatureEncoder` and
    FC 512 (paper section 4.3), for state ``(D,)`` ``nn.Identity`` and the MLP of ``hidden``;
    ``torso.out_features`` is what a head reads. Arguments as :func:`check_network_args` accepts them."""
    obs_shape, _, hidden = check_network_args(obs_shape, 1, hidden)
    if len(obs_shape) == 3:
        encoder = NatureEncoder(*obs_shape)
        return encoder, MLPTorso(encoder.out_features, (CNN_FC_UNITS,), noisy, sigma_0)
    return nn.Identity(), MLPTorso(obs_shape[0], hidden, noisy, sigma_0)


def scale_observation(obs: torch.Tensor, pixels: bool, channels_last: bool = False) -> torch.Tensor:
    """A network's input from an observation: uint8 pixels as float in [0, 1] (Mnih et al. 2015),
    channels-last where ``channels_last``; state as float (see :meth:`QNetwork.scale`)."""
    if not pixels:
        return obs.float()
    # uint8 stays uint8 on the wire and in replay; scale here.
    if channels_last:
        # Reorder while still uint8 (a quarter of the bytes); .to() keeps the layout.
        obs = obs.contiguous(memory_format=torch.channels_last)
    dtype = torch.float32
    if torch.is_autocast_enabled(obs.device.type):
        # Under autocast the first conv would cast to the low dtype anyway: convert once.
        dtype = torch.get_autocast_dtype(obs.device.type)
    x = obs.to(dtype)
    return x.div_(255.0) if x is not obs else x / 255.0  # in place only on our own copy


class QNetwork(nn.Module):
    """Q(s, .) for pixel or state observations.

    Args:
        obs_shape: ``(frame_stack, 84, 84)`` builds the CNN (uint8 input, scaled by 1/255 here);
            ``(D,)`` builds the MLP (float32 input).
        num_actions: number of discrete actions (>= 1; the Pong env has 3).
        noisy: replace every fully connected layer (FC 512 / MLP layers and the head) by NoisyLinear.
        dueling: dueling head (V + A - mean A) instead of a plain linear head.
        hidden: MLP hidden sizes (state observations only; the CNN always has FC 512, paper 4.3).
        sigma_0: NoisyLinear sigma_0 (Fortunato et al. 2017: 0.5).

    ``forward`` returns float Q-values ``(B, num_actions)`` (bf16 under a bf16 autocast).
    """

    def __init__(
        self,
        obs_shape: Sequence[int],
        num_actions: int,
        noisy: bool = False,
        dueling: bool = False,
        hidden: Sequence[int] = DEFAULT_HIDDEN,
        sigma_0: float = DEFAULT_SIGMA_0,
    ) -> None:
        super().__init__()
        obs_shape, num_actions, hidden = check_network_args(obs_shape, num_actions, hidden)
        self.obs_shape = obs_shape
        self.num_actions = num_actions
        self.noisy = bool(noisy)
        self.dueling = bool(dueling)
        self.hidden = hidden
        self.sigma_0 = float(sigma_0)
        self.pixels = len(obs_shape) == 3
        self.channels_last = False
        self.encoder, self.torso = build_torso(obs_shape, hidden, noisy, sigma_0)
        head_cls = DuelingHead if dueling else QHead
        self.head = head_cls(self.torso.out_features, self.num_actions, noisy, sigma_0)

    def to_channels_last(self) -> QNetwork:
        """Store conv weights and feed conv inputs channels-last (fast oneDNN path for bf16 on CPU)."""
        if self.pixels:
            self.encoder.to(memory_format=torch.channels_last)
            self.channels_last = True
        return self

    def to_channels_first(self) -> QNetwork:
        """Back to the default NCHW layout (undoes :meth:`to_channels_last`)."""
        if self.pixels:
            self.encoder.to(memory_format=torch.contiguous_format)
            self.channels_last = False
        return self

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.q_from_scaled(self.scale(obs))

    def scale(self, obs: torch.Tensor) -> torch.Tensor:
        """The network's input from an observation: uint8 pixels as float in [0, 1] (Mnih et al.
        2015), channels-last where the network is; state as float. ``forward(obs)`` is
        ``q_from_scaled(scale(obs))``; a learner that feeds one batch to several forwards (the
        online and target nets over the next observations) scales it once."""
        return scale_observation(obs, self.pixels, self.channels_last)

    def q_from_scaled(self, x: torch.Tensor) -> torch.Tensor:
        """Q-values from an input :meth:`scale` made."""
        h = self.encoder(x) if self.pixels else x
        return self.head(self.torso(h))

    def reset_noise(self, generator: torch.Generator | None = None) -> None:
        """Resample the noise of every noisy layer (no-op for a plain network)."""
        _reset_noise(self, generator)

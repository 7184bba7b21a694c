"""The R2D2 loss (Kapturowski et al. 2019) over a batch of replayed sequences, and its priorities.

This module owns :func:`r2d2_loss` (what a recurrent learner minimises), :func:`r2d2_td` (the TD
errors alone: an actor's initial priorities, with its one network as online and target),
:func:`sequence_priorities` (R2D2's max/mean mix) and :func:`sequence_tensors` (a numpy batch of
:class:`~apex_pong.replay.sequence.SequenceAdder` sequences as time-major torch tensors).

For a batch of sequences of ``L = burn_in + U`` steps (keys of :mod:`apex_pong.replay.sequence`,
time-major: ``obs (L+1, B, ...)``, the per-step keys ``(L, B)``, ``state_h/state_c (B, H)``):

1. **Burn-in** (section 3, "stored state" with burn-in): the online and the target network each
   run over the first ``burn_in`` steps from the stored state, without gradient, to their own
   start states for the unroll. ``episode_start`` is passed as the networks' ``reset``.
2. **Unroll**: both run over steps ``burn_in .. L-1`` and the observation after them (``U + 1``
   observations); the online one with gradient.
3. **Targets**: n-step double Q through the value rescaling h (:mod:`value_rescale`), for each
   unroll step t::

       a*_j  = argmax_a Q_online(s_j, a)
       y_t   = h( sum_{k<m} gamma^k r_{t+k} + gamma^m h^-1(Q_target(s_{t+m}, a*_{t+m})) )
       delta = y_t - Q_online(s_t, a_t)

   where ``m <= n`` stops early at the sequence's end or at its last valid step (a truncated
   tail or a cut sequence bootstraps from the observation after it, with ``gamma^m``), and a
   terminated step ends the return with no bootstrap. Padded steps (``mask`` False) carry no loss.
4. **Loss**: ``mean_b( w_b * sum_t mask 0.5 delta^2 / U )`` (``huber_delta``: a Huber loss
   instead); ``w_b`` the sequence's importance weight (``weights``; absent: ones).
5. **Priorities** (section 2): ``p = eta max_t |delta_t| + (1 - eta) mean_t |delta_t|`` over the
   sequence's valid unroll steps, ``eta = 0.9``.

Departures and choices:

- The squared loss is summed over the unroll and divided by its length ``U`` (a constant), so
  its scale is the DQN loss's per transition and the project's learning rate and gradient
  clipping carry over; Acme's R2D2 sums over time. Padded steps count as zeros in that mean.
- R2D2 found no benefit from importance weights and left them out; here they are applied when
  the batch has ``weights`` (prioritized replay's), so the trainer chooses.
- The online network's argmax comes from the same unroll (and the same noise sample, for noisy
  nets) as its ``Q(s_t, a_t)``; noise is resampled by the caller, as for the DQN loss.
- Q-values are in the rescaled space (what the network learns); ``q_mean`` reports them as such.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from apex_pong.agents.value_rescale import DEFAULT_RESCALE_EPS, inverse_value_rescale, value_rescale

__all__ = [
    "DEFAULT_PRIORITY_ETA",
    "SEQUENCE_KEYS",
    "R2D2LossOutput",
    "r2d2_loss",
    "r2d2_td",
    "sequence_priorities",
    "sequence_tensors",
]

# Kapturowski et al. 2019, section 2: eta = 0.9 (and a priority exponent of 0.9, the replay's alpha).
DEFAULT_PRIORITY_ETA = 0.9
# What the loss reads from a batch (plus ``weights``, optional).
SEQUENCE_KEYS = ("obs", "action", "reward", "terminated", "mask", "episode_start", "state_h", "state_c")


class R2D2LossOutput(NamedTuple):
    """What :func:`r2d2_loss` returns (tensors on the networks' device)."""

    loss: torch.Tensor  # scalar, differentiable w.r.t. the online network
    priorities: torch.Tensor  # (B,) float32, detached: the sequences' new priorities
    td_abs: torch.Tensor  # (U, B) float32, detached: |delta| of the unroll steps, 0 where padded
    q_mean: torch.Tensor  # scalar float32, detached: mean Q_online(s_t, a_t) over valid unroll steps


def _check(name: str, value: object, ok: bool, allowed: str) -> None:
    if isinstance(value, bool) or not ok:
        raise ValueError(f"{name}={value!r} is invalid; allowed: {allowed}")


def _check_settings(burn_in: int, length: int, n: int, gamma: float) -> None:
    _check(
        "burn_in",
        burn_in,
        isinstance(burn_in, (int, np.integer)) and 0 <= burn_in < length,
        f"an integer 0 <= burn_in < {length} (the sequences' length; an unroll must remain)",
    )
    _check("n", n, isinstance(n, (int, np.integer)) and n >= 1, "an integer >= 1 (R2D2: 5)")
    _check(
        "gamma",
        gamma,
        isinstance(gamma, (int, float)) and 0.0 <= gamma <= 1.0,
        "0 <= gamma <= 1 (R2D2: 0.997)",
    )


def _check_batch(batch: Mapping[str, torch.Tensor]) -> int:
    for key in SEQUENCE_KEYS:
        if key not in batch:
            raise ValueError(f"batch lacks {key!r}; allowed: a batch with {', '.join(SEQUENCE_KEYS)}")
    length = int(batch["action"].shape[0])
    if int(batch["obs"].shape[0]) != length + 1:
        raise ValueError(
            f"obs has {int(batch['obs'].shape[0])} steps for sequences of {length}"
            f"; allowed: {length + 1} (one more: the bootstrap observation)"
        )
    return length


def r2d2_td(
    online: nn.Module,
    target: nn.Module,
    batch: Mapping[str, torch.Tensor],
    *,
    burn_in: int,
    n: int,
    gamma: float,
    rescale_eps: float = DEFAULT_RESCALE_EPS,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(delta, q_sa, mask)``, each ``(U, B)``, of the unroll steps (see the module docstring).

    ``delta`` carries the gradient of ``Q_online(s_t, a_t)`` when grad mode is on; ``mask`` is the
    batch's for the unroll steps. ``online`` and ``target`` may be one module (an actor's network).
    Both map ``(obs (T, B, ...), (h, c), reset (T, B))`` to ``(q (T, B, A), (h, c))``.
    """
    length = _check_batch(batch)
    _check_settings(burn_in, length, n, gamma)
    obs = batch["obs"]
    device = obs.device
    # The reset of each observation: the bootstrap one after the last step never starts an episode.
    reset = torch.cat([batch["episode_start"].bool(), torch.zeros_like(batch["episode_start"][:1]).bool()])
    state = (batch["state_h"].float(), batch["state_c"].float())
    with torch.no_grad():
        on_state = tgt_state = state
        if burn_in:
            _, on_state = online(obs[:burn_in], state, reset[:burn_in])
            _, tgt_state = target(obs[:burn_in], state, reset[:burn_in])
        q_tgt, _ = target(obs[burn_in:], tgt_state, reset[burn_in:])
    on_state = (on_state[0].detach(), on_state[1].detach())
    q_on, _ = online(obs[burn_in:], on_state, reset[burn_in:])  # (U + 1, B, A)
    unroll = length - burn_in
    action = batch["action"][burn_in:].long()
    q_sa = q_on[:unroll].float().gather(2, action.unsqueeze(2)).squeeze(2)
    mask = batch["mask"][burn_in:].bool()
    with torch.no_grad():
        # v[j]: the bootstrap value of the observation after unroll step j.
        a_star = q_on[1:].argmax(dim=2, keepdim=True)
        v = inverse_value_rescale(q_tgt[1:].float().gather(2, a_star).squeeze(2), rescale_eps)
        reward = batch["reward"][burn_in:].float()
        going_on = ~batch["terminated"][burn_in:].bool()
        steps = torch.arange(unroll, device=device)
        ret = torch.zeros_like(reward)
        disc = torch.ones_like(reward)
        boot = torch.zeros(reward.shape, dtype=torch.long, device=device)
        alive = torch.ones_like(mask)
        for k in range(int(n)):
            j = steps + k
            inside = (j < unroll).view(-1, 1)
            jj = j.clamp(max=unroll - 1)
            take = alive & inside & mask[jj]
            ret = torch.where(take, ret + disc * reward[jj], ret)
            disc = torch.where(take, disc * (gamma * going_on[jj].float()), disc)
            boot = torch.where(take, jj.view(-1, 1).expand_as(boot), boot)
            alive = take & going_on[jj]
        y = value_rescale(ret + disc * v.gather(0, boot), rescale_eps)
    return y - q_sa, q_sa, mask


def sequence_priorities(
    td_abs: torch.Tensor, mask: torch.Tensor, eta: float = DEFAULT_PRIORITY_ETA
) -> torch.Tensor:
    """``eta max_t |delta_t| + (1 - eta) mean_t |delta_t|`` over each sequence's valid steps (``(U, B)``
    in, ``(B,)`` float32 out; 0 for a sequence without one)."""
    _check("eta", eta, isinstance(eta, (int, float)) and 0.0 <= eta <= 1.0, "0 <= eta <= 1 (R2D2: 0.9)")
    mask = mask.bool()
    td = torch.where(mask, td_abs.float().abs(), 0.0)
    count = mask.sum(dim=0)
    mean = td.sum(dim=0) / count.clamp(min=1)
    return eta * td.amax(dim=0) + (1.0 - eta) * mean


def r2d2_loss(
    online: nn.Module,
    target: nn.Module,
    batch: Mapping[str, torch.Tensor],
    *,
    burn_in: int,
    n: int,
    gamma: float,
    eta: float = DEFAULT_PRIORITY_ETA,
    rescale_eps: float = DEFAULT_RESCALE_EPS,
    huber_delta: float | None = None,
) -> R2D2LossOutput:
    """The importance-weighted R2D2 loss and the sequences' new priorities (see the module docstring).

    ``batch``: time-major tensors (:func:`sequence_tensors`), ``weights (B,)`` optional.
    ``huber_delta`` None: ``0.5 delta^2`` (R2D2, Acme); a number > 0: the Huber loss of that threshold.
    The trainer passes its ``n`` and ``gamma`` (R2D2 used 5 and 0.997).
    """
    _check("eta", eta, isinstance(eta, (int, float)) and 0.0 <= eta <= 1.0, "0 <= eta <= 1 (R2D2: 0.9)")
    if huber_delta is not None:
        _check(
            "huber_delta",
            huber_delta,
            isinstance(huber_delta, (int, float)) and math.isfinite(huber_delta) and huber_delta > 0,
            "> 0, or None for the squared loss",
        )
    delta, q_sa, mask = r2d2_td(
        online, target, batch, burn_in=burn_in, n=n, gamma=gamma, rescale_eps=rescale_eps
    )
    if huber_delta is None:
        per_step = 0.5 * delta.square()
    else:
        per_step = F.huber_loss(delta, torch.zeros_like(delta), reduction="none", delta=float(huber_delta))
    per_seq = torch.where(mask, per_step, 0.0).sum(dim=0) / delta.shape[0]
    weights = batch.get("weights")
    loss = (per_seq * weights.float()).mean() if weights is not None else per_seq.mean()
    td_abs = torch.where(mask, delta.detach().abs(), 0.0)
    valid = mask.sum().clamp(min=1)
    return R2D2LossOutput(
        loss=loss,
        priorities=sequence_priorities(td_abs, mask, eta),
        td_abs=td_abs,
        q_mean=torch.where(mask, q_sa.detach(), 0.0).sum() / valid,
    )


def sequence_tensors(
    batch: Mapping[str, np.ndarray], device: torch.device | str = "cpu", frame_stack: int = 4
) -> dict[str, torch.Tensor]:
    """Time-major torch tensors of a numpy sequence batch (:mod:`apex_pong.replay.sequence`'s keys,
    ``(M, ...)``): ``obs (L+1, M, ...)`` (pixels: the stacks rebuilt from ``obs_frames`` on
    ``device``, uint8, so only ``L + S`` frames a sequence travel), ``action``, ``reward``,
    ``terminated``, ``mask``, ``episode_start`` ``(L, M)``, ``state_h``/``state_c`` ``(M, H)`` and,
    if present, ``weights (M,)``."""
    device = torch.device(device)
    if "obs" not in batch and "obs_frames" not in batch:
        raise ValueError(
            f"sequence batch lacks 'obs' (state) or 'obs_frames' (pixels); allowed keys: {SEQUENCE_KEYS}"
        )
    nb = device.type == "cuda"
    arrays = [np.asarray(v) for v in batch.values()]
    read_only = any(not a.flags.writeable for a in arrays)
    with warnings.catch_warnings() if read_only else contextlib.nullcontext():
        if read_only:  # replay hands out read-only arrays; these are only read
            warnings.filterwarnings("ignore", message="The given NumPy array is not writable")

        def tensor(key: str, dtype: type) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(batch[key], dtype=dtype)).to(device, non_blocking=nb)

        if "obs" in batch:
            obs = tensor("obs", np.float32).transpose(0, 1)
        else:
            frames = tensor("obs_frames", np.uint8)  # (M, L+S, H, W)
            s = int(frame_stack)
            if s < 1 or frames.dim() != 4 or frames.shape[1] <= s - 1:
                raise ValueError(f"obs_frames has shape {tuple(frames.shape)}; allowed: (M, L + {s}, H, W)")
            obs = frames.unfold(1, s, 1).permute(1, 0, 4, 2, 3)  # (L+1, M, S, H, W), a view
        out = {
            "obs": obs,
            "action": tensor("action", np.int64).t(),
            "reward": tensor("reward", np.float32).t(),
            "terminated": tensor("terminated", np.bool_).t(),
            "mask": tensor("mask", np.bool_).t(),
            "episode_start": tensor("episode_start", np.bool_).t(),
            "state_h": tensor("state_h", np.float32),
            "state_c": tensor("state_c", np.float32),
        }
        if "weights" in batch:
            out["weights"] = tensor("weights", np.float32)
    return out

"""The n-step double Q-learning loss with importance-sampling weights: the one TD formula.

This module owns :func:`double_q_loss` (the learner's loss), :func:`double_q_td` (the TD error
alone, what actors use for Ape-X initial priorities), so learner and actors share one formula,
and :func:`batch_tensors` (a numpy batch of docs/internals.md as torch tensors).

For a sampled transition (s, a, R, d, s') (see docs/internals.md: ``reward`` is the n-step return
``sum_k gamma^k r_{t+k}``, ``discount`` is ``gamma^k`` or 0 if the episode terminated)::

    a*     = argmax_a' Q_online(s', a')                  (double Q: van Hasselt et al. 2016)
    y      = R + d * Q_target(s', a*)                    (n-step target: Ape-X, Horgan et al. 2018)
    delta  = y - Q_online(s, a)
    loss   = mean_i( w_i * huber(delta_i) )              (w: IS weights of prioritized replay, Schaul 2016)
    priority_i = |delta_i|                                 (Ape-X: new priorities from the learner's TD)

Departures from the paper: the paper (section 4.2) writes the one-step Q-learning update; this is
the n-step double-Q form of Ape-X (``double=False`` gives the max target of Mnih et al. 2015, for
comparisons with plain DQN). Huber (smooth L1, delta 1) as in Mnih et al. 2015's error clipping.
The online network's argmax and its Q(s, a) use the same noise sample for noisy nets.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["LossOutput", "batch_tensors", "double_q_loss", "double_q_td"]


class LossOutput(NamedTuple):
    """What :func:`double_q_loss` returns (all tensors on the networks' device)."""

    loss: torch.Tensor  # scalar, differentiable w.r.t. the online network
    td_abs: torch.Tensor  # (B,) float32 |TD error|, detached: the new priorities
    q_mean: torch.Tensor  # scalar float32, detached: mean Q_online(s, a) of the batch


@torch.no_grad()
def _double_q_target(
    online: nn.Module,
    target: nn.Module,
    next_obs: torch.Tensor,
    reward: torch.Tensor,
    discount: torch.Tensor,
    double: bool = True,
) -> torch.Tensor:
    """y = R + d * Q_target(s', argmax_a Q_online(s', a)), float32, no gradient.

    ``double=False``: the max target of Mnih et al. 2015, y = R + d * max_a Q_target(s', a)
    (one forward fewer; what Stable-Baselines3's DQN does).
    """
    # The target is a constant of the loss: no autograd graph for its forwards (the decorator).
    if not double:
        return reward.float() + discount.float() * target(next_obs).float().amax(dim=1)
    a_star = online(next_obs).argmax(dim=1, keepdim=True)
    q_next = target(next_obs).float().gather(1, a_star).squeeze(1)
    return reward.float() + discount.float() * q_next


def double_q_td(
    online: nn.Module,
    target: nn.Module,
    obs: torch.Tensor,
    action: torch.Tensor,
    reward: torch.Tensor,
    discount: torch.Tensor,
    next_obs: torch.Tensor,
    double: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """TD error ``delta = y - Q_online(s, a)`` and ``Q_online(s, a)``, both float32 ``(B,)``.

    ``delta`` carries the gradient of ``Q_online(s, a)`` when grad mode is on. ``online`` and
    ``target`` may be the same module (an actor's single network). ``double=False`` uses the
    max target instead of double Q.
    """
    y = _double_q_target(online, target, next_obs, reward, discount, double)
    q_sa = online(obs).float().gather(1, action.long().view(-1, 1)).squeeze(1)
    return y - q_sa, q_sa


def double_q_loss(
    online: nn.Module,
    target: nn.Module,
    obs: torch.Tensor,
    action: torch.Tensor,
    reward: torch.Tensor,
    discount: torch.Tensor,
    next_obs: torch.Tensor,
    weights: torch.Tensor | None = None,
    huber_delta: float = 1.0,
    double: bool = True,
) -> LossOutput:
    """Importance-weighted Huber loss of the n-step double-Q TD error (see module docstring).

    ``weights`` None means all ones (uniform replay); ``double=False``: the max target.
    """
    delta, q_sa = double_q_td(online, target, obs, action, reward, discount, next_obs, double)
    # huber(delta) with y fixed: smooth_l1(q_sa, y) == smooth_l1(delta, 0) per element.
    per_sample = F.huber_loss(delta, torch.zeros_like(delta), reduction="none", delta=huber_delta)
    loss = (per_sample * weights.float()).mean() if weights is not None else per_sample.mean()
    return LossOutput(loss=loss, td_abs=delta.detach().abs(), q_mean=q_sa.detach().mean())


def _rebuild_stacks(
    batch: Mapping[str, np.ndarray], device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(obs, next_obs)`` uint8 stacks on ``device`` from a batch that carries each frame once.

    On CPU numpy puts the rows back and gathers the stacks (faster than torch's indexing there);
    on CUDA only the distinct rows travel to the device and are placed there.
    """
    from apex_pong.replay.batches import decode_frames

    idx = np.concatenate([np.asarray(batch["obs_idx"]), np.asarray(batch["next_obs_idx"])])
    b = np.shape(batch["obs_idx"])[0]
    if device.type == "cuda" and "row_mask" in batch:
        mask = torch.from_numpy(np.ascontiguousarray(batch["row_mask"], dtype=bool))
        mask = mask.to(device, non_blocking=True)
        rows = torch.from_numpy(np.array(batch["frame_rows"], dtype=np.uint8)).to(device, non_blocking=True)
        frames = torch.zeros((mask.numel(), rows.shape[1]), dtype=torch.uint8, device=device)
        frames[mask.view(-1)] = rows
        frames = frames.view(*mask.shape, rows.shape[1])
        stacks = frames[torch.from_numpy(idx.astype(np.int64)).to(device, non_blocking=True)]
    else:
        frames = decode_frames(batch)
        stacks = torch.from_numpy(frames[idx]).to(device, non_blocking=device.type == "cuda")
    return stacks[:b], stacks[b:]


def batch_tensors(
    batch: Mapping[str, np.ndarray], device: torch.device | str = "cpu"
) -> dict[str, torch.Tensor]:
    """Torch views of a batch: ``obs``, ``next_obs`` (uint8 pixels stay uint8), ``action``, ``reward``,
    ``discount`` and, if present, ``weights``. Accepts the sampled format (full ``obs``/``next_obs``)
    or the replay wire format for pixels (``frames`` + ``obs_idx``/``next_obs_idx``)."""
    device = torch.device(device)
    nb = device.type == "cuda"
    stacks: tuple[torch.Tensor, torch.Tensor] | None = None
    if "obs" in batch:
        obs, next_obs = batch["obs"], batch["next_obs"]
    elif "frames" in batch or "row_mask" in batch:
        # Each distinct frame once: the stacks are rebuilt here, on the learner's device.
        stacks = _rebuild_stacks(batch, device)
        obs = next_obs = None
    else:
        raise ValueError(
            f"batch keys {sorted(batch)} are invalid; allowed: 'obs'/'next_obs', 'frames'/'obs_idx' "
            "or 'frame_rows'/'row_mask'/'obs_idx'"
        )

    def tensor(a: np.ndarray, dtype: type | None = None) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a, dtype=dtype)).to(device, non_blocking=nb)

    arrays = (obs, next_obs, batch["action"], batch["reward"], batch["discount"], batch.get("weights"))
    read_only = any(isinstance(a, np.ndarray) and not a.flags.writeable for a in arrays)
    with warnings.catch_warnings() if read_only else contextlib.nullcontext():
        if read_only:  # replay and msgpack hand out read-only arrays; the learner only reads them
            warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        out = {
            "obs": tensor(obs) if stacks is None else stacks[0],
            "next_obs": tensor(next_obs) if stacks is None else stacks[1],
            "action": tensor(batch["action"], np.int64),
            "reward": tensor(batch["reward"], np.float32),
            "discount": tensor(batch["discount"], np.float32),
        }
        if "weights" in batch:
            out["weights"] = tensor(batch["weights"], np.float32)
    return out

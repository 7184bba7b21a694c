"""The bare PyTorch DQN step the learner is held to, and the timer every contestant runs under."""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from apex_pong.agents import QNetwork

__all__ = ["bare_step_fn", "time_steps"]


def bare_step_fn(
    net: QNetwork, batch: dict[str, np.ndarray], device: torch.device, precision: str, double_q: bool
) -> Callable[[], None]:
    """The plain PyTorch DQN step (docs/reference.md) on a fixed batch: what the learner is held to."""
    target = copy.deepcopy(net).requires_grad_(False)
    opt = torch.optim.Adam(net.parameters(), lr=1e-4, eps=1.5e-4)
    o = torch.from_numpy(batch["obs"]).to(device)
    no = torch.from_numpy(batch["next_obs"]).to(device)
    a = torch.from_numpy(batch["action"]).to(device).view(-1, 1)
    r = torch.from_numpy(batch["reward"]).to(device)
    d = torch.from_numpy(batch["discount"]).to(device)
    bf16 = precision == "bf16"

    def step() -> None:
        if net.noisy:
            net.reset_noise()
            target.reset_noise()
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16):
            with torch.no_grad():
                q_next = target(no).float()
                if double_q:
                    q_next = q_next.gather(1, net(no).argmax(1, keepdim=True)).squeeze(1)
                else:
                    q_next = q_next.max(1).values
                y = r + d * q_next
            q = net(o).float().gather(1, a).squeeze(1)
            loss = F.smooth_l1_loss(q, y)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def _sync(device: torch.device) -> None:
    """Wait for ``device``'s queued work (a no-op on the CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_steps(fn: Callable[[], Any], seconds: float, device: torch.device) -> tuple[int, float]:
    """Run ``fn`` for about ``seconds``; returns (steps, elapsed seconds)."""
    _sync(device)
    start = time.perf_counter()
    steps = 0
    while True:
        fn()
        steps += 1
        if steps % 4 == 0 or device.type != "cuda":
            _sync(device)
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                return steps, elapsed

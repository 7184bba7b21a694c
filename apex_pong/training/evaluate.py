"""Greedy evaluation of a Q-network, and videos of a game for people.

Evaluation plays `episodes` games at once in a vector env with the mean weights (noisy layers in
eval mode, no epsilon) and returns each game's total reward. Used by both trainers and by
`apex-pong eval`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from apex_pong.envs import RefractivePongEnv
from apex_pong.envs.vector import RefractivePongVectorEnv


@torch.no_grad()
def greedy_actions(network: torch.nn.Module, obs: np.ndarray, device: torch.device) -> np.ndarray:
    q = network(torch.as_tensor(obs, device=device))
    return q.argmax(dim=1).cpu().numpy()


def evaluate(
    network: torch.nn.Module,
    env_kwargs: dict[str, Any],
    episodes: int,
    seed: int,
    device: torch.device | str = "cpu",
) -> dict[str, Any]:
    """Play `episodes` greedy games; returns mean reward, rewards and lengths."""
    if episodes < 1:
        raise ValueError(f"episodes={episodes!r} is out of range; allowed: an integer >= 1")
    device = torch.device(device)
    was_training = network.training
    network.eval()
    venv = RefractivePongVectorEnv(episodes, **env_kwargs)
    try:
        obs, _ = venv.reset(seed=seed)
        rewards = np.zeros(episodes, dtype=np.float64)
        lengths = np.zeros(episodes, dtype=np.int64)
        done = np.zeros(episodes, dtype=bool)
        while not done.all():
            actions = greedy_actions(network, obs, device)
            obs, reward, terminated, truncated, _ = venv.step(actions)
            live = ~done
            rewards[live] += reward[live]
            lengths[live] += 1
            done |= terminated | truncated
    finally:
        venv.close()
        network.train(was_training)
    return {
        "mean_reward": float(rewards.mean()),
        "episodes": int(episodes),
        "rewards": [float(r) for r in rewards],
        "lengths": [int(n) for n in lengths],
    }


def record_video(
    network: torch.nn.Module,
    env_kwargs: dict[str, Any],
    path: str | Path,
    seed: int,
    device: torch.device | str = "cpu",
    max_frames: int = 3000,
    fps: int = 30,
) -> dict[str, Any]:
    """Play one greedy game and write its rgb_array frames as a GIF or MP4 (by suffix)."""
    import imageio.v2 as imageio

    path = Path(path)
    if path.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"video={str(path)!r} has an unsupported suffix; allowed: .gif, .mp4")
    device = torch.device(device)
    network.eval()
    env = RefractivePongEnv(render_mode="rgb_array", **env_kwargs)
    obs, _ = env.reset(seed=seed)
    frames = [env.render()]
    total, steps, done = 0.0, 0, False
    while not done and steps < max_frames:
        action = int(greedy_actions(network, obs[None], device)[0])
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        steps += 1
        done = terminated or truncated
        frames.append(env.render())
    env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        imageio.mimsave(path, frames[::2], duration=2000 / fps, loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps)
    return {"video": str(path), "frames": len(frames), "reward": total, "complete": done}

"""Greedy evaluation of a Q-network, and videos of a game for people.

Evaluation plays `episodes` games at once in a vector env with the mean weights (noisy layers in
eval mode, no epsilon) and returns each game's total reward. Used by both trainers and by
`apex-pong eval`. A recurrent network (r2d2) carries each game's LSTM state from step to step,
from the zero state at the game's start.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from apex_pong.agents.recurrent_policy import GreedyStepper, is_recurrent
from apex_pong.envs import RefractivePongEnv
from apex_pong.envs.vector import RefractivePongVectorEnv


@torch.no_grad()
def greedy_actions(network: torch.nn.Module, obs: np.ndarray, device: torch.device) -> np.ndarray:
    q = network(torch.as_tensor(obs, device=device))
    return q.argmax(dim=1).cpu().numpy()


def _actor(network: torch.nn.Module, games: int, device: torch.device) -> Callable[[np.ndarray], np.ndarray]:
    """Greedy actions of ``games`` games from their observations: a recurrent network's state
    carried from step to step (each game played once from its reset: no episode restarts)."""
    if is_recurrent(network):
        stepper = GreedyStepper(network, games, device)
        return stepper.actions
    return lambda obs: greedy_actions(network, obs, device)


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
        act = _actor(network, episodes, device)
        while not done.all():
            actions = act(obs)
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
    max_frames: int = 0,
    fps: int = 30,
) -> dict[str, Any]:
    """Play one greedy game and write its rgb_array frames as a GIF or MP4 (by suffix).

    The whole game is recorded (up to the env's ``max_episode_steps``) unless ``max_frames`` (>= 1)
    caps it; ``complete`` in the result says whether the game ended inside the video, ``capped``
    whether the cap stopped it. Frames are encoded as they come, not held: MP4 keeps every frame
    (needs ``imageio-ffmpeg``); a GIF keeps every second frame at half size (a palette image, about
    30 kB each), so a long game stays within a few hundred MB while it is written.
    """
    import imageio.v2 as imageio

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"video={str(path)!r} has an unsupported suffix; allowed: .gif, .mp4")
    if isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 0:
        raise ValueError(f"max_frames={max_frames!r} is out of range; allowed: 0 (the whole game) or >= 1")
    if suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ValueError(
                "an .mp4 video needs the imageio-ffmpeg package (pip install imageio-ffmpeg); allowed: .gif"
            ) from None
    device = torch.device(device)
    was_training = network.training
    network.eval()
    env = RefractivePongEnv(render_mode="rgb_array", **env_kwargs)
    path.parent.mkdir(parents=True, exist_ok=True)
    gif_frames: list[Any] = []
    writer = imageio.get_writer(path, fps=fps, macro_block_size=1) if suffix == ".mp4" else None

    def add(frame: np.ndarray, index: int) -> None:
        if writer is not None:
            writer.append_data(frame)
        elif index % 2 == 0:
            from PIL import Image

            small = Image.fromarray(np.ascontiguousarray(frame[::2, ::2]))
            gif_frames.append(small.quantize(colors=64, method=Image.Quantize.MEDIANCUT))

    total, steps, done = 0.0, 0, False
    try:
        obs, info = env.reset(seed=seed)
        add(env.render(), 0)
        act = _actor(network, 1, device)
        while not done and (max_frames == 0 or steps + 1 < max_frames):
            action = int(act(obs[None])[0])
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            steps += 1
            done = terminated or truncated
            add(env.render(), steps)
        score = [int(v) for v in info.get("score", ())]  # (agent, opponent)
    finally:
        env.close()
        network.train(was_training)
        if writer is not None:
            writer.close()
    if writer is None:
        gif_frames[0].save(
            path, save_all=True, append_images=gif_frames[1:], duration=round(2000 / fps), loop=0
        )
    return {
        "video": str(path),
        "frames": steps + 1,
        "steps": steps,
        "reward": total,
        "complete": done,
        "capped": not done,
        "score": score,
    }

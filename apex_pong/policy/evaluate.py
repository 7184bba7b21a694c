"""Greedy games of a checkpoint, on the env it trained on or another, and a video of one game.

What ``apex-pong eval`` runs. The checkpoint's own settings rebuild its network (noisy nets in
eval mode: their mean weights); evaluation is one process playing on one env, so how the run was
distributed (its shared medium, Ray, Redis, metrics, fine-tuning source) is none of its
settings. Every check that can refuse (the checkpoint, the settings, the device, the video's
file) raises ValueError before a game is played.
"""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path
from typing import Any

__all__ = ["evaluate_checkpoint"]


def evaluate_checkpoint(
    checkpoint: str | Path,
    *,
    episodes: int = 5,
    seed: int = 12345,
    device: str = "auto",
    env_preset: str | None = None,
    refraction_speed: float | None = None,
    video: str | Path | None = None,
    video_max_frames: int = 0,
    force: bool = False,
) -> dict[str, Any]:
    """Play ``episodes`` greedy games with ``checkpoint`` (a run directory or its
    ``checkpoint.pt``); returns ``mean_reward``, ``rewards``, ``lengths``, ``episodes``,
    ``checkpoint``, ``env_preset`` and ``algo``.

    ``env_preset`` and ``refraction_speed`` play on another medium than the run's. ``video``
    (a ``.gif``, or ``.mp4`` with imageio-ffmpeg) also records one whole game, or its first
    ``video_max_frames`` frames, through a temporary file beside it (an existing file is kept
    without ``force``); the result's ``video`` then says what it holds.
    """
    from apex_pong.run.evaluate import evaluate, record_video
    from apex_pong.run.outputs import atomic_output

    cfg, learner, where = _load(
        checkpoint, episodes, device, env_preset, refraction_speed, video, video_max_frames, force
    )
    result = evaluate(learner.online, cfg.env_kwargs(), episodes, seed=seed, device=where)
    result.update({"checkpoint": str(checkpoint), "env_preset": cfg.env_preset, "algo": cfg.algo})
    if video:  # written to a temporary file beside it, renamed once whole
        with atomic_output(video, force, "--video") as partial:
            recorded = record_video(
                learner.online, cfg.env_kwargs(), partial, seed=seed, device=where,
                max_frames=video_max_frames,
            )  # fmt: skip
        result["video"] = {**recorded, "video": str(video)}
    return result


def _load(
    checkpoint: str | Path,
    episodes: int,
    device: str,
    env_preset: str | None,
    refraction_speed: float | None,
    video: str | Path | None,
    video_max_frames: int,
    force: bool,
) -> tuple[Any, Any, Any]:
    """Every check, then the checkpoint's learner: (settings, learner, device); ValueError."""
    from apex_pong.agents import resolve_device
    from apex_pong.agents.build import make_learner
    from apex_pong.config import config_from_dict
    from apex_pong.run.outputs import check_writable_output
    from apex_pong.run.rundir import load_checkpoint

    if episodes < 1:
        raise ValueError(f"--episodes={episodes} is out of range; allowed: an integer >= 1")
    if video_max_frames < 0:
        raise ValueError(
            f"--video-max-frames={video_max_frames} is out of range; allowed: 0 (the whole game) or >= 1"
        )
    overrides: dict[str, Any] = {"device": device}
    if env_preset is not None:
        overrides["env_preset"] = env_preset
    if refraction_speed is not None:
        overrides["refraction_speed"] = refraction_speed
    try:
        if video:  # before any game is played: an existing video is kept without force
            check_writable_output(video, force, "--video")
        payload = load_checkpoint(checkpoint)
        saved = config_from_dict(dict(payload["config"]))
        one_process = dataclasses.replace(
            saved, medium_sync="none", ray_address=None, redis_url=None, init_from=None, run_dir=None,
            metrics_port=0,
        )  # fmt: skip
        cfg = config_from_dict(overrides, one_process).validate()
        where = resolve_device(cfg.device)
        if video and not str(video).lower().endswith((".gif", ".mp4")):
            raise ValueError(f"--video={str(video)!r} has an unsupported suffix; allowed: .gif, .mp4")
        if video and str(video).lower().endswith(".mp4") and not importlib.util.find_spec("imageio_ffmpeg"):
            raise ValueError("--video .mp4 needs imageio-ffmpeg (pip install imageio-ffmpeg); allowed: .gif")
        from apex_pong.envs import RefractivePongEnv

        probe = RefractivePongEnv(**cfg.env_kwargs())
        learner = make_learner(cfg, tuple(probe.observation_space.shape), int(probe.action_space.n))
        probe.close()
        learner.load_state_dict(payload["learner"])
    except (KeyError, RuntimeError, TypeError) as exc:  # a state dict of another network or shape
        raise ValueError(
            f"checkpoint {str(checkpoint)!r} does not fit the network its settings describe "
            f"({_state_dict_reason(exc)})"
        ) from None
    return cfg, learner, where


def _state_dict_reason(exc: BaseException) -> str:
    """The informative line of a load_state_dict error (PyTorch's text spans several lines)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    detail = next((ln for ln in lines[1:] if ln.startswith(("size mismatch", "Missing", "Unexpected"))), None)
    text = detail or (lines[0] if lines else type(exc).__name__)
    return text[:200]

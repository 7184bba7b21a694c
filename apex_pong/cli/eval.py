"""`apex-pong eval`: greedy games of a checkpoint, and a video of one
(:func:`apex_pong.policy.evaluate.evaluate_checkpoint`)."""

from __future__ import annotations

import argparse
import json

from apex_pong.cli.common import CHOICES, CliError, add_command

EXAMPLES = """examples:
  apex-pong eval --checkpoint runs/mine --episodes 10
  apex-pong eval --checkpoint runs/mine/checkpoint.pt --env-preset changing --json
  apex-pong eval --checkpoint runs/mine --video game.gif"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    from apex_pong.envs import ENV_PRESETS

    p = add_command(
        subparsers,
        "eval",
        run,
        help="greedy evaluation of a checkpoint",
        description="Play greedy games with a checkpoint (noisy nets on their mean weights).",
        epilog=EXAMPLES,
    )
    p.add_argument("--checkpoint", required=True, metavar="PATH", help="checkpoint.pt or a run directory")
    p.add_argument(
        "--env-preset",
        default=None,
        metavar="{" + ",".join(ENV_PRESETS) + "}",
        help="evaluate on another preset (default: the run's)",
    )
    p.add_argument(
        "--refraction-speed",
        type=float,
        default=None,
        metavar="X",
        help="override the layer speed ratio (default: the preset's)",
    )
    p.add_argument("--episodes", type=int, default=5, metavar="N", help="games to play (default: 5)")
    p.add_argument(
        "--seed", type=int, default=12345, metavar="N", help="seed of the evaluation games (default: 12345)"
    )
    p.add_argument(
        "--device",
        default="auto",
        metavar="{" + ",".join(CHOICES["device"]) + "}",
        help="where the network runs (default: auto)",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON (default: a short text)")
    p.add_argument(
        "--video",
        metavar="FILE",
        help="also record one whole game as GIF or MP4 (by suffix; MP4 needs imageio-ffmpeg)",
    )
    p.add_argument(
        "--video-max-frames", type=int, default=0, metavar="N",
        help="stop the video after N frames (default: 0, the whole game)",
    )  # fmt: skip
    p.add_argument("--force", action="store_true", help="replace the --video FILE if it exists")
    return p


def run(args: argparse.Namespace) -> int:
    from apex_pong.policy.evaluate import evaluate_checkpoint

    try:
        result = evaluate_checkpoint(
            args.checkpoint, episodes=args.episodes, seed=args.seed, device=args.device,
            env_preset=args.env_preset, refraction_speed=args.refraction_speed, video=args.video,
            video_max_frames=args.video_max_frames, force=args.force,
        )  # fmt: skip
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.json:
        print(json.dumps(result, sort_keys=True))
        return 0
    print(
        f"{result['algo']} on {result['env_preset']}: mean reward {result['mean_reward']:+.2f} over "
        f"{result['episodes']} games {result['rewards']}"
    )
    if args.video:
        video = result["video"]
        agent, opponent = video["score"] or (0, 0)
        how = (
            f"the whole game, {video['steps']} steps, {agent}-{opponent} for the agent (right paddle)"
            if video["complete"]
            else f"stopped at the frame cap of {args.video_max_frames} frames before the game ended "
            f"({agent}-{opponent} so far); --video-max-frames 0 records the whole game"
        )
        print(f"video {video['video']}: {how}")
    return 0

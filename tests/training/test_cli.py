"""Smoke runs of every command with tiny budgets, resume, and bad input (exit 2, one line)."""

from __future__ import annotations

import json
import re
import subprocess

import pytest

import apex_pong
from apex_pong.cli import main
from apex_pong.run.rundir import load_checkpoint, read_episodes

TINY = [
    "--env-steps", "400", "--envs", "4", "--points-to-win", "2", "--learning-starts", "64",
    "--batch-size", "16", "--replay-capacity", "2000", "--eval-episodes", "1", "--metrics-port", "0",
    "--checkpoint-interval", "200", "--no-progress", "--samples-per-insert", "4", "--hidden", "32,32",
]  # fmt: skip


def run_cli(capsys, *args: str) -> subprocess.CompletedProcess:
    """The CLI in this process (a real process per case costs ~3 s of CPU for imports; the
    bad-input table in tests/cli runs a few cases as processes too)."""
    capsys.readouterr()
    try:
        code = main(list(args))
    except SystemExit as exc:  # argparse's refusals
        code = exc.code
    captured = capsys.readouterr()
    return subprocess.CompletedProcess(["apex-pong", *args], code, captured.out, captured.err)


@pytest.mark.parametrize(
    ("algo", "obs"),
    [("dqn", "state"), ("noisy", "state"), ("dqn", "pixels"), ("noisy", "pixels")],
)
def test_train_tiny_writes_the_run_directory(tmp_path, capsys, algo, obs):
    run_dir = tmp_path / "run"
    extra = ["--max-episode-steps", "150"] if obs == "pixels" else []
    argv = ["train", "--algo", algo, "--obs", obs, "--run-dir", str(run_dir), "--json", *TINY, *extra]
    assert main(argv) == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary == json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["env_steps"] >= 400 and summary["learner_updates"] > 0
    assert summary["eval"]["episodes"] == 1
    for key in ("env_steps", "learner_updates", "wall_time_s", "final_avg_reward_10", "eval"):
        assert key in summary
    assert (run_dir / "config.toml").exists()
    payload = load_checkpoint(run_dir / "checkpoint.pt")
    assert payload["counters"]["env_steps"] == summary["env_steps"]
    assert payload["config"]["algo"] == algo


def test_resume_extends_a_run(tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert main(["train", "--run-dir", str(run_dir), *TINY]) == 0
    first = json.loads((run_dir / "summary.json").read_text())
    episodes_before = len(read_episodes(run_dir))
    assert main(["train", "--resume", str(run_dir), "--env-steps", "800"]) == 0
    second = json.loads((run_dir / "summary.json").read_text())
    assert second["env_steps"] >= 800
    assert second["learner_updates"] > first["learner_updates"]
    assert len(read_episodes(run_dir)) >= episodes_before
    assert "env_steps = 800" in (run_dir / "config.toml").read_text()


def test_config_file_with_overrides(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('algo = "noisy"\n[replay]\nreplay_capacity = 1500\n')
    run_dir = tmp_path / "run"
    assert main(["train", "--config", str(cfg), "--run-dir", str(run_dir), *TINY]) == 0
    text = (run_dir / "config.toml").read_text()
    assert 'algo = "noisy"' in text and "replay_capacity = 2000" in text  # the flag wins


def test_eval_json_and_video(tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert main(["train", "--run-dir", str(run_dir), *TINY]) == 0
    capsys.readouterr()
    video = tmp_path / "game.gif"
    assert (
        main(["eval", "--checkpoint", str(run_dir), "--episodes", "2", "--json", "--video", str(video)]) == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert result["episodes"] == 2 and len(result["rewards"]) == 2
    assert video.stat().st_size > 1000
    assert main(["eval", "--checkpoint", str(run_dir / "checkpoint.pt"), "--env-preset", "half-speed"]) == 0
    assert "half-speed" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["train", "--algo", "ppo"], "algo='ppo' is not allowed; allowed: dqn, noisy"),
        (["train", "--env-preset", "fast"], "env_preset='fast' is not allowed; allowed: baseline"),
        (["train", "--env-steps", "-5"], "env_steps=-5"),
        (["train", "--refraction-speed", "0"], "refraction_speed=0.0"),
        (["train", "--envs", "zero"], "invalid int value"),
        (["train", "--config", "/nonexistent/c.toml"], "does not exist"),
        (["eval", "--checkpoint", "/nonexistent/checkpoint.pt"], "does not exist"),
        (["eval", "--checkpoint", "x", "--episodes", "0"], "episodes=0"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, message, capsys):
    proc = run_cli(capsys, *args)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr


def test_corrupt_checkpoint_and_existing_run_dir(tmp_path, capsys):
    bad = tmp_path / "checkpoint.pt"
    bad.write_bytes(b"\x00garbage")
    proc = run_cli(capsys, "eval", "--checkpoint", str(bad))
    assert proc.returncode == 2 and "corrupt" in proc.stderr
    run_dir = tmp_path / "run"
    assert main(["train", "--run-dir", str(run_dir), *TINY]) == 0
    before = {p.name: p.read_bytes() for p in run_dir.iterdir()}
    proc = run_cli(capsys, "train", "--run-dir", str(run_dir), *TINY)
    assert proc.returncode == 2 and "already holds a run" in proc.stderr
    assert {p.name: p.read_bytes() for p in run_dir.iterdir()} == before


def test_train_prints_a_short_summary_for_people(tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert main(["train", "--run-dir", str(run_dir), *TINY]) == 0
    out = capsys.readouterr().out
    summary = json.loads((run_dir / "summary.json").read_text())
    assert not out.lstrip().startswith("{")
    lines = out.strip().splitlines()
    assert 5 <= len(lines) <= 10
    text = "\n".join(lines)
    assert f"{summary['env_steps']:,}" in text
    assert f"{summary['eval']['mean_reward']:+.2f} mean reward over 1 greedy game" in text
    assert "with exploration (final_avg_reward_10)" in text
    assert str(run_dir) in text and "episodes.csv" in text and "checkpoint.pt" in text


def test_help_shows_choices_defaults_once_an_example_and_the_version(capsys):
    for command in ("train", "eval", "bench", "export"):
        with pytest.raises(SystemExit) as exit_info:
            main([command, "--help"])
        assert exit_info.value.code == 0
        text = capsys.readouterr().out
        assert "examples:\n  apex-pong " + command in text, command
        if command == "train":
            assert "--algo {dqn,noisy,r2d2}" in text
            assert "--env-preset {baseline,half-speed,double-speed,changing}" in text
            assert "--obs {state,state-positions,pixels}" in text
            options = re.split(r"\n  (?=--)", text)
            assert all(chunk.count("default") <= 1 for chunk in options)
            assert "(default: on)" in text and "(default: 256,256)" in text
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"apex-pong {apex_pong.__version__}"


def test_eval_video_records_the_whole_game_or_says_it_stopped(tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert main(["train", "--run-dir", str(run_dir), *TINY]) == 0
    capsys.readouterr()
    video = tmp_path / "whole.gif"
    assert main(["eval", "--checkpoint", str(run_dir), "--episodes", "1", "--video", str(video)]) == 0
    out = capsys.readouterr().out
    assert "the whole game" in out and "agent (right paddle)" in out
    argv = ["eval", "--checkpoint", str(run_dir), "--episodes", "1", "--video", str(video), "--json"]
    assert main(argv) == 2  # an existing video is kept
    assert "already exists; pass --force" in capsys.readouterr().err
    assert main([*argv, "--force"]) == 0
    whole = json.loads(capsys.readouterr().out)["video"]
    assert whole["complete"] and not whole["capped"] and max(whole["score"]) == 2  # points_to_win 2
    from PIL import Image

    with Image.open(video) as gif:
        assert gif.n_frames == (whole["frames"] + 1) // 2  # every second frame
    capped = tmp_path / "capped.gif"
    argv = ["eval", "--checkpoint", str(run_dir), "--episodes", "1", "--video", str(capped)]
    assert main([*argv, "--video-max-frames", "20"]) == 0
    out = capsys.readouterr().out
    assert "stopped at the frame cap of 20 frames" in out and "--video-max-frames 0" in out
    with Image.open(capped) as gif:
        assert gif.n_frames == 10
    assert main([*argv, "--video-max-frames", "-1"]) == 2
    assert "video-max-frames=-1" in capsys.readouterr().err

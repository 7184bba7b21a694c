"""Every command's --help reads as plain text: argparse's escapes never reach the user."""

from __future__ import annotations

import pytest

from apex_pong.cli import main

COMMANDS = [
    [], ["train"], ["eval"], ["export"], ["bench"], ["cluster"], ["experiment"], ["plot"],
    *[["bench", b] for b in ("env", "learner", "replay", "actors", "trainer", "policy", "startup")],
]  # fmt: skip


def _help(capsys, argv: list[str]) -> str:
    with pytest.raises(SystemExit) as done:
        main([*argv, "--help"])
    assert done.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("argv", COMMANDS, ids=lambda a: " ".join(a) or "apex-pong")
def test_help_has_no_doubled_percent_sign(capsys, argv):
    text = _help(capsys, argv)
    assert text.strip()
    assert "%%" not in text, f"apex-pong {' '.join(argv)} --help shows an escaped percent sign"
    assert "%(" not in text


def test_experiment_help_names_the_confidence_level(capsys):
    text = " ".join(_help(capsys, ["experiment"]).split())
    assert "95% Student-t CIs" in text


def _flags(text: str) -> set[str]:
    return {word.rstrip(",") for word in text.split() if word.startswith("--")}


def test_cluster_up_shows_its_own_defaults_and_not_the_flags_it_refuses(capsys):
    text = _help(capsys, ["cluster", "up"])
    joined = " ".join(text.split())
    assert "Ape-X actors, spread over the workers (>= 1) (default: 4)" in joined  # not train's 0
    assert "actors) (default: 1000000)" in joined  # --env-steps: not train's 200000
    assert "--workers W Ray worker containers (default: 2)" in joined
    for refused in ("--ray-address", "--metrics-port", "--metrics-host", "--redis-url", "--run-dir"):
        assert f"[{refused}" not in text and f"  {refused} " not in text, refused


def test_bench_env_is_named_as_the_command_and_json_is_its_switch(monkeypatch, capsys):
    import json

    from apex_pong.bench import env_bench

    assert _help(capsys, ["bench", "env"]).startswith("usage: apex-pong bench env ")
    monkeypatch.setattr(env_bench, "VECTOR_SIZES", (2,))
    monkeypatch.setattr(env_bench, "TARGETS", {"single_state_raw": ("steps_per_s", 1.0)})
    argv = ["bench", "env", "--seconds", "0.03", "--no-ale"]
    assert main([*argv, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["benchmark"] == "env_throughput"
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "single_state_raw" in text and "env steps/s" in text and not text.lstrip().startswith("{")


@pytest.mark.parametrize("argv", [["train"], ["cluster", "up"]])
def test_medium_sync_lists_its_values(capsys, argv):
    assert "--medium-sync {none,shared}" in _help(capsys, argv)


def test_eval_formats_its_help_like_train(capsys):
    text = " ".join(_help(capsys, ["eval"]).split())
    for shown in ("--env-preset {baseline,half-speed,double-speed,changing}", "--device {auto,cpu,cuda}",
                  "--episodes N games to play (default: 5)", "--seed N", "(default: 12345)",
                  "--refraction-speed X"):  # fmt: skip
        assert shown in text, shown
    train = " ".join(_help(capsys, ["train"]).split())
    assert "--device {auto,cpu,cuda}" in train and "--seed N" in train


def test_the_distributed_algorithms_have_the_run_directories_names(capsys):
    text = " ".join(_help(capsys, ["experiment"]).split())
    assert "dqn, noisy, dqn-apex, noisy-apex" in text and "apex-dqn" not in text


def test_bench_trainer_takes_the_replay_ratio_as_train_does(capsys):
    bench = _flags(_help(capsys, ["bench", "trainer"]))
    train = _flags(_help(capsys, ["train"]))
    assert "--samples-per-insert" in bench & train
    assert "--train-freq" not in bench | train
    with pytest.raises(SystemExit) as done:
        main(["bench", "trainer", "--train-freq", "4"])
    assert done.value.code == 2
    assert "unrecognized arguments: --train-freq 4" in capsys.readouterr().err


def test_plot_title_defaults_to_what_its_help_says(monkeypatch, capsys, tmp_path, finished_run):
    from apex_pong.experiments import plots

    assert "(default: the number of runs, e.g. '3 runs')" in " ".join(_help(capsys, ["plot"]).split())
    titles = []
    draw = plots.draw_episodes
    monkeypatch.setattr(
        plots, "draw_episodes", lambda g, w, title, **kw: titles.append(title) or draw(g, w, title)
    )
    assert main(["plot", str(finished_run), str(finished_run), "--out", str(tmp_path / "p.png")]) == 0
    assert main(["plot", str(finished_run), "--out", str(tmp_path / "q.png")]) == 0
    assert titles == ["2 runs", "1 run"]


@pytest.mark.parametrize(
    ("theirs", "ours"),
    [
        ("learning_rate", "lr"),
        ("buffer_size", "replay_capacity"),
        ("exploration_fraction", "epsilon_decay_steps"),
        ("exploration_initial_eps", "epsilon0"),
        ("exploration_final_eps", "epsilon_floor"),
        ("target_network_frequency", "target_update_interval"),
        ("tau", "target_update_interval"),
        ("gradient_steps", "samples_per_insert"),
        ("total_timesteps", "env_steps"),
        ("start_e", "epsilon0"),
    ],
)
def test_a_setting_named_as_sb3_or_cleanrl_name_it_points_to_ours(tmp_path, capsys, theirs, ours):
    path = tmp_path / "theirs.toml"
    path.write_text(f"{theirs} = 1\n")
    assert main(["train", "--config", str(path), "--run-dir", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"unknown setting '{theirs}'; did you mean `{ours}`?" in err[0], err
    assert not (tmp_path / "r").exists()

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
    assert "95% bootstrap CIs" in text

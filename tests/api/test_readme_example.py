"""The README's Python API example, taken from the README itself and run as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[2] / "README.md"


def readme_python_example() -> str:
    text = README.read_text()
    section = text.split("\n## Python API\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, "the Python API section should hold exactly one python example"
    return blocks[0]


@pytest.mark.slow  # 5,000 env steps of training: 1-2 minutes on the loaded 2-core machine
def test_the_readme_example_trains_loads_and_plays_a_game(tmp_path, monkeypatch, capsys):
    code = readme_python_example()
    for needed in (
        "from apex_pong import TrainConfig, load_policy, train",
        "policy.act(obs)",
        'gym.make("apex_pong/RefractivePong-v0", obs_type="state")',
    ):
        assert needed in code
    monkeypatch.chdir(tmp_path)  # its run directory goes under ./runs
    namespace: dict = {"__name__": "__readme__"}
    exec(compile(code, str(README), "exec"), namespace)
    out = capsys.readouterr().out
    summary = namespace["summary"]
    assert summary["env_steps"] >= 5_000 and summary["eval"]["episodes"] == 5
    assert Path(summary["run_dir"]).is_dir() and str(Path(summary["run_dir"]).parent) == "runs"
    agent, opponent = namespace["info"]["score"]
    assert max(agent, opponent) == 20 or namespace["truncated"]  # a whole game was played
    assert f"score (agent, opponent): {namespace['info']['score']}" in out

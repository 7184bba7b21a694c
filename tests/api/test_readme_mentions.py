"""The README keeps what a newcomer needs (fast check; the example itself runs in test_readme_example)."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
NEEDED = (
    "Reinforcement Learning for Underwater Communication",
    "+20 is a 20-0 win",
    "**right** paddle",
    "https://download.pytorch.org/whl/cpu",
    'gym.make("apex_pong/RefractivePong-v0",',
    "apex-pong export",
    "`half-speed`",
    "`double-speed`",
    "`changing`",
)


def test_readme_keeps_the_setup_commands_and_what_a_newcomer_needs():
    text = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert ci in text  # CI runs the README's second command verbatim
    for needed in NEEDED:
        assert needed in text, needed
    tests = text.split("\n## Tests\n", 1)[1]
    assert tests.index('-m "not slow and not integration" tests') < tests.index("python -m pytest tests ")


def test_no_file_outside_the_repository_is_named():
    docs = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    docs += sorted((ROOT / "apex_pong").rglob("*.py"))
    for path in docs:
        body = path.read_text()
        for name in ("DESIGN.md", "ANCHORS.md", "STYLE.md", "../shared", "/work/"):
            assert name not in body, f"{path.relative_to(ROOT)} names {name}"

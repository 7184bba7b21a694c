"""Progress: a bar on a TTY, plain periodic lines otherwise; rates over a sliding window."""

from __future__ import annotations

import io
import math

import pytest

from apex_pong.telemetry.progress import Progress, format_duration


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class FakeTTY(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_log_lines_when_not_a_tty() -> None:
    clock, out = Clock(), io.StringIO()
    p = Progress(1000, stream=out, interval_s=5, rate_window_s=10, clock=clock)
    assert not p.tty
    for i in range(1, 11):
        clock.t += 1
        p.episode(-float(i))
        p.update(i * 50, i * 5)
    p.close()
    lines = out.getvalue().splitlines()
    # First report, one every 5 s after it, and the final one.
    assert len(lines) == 3
    assert "\r" not in out.getvalue()
    last = lines[-1]
    assert "env_steps=500/1000 (50.0%)" in last
    assert "steps/s=50.0" in last and "updates/s=5.0" in last
    assert "reward=-5.50" in last
    assert "eta=10s" in last


def test_bar_redraws_in_place_on_a_tty() -> None:
    clock, out = Clock(), FakeTTY()
    p = Progress(200, stream=out, clock=clock, desc="run1")
    assert p.tty
    for i in range(1, 5):
        clock.t += 1
        p.update(i * 50, i, reward=2.0)
    p.write("eval: +3.0")
    p.close()
    text = out.getvalue()
    assert text.count("\r") >= 4
    assert "eval: +3.0\n" in text
    assert text.endswith("\n")
    assert "100%" in text and "200/200" in text
    assert "reward +2.00" in text


@pytest.mark.parametrize("columns", [16, 24, 32, 40, 50, 60, 80, 100, 120, 160, 240])
def test_bar_fits_the_terminal_and_keeps_the_eta(monkeypatch, columns: int) -> None:
    monkeypatch.setenv("COLUMNS", str(columns))
    monkeypatch.setenv("LINES", "24")
    clock = Clock()
    p = Progress(2_000_000, stream=FakeTTY(), clock=clock, desc="baseline__noisy-apex2__0")
    for i in range(1, 6):
        clock.t += 1
        p.update(i * 40_000, i * 300, reward=-12.5)
    text = p._tty_text(clock.t)
    assert len(text) <= columns - 1
    assert "eta 45s" in text  # 1.8M steps left at 40k steps/s
    if columns >= 100:
        assert "steps/s" in text and "reward -12.50" in text


def test_rates_follow_the_recent_speed() -> None:
    clock = Clock()
    p = Progress(None, stream=io.StringIO(), rate_window_s=10, clock=clock)
    assert all(math.isnan(r) for r in p.rates()) or p.rates() == (0.0, 0.0)
    steps = 0
    for _ in range(30):  # 100 steps/s for 30 s ...
        clock.t += 1
        steps += 100
        p.update(steps, 0)
    for _ in range(30):  # ... then 10 steps/s
        clock.t += 1
        steps += 10
        p.update(steps, 0)
    steps_s, _ = p.rates()
    assert steps_s == pytest.approx(10.0)


def test_disabled_writes_nothing_and_resume_starts_from_initial() -> None:
    out = io.StringIO()
    clock = Clock()
    p = Progress(100, stream=out, enabled=False, initial=40, clock=clock)
    clock.t += 2
    p.update(60, 0)
    p.write("hi")
    p.close()
    assert out.getvalue() == ""
    assert p.rates()[0] == pytest.approx(10.0)  # (60 - 40) / 2 s, not 60 / 2 s


@pytest.mark.parametrize(
    ("seconds", "text"),
    [(0, "0s"), (59.4, "59s"), (75, "1m15s"), (3725, "1h02m"), (math.nan, "?"), (-1, "?")],
)
def test_format_duration(seconds: float, text: str) -> None:
    assert format_duration(seconds) == text


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="total"):
        Progress(-1)
    with pytest.raises(ValueError, match="interval_s"):
        Progress(10, interval_s=0)

"""Training progress on the terminal.

`Progress` shows env steps (against the budget), env steps/s, learner updates/s and the mean
return of the last episodes. On a TTY it draws a `tqdm` bar in place (at most 10 times a second)
that fits the terminal's width as it is now: the ETA always shows, and the rates and reward are
dropped, last first, when the terminal is too narrow for them. Anywhere else (a log file, CI,
a container's stdout) it prints a plain line every `interval_s` seconds, so logs stay readable
and greppable (tqdm would write carriage returns there). Rates are measured over the last `rate_window_s`
seconds, not since the start, so they follow the current speed.

The trainers feed it absolute totals (`update(env_steps, updates)`) and either finished
episodes' returns (`episode(reward)`) or their own moving average (`update(..., reward)`);
`write(text)` prints a message without tearing the bar. It reads no clock other than the one
it is given.
"""

from __future__ import annotations

import math
import shutil
import sys
import time
from collections import deque
from collections.abc import Callable
from typing import Any, TextIO

__all__ = ["Progress", "format_duration"]


def format_duration(seconds: float) -> str:
    """``75`` -> ``"1m15s"``; ``3725`` -> ``"1h02m"``; NaN or negative -> ``"?"``."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = round(seconds)
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{(s % 3600) // 60:02d}m"


def _fmt_rate(value: float) -> str:
    if not math.isfinite(value):
        return "-"
    if value >= 10_000:
        return f"{value / 1000:.1f}k"
    return f"{value:.1f}" if value < 100 else f"{value:.0f}"


class Progress:
    """A progress bar (TTY) or periodic log line (anything else) for one training run.

    Args:
        total: the run's env-step budget (None: no bar, no ETA).
        enabled: False writes nothing at all (``--no-progress``, tests).
        initial: env steps already done (a resumed run), so rates and ETA start right.
        stream: where to write (default ``sys.stderr``).
        tty: force bar (True) or log lines (False); default ``stream.isatty()``.
        interval_s: seconds between log lines when not a TTY.
        reward_window: the mean return is over this many last episodes.
        rate_window_s: steps/s and updates/s are measured over about this many seconds.
        desc: a short prefix, e.g. the run's name.
        clock: monotonic clock in seconds (injectable for tests).
    """

    TTY_REFRESH_S = 0.1

    def __init__(
        self,
        total: int | None = None,
        *,
        enabled: bool = True,
        initial: int = 0,
        stream: TextIO | None = None,
        tty: bool | None = None,
        interval_s: float = 30.0,
        reward_window: int = 100,
        rate_window_s: float = 10.0,
        desc: str = "train",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if total is not None and total < 0:
            raise ValueError(f"total must be >= 0 or None, got {total}")
        if initial < 0:
            raise ValueError(f"initial must be >= 0, got {initial}")
        if interval_s <= 0:
            raise ValueError(f"interval_s must be > 0, got {interval_s}")
        if reward_window < 1:
            raise ValueError(f"reward_window must be >= 1, got {reward_window}")
        self.total = total
        self.enabled = bool(enabled)
        self.stream = stream if stream is not None else sys.stderr
        if tty is None:
            isatty = getattr(self.stream, "isatty", None)
            tty = bool(isatty()) if callable(isatty) else False
        self.tty = tty
        self.interval_s = float(interval_s)
        self.rate_window_s = float(rate_window_s)
        self.desc = desc
        self._clock = clock
        self._start = clock()
        self._rewards: deque[float] = deque(maxlen=reward_window)
        self._episodes = 0
        self._samples: deque[tuple[float, int, int]] = deque([(self._start, int(initial), 0)])
        self._reported_reward: float | None = None
        self.env_steps = int(initial)
        self.updates = 0
        self._last_render = -math.inf
        self._bar: Any = None  # the tqdm bar, made at the first draw on a TTY
        self._closed = False

    # ------------------------------------------------------------------ feeding

    def episode(self, reward: float) -> None:
        """One finished episode's undiscounted return."""
        self._rewards.append(float(reward))
        self._episodes += 1

    def update(
        self, env_steps: int, updates: int, reward: float | None = None, *, force: bool = False
    ) -> None:
        """Report the run's totals so far; redraws or logs when it is time (or `force`).

        `reward`, when given, is the caller's own moving average of returns and is shown
        instead of the mean of the episodes passed to `episode`.
        """
        now = self._clock()
        self.env_steps, self.updates = int(env_steps), int(updates)
        if reward is not None:
            self._reported_reward = float(reward)
        self._samples.append((now, self.env_steps, self.updates))
        # Keep one sample older than the window so the rate spans the whole window.
        while len(self._samples) > 2 and now - self._samples[1][0] >= self.rate_window_s:
            self._samples.popleft()
        due = self.TTY_REFRESH_S if self.tty else self.interval_s
        if force or now - self._last_render >= due:
            self._render(now)

    def write(self, text: str) -> None:
        """Print a message on its own line (above the bar on a TTY)."""
        if not self.enabled:
            return
        if self.tty and self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            self.stream.write(text + "\n")
            self.stream.flush()

    def close(self) -> None:
        """Write the final state (and end the bar's line on a TTY). Safe to call twice."""
        if self._closed or not self.enabled:
            self._closed = True
            return
        self._render(self._clock())
        if self._bar is not None:
            self._bar.close()  # ends the bar's line
        self._closed = True

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ reading

    def rates(self) -> tuple[float, float]:
        """(env steps/s, updates/s) over the rate window; NaN before two reports."""
        (t0, s0, u0), (t1, s1, u1) = self._samples[0], self._samples[-1]
        dt = t1 - t0
        if dt <= 0:
            return math.nan, math.nan
        return (s1 - s0) / dt, (u1 - u0) / dt

    def mean_reward(self) -> float:
        """The caller's reported average if any, else the mean return of the last
        `reward_window` episodes (NaN before the first)."""
        if self._reported_reward is not None:
            return self._reported_reward
        return sum(self._rewards) / len(self._rewards) if self._rewards else math.nan

    def line(self) -> str:
        """The status text without bar or carriage return (what a log line shows)."""
        now = self._clock()
        steps_s, updates_s = self.rates()
        elapsed = now - self._start
        parts = [self.desc]
        if self.total:
            pct = 100.0 * self.env_steps / self.total
            parts.append(f"env_steps={self.env_steps}/{self.total} ({pct:.1f}%)")
        else:
            parts.append(f"env_steps={self.env_steps}")
        parts.append(f"steps/s={_fmt_rate(steps_s)}")
        parts.append(f"updates={self.updates}")
        parts.append(f"updates/s={_fmt_rate(updates_s)}")
        reward = self.mean_reward()
        reward_txt = "-" if math.isnan(reward) else f"{reward:+.2f}"
        parts.append(f"reward={reward_txt}")
        parts.append(f"episodes={self._episodes}")
        parts.append(f"elapsed={format_duration(elapsed)}")
        if self.total:
            remaining = max(self.total - self.env_steps, 0)
            eta = remaining / steps_s if steps_s and math.isfinite(steps_s) and steps_s > 0 else math.nan
            parts.append(f"eta={format_duration(eta)}")
        return " ".join(parts)

    # ------------------------------------------------------------------ drawing

    def _tty_parts(self, now: float) -> tuple[str, list[str]]:
        """The ETA (or elapsed time) that always shows, and the extras in the order they go."""
        steps_s, updates_s = self.rates()
        reward = self.mean_reward()
        if self.total and math.isfinite(steps_s) and steps_s > 0:
            eta = "eta " + format_duration(max(self.total - self.env_steps, 0) / steps_s)
        elif self.total:
            eta = "eta ?"
        else:
            eta = "elapsed " + format_duration(now - self._start)
        extras = [
            f"{_fmt_rate(steps_s)} steps/s",
            "reward " + ("-" if math.isnan(reward) else f"{reward:+.2f}"),
            f"{_fmt_rate(updates_s)} upd/s",
        ]
        return eta, extras

    def _render(self, now: float) -> None:
        self._last_render = now
        if not self.enabled:
            return
        if self.tty:
            bar = self._tqdm()
            width = shutil.get_terminal_size((100, 24)).columns - 1
            bar.ncols = width
            bar.bar_format = self.bar_format(width, now)
            bar.n = self.env_steps
            bar.refresh()
        else:
            self.stream.write(self.line() + "\n")
            self.stream.flush()

    def _tqdm(self) -> Any:
        if self._bar is None:
            from tqdm import tqdm

            self._bar = tqdm(
                total=self.total or None,
                initial=self.env_steps,
                file=self.stream,
                desc=self.desc,
                mininterval=0,
                miniters=0,
                leave=True,
                unit=" steps",
                ascii=None,
            )
        return self._bar

    def bar_format(self, width: int, now: float | None = None) -> str:
        """A tqdm ``bar_format`` whose text fits ``width`` columns with the ETA kept.

        The bar gets the room left (tqdm fills ``{bar}`` to the width); it goes when fewer
        than 10 columns are left for it, after the extras (upd/s, reward, steps/s) went.
        """
        now = self._clock() if now is None else now
        eta, extras = self._tty_parts(now)
        if self.total:
            count = f"{self.env_steps}/{self.total}"
            head = f"{self.desc} {{percentage:3.0f}}%"
        else:
            count = f"{self.env_steps} steps"
            head = self.desc
        width = max(int(width), 1)
        min_bar = 10 if self.total else 0
        for keep in range(len(extras), -1, -1):
            tail = " | ".join([f"{count} {eta}", *extras[:keep]])
            fixed = len(head.replace("{percentage:3.0f}", "100")) + len(tail) + 4  # "|" "| " " "
            if fixed + min_bar <= width:
                if self.total:
                    return f"{head}|{{bar}}| {_escape(tail)}"
                return f"{head} {_escape(tail)}"
        # Too narrow for a bar: the ETA first, then what fits of the rest.
        return _escape(f"{eta} {count}")

    def _tty_text(self, now: float) -> str:
        """The bar's current text, as tqdm draws it (for tests and ``line`` readers)."""
        from tqdm import tqdm

        width = shutil.get_terminal_size((100, 24)).columns - 1
        return tqdm.format_meter(
            self.env_steps,
            self.total or None,
            now - self._start,
            ncols=width,
            prefix=self.desc,
            bar_format=self.bar_format(width, now),
        )


def _escape(text: str) -> str:
    return text.replace("{", "{{").replace("}", "}}")

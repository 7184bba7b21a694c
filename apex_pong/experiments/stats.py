"""Statistics of runs: moving averages, the first episode at a level, means and 95% CIs.

Confidence intervals over seeds are Student-t intervals by default: mean +- t(0.975, n - 1) s /
sqrt(n), with ``s`` the sample standard deviation. At the 2-5 seeds a figure here affords, the
percentile bootstrap (``method="bootstrap"``: ``rliable``'s, Agarwal et al. 2021, "Deep
Reinforcement Learning at the Edge of the Statistical Precipice", with a fixed random state) is
too narrow: with 3 seeds it resamples 10 distinct means and its 95% interval is about the middle of
the seeds' range, so it covers the true mean of normal scores in about 3 of 4 figures (the t
interval in 19 of 20; ``tests/experiments/test_stats_plots.py`` simulates both). Two invocations of
a figure with 3 distributed seeds each gave bootstrap intervals that did not overlap. Simulated with
normal scores, the t interval is on average 2.6x as wide as the bootstrap's at 3 seeds, 1.6x at 5
and 1.2x at 10 (coverage 0.95 each, the bootstrap's 0.75, 0.83, 0.90).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

#: Bootstrap replications of each interval (rliable's default is 50,000; 5,000 keeps a summary of
#: a few seeds under a second and moves the bounds of the runs here by well under 1%).
BOOTSTRAP_REPS = 5_000
CI_SIZE = 0.95
#: The interval methods of :func:`mean_ci`; the first is the default.
CI_METHODS = ("t", "bootstrap")
CI_METHOD = CI_METHODS[0]


def moving_average(values: Sequence[float], window: int) -> np.ndarray:
    """Trailing mean over ``window`` episodes; the first ``window - 1`` use the episodes so far."""
    x = np.asarray(values, dtype=np.float64)
    if window < 1:
        raise ValueError(f"window={window!r} is out of range; allowed: an integer >= 1")
    if x.size == 0:
        return x
    csum = np.concatenate(([0.0], np.cumsum(x)))
    idx = np.arange(1, x.size + 1)
    lo = np.maximum(0, idx - window)
    return (csum[idx] - csum[lo]) / (idx - lo)


def first_reach(values: Sequence[float], threshold: float, window: int) -> int | None:
    """1-based episode at which the mean of the last ``window`` full episodes first reaches
    ``threshold``; None if it never does (a partial window never counts)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size < window:
        return None
    csum = np.concatenate(([0.0], np.cumsum(x)))
    means = (csum[window:] - csum[:-window]) / window
    hits = np.flatnonzero(means >= threshold - 1e-12)
    return int(hits[0]) + window if hits.size else None


def final_average(values: Sequence[float], window: int) -> float | None:
    """Mean of the last ``window`` episodes (all of them if fewer); None without episodes."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return None
    return float(x[-window:].mean())


def mean_ci(values: Sequence[float | None], seed: int = 0, method: str = CI_METHOD) -> dict[str, float | int]:
    """Mean over the values that exist, its 95% interval and their count.

    ``method``: ``"t"`` (Student-t over the values, the default) or ``"bootstrap"`` (rliable's
    percentile bootstrap, reproducible through ``seed``). ``None``/NaN entries (a seed that never
    reached a level) are left out and counted in ``n`` against ``of``; with fewer than two values
    the interval is NaN.
    """
    if method not in CI_METHODS:
        raise ValueError(f"method={method!r} is not an interval method; allowed: {', '.join(CI_METHODS)}")
    present = [float(v) for v in values if v is not None and not math.isnan(float(v))]
    out: dict[str, float | int] = {"n": len(present), "of": len(values)}
    if not present:
        return {**out, "mean": math.nan, "ci_low": math.nan, "ci_high": math.nan}
    arr = np.asarray(present, dtype=np.float64)
    mean = float(arr.mean())
    if arr.size < 2:
        return {**out, "mean": mean, "ci_low": math.nan, "ci_high": math.nan}
    if method == "t":
        lo, hi = t_interval(arr)
        return {**out, "mean": mean, "ci_low": lo, "ci_high": hi}
    import warnings

    from rliable import library as rly

    # rliable 1.2 draws its resampling indices from numpy's global generator (its random_state
    # reaches only arch's), so that generator is seeded here and restored afterwards.
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():  # arch's notice that RandomState will give way to Generator
            warnings.simplefilter("ignore", FutureWarning)
            point, interval = rly.get_interval_estimates(
                {"x": arr.reshape(-1, 1)},
                lambda scores: np.array([np.mean(scores)]),
                reps=BOOTSTRAP_REPS,
                confidence_interval_size=CI_SIZE,
                random_state=np.random.RandomState(seed),
            )
    finally:
        np.random.set_state(saved)
    lo, hi = interval["x"][:, 0]
    return {**out, "mean": float(point["x"][0]), "ci_low": float(lo), "ci_high": float(hi)}


def t_interval(values: Sequence[float], size: float = CI_SIZE) -> tuple[float, float]:
    """The two-sided Student-t interval of the mean of ``values`` (at least two) at ``size``."""
    from scipy import stats as scipy_stats

    arr = np.asarray(values, dtype=np.float64)
    if arr.size < 2:
        raise ValueError(f"{arr.size} values cannot make an interval; allowed: 2 or more")
    mean = float(arr.mean())
    quantile = float(scipy_stats.t.ppf(0.5 + size / 2, arr.size - 1))
    half = quantile * float(arr.std(ddof=1)) / math.sqrt(arr.size)
    return mean - half, mean + half


def intervals_overlap(a: dict[str, float | int], b: dict[str, float | int]) -> bool | None:
    """True if two ``mean_ci`` intervals overlap; None when either has no interval."""
    vals = [a.get("ci_low"), a.get("ci_high"), b.get("ci_low"), b.get("ci_high")]
    if any(v is None or math.isnan(float(v)) for v in vals):
        return None
    return not (float(a["ci_high"]) < float(b["ci_low"]) or float(b["ci_high"]) < float(a["ci_low"]))

"""Fast tests of the experiments' statistics and figures (no training)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from apex_pong.experiments import plots
from apex_pong.experiments.stats import (
    final_average,
    first_reach,
    intervals_overlap,
    mean_ci,
    moving_average,
    t_interval,
)


def trailing_mean(values, window):
    out = []
    for i in range(len(values)):
        part = values[max(0, i + 1 - window) : i + 1]
        out.append(sum(part) / len(part))
    return out


def test_moving_average_is_the_trailing_mean_with_a_partial_start():
    values = [float(v) for v in [-20, -18, -5, 3, 7, 12, 20, 19, -4, 6, 8]]
    for window in (1, 3, 10, 100):
        np.testing.assert_allclose(moving_average(values, window), trailing_mean(values, window))
    with pytest.raises(ValueError, match="window=0"):
        moving_average(values, 0)


def test_first_reach_counts_only_full_windows():
    # One +20 game cannot reach a 10-episode average of +10 on its own.
    assert first_reach([20.0] + [-20.0] * 20, 10.0, 10) is None
    values = [0.0] * 5 + [15.0] * 10
    # Episodes 6..15 are +15: the window ending at episode 12 holds 7 x 15 + 3 x 0 = 10.5.
    assert first_reach(values, 10.0, 10) == 12
    assert first_reach([10.0] * 10, 10.0, 10) == 10
    assert first_reach([10.0] * 9, 10.0, 10) is None


def test_final_average_takes_the_last_window():
    assert final_average([1.0, 2.0, 3.0, 4.0], 2) == 3.5
    assert final_average([1.0, 2.0], 10) == 1.5
    assert final_average([], 10) is None


def test_mean_ci_is_a_student_t_interval_by_default():
    # 3 seeds: mean 16, s = 2, t(0.975, 2) = 4.302653: half-width 4.302653 * 2 / sqrt(3) = 4.968275.
    ci = mean_ci([14.0, 16.0, 18.0])
    assert ci["mean"] == pytest.approx(16.0)
    assert ci["ci_low"] == pytest.approx(16.0 - 4.968275, abs=1e-5)
    assert ci["ci_high"] == pytest.approx(16.0 + 4.968275, abs=1e-5)
    # Two seeds: t(0.975, 1) = 12.7062; equal values: a zero-width interval at the mean.
    two = mean_ci([1.0, 3.0])
    assert two["ci_high"] - two["mean"] == pytest.approx(12.7062 * math.sqrt(2) / math.sqrt(2), abs=1e-3)
    same = mean_ci([5.0, 5.0, 5.0])
    assert same["ci_low"] == same["ci_high"] == 5.0
    with pytest.raises(ValueError, match="method='normal'"):
        mean_ci([1.0, 2.0], method="normal")


def _bootstrap_interval(x, rng, reps=400):
    means = rng.choice(x, size=(reps, x.size), replace=True).mean(axis=1)
    return np.percentile(means, [2.5, 97.5])


def test_the_t_interval_covers_at_small_n_where_the_percentile_bootstrap_does_not():
    # Normal scores of 3 seeds, 2,000 figures: how often does each interval hold the true mean?
    rng = np.random.default_rng(0)
    t_hits = boot_hits = 0
    trials = 2000
    for _ in range(trials):
        x = rng.normal(10.0, 3.0, size=3)
        lo, hi = t_interval(x)
        t_hits += lo <= 10.0 <= hi
        blo, bhi = _bootstrap_interval(x, rng)
        boot_hits += blo <= 10.0 <= bhi
    assert 0.93 <= t_hits / trials <= 0.97
    assert boot_hits / trials < 0.85


def test_the_bootstrap_method_brackets_the_mean_and_is_reproducible():
    values = [3.0, 9.0, 4.0, 12.0, 7.0]
    np.random.seed(1)
    ci = mean_ci(values, method="bootstrap")
    assert ci["mean"] == pytest.approx(np.mean(values))
    assert min(values) <= ci["ci_low"] < ci["mean"] < ci["ci_high"] <= max(values)
    # The same interval whatever numpy's global generator holds (rliable resamples from it),
    # and that generator is left as it was.
    np.random.seed(2)
    expected_next = np.random.random()
    np.random.seed(2)
    assert mean_ci(values, method="bootstrap") == ci
    assert np.random.random() == expected_next
    # Seeds that never reached a level are counted, not averaged.
    part = mean_ci([10.0, None, 30.0, math.nan])
    assert (part["n"], part["of"], part["mean"]) == (2, 4, 20.0)
    one = mean_ci([5.0])
    assert one["mean"] == 5.0 and math.isnan(one["ci_low"])
    assert math.isnan(mean_ci([None])["mean"])


def test_intervals_overlap():
    a = {"ci_low": 0.0, "ci_high": 1.0}
    assert intervals_overlap(a, {"ci_low": 0.5, "ci_high": 2.0}) is True
    assert intervals_overlap(a, {"ci_low": 1.5, "ci_high": 2.0}) is False
    assert intervals_overlap(a, {"ci_low": math.nan, "ci_high": 2.0}) is None


def test_episode_figure_draws_the_mean_of_each_seeds_moving_average(tmp_path):
    rng = np.random.default_rng(0)
    seeds = [
        (list(rng.integers(-20, 21, n).astype(float)), list(rng.integers(50, 900, n).astype(float)))
        for n in (30, 25, 28)
    ]
    other = [(list(rng.integers(-20, 21, 12).astype(float)), list(rng.integers(50, 900, 12).astype(float)))]
    fig = plots.draw_episodes({"Noisy": seeds, "DQN": other}, 10, "test", tmp_path / "f.png")
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lines = plots.lines_of(fig)
    n = 25  # the episodes every seed has
    want_reward = np.mean([trailing_mean(r, 10)[:n] for r, _ in seeds], axis=0)
    want_length = np.mean([trailing_mean(ln, 10)[:n] for _, ln in seeds], axis=0)
    np.testing.assert_allclose(lines["reward:Noisy"][0], np.arange(1, n + 1))
    np.testing.assert_allclose(lines["reward:Noisy"][1], want_reward)
    np.testing.assert_allclose(lines["length:Noisy"][1], want_length)
    final = np.mean([np.mean(r[-10:]) for r, _ in seeds])
    np.testing.assert_allclose(lines["final:Noisy"][1], [final, final])
    np.testing.assert_allclose(lines["reward:DQN"][1], trailing_mean(other[0][0], 10))
    legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert f"Noisy ({final:+.1f})" in legend


def test_scaling_figure_plots_the_summary_means(tmp_path):
    rows = [
        {
            "label": "Distributed Noisy",
            "num_actors": n,
            "wall_time_to_target_s_mean": w,
            "wall_time_to_target_s_ci_low": w - 1,
            "wall_time_to_target_s_ci_high": w + 1,
            "env_steps_to_target_mean": e,
            "env_steps_to_target_ci_low": e,
            "env_steps_to_target_ci_high": e,
            "eval_mean_reward_mean": g,
            "eval_mean_reward_ci_low": g,
            "eval_mean_reward_ci_high": g,
            "wall_time_s_mean": total,
            "env_steps_budget": 150_000,
        }
        for n, w, e, g, total in (
            (0, 150.0, 1e5, 19.3, 230.0),
            (1, 100.0, 7e4, 19.9, 300.0),
            (2, 60.0, 7.5e4, 12.4, 300.0),
            (4, math.nan, math.nan, -4.3, 340.0),
        )
    ]
    fig = plots.draw_scaling(rows, "scaling", tmp_path / "s.png")
    lines = plots.lines_of(fig)
    x, y = lines["wall_time_to_target_s:Distributed Noisy"]
    np.testing.assert_allclose(x, [0, 1, 2])
    np.testing.assert_allclose(y, [150.0, 100.0, 60.0])
    # The count that never got there is drawn at what its run spent, marked as not reached.
    x, y = lines["wall_time_to_target_s:Distributed Noisy:not-reached"]
    np.testing.assert_allclose(x, [4])
    np.testing.assert_allclose(y, [340.0])
    x, y = lines["env_steps_to_target:Distributed Noisy:not-reached"]
    np.testing.assert_allclose(y, [150_000])
    x, y = lines["eval_mean_reward:Distributed Noisy"]  # every count has a final evaluation
    np.testing.assert_allclose(x, [0, 1, 2, 4])
    np.testing.assert_allclose(y, [19.3, 19.9, 12.4, -4.3])
    assert list(fig.axes[0].get_xticks()) == [0, 1, 2, 4]
    assert (tmp_path / "s.png").is_file()


def test_scaling_figure_axes_do_not_magnify_small_differences():
    """Time and env steps start at 0, and the greedy panel spans at least 4 reward points: greedy
    scores of +20.0 and +19.9 (one point lost in 10 games) must not look like a collapse."""
    rows = [
        {
            "label": "Distributed Noisy",
            "num_actors": n,
            "wall_time_to_target_s_mean": w,
            "env_steps_to_target_mean": e,
            "eval_mean_reward_mean": g,
            "wall_time_s_mean": 170.0,
            "env_steps_budget": 150_000,
        }
        for n, w, e, g in ((0, 101.6, 93_448, 20.0), (1, 91.8, 96_296, 20.0), (4, math.nan, math.nan, 19.9))
    ]
    fig = plots.draw_scaling(rows, "scaling")
    assert fig.axes[0].get_ylim()[0] == 0
    assert fig.axes[1].get_ylim()[0] == 0
    lo, hi = fig.axes[2].get_ylim()
    assert hi - lo >= 4 and lo <= 19.9 and hi >= 20.0


def test_every_figure_draws_the_greedy_evaluations_over_env_steps(tmp_path):
    """The third panel: each algorithm's greedy evaluations, the mean over seeds at the env steps
    every seed spans (a seed evaluated at other steps is interpolated there)."""
    seeds = [([1.0] * 20, [100.0] * 20)] * 2
    evals = {
        "Distributed": [([1000, 2000, 3000], [-10.0, 0.0, 10.0]), ([1500, 2500, 3500], [-5.0, 5.0, 15.0])],
        "DQN": [([1000, 2000], [-20.0, -2.0])],
    }
    fig = plots.draw_episodes(
        {"Distributed": seeds, "DQN": seeds[:1]}, 5, "t", tmp_path / "f.png", evals=evals
    )
    lines = plots.lines_of(fig)
    x, y = lines["greedy:Distributed"]
    assert list(x) == [2000.0, 3000.0]  # the first seed's steps within what both seeds span
    assert list(y) == pytest.approx([(0.0 + 0.0) / 2, (10.0 + 10.0) / 2])  # seed 2 at 2000: 0, at 3000: 10
    assert list(lines["greedy:DQN"][1]) == [-20.0, -2.0]
    assert len(fig.axes) == 3 and "env steps" in fig.axes[2].get_xlabel()
    # Without evaluations the figure keeps its two panels.
    assert len(plots.draw_episodes({"DQN": seeds[:1]}, 5, "t").axes) == 2


def test_plot_runs_draws_each_runs_evals(tmp_path):
    from apex_pong.config import TrainConfig, dump_toml

    runs = []
    for seed in (0, 1):
        d = tmp_path / f"run{seed}"
        d.mkdir()
        (d / "config.toml").write_text(dump_toml(TrainConfig(seed=seed)))
        (d / "episodes.csv").write_text(
            "episode,actor,reward,length,env_steps,learner_updates,medium_speed,medium_step,wall_time_s\n"
            + "".join(f"{i},0,{i},100,{i * 100},0,1,0,{i}\n" for i in range(1, 6))
        )
        (d / "evals.csv").write_text(
            "env_steps,wall_time_s,learner_updates,episodes,mean_reward,std_reward,min_reward,max_reward\n"
            f"100,1,0,5,{-10 + seed},0,0,0\n500,5,0,5,{10 + seed},0,0,0\n"
        )
        runs.append(d)
    out = plots.plot_runs(runs, tmp_path / "runs.png", window=2)
    assert out.is_file()
    fig = plots.draw_episodes(plots.groups_from_run_dirs(runs), 2, "t", evals=plots.evals_from_run_dirs(runs))
    assert list(plots.lines_of(fig)["greedy:DQN"][1]) == pytest.approx([-9.5, 10.5])

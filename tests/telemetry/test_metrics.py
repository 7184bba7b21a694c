"""The exporter serves every documented name (docs/reference.md) with the right type and labels."""

from __future__ import annotations

import math
import threading
import time
import urllib.request

import pytest
from prometheus_client.parser import text_string_to_metric_families

from apex_pong.telemetry.metric_specs import METRICS
from apex_pong.telemetry.metrics import Metrics

# docs/reference.md, metric names: name -> (type, per actor?)
DESIGN_NAMES = {
    "apex_learner_updates_total": ("counter", False),
    "apex_learner_loss": ("gauge", False),
    "apex_learner_q_mean": ("gauge", False),
    "apex_replay_size": ("gauge", False),
    "apex_replay_inserts_total": ("counter", False),
    "apex_replay_samples_total": ("counter", False),
    "apex_actor_env_steps_total": ("counter", True),
    "apex_episodes_total": ("counter", True),
    "apex_episode_reward": ("histogram", None),
    "apex_episode_length": ("histogram", None),
    "apex_actor_epsilon": ("gauge", True),
    "apex_noisy_sigma_mean": ("gauge", False),
    "apex_weights_version": ("gauge", False),
    "apex_actor_weights_lag": ("gauge", True),
    "apex_medium_speed": ("gauge", None),
    "apex_actor_restarts_total": ("counter", None),
}
# The issue adds these histograms.
ISSUE_HISTOGRAMS = (
    "apex_learner_step_seconds",
    "apex_replay_sample_seconds",
    "apex_actor_weight_pull_seconds",
)


def scrape(metrics: Metrics) -> dict[str, tuple[str, list]]:
    """Exposed sample name -> (family type, samples), from the registry's text format."""
    out: dict[str, tuple[str, list]] = {}
    for family in text_string_to_metric_families(metrics.exposition().decode()):
        for sample in family.samples:
            out.setdefault(sample.name, (family.type, []))[1].append(sample)
    return out


def fed(port: int = 0) -> Metrics:
    m = Metrics("run-a", "dqn", port=port, actors=[0, 1])
    m.actor_steps(0, 8)
    m.actor_steps_total(1, 16)
    m.episode(0, -3.0, 812)
    m.actor_epsilon(0, 0.4)
    m.actor_weights_lag(1, 2)
    m.weight_pull(1, 0.004)
    m.actor_restart(1)
    m.learner_update(0.25, 1.5, step_seconds=0.02, grad_norm=3.0)
    m.replay(1000, 1200, 4800, sample_seconds=0.001)
    m.weights(7)
    m.noisy_sigma(0.3)
    m.medium_speed(1.2)
    return m


def test_every_design_metric_is_exported_with_its_type_and_labels() -> None:
    samples = scrape(fed())
    for name, (kind, per_actor) in DESIGN_NAMES.items():
        sample_name = name + "_count" if kind == "histogram" else name
        assert sample_name in samples, f"{name} is not exported"
        family_type, rows = samples[sample_name]
        assert family_type == kind, f"{name}: {family_type}, DESIGN wants {kind}"
        for row in rows:
            assert row.labels["run"] == "run-a" and row.labels["algo"] == "dqn"
            if per_actor is True:
                assert "actor" in row.labels, name
            if per_actor is False:
                assert set(row.labels) == {"run", "algo"}, name
    for name in ISSUE_HISTOGRAMS:
        assert samples[name + "_bucket"][0] == "histogram"


def test_only_low_cardinality_labels() -> None:
    for spec in METRICS:
        assert set(spec.labels) <= {"run", "algo", "actor"}, spec.name
        assert spec.labels[:2] == ("run", "algo"), spec.name
        assert spec.name.startswith("apex_"), spec.name
        assert spec.name.endswith("_total") == (spec.kind == "counter"), spec.name
    for family in text_string_to_metric_families(fed().exposition().decode()):
        for sample in family.samples:
            assert set(sample.labels) <= {"run", "algo", "actor", "le"}, sample


def test_values_reach_the_registry() -> None:
    m = fed()
    assert m.value("apex_actor_env_steps_total", 0) == 8
    assert m.value("apex_actor_env_steps_total", 1) == 16
    assert m.value("apex_episodes_total", 0) == 1
    assert m.value("apex_episode_reward", 0) == 1  # histogram count
    assert m.value("apex_episode_reward_mean", 0) == -3.0
    assert m.value("apex_learner_updates_total") == 1
    assert m.value("apex_learner_loss") == 0.25
    assert m.value("apex_replay_samples_per_insert") == 4.0
    assert m.value("apex_replay_inserts_total") == 1200
    assert m.value("apex_weights_version") == 7
    assert m.value("apex_medium_speed", "shared") == pytest.approx(1.2)
    assert m.value("apex_actor_restarts_total", 1) == 1


def test_series_exist_before_anything_is_reported() -> None:
    """Sequential and distributed trainers export the same names from the first scrape."""
    samples = scrape(Metrics("idle", "noisy", port=0, actors=[0]))
    for spec in METRICS:
        sample_name = spec.name + "_count" if spec.kind == "histogram" else spec.name
        assert sample_name in samples, spec.name
    m = Metrics("idle", "noisy", port=0)
    assert math.isnan(m.value("apex_learner_loss"))  # "not reported", not a made-up 0
    assert m.value("apex_learner_updates_total") == 0


@pytest.mark.parametrize(
    ("totals", "expected"),
    [
        ([10, 25, 25, 40], 40),  # cumulative counts: grows by the differences
        ([10, 30, 5, 20], 50),  # 30, then the actor restarted from 0 and reached 20
        ([0, 0], 0),
    ],
)
def test_absolute_totals_become_increments(totals: list[int], expected: int) -> None:
    m = Metrics("r", "dqn", port=0)
    for total in totals:
        m.actor_steps_total(3, total)
        m.episodes_total(3, total)
    assert m.value("apex_actor_env_steps_total", 3) == expected
    assert m.value("apex_episodes_total", 3) == expected


def test_reward_mean_is_a_moving_window_per_actor() -> None:
    m = Metrics("r", "dqn", port=0, reward_window=3)
    for reward in (-20, -10, 0, 10):
        m.episode(0, reward, 100)
    m.episode(1, 5, 100)
    assert m.value("apex_episode_reward_mean", 0) == 0.0  # mean of -10, 0, 10
    assert m.value("apex_episode_reward_mean", 1) == 5.0
    assert m.value("apex_episode_reward", 0) == 4  # every episode counted in the histogram


def test_learner_and_replay_totals() -> None:
    m = Metrics("r", "dqn", port=0)
    m.learner_updates_total(100)
    m.learner_updates_total(150)
    m.replay(10, 100, 200)
    m.replay(20, 300, 900)
    assert m.value("apex_learner_updates_total") == 150
    assert m.value("apex_replay_samples_total") == 900
    assert m.value("apex_replay_samples_per_insert") == 3.0
    assert m.value("apex_replay_size") == 20


@pytest.mark.parametrize("bad", [-1, math.nan, math.inf])
def test_bad_input_names_the_value(bad: float) -> None:
    m = Metrics("r", "dqn", port=0)
    with pytest.raises(ValueError, match="must be a finite number"):
        m.actor_steps(0, bad)


def test_bad_constructor_arguments() -> None:
    with pytest.raises(ValueError, match="port"):
        Metrics("r", "dqn", port=70000)
    with pytest.raises(ValueError, match="run"):
        Metrics("", "dqn", port=0)
    with pytest.raises(ValueError, match="unknown metric"):
        Metrics("r", "dqn", port=0).value("apex_nope")


def test_exporter_on_an_ephemeral_loopback_port() -> None:
    with fed(port=-1) as m:
        assert m.port and m.port > 0
        assert m.host == "127.0.0.1"
        assert m.url == f"http://127.0.0.1:{m.port}/metrics"
        body = urllib.request.urlopen(m.url, timeout=5).read().decode()
        assert 'apex_learner_updates_total{algo="dqn",run="run-a"} 1.0' in body
    # Closed: the port no longer answers.
    with pytest.raises(OSError):
        urllib.request.urlopen(f"http://127.0.0.1:{m.port}/metrics", timeout=2)


def test_two_runs_in_one_process_do_not_collide() -> None:
    a, b = Metrics("a", "dqn", port=0), Metrics("b", "noisy", port=0)
    a.actor_steps(0, 5)
    b.actor_steps(0, 1)
    assert (a.value("apex_actor_env_steps_total", 0), b.value("apex_actor_env_steps_total", 0)) == (5, 1)
    assert b'run="a"' not in b.exposition()


def test_host_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("APEX_METRICS_HOST", "127.0.0.1")
    with Metrics("r", "dqn", port=-1) as m:
        assert m.host == "127.0.0.1"
    assert Metrics("r", "dqn", port=0).port is None


class _Scraper:
    """A scraper thread: fetches ``url`` every ``every`` seconds, ``times`` times (None: until
    stopped), and keeps (start, body) of each fetch."""

    def __init__(self, url: str, every: float, times: int | None = None) -> None:
        self.url, self.every, self.times = url, every, times
        self.fetches: list[tuple[float, str]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        n = 0
        while not self.stop.is_set() and (self.times is None or n < self.times):
            start = time.monotonic()
            body = urllib.request.urlopen(self.url, timeout=5).read().decode()
            self.fetches.append((start, body))
            n += 1
            self.stop.wait(self.every)

    def join(self) -> None:
        self.stop.set()
        self.thread.join(timeout=10)


def test_final_scrape_is_not_waited_for_without_an_exporter_or_a_scraper() -> None:
    assert Metrics("r", "dqn", port=0).await_final_scrape() is None
    with Metrics("r", "dqn", port=-1) as m:  # nothing ever scraped it: a local run does not wait
        t0 = time.monotonic()
        assert m.await_final_scrape() is None
        assert time.monotonic() - t0 < 0.5


def test_the_final_figures_reach_a_scraper_that_was_seen() -> None:
    lines: list[str] = []
    with Metrics("run-a", "dqn", port=-1) as m:
        scraper = _Scraper(m.url, every=0.3)
        deadline = time.monotonic() + 10
        while m.scrapes < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        m.learner_updates_total(7)  # the run's last figure, set after the scraper's latest visit
        ended = time.monotonic()
        waited = m.await_final_scrape(say=lines.append)
        scraper.join()
    assert waited is not None and waited < 2.0  # about one interval (0.3 s), at most 1.5 of them
    after = [body for start, body in scraper.fetches if start >= ended]
    assert after and 'apex_learner_updates_total{algo="dqn",run="run-a"} 7.0' in after[0]
    assert lines == []  # a short wait says nothing


def test_the_final_wait_is_bounded_when_the_scraper_is_gone() -> None:
    with Metrics("r", "dqn", port=-1) as m:
        scraper = _Scraper(m.url, every=0.2, times=3)
        scraper.thread.join(timeout=10)
        assert m.scrapes == 3
        waited = m.await_final_scrape()
    assert waited is not None and 0.25 <= waited < 1.5  # 1.5 x the 0.2 s interval, not forever


def test_the_final_wait_after_a_single_scrape_says_so_and_ends_with_the_next() -> None:
    lines: list[str] = []
    with Metrics("r", "dqn", port=-1) as m:
        urllib.request.urlopen(m.url, timeout=5).read()
        late = threading.Timer(0.3, lambda: urllib.request.urlopen(m.url, timeout=5).read())
        late.start()
        waited = m.await_final_scrape(max_wait_s=20, say=lines.append)
        late.join()
    assert waited is not None and 0.2 <= waited < 5  # the next scrape ended it, not the 15 s bound
    assert len(lines) == 1 and "up to 15 s" in lines[0] and "APEX_FINAL_SCRAPE_S=0" in lines[0]


def test_the_final_wait_can_be_turned_off_and_bad_limits_are_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("APEX_FINAL_SCRAPE_S", "0")
    with Metrics("r", "dqn", port=-1) as m:
        urllib.request.urlopen(m.url, timeout=5).read()
        assert m.await_final_scrape() is None
        with pytest.raises(ValueError, match="max_wait_s"):
            m.await_final_scrape(max_wait_s=-1)
    for bad in ("-3", "soon", "nan"):
        monkeypatch.setenv("APEX_FINAL_SCRAPE_S", bad)
        with pytest.raises(ValueError, match=rf"APEX_FINAL_SCRAPE_S='{bad}'.*seconds >= 0"):
            Metrics("r", "dqn", port=0)

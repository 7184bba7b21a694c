"""SampleToInsertRatio: which inserts and samples are allowed at given counts (no Ray)."""

from __future__ import annotations

import math

import pytest

from apex_pong.apex.rate_limiter import SampleToInsertRatio, error_buffer_for

# spi 8, min size 100, buffer 400 samples (tolerance 0.5 of 8 x 100):
#   sampling n allowed  iff inserts >= 100 and samples + n <= (inserts - 100) * 8 + 400
#   inserting allowed   iff inserts < 100 or inserts * 8 - samples <= 100 * 8 + 400
LIMITER = SampleToInsertRatio(8.0, 100, error_buffer_for(8.0, 100, 0.5), min_buffer=32)

SAMPLE_CASES = [
    # inserts, samples, n, allowed
    (0, 0, 32, False),  # empty
    (99, 0, 32, False),  # below min size
    (100, 0, 32, True),  # at min size: the buffer allows a head start
    (100, 368, 32, True),  # exactly at the buffer (368 + 32 = 400)
    (100, 369, 32, False),  # one past it
    (150, 768, 32, True),  # 50 more inserts buy 400 more samples: 800 allowed
    (150, 769, 32, False),
    (1000, 7568, 32, True),  # limit (1000 - 100) * 8 + 400 = 7600, reached exactly
    (1000, 7569, 32, False),
]

INSERT_CASES = [
    # inserts, samples, allowed
    (0, 0, True),
    (99, 0, True),  # filling up never waits
    (100, 0, True),  # diff 800 <= 1200
    (150, 0, True),  # diff 1200 <= 1200
    (151, 0, False),  # actors 51 transitions ahead: more than buffer / spi = 50
    (151, 8, True),  # the learner sampled 8: back within the buffer
    (1000, 6800, True),  # diff 1200
    (1000, 6799, False),
]


@pytest.mark.parametrize(("inserts", "samples", "n", "allowed"), SAMPLE_CASES)
def test_sampling_table(inserts, samples, n, allowed):
    assert LIMITER.can_sample(inserts, samples, n) is allowed


@pytest.mark.parametrize(("inserts", "samples", "allowed"), INSERT_CASES)
def test_insert_table(inserts, samples, allowed):
    assert LIMITER.can_insert(inserts, samples) is allowed


def test_off_gates_only_min_size():
    off = SampleToInsertRatio(0.0, 100, 0.0)
    assert not off.enabled
    assert not off.can_sample(99, 0, 32)
    assert off.can_sample(100, 10**9, 32)
    assert off.can_insert(10**6, 0)
    assert off.max_samples(100) == math.inf


def test_buffer_is_at_least_one_batch():
    lim = SampleToInsertRatio(8.0, 100, 0.0, min_buffer=64)
    assert lim.error_buffer == 64
    # With no buffer at all neither side could move at the minimum size; with one batch they can.
    assert lim.can_sample(100, 0, 64)
    assert lim.can_insert(100, 64)


def test_no_deadlock_over_a_long_simulation():
    """Alternate greedy sides: the ratio holds within the buffer and neither side starves."""
    lim = SampleToInsertRatio(4.0, 200, error_buffer_for(4.0, 200, 0.25), min_buffer=64)
    inserts = samples = 0
    for _ in range(20_000):
        progressed = False
        if lim.can_insert(inserts, samples):
            inserts += 50
            progressed = True
        if lim.can_sample(inserts, samples, 64):
            samples += 64
            progressed = True
        assert progressed
        if inserts >= 200:
            drift = (inserts - 200) * 4.0 - samples
            assert -lim.error_buffer - 64 <= drift <= lim.error_buffer + 50 * 4.0
    assert samples / inserts == pytest.approx(4.0, rel=0.05)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"samples_per_insert": -1.0, "min_size": 1, "error_buffer": 0.0}, "samples_per_insert=-1.0"),
        ({"samples_per_insert": 1.0, "min_size": 0, "error_buffer": 0.0}, "min_size=0"),
        ({"samples_per_insert": 1.0, "min_size": 1, "error_buffer": math.nan}, "error_buffer=nan"),
    ],
)
def test_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SampleToInsertRatio(**kwargs)

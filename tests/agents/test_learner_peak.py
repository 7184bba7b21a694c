"""The learner-against-the-peak benchmark (``apex-pong bench learner --peak``): its FLOP count is
the Nature CNN's by hand, and its figures are rates and fractions of a measured peak."""

from __future__ import annotations

import json

import numpy as np
import pytest

from apex_pong.bench.learner_inputs import random_sampled_batch
from apex_pong.bench.learner_peak import count_flops, matmul_peak_step, run_peak_benchmark, variant_learner

# Multiply-accumulates per sample of the Nature CNN forward on 4 x 84 x 84 (Mnih et al. 2015),
# with a dueling head of 3 actions: conv 8x8/4 to 32 x 20 x 20, conv 4x4/2 to 64 x 9 x 9, conv
# 3x3/1 to 64 x 7 x 7, FC 3136 -> 512, value 512 -> 1 and advantage 512 -> 3.
CONV1 = 20 * 20 * 32 * (8 * 8 * 4)
FORWARD_MACS = CONV1 + 9 * 9 * 64 * (4 * 4 * 32) + 7 * 7 * 64 * (3 * 3 * 64) + 3136 * 512 + 512 * 4


def test_the_update_counts_five_forwards_but_the_first_layers_input_gradient() -> None:
    """Double Q: online(s') and target(s') without grad, online(s) with grad, its backward (the
    weights' gradients, a forward's worth, and the inputs' gradients but for the first conv's,
    whose input is the observation)."""
    for batch_size in (1, 3):
        batch = random_sampled_batch("pixels", batch_size, np.random.default_rng(0))
        learner = variant_learner("pixels", "default", dueling=True, seed=0)
        flops = count_flops(lambda lr=learner, b=batch: lr.update(b))
        assert flops == 2 * batch_size * (5 * FORWARD_MACS - CONV1)


def test_matmul_peak_step_counts_two_n_cubed() -> None:
    step, flops = matmul_peak_step(128)
    assert flops == 2 * 128**3 == count_flops(step)


def test_peak_benchmark_reports_rates_and_fractions_per_threads_and_batch() -> None:
    out = run_peak_benchmark(
        "state", batch_sizes=(8, 16), threads=(1,), variants=("default",), seconds=0.2, rounds=2, matmul_n=128
    )
    json.dumps(out)
    assert [(r["threads"], r["batch_size"]) for r in out["runs"]] == [(1, 8), (1, 16)]
    for run in out["runs"]:
        assert run["peak_gflops"] > 0
        for name in ("default", "bare"):
            assert run[name]["ms"] > 0 and run[name]["gflops"] > 0
            assert 0 < run[name]["fraction_of_peak"] < 5  # a small matmul's peak can be beaten; never 0
    assert out["runs"][1]["default"]["gflop_per_update"] > out["runs"][0]["default"]["gflop_per_update"]


@pytest.mark.parametrize(
    "kwargs",
    [{"threads": (0,)}, {"batch_sizes": ()}, {"variants": ("fp16",)}, {"seconds": 0}, {"matmul_n": 8}],
)
def test_peak_benchmark_refuses_bad_settings_by_name(kwargs: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        run_peak_benchmark("state", **kwargs)


def test_the_command_prints_json_and_refuses_in_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    from apex_pong.bench.learner_bench import main

    argv = ["--peak", "--obs", "state", "--batch-sizes", "8", "--peak-threads", "1", "--seconds", "0.1"]
    assert main([*argv, "--rounds", "1", "--matmul-n", "128", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["benchmark"] == "learner_peak"
    assert main(["--peak", "--peak-threads", "two"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "peak_threads" in err[0]

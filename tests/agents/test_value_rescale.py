"""R2D2's value rescaling h and its inverse, against values computed by hand and the paper's formula."""

from __future__ import annotations

import math

import pytest
import torch

from apex_pong.agents.value_rescale import (
    DEFAULT_RESCALE_EPS,
    inverse_value_rescale,
    value_rescale,
)


def paper_h(x: float, eps: float = 1e-3) -> float:
    """h(x) = sign(x)(sqrt(|x| + 1) - 1) + eps x, as printed (Kapturowski et al. 2019, section 2)."""
    return math.copysign(math.sqrt(abs(x) + 1.0) - 1.0, x) + eps * x


def paper_h_inv(x: float, eps: float = 1e-3) -> float:
    """sign(x)(((sqrt(1 + 4 eps (|x| + 1 + eps)) - 1) / (2 eps))^2 - 1) (Pohlen et al. 2018)."""
    root = (math.sqrt(1.0 + 4.0 * eps * (abs(x) + 1.0 + eps)) - 1.0) / (2.0 * eps)
    return math.copysign(root * root - 1.0, x)


def test_eps_default_is_the_papers() -> None:
    assert DEFAULT_RESCALE_EPS == 1e-3


@pytest.mark.parametrize(
    ("x", "expected"),
    [
        (0.0, 0.0),
        (3.0, 1.0 + 0.003),  # sqrt(4) - 1 = 1
        (-8.0, -2.0 - 0.008),  # -(sqrt(9) - 1) - 0.008
        (15.0, 3.0 + 0.015),
        (-0.44, -(1.2 - 1.0) - 0.00044),  # sqrt(1.44) = 1.2
        (99.0, 9.0 + 0.099),
        (1e6, (math.sqrt(1e6 + 1.0) - 1.0) + 1000.0),
    ],
)
def test_h_by_hand(x: float, expected: float) -> None:
    t = torch.tensor([x], dtype=torch.float64)
    assert value_rescale(t).item() == pytest.approx(expected, rel=1e-13, abs=1e-15)
    # and the inverse takes the hand value back
    back = inverse_value_rescale(torch.tensor([expected], dtype=torch.float64)).item()
    assert back == pytest.approx(x, rel=1e-12, abs=1e-12)


def test_inverse_matches_the_papers_formula_in_float64() -> None:
    xs = torch.cat([torch.linspace(-1e5, 1e5, 2001), torch.linspace(-10, 10, 2001)]).double()
    got = inverse_value_rescale(xs)
    want = torch.tensor([paper_h_inv(float(x)) for x in xs], dtype=torch.float64)
    # The printed formula loses ~1e-10 absolute to cancellation near 0 even in float64.
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-9)
    got_h = value_rescale(xs)
    want_h = torch.tensor([paper_h(float(x)) for x in xs], dtype=torch.float64)
    torch.testing.assert_close(got_h, want_h, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("eps", [1e-3, 1e-2, 0.5, 0.0])
def test_round_trip_float64_over_a_wide_range(eps: float) -> None:
    mags = torch.logspace(-12, 9, 500, dtype=torch.float64)
    xs = torch.cat([-mags.flip(0), torch.zeros(1, dtype=torch.float64), mags])
    torch.testing.assert_close(
        inverse_value_rescale(value_rescale(xs, eps), eps), xs, rtol=1e-12, atol=1e-300
    )
    torch.testing.assert_close(
        value_rescale(inverse_value_rescale(xs, eps), eps), xs, rtol=1e-12, atol=1e-300
    )


def test_round_trip_float32_to_float_precision() -> None:
    mags = torch.logspace(-8, 7, 1000, dtype=torch.float32)
    xs = torch.cat([-mags.flip(0), torch.zeros(1), mags])
    back = inverse_value_rescale(value_rescale(xs))
    assert back.dtype == torch.float32
    # A few float32 ulps (5), relative, including tiny values (no cancellation in either direction).
    torch.testing.assert_close(back, xs, rtol=6e-7, atol=0.0)


def test_the_printed_inverse_loses_small_values_in_float32_and_this_one_does_not() -> None:
    # Why the module evaluates an equal form: the printed h^-1 subtracts numbers close to 1.
    x = torch.tensor([1e-4, 1e-2], dtype=torch.float32)
    eps = 1e-3
    root = ((1 + 4 * eps * (x.abs() + 1 + eps)).sqrt() - 1) / (2 * eps)
    printed = x.sign() * (root * root - 1)
    want = torch.tensor([paper_h_inv(float(v)) for v in x.double()], dtype=torch.float64)
    assert ((printed.double() - want).abs() / want).max() > 1e-3
    ours = inverse_value_rescale(x).double()
    torch.testing.assert_close(ours, want, rtol=6e-7, atol=0.0)


def test_eps_zero_is_the_plain_square_root_and_its_inverse() -> None:
    # h(x) = sign(x)(sqrt(|x| + 1) - 1), h^-1(x) = sign(x)((|x| + 1)^2 - 1): the stable forms need no eps > 0.
    xs = torch.tensor([-8.0, 0.0, 3.0], dtype=torch.float64)
    assert value_rescale(xs, 0.0).tolist() == pytest.approx([-2.0, 0.0, 1.0])
    assert inverse_value_rescale(torch.tensor([-2.0, 0.0, 1.0], dtype=torch.float64), 0.0).tolist() == (
        pytest.approx([-8.0, 0.0, 3.0])
    )


def test_odd_monotone_and_exact_zero() -> None:
    xs = torch.linspace(-50, 50, 1001, dtype=torch.float64)
    hx = value_rescale(xs)
    torch.testing.assert_close(value_rescale(-xs), -hx)
    assert torch.all(hx[1:] > hx[:-1])
    assert value_rescale(torch.zeros(3)).eq(0).all()
    assert inverse_value_rescale(torch.zeros(3)).eq(0).all()
    assert not torch.signbit(inverse_value_rescale(torch.zeros(1))).any()


def test_gradient_is_finite_at_zero_and_matches_the_derivative() -> None:
    x = torch.tensor([0.0, 3.0, -8.0], dtype=torch.float64, requires_grad=True)
    value_rescale(x).sum().backward()
    # h'(x) = 1 / (2 sqrt(|x| + 1)) + eps
    expected = [0.5 + 1e-3, 0.25 + 1e-3, 1.0 / 6.0 + 1e-3]
    assert x.grad.tolist() == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("eps", [-1e-3, float("nan"), float("inf"), True, "0.001"])
def test_bad_eps_is_refused(eps: float) -> None:
    with pytest.raises(ValueError, match=r"eps=.*allowed"):
        value_rescale(torch.ones(1), eps)
    with pytest.raises(ValueError, match=r"eps=.*allowed"):
        inverse_value_rescale(torch.ones(1), eps)

"""R2D2's invertible value rescaling h and its exact inverse (Pohlen et al. 2018; Kapturowski et al. 2019).

This module owns :func:`value_rescale` (h) and :func:`inverse_value_rescale` (h^-1), the pair the
R2D2 loss (:mod:`apex_pong.agents.r2d2_loss`) applies to its n-step targets::

    h(x)    = sign(x) (sqrt(|x| + 1) - 1) + eps x
    h^-1(x) = sign(x) ( ((sqrt(1 + 4 eps (|x| + 1 + eps)) - 1) / (2 eps))^2 - 1 )

with ``eps = 1e-3`` (R2D2, section 2, after Pohlen et al. 2018, who give the inverse). The inverse
follows from solving ``y = u - 1 + eps (u^2 - 1)`` for ``u = sqrt(|x| + 1)``; the tests check it
against the printed form in float64 and the round trip in both precisions.

Departure: the formulas are evaluated in an algebraically equal form without cancellation, so
that the round trip holds to a few float32 ulps *relative* for every magnitude, tiny values
included (the printed forms subtract numbers close to 1 and lose about ``1e-4`` absolute in
float32 near 0):

- ``sqrt(|x| + 1) - 1 = |x| / (sqrt(|x| + 1) + 1)``, so ``h(x) = x / (sqrt(|x| + 1) + 1) + eps x``;
- with ``A = 1 + eps + |x|`` and ``s = sqrt(1 + 4 eps A)``: the printed root is ``u = 2A / (s + 1)``
  and ``u - 1 = 4 A |x| / ((2A - 1 + s)(s + 1))``, so ``h^-1(x) = x * 4A (u + 1) / ((2A - 1 + s)(s + 1))``
  (``(u - 1)(u + 1) = u^2 - 1``).

Both are smooth through 0 (``h'(0) = 1/2 + eps``) and need no ``eps > 0``: ``eps = 0`` gives
``sign(x)(sqrt(|x| + 1) - 1)`` and its inverse ``sign(x)((|x| + 1)^2 - 1)``.
"""

from __future__ import annotations

import math

import torch

__all__ = ["DEFAULT_RESCALE_EPS", "inverse_value_rescale", "value_rescale"]

# Kapturowski et al. 2019, section 2 (and Pohlen et al. 2018): eps = 1e-3.
DEFAULT_RESCALE_EPS = 1e-3


def _check_eps(eps: float) -> float:
    if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not (math.isfinite(eps) and eps >= 0):
        raise ValueError(f"eps={eps!r} is invalid; allowed: a finite number >= 0 (R2D2 uses 1e-3)")
    return float(eps)


def value_rescale(x: torch.Tensor, eps: float = DEFAULT_RESCALE_EPS) -> torch.Tensor:
    """h(x) = sign(x)(sqrt(|x| + 1) - 1) + eps x, elementwise, in ``x``'s dtype (differentiable)."""
    eps = _check_eps(eps)
    return x / (torch.sqrt(x.abs() + 1.0) + 1.0) + eps * x


def inverse_value_rescale(x: torch.Tensor, eps: float = DEFAULT_RESCALE_EPS) -> torch.Tensor:
    """h^-1(x), the exact inverse of :func:`value_rescale` for the same ``eps`` (see the module docstring)."""
    eps = _check_eps(eps)
    a = x.abs() + (1.0 + eps)
    s = torch.sqrt(4.0 * eps * a + 1.0)
    u = 2.0 * a / (s + 1.0)
    return x * (4.0 * a * (u + 1.0)) / ((2.0 * a - 1.0 + s) * (s + 1.0))

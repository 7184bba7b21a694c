"""Factorised Gaussian noisy linear layer (NoisyNet) and a sigma metric helper.

This module owns :class:`NoisyLinear` and :func:`noisy_sigma_mean` (for the metric
``apex_noisy_sigma_mean``).

What it implements (Fortunato et al. 2017, "Noisy Networks for Exploration", section 3):

    y = (mu_w + sigma_w * eps_w) x + mu_b + sigma_b * eps_b

with factorised noise: ``eps_w = f(eps_out) f(eps_in)^T``, ``eps_b = f(eps_out)``,
``f(x) = sgn(x) sqrt(|x|)``, ``eps_in ~ N(0, I_p)``, ``eps_out ~ N(0, I_q)``, and the
initialisation ``mu ~ U(-1/sqrt(p), 1/sqrt(p))``, ``sigma = sigma_0 / sqrt(p)``, ``sigma_0 = 0.5``,
where p is the number of inputs (Fortunato et al. 2017, section 3.2).

Departures and choices:

- Noise changes only when :meth:`NoisyLinear.reset_noise` is called (the learner calls it once
  per batch, the actor once per ``act`` call); one noise sample is shared by all rows of a batch,
  as in the paper's factorised variant.
- ``eval()`` uses the mean weights ``mu`` (Fortunato et al. evaluate greedy on the mean too).
- The noise buffers are not saved in ``state_dict`` (``persistent=False``): noise is not state,
  it is resampled before it is used, so checkpoints and pushed weights hold parameters only.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["NoisyLinear", "noisy_sigma_mean", "reset_noise"]

# Fortunato et al. 2017, section 3.2: sigma_0 = 0.5 for factorised noise.
DEFAULT_SIGMA_0 = 0.5


def _scaled_noise(size: int, *, device: torch.device, generator: torch.Generator | None) -> torch.Tensor:
    """f(x) = sgn(x) sqrt(|x|) of x ~ N(0, 1) (Fortunato et al. 2017, eq. 11)."""
    x = torch.randn(size, device=device, generator=generator)
    return x.sign() * x.abs().sqrt()


class NoisyLinear(nn.Module):
    """A linear layer with learned factorised Gaussian noise on its weights and bias.

    Args:
        in_features: p, the number of inputs (>= 1).
        out_features: q, the number of outputs (>= 1).
        sigma_0: scale of the initial sigma, ``sigma = sigma_0 / sqrt(p)`` (> 0; Fortunato et al.: 0.5).

    Parameters ``weight_mu``, ``weight_sigma`` (q, p) and ``bias_mu``, ``bias_sigma`` (q,) are all
    trained by gradient descent. In train mode the forward pass uses ``mu + sigma * eps`` with the
    current noise; in eval mode it uses ``mu``.
    """

    def __init__(self, in_features: int, out_features: int, sigma_0: float = DEFAULT_SIGMA_0) -> None:
        super().__init__()
        if in_features < 1 or out_features < 1:
            raise ValueError(
                f"in_features={in_features}, out_features={out_features} are invalid; allowed: integers >= 1"
            )
        if not sigma_0 > 0:
            raise ValueError(f"sigma_0={sigma_0} is invalid; allowed: > 0")
        self.in_features = int(in_features)
        self.out_features = int(out_features)
        self.sigma_0 = float(sigma_0)
        self.weight_mu = nn.Parameter(torch.empty(out_features, in_features))
        self.weight_sigma = nn.Parameter(torch.empty(out_features, in_features))
        self.bias_mu = nn.Parameter(torch.empty(out_features))
        self.bias_sigma = nn.Parameter(torch.empty(out_features))
        # Factorised noise: p + q numbers per sample (Fortunato et al. 2017, section 3.1 (b)).
        self.register_buffer("eps_in", torch.zeros(in_features), persistent=False)
        self.register_buffer("eps_out", torch.zeros(out_features), persistent=False)
        self.reset_parameters()
        self.reset_noise()

    def reset_parameters(self) -> None:
        """Fortunato et al. 2017, section 3.2: mu ~ U(-1/sqrt(p), 1/sqrt(p)), sigma = sigma_0/sqrt(p)."""
        bound = 1.0 / math.sqrt(self.in_features)
        with torch.no_grad():
            self.weight_mu.uniform_(-bound, bound)
            self.bias_mu.uniform_(-bound, bound)
            self.weight_sigma.fill_(self.sigma_0 / math.sqrt(self.in_features))
            self.bias_sigma.fill_(self.sigma_0 / math.sqrt(self.in_features))

    @torch.no_grad()
    def reset_noise(self, generator: torch.Generator | None = None) -> None:
        """Draw new factorised noise; it is used by every forward pass in train mode until the next call."""
        device = self.weight_mu.device
        self.eps_in.copy_(_scaled_noise(self.in_features, device=device, generator=generator))
        self.eps_out.copy_(_scaled_noise(self.out_features, device=device, generator=generator))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training:
            return F.linear(x, self.weight_mu, self.bias_mu)
        # Build the q x p noisy weight once: cheaper than the two-matmul factorised form
        # for the batch sizes a DQN learner uses (one elementwise pass over q*p vs. an extra matmul).
        weight = torch.addcmul(self.weight_mu, self.weight_sigma, torch.outer(self.eps_out, self.eps_in))
        bias = torch.addcmul(self.bias_mu, self.bias_sigma, self.eps_out)
        return F.linear(x, weight, bias)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, sigma_0={self.sigma_0}"


def reset_noise(module: nn.Module, generator: torch.Generator | None = None) -> None:
    """Resample the noise of every :class:`NoisyLinear` inside ``module`` (a no-op if there is none).

    One draw for all layers: one ``randn`` of their total size, read as every layer's ``eps_out``
    (in module order), then every layer's ``eps_in``, with ``f`` applied once: about 6 small
    torch ops per network instead of 6 per layer (acting resamples the noise at every vector
    step, the learner twice per update). A network whose parameters the fused MLP update laid
    out flat (``fused_mlp._FlatMLP``) keeps these buffers contiguous and draws straight into them
    (4 ops); the numbers are the same for the same generator either way.
    """
    flat = module.__dict__.get("_flat_mlp")
    if flat is not None and flat.noisy and flat.noise_in_place():
        flat.reset_noise(generator)
        return
    cached = module.__dict__.get("_noisy_buffers")
    if cached is None:
        layers = [m for m in module.modules() if isinstance(m, NoisyLinear)]
        sizes = [m.out_features for m in layers] + [m.in_features for m in layers]
        cached = ([m._buffers for m in layers], sizes)
        module.__dict__["_noisy_buffers"] = cached
    buffer_dicts, sizes = cached
    if not buffer_dicts:
        return
    # .to() (or a flat layout) replaces the buffers: read them from the layers at each call.
    buffers = [d["eps_out"] for d in buffer_dicts] + [d["eps_in"] for d in buffer_dicts]
    with torch.no_grad():
        flat_eps = torch.randn(sum(sizes), device=buffers[0].device, generator=generator)
        torch.copysign(flat_eps.abs().sqrt_(), flat_eps, out=flat_eps)
        torch._foreach_copy_(buffers, list(flat_eps.split(sizes)))


def noisy_sigma_mean(module: nn.Module) -> float | None:
    """Mean |sigma| over all sigma entries (weights and biases) of the noisy layers in ``module``.

    Feeds the metric ``apex_noisy_sigma_mean``: how much exploration noise the net still keeps.
    Returns None when ``module`` has no noisy layer. Costs one host sync; call it at metric time.
    """
    total = None
    count = 0
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, NoisyLinear):
                s = m.weight_sigma.abs().sum() + m.bias_sigma.abs().sum()
                total = s if total is None else total + s
                count += m.weight_sigma.numel() + m.bias_sigma.numel()
    if total is None:
        return None
    return float(total) / count

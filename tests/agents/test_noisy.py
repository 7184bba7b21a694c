"""NoisyLinear: init ranges (Fortunato et al. 2017, section 3.2), learned sigma, noise and eval mode."""

from __future__ import annotations

import math

import pytest
import torch

from apex_pong.agents import NoisyLinear, QNetwork, noisy_sigma_mean


def test_init_ranges() -> None:
    layer = NoisyLinear(64, 16, sigma_0=0.5)
    bound = 1 / math.sqrt(64)
    assert layer.weight_mu.abs().max() <= bound
    assert layer.bias_mu.abs().max() <= bound
    assert torch.allclose(layer.weight_sigma, torch.full((16, 64), 0.5 / 8))
    assert torch.allclose(layer.bias_sigma, torch.full((16,), 0.5 / 8))
    # Uniform init fills the range, not just a corner of it.
    assert layer.weight_mu.abs().max() > 0.9 * bound


def test_sigma_is_learned_parameter_with_gradient() -> None:
    layer = NoisyLinear(8, 4)
    names = {n for n, _ in layer.named_parameters()}
    assert {"weight_mu", "weight_sigma", "bias_mu", "bias_sigma"} == names
    layer(torch.randn(5, 8)).pow(2).sum().backward()
    assert layer.weight_sigma.grad is not None and layer.weight_sigma.grad.abs().sum() > 0
    assert layer.bias_sigma.grad is not None and layer.bias_sigma.grad.abs().sum() > 0


def test_reset_noise_changes_train_output_only() -> None:
    torch.manual_seed(0)
    layer = NoisyLinear(8, 4)
    x = torch.randn(3, 8)
    y1 = layer(x)
    assert torch.equal(y1, layer(x)), "noise must only change on reset_noise()"
    layer.reset_noise()
    assert not torch.allclose(y1, layer(x))


def test_eval_is_deterministic_and_uses_mean_weights() -> None:
    layer = NoisyLinear(8, 4).eval()
    x = torch.randn(3, 8)
    y = layer(x)
    layer.reset_noise()
    assert torch.equal(y, layer(x))
    assert torch.allclose(y, x @ layer.weight_mu.T + layer.bias_mu)


def test_factorised_noise_form() -> None:
    layer = NoisyLinear(5, 3)
    x = torch.randn(2, 5)
    w = layer.weight_mu + layer.weight_sigma * torch.outer(layer.eps_out, layer.eps_in)
    b = layer.bias_mu + layer.bias_sigma * layer.eps_out
    assert torch.allclose(layer(x), x @ w.T + b, atol=1e-6)
    # f(x) = sgn(x) sqrt|x| of a standard normal: |f| has E = E|x|^0.5 ~ 0.82, never huge.
    assert layer.eps_in.abs().max() < 3


def test_noise_not_in_state_dict_and_sigma_mean() -> None:
    net = QNetwork((6,), 3, noisy=True, dueling=True, hidden=(16,))
    assert not any("eps" in k for k in net.state_dict())
    expected = torch.cat(
        [p.detach().abs().flatten() for n, p in net.named_parameters() if "sigma" in n]
    ).mean()
    assert noisy_sigma_mean(net) == pytest.approx(float(expected))
    assert noisy_sigma_mean(QNetwork((6,), 3)) is None


def test_noisy_variant_replaces_every_fc_layer() -> None:
    net = QNetwork((4, 84, 84), 3, noisy=True, dueling=True)
    assert not any(isinstance(m, torch.nn.Linear) for m in net.modules())
    assert sum(isinstance(m, NoisyLinear) for m in net.modules()) == 3  # FC 512, V, A


@pytest.mark.parametrize(
    "kwargs", [{"in_features": 0, "out_features": 2}, {"in_features": 2, "out_features": 2, "sigma_0": 0}]
)
def test_bad_arguments(kwargs: dict) -> None:
    with pytest.raises(ValueError, match="allowed"):
        NoisyLinear(**kwargs)

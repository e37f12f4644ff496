import math

import pytest
import torch

from vertiakd.integrators import INTEGRATORS, integrate


def _decay(y: torch.Tensor) -> torch.Tensor:
    return -1.5 * y


def _oscillator(y: torch.Tensor) -> torch.Tensor:
    """Harmonic oscillator q'' = -w^2 q as y = [q, p], w = 2 rad/s."""
    return torch.stack([y[..., 1], -4.0 * y[..., 0]], -1)


def _oscillator_exact(t: float) -> torch.Tensor:
    return torch.tensor([math.cos(2 * t), -2 * math.sin(2 * t)], dtype=torch.float64)


def test_rk4_matches_exponential_decay():
    y0 = torch.tensor([1.0, -2.0], dtype=torch.float64)
    y = integrate(_decay, y0, dt=0.1, method="rk4", steps=10)
    torch.testing.assert_close(y, y0 * math.exp(-1.5), atol=0, rtol=1e-5)
    # On a linear ODE one RK4 step multiplies by the 4th-order Taylor polynomial of exp(-k dt).
    z = -1.5 * 0.1
    torch.testing.assert_close(y, y0 * (1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24) ** 10, atol=1e-14, rtol=0)


@pytest.mark.parametrize(("method", "order"), [("euler", 1), ("midpoint", 2), ("rk4", 4)])
def test_convergence_order_on_the_harmonic_oscillator(method: str, order: int):
    y0 = torch.tensor([1.0, 0.0], dtype=torch.float64)
    errors = []
    for steps in (20, 40, 80):
        y = integrate(_oscillator, y0, dt=2.0 / steps, method=method, steps=steps)
        errors.append(float((y - _oscillator_exact(2.0)).norm()))
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    for ratio in ratios:  # halving dt divides the error by 2^order
        assert ratio == pytest.approx(2**order, rel=0.1), (method, errors)


def test_steps_work_on_batched_tensors_and_keep_gradients():
    y0 = torch.randn(3, 5, 2, dtype=torch.float64, requires_grad=True)
    y = integrate(_oscillator, y0, dt=0.05, steps=4)
    assert y.shape == y0.shape
    y.sum().backward()
    assert y0.grad is not None and torch.isfinite(y0.grad).all()


def test_registry_and_clear_errors():
    assert set(INTEGRATORS) == {"euler", "midpoint", "rk4"}
    y0 = torch.zeros(2)
    with pytest.raises(ValueError, match=r"unknown integrator 'rk5'.*euler.*midpoint.*rk4"):
        integrate(_decay, y0, 0.1, method="rk5")
    with pytest.raises(ValueError, match="steps"):
        integrate(_decay, y0, 0.1, steps=0)
    with pytest.raises(ValueError, match="dt"):
        integrate(_decay, y0, 0.0)


def test_the_preset_offers_exactly_the_registered_integrators():
    from typing import get_args

    from vertiakd.config import FunctionEncoderConfig

    assert set(get_args(FunctionEncoderConfig.model_fields["integrator"].annotation)) == set(INTEGRATORS)

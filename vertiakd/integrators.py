"""Fixed-step one-step ODE integrators, chosen by name from a registry as in torchdiffeq, for autonomous
dynamics ``dy/dt = f(y)``. The names are this module's own: ``rk4`` here is the classical 1/6-1/3-1/3-1/6
Runge-Kutta, which torchdiffeq's ``rk4`` is not (that one is the 3/8 rule).

The function encoder holds controls and terrain constant over one control period (zero-order hold),
so its vector field within a step depends on the ODE state only and no time argument is needed.
Every step works on tensors of any shape and is differentiable (numpy arrays work the same way).
"""

from __future__ import annotations

from collections.abc import Callable

from torch import Tensor

VectorField = Callable[[Tensor], Tensor]  # state -> rate of the same shape (units of state per s)
Step = Callable[[VectorField, Tensor, float], Tensor]


def euler_step(f: VectorField, y: Tensor, dt: float) -> Tensor:
    """Forward Euler, 1st order: y + dt f(y)."""
    return y + dt * f(y)


def midpoint_step(f: VectorField, y: Tensor, dt: float) -> Tensor:
    """Explicit midpoint, 2nd order."""
    k1 = f(y)
    return y + dt * f(y + 0.5 * dt * k1)


def rk4_step(f: VectorField, y: Tensor, dt: float) -> Tensor:
    """Classical Runge-Kutta, 4th order (the paper's integrator for the basis functions, Sec. IV-C)."""
    k1 = f(y)
    k2 = f(y + 0.5 * dt * k1)
    k3 = f(y + 0.5 * dt * k2)
    k4 = f(y + dt * k3)
    return y + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


INTEGRATORS: dict[str, Step] = {"euler": euler_step, "midpoint": midpoint_step, "rk4": rk4_step}


def get_step(method: str) -> Step:
    """The one-step integrator called ``method``; unknown names raise a ValueError listing the choices."""
    try:
        return INTEGRATORS[method]
    except KeyError:
        raise ValueError(f"unknown integrator {method!r}; choose one of {sorted(INTEGRATORS)}") from None


def integrate(f: VectorField, y0: Tensor, dt: float, method: str = "rk4", steps: int = 1) -> Tensor:
    """State after ``steps`` fixed steps of ``dt`` (s) from ``y0`` with the named integrator."""
    step = get_step(method)
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    y = y0
    for _ in range(steps):
        y = step(f, y, dt)
    return y

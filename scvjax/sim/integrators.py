"""Fixed-step integrators for dx/dt = f(t, x) over one control interval (zero-order hold).

Both take ``substeps`` equal sub-steps of h = dt / substeps. RK4 is the classical
fourth-order method (global error O(h^4)); Euler is first order and offered only to study
the effect of the integrator.
"""
from __future__ import annotations

from typing import Callable

INTEGRATORS = ("rk4", "euler")


def rk4_step(f: Callable, t, x, h):
    k1 = f(t, x)
    k2 = f(t + 0.5 * h, x + 0.5 * h * k1)
    k3 = f(t + 0.5 * h, x + 0.5 * h * k2)
    k4 = f(t + h, x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def euler_step(f: Callable, t, x, h):
    return x + h * f(t, x)


def integrate_interval(f: Callable, t, x, dt, *, method: str = "rk4", substeps: int = 1):
    """Advance x from t to t + dt with ``substeps`` steps of ``method`` (static)."""
    step = rk4_step if method == "rk4" else euler_step
    h = dt / substeps
    for i in range(substeps):  # static and small: unrolled
        x = step(f, t + i * h, x, h)
    return x

"""Gaussian RBF network that estimates the uncertainty bound gamma_bar (eqs. 28-30, 37).

    phi_i(v) = exp(-||v - c_i||^2 / (2 sigma_i^2)),  i = 1..N            (eq. 29)
    gamma_hat = w^T phi(v)                                               (eq. 28)
    dw/dt = xi ||s|| phi(v)                                              (eq. 37)
    c_i(k) = c_i(k-1) + eta dt Dc_i + alpha [c_i(k-1) - c_i(k-2)]        (eq. 30)
    sigma_i(k) = sigma_i(k-1) + eta dt Dsigma_i + alpha [sigma_i(k-1) - sigma_i(k-2)]

(and, as options, the leakage and projection of the robust adaptive laws: ``update``).

The paper leaves Dc_i and Dsigma_i to its ref. [32]. Reading (notes, point 7): the centres
and widths move along the gradient of the network output, scaled by ||s|| like the weights
in eq. (37):

    Dc_i = ||s|| d gamma_hat / d c_i = ||s|| w_i phi_i (v - c_i) / sigma_i^2
    Dsigma_i = ||s|| d gamma_hat / d sigma_i = ||s|| w_i phi_i ||v - c_i||^2 / sigma_i^3

The paper's iteration index is read as the control sample k, and the increment is scaled by
the control period dt so that, for a fixed momentum alpha, the update converges to the ODE
dc/dt = eta Dc / (1 - alpha) as dt -> 0 (the result does not depend on dt at first order).

v is the network input (the state x in the paper, scaled element-wise by ``input_scale``).
Shapes: v (D,), centres (D, N), widths (N,), weights (N,), each optionally followed by the
same trailing batch axes (``scvjax._linalg``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from scvjax import _linalg as la


class RBFState(NamedTuple):
    weights: jnp.ndarray        # (N,) w_hat, units of gamma (same as E: m/s^2-ish)
    centres: jnp.ndarray        # (D, N) c_i, units of the scaled input
    widths: jnp.ndarray         # (N,) sigma_i, units of the scaled input
    centres_step: jnp.ndarray   # (D, N) c_i(k-1) - c_i(k-2), the momentum term of eq. (30)
    widths_step: jnp.ndarray    # (N,) sigma_i(k-1) - sigma_i(k-2)


def init(weights, centres, widths) -> RBFState:
    return RBFState(weights=weights, centres=centres, widths=widths,
                    centres_step=jnp.zeros_like(centres), widths_step=jnp.zeros_like(widths))


def features(v, centres, widths):
    """phi(v) (N,) of eq. (29)."""
    inv = 1.0 / widths
    d2 = la.sumsq(v[:, None] - centres)
    return jnp.exp(-0.5 * d2 * (inv * inv))


def output(state: RBFState, v):
    """gamma_hat = w^T phi(v) (eq. 28), with phi returned for the updates."""
    phi = features(v, state.centres, state.widths)
    return la.lsum(state.weights * phi), phi


def update(state: RBFState, v, phi, s_norm, xi, eta, alpha, dt, *, adapt_shape: bool = True, leak=None,
           prior: RBFState | None = None, w_max=None) -> RBFState:
    """One control sample of eqs. (37) (explicit Euler) and (30).

    Written with one reciprocal 1/sigma_i per centre and no other division (divisions are
    "expensive" operations that XLA keeps as separate kernels when they have several users).

    Robust modifications (``scvjax.control.smc.robust_adaptation``; None: off, the paper's laws):
    ``leak`` (k, 1/s: sigma-modification, or k = leak ||s||: e-modification) adds
    -k dt (theta - theta0) to the weights, centres and widths, theta0 those of ``prior`` (the
    starting network); ``w_max`` clips the new weights to [0, w_max] (projection onto a box).
    """
    w_new = state.weights + (dt * xi) * (s_norm * phi)
    if leak is not None:
        w_new = w_new - (dt * leak) * (state.weights - prior.weights)
    if w_max is not None:
        w_new = jnp.clip(w_new, 0.0, w_max)
    if not adapt_shape:
        return state._replace(weights=w_new)
    inv = 1.0 / state.widths                                # (N,)
    inv2 = inv * inv
    diff = v[:, None] - state.centres                       # (D, N)
    d2 = la.sumsq(diff)                                     # (N,)
    g = (eta * dt) * (s_norm * state.weights * phi) * inv2  # (N,) eta dt ||s|| w_i phi_i / sigma_i^2
    c_new = state.centres + g * diff + alpha * state.centres_step
    s_new = state.widths + (g * d2) * inv + alpha * state.widths_step
    if leak is not None:
        c_new = c_new - (dt * leak) * (state.centres - prior.centres)
        s_new = s_new - (dt * leak) * (state.widths - prior.widths)
    # The last increment is carried instead of the previous value (same numbers: c(k) - c(k-1)
    # is exactly what the next step would compute), which saves a copy of the centres per step.
    return RBFState(weights=w_new, centres=c_new, widths=s_new,
                    centres_step=c_new - state.centres, widths_step=s_new - state.widths)

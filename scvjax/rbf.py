"""Gaussian RBF network that estimates the uncertainty bound gamma_bar (eqs. 28-30, 37).

    phi_i(v) = exp(-||v - c_i||^2 / (2 sigma_i^2)),  i = 1..N            (eq. 29)
    gamma_hat = w^T phi(v)                                               (eq. 28)
    dw/dt = xi ||s|| phi(v)                                              (eq. 37)
    c_i(k) = c_i(k-1) + eta dt Dc_i + alpha [c_i(k-1) - c_i(k-2)]        (eq. 30)
    sigma_i(k) = sigma_i(k-1) + eta dt Dsigma_i + alpha [sigma_i(k-1) - sigma_i(k-2)]

The paper leaves Dc_i and Dsigma_i to its ref. [32]. Reading (notes, point 7): the centres
and widths move along the gradient of the network output, scaled by ||s|| like the weights
in eq. (37):

    Dc_i = ||s|| d gamma_hat / d c_i = ||s|| w_i phi_i (v - c_i) / sigma_i^2
    Dsigma_i = ||s|| d gamma_hat / d sigma_i = ||s|| w_i phi_i ||v - c_i||^2 / sigma_i^3

The paper's iteration index is read as the control sample k, and the increment is scaled by
the control period dt so that, for a fixed momentum alpha, the update converges to the ODE
dc/dt = eta Dc / (1 - alpha) as dt -> 0 (the result does not depend on dt at first order).

v is the network input (the state x in the paper, scaled element-wise by ``input_scale``).
Shapes: v (D,), centres (D, N), widths (N,), weights (N,).
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


class RBFState(NamedTuple):
    weights: jnp.ndarray        # (N,) w_hat, units of gamma (same as E: m/s^2-ish)
    centres: jnp.ndarray        # (D, N) c_i, units of the scaled input
    widths: jnp.ndarray         # (N,) sigma_i, units of the scaled input
    centres_prev: jnp.ndarray   # (D, N) c_i at the previous sample (momentum term)
    widths_prev: jnp.ndarray    # (N,)


def init(weights, centres, widths) -> RBFState:
    return RBFState(weights=weights, centres=centres, widths=widths,
                    centres_prev=centres, widths_prev=widths)


def features(v, centres, widths):
    """phi(v) (N,) of eq. (29)."""
    d2 = jnp.sum((v[:, None] - centres) ** 2, axis=0)
    return jnp.exp(-d2 / (2.0 * widths**2))


def output(state: RBFState, v):
    """gamma_hat = w^T phi(v) (eq. 28), with phi returned for the updates."""
    phi = features(v, state.centres, state.widths)
    return jnp.dot(state.weights, phi), phi


def update(state: RBFState, v, phi, s_norm, xi, eta, alpha, dt, *, adapt_shape: bool = True) -> RBFState:
    """One control sample of eqs. (37) (explicit Euler) and (30)."""
    w_new = state.weights + dt * xi * s_norm * phi
    if not adapt_shape:
        return state._replace(weights=w_new)
    diff = v[:, None] - state.centres                       # (D, N)
    d2 = jnp.sum(diff**2, axis=0)                           # (N,)
    g = s_norm * state.weights * phi                        # (N,)
    dc = g * diff / state.widths**2                         # (D, N)
    dsig = g * d2 / state.widths**3                         # (N,)
    c_new = state.centres + eta * dt * dc + alpha * (state.centres - state.centres_prev)
    s_new = state.widths + eta * dt * dsig + alpha * (state.widths - state.widths_prev)
    return RBFState(weights=w_new, centres=c_new, widths=s_new,
                    centres_prev=state.centres, widths_prev=state.widths)

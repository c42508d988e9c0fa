"""Trim and feedforward: the inputs that hold a state, or make the plant follow a path (eq. 13).

Rows 2-3 of eq. (13) are linear in u with the invertible 2x2 block B_2 = B[2:4]:

    [dw/dt, dq/dt] = A_2 x + B_2 u + C_g2 + D_p2 F_p(w)
    =>  u = B_2^-1 ([dw/dt, dq/dt] - A_2 x - C_g2 - D_p2 F_p(w))         (``inverse_input``)

Rows 0-1 carry no input: dz/dt = w - V theta, dtheta/dt = q are kinematics, which a
path must satisfy by construction (``scvjax.model.reference``).

Constant flight-path trim (``trim``): q = 0, dw/dt = dq/dt = 0, and dz/dt = w - V theta
constant. The trim has one free parameter besides the descent rate: the angle of attack
(w). The default w = 0 flies at zero angle of attack, where no planing force acts
(|w| below the immersion threshold); a given w inside the planing range is trimmed with its
planing force. Level trim of the nominal plant: delta_f = 0.132 rad, delta_c = -0.0156 rad.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from scvjax import _linalg as la
from scvjax.model.plant import PlantParams, plant_matrices, planing_constants, planing_force, planing_force_from


class Trim(NamedTuple):
    x: jnp.ndarray  # (4,) trim state [z m, theta rad, w m/s, q rad/s]
    u: jnp.ndarray  # (2,) trim input [delta_f, delta_c] rad


def inverse_input(p: PlantParams, x, xdot23, planing_scale=1.0):
    """u making [dw/dt, dq/dt] = ``xdot23`` at state x (shapes (4, ...), (2, ...) -> (2, ...)).

    ``planing_scale`` multiplies D_p F_p (1: the plant of eq. 13).
    """
    m = plant_matrices(p)
    F = planing_force(x[2], p)
    rhs0 = xdot23[0] - (m.A[2, 2] * x[2] + m.A[2, 3] * x[3] + m.Cg[2] + planing_scale * m.Dp[2] * F)
    rhs1 = xdot23[1] - (m.A[3, 2] * x[2] + m.A[3, 3] * x[3] + m.Cg[3] + planing_scale * m.Dp[3] * F)
    Binv = la.inv2(m.B[2:4])
    return jnp.stack([Binv[0, 0] * rhs0 + Binv[0, 1] * rhs1, Binv[1, 0] * rhs0 + Binv[1, 1] * rhs1])


def trim(p: PlantParams = PlantParams(), *, w=0.0, dz_dt=0.0, z=0.0) -> Trim:
    """Constant flight-path trim of ``p``: angle of attack w/V, descent rate dz/dt (m/s), depth z.

    theta = (w - dz/dt)/V, q = 0, and u from ``inverse_input`` with zero accelerations,
    including the planing force at w. PlantParams leaves may be 1-D arrays (samples): the
    result then carries a trailing batch axis.
    """
    w = jnp.asarray(w, dtype=jnp.result_type(float))
    zero = jnp.zeros_like(w * p.V)
    theta = (w - dz_dt) / p.V
    x = jnp.stack([zero + z, zero + theta, zero + w, zero])
    u = inverse_input(p, x, jnp.stack([zero, zero]))
    return Trim(x=x, u=u)


def residual(p: PlantParams, x, u):
    """dx/dt of eq. (13) at (x, u) with the trim's kinematic target removed: [0, dtheta, dw, dq].

    For a trim, every entry is zero (dz/dt is the constant descent rate, reported separately).
    """
    m = plant_matrices(p)
    F = planing_force(x[2], p)
    dx = la.mv(m.A, x) + la.mv(m.B, u) + m.Cg + m.Dp * F
    return jnp.stack([jnp.zeros_like(dx[0]), dx[1], dx[2], dx[3]])


class Feedforward(NamedTuple):
    """Constants of ``model_terms_input`` (once per rollout; optional trailing batch axes)."""

    B2_inv: jnp.ndarray  # (2, 2) inverse of rows w, q of the nominal B
    Cg2: jnp.ndarray     # (2,) rows w, q of C_g, m/s^2 and rad/s^2
    Dp2: jnp.ndarray     # (2,) rows w, q of D_p
    planing: object      # PlaningConstants of the nominal model


def feedforward_constants(model: PlantParams) -> Feedforward:
    m = plant_matrices(model)
    return Feedforward(B2_inv=la.inv2(m.B[2:4]), Cg2=m.Cg[2:4], Dp2=m.Dp[2:4], planing=planing_constants(model))


def model_terms_input(x_d, ff: Feedforward):
    """-B_2^-1 (C_g2 + D_p2 F_p(w_d)) (2,): the input for the gravity and planing terms of eq. (13),
    which a reference model dx_d/dt = A x_d + B u_d (``dive``, ``depth_sine``) leaves out. With it,
    u_d + model_terms_input(x_d) is the nominal feedforward (``scvjax.model.reference.feedforward``)."""
    g = ff.Cg2 + ff.Dp2 * planing_force_from(x_d[2], ff.planing)
    return -la.mv(ff.B2_inv, g)

"""Differentiable LQR design in JAX: zero-order-hold discretisation and the discrete-time
algebraic Riccati equation (DARE), solved by the structure-preserving doubling algorithm.

For x_{k+1} = Phi x_k + Gam u_k and the cost sum_k x_k^T Q x_k + u_k^T R u_k, the DARE

    P = Phi^T P Phi - Phi^T P Gam (R + Gam^T P Gam)^-1 Gam^T P Phi + Q

has a unique stabilising solution P when (Phi, Gam) is stabilisable and (Phi, Q^1/2) is
detectable; the optimal law is u = -K x, K = (R + Gam^T P Gam)^-1 Gam^T P Phi.

Doubling (Chu, Fan, Lin and Wang, "Structure-preserving algorithms for periodic discrete-time
algebraic Riccati equations", Int. J. Control 77, 2004; the SDA of the DARE): with
A_0 = Phi, G_0 = Gam R^-1 Gam^T, H_0 = Q and W_k = I + G_k H_k,

    A_{k+1} = A_k W_k^-1 A_k,   G_{k+1} = G_k + A_k W_k^-1 G_k A_k^T,
    H_{k+1} = H_k + A_k^T H_k W_k^-1 A_k,

H_k -> P quadratically, and A_k is the closed-loop transition over 2^k steps. A fixed
number of iterations (``DOUBLINGS``) is used so that the solve is a fixed graph that
``jax.grad``, ``jax.vmap`` and ``jax.jit`` go through: 2^48 control periods covers any
closed-loop time constant this model can have. No SciPy: the design must be differentiable
in Q, R and the model's parameters; ``tests/test_lqr.py`` checks it against
``scipy.linalg.solve_discrete_are`` and the gradient against finite differences.

Shapes: matrices carry leading batch axes (``(..., n, n)``; ``jnp.matmul`` broadcasting).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

DOUBLINGS = 48


def zoh(A, B, dt):
    """Zero-order-hold discretisation: Phi = exp(A dt), Gam = int_0^dt exp(A s) ds B.

    A (..., n, n), B (..., n, m), dt in s. Uses the exponential of [[A, B], [0, 0]] dt.
    """
    n, m = A.shape[-1], B.shape[-1]
    batch = A.shape[:-2]
    top = jnp.concatenate([A, B], axis=-1)
    M = jnp.concatenate([top, jnp.zeros(batch + (m, n + m), A.dtype)], axis=-2) * dt
    flat = M.reshape((-1, n + m, n + m))
    E = jax.vmap(jax.scipy.linalg.expm)(flat).reshape(batch + (n + m, n + m))
    return E[..., :n, :n], E[..., :n, n:]


def _T(a):
    return jnp.swapaxes(a, -1, -2)


def solve_dare(Phi, Gam, Q, R, iterations: int = DOUBLINGS):
    """The stabilising solution P (..., n, n) of the DARE (doubling, ``iterations`` steps).

    Phi (..., n, n), Gam (..., n, m), Q (..., n, n) symmetric >= 0, R (..., m, m) symmetric > 0.
    """
    n, m = Phi.shape[-1], Gam.shape[-1]
    for name, a, shp in (("Phi", Phi, (n, n)), ("Gam", Gam, (n, m)), ("Q", Q, (n, n)), ("R", R, (m, m))):
        if a.ndim < 2 or tuple(a.shape[-2:]) != shp:
            raise ValueError(f"solve_dare: {name} must end in shape {shp}, got {tuple(a.shape)}")
    if not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"solve_dare: iterations must be an int >= 1, got {iterations!r}")
    eye = jnp.eye(n, dtype=Phi.dtype)
    G0 = Gam @ jnp.linalg.solve(R, _T(Gam))
    G0 = 0.5 * (G0 + _T(G0))

    def body(carry, _):
        A, G, H = carry
        W = eye + G @ H
        WiA = jnp.linalg.solve(W, A)            # W^-1 A
        WiG = jnp.linalg.solve(W, G)            # W^-1 G
        A1 = A @ WiA
        G1 = G + A @ WiG @ _T(A)
        H1 = H + _T(A) @ H @ WiA
        return (A1, 0.5 * (G1 + _T(G1)), 0.5 * (H1 + _T(H1))), None

    (_, _, P), _ = jax.lax.scan(body, (Phi, G0, Q), None, length=iterations)
    return P


def dlqr(Phi, Gam, Q, R, iterations: int = DOUBLINGS):
    """(K, P): the optimal discrete gain K (..., m, n) of u = -K x, and the DARE solution."""
    P = solve_dare(Phi, Gam, Q, R, iterations)
    S = R + _T(Gam) @ P @ Gam
    K = jnp.linalg.solve(S, _T(Gam) @ P @ Phi)
    return K, P

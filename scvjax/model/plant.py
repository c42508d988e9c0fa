"""Longitudinal plant of the supercavitating vehicle (paper eqs. 1-13).

Notation (used throughout the package):
  x = [z, theta, w, q]      state: depth (m, positive down), pitch (rad),
                            vertical speed (m/s), pitch rate (rad/s)          shape (4,)
  u = [delta_f, delta_c]    fin and cavitator deflections (rad)              shape (2,)
  t                         time (s)

The state equation is eq. (13)::

    dx/dt = A x + B u + C_g + D_p F_p(w)

with the planing force F_p of eqs. (9)-(12). The coefficients follow the closed forms in
``docs/paper_notes.md`` ("State equation (13)"): the printed list of eq. (13) corresponds
to a fin moment arm l_f = 3L/4 (``fin_arm=0.75``); eqs. (6)-(7) put the fin at l_f = L
(``fin_arm=1.0``). The cavitator term atan(w/V) of eq. (5) is absent from eq. (13) and
therefore absent here.

Every quantity that depends on the cavitator drag coefficient ``cx0`` (A, B via C; the
cavity radius R_c and its rate dR_c/dt) is recomputed from it: the paper's model
uncertainty is a change of ``cx0``.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from scvjax import _linalg as la
from scvjax import validation as v


class PlantParams(NamedTuple):
    """Physical constants of the vehicle and flow (SI units). Defaults: nominal values.

    The true plant of a rollout (``rollout(plant, ...)``) and the controller's nominal model
    (``SMCParams.model`` etc.) are both a ``PlantParams``; the paper's model uncertainty is a
    change of ``cx0`` (+-10 %). Every field is a scalar, or (in ``rollout_batch``, a ``Samples``
    batch) a 1-D array of one value per sample; the functions of this module also accept leaves
    with trailing batch axes. Values are checked (``ValueError`` naming the field) when a rollout
    validates its inputs: positive V, sigma, cx0, Rn, R, L, n, k, rho; g >= 0; fin_arm in (0, 1];
    sigma < 0.64 and a cavity (eqs. 10-12) wider than the body.
    """

    g: float = 9.81        # gravitational acceleration, m/s^2
    V: float = 75.0        # forward speed, m/s
    sigma: float = 0.03    # cavitation number, -
    cx0: float = 0.82      # cavitator drag coefficient, -
    Rn: float = 0.0191     # cavitator radius, m
    R: float = 0.0508      # body radius, m
    L: float = 1.8         # body length, m
    n: float = 0.5         # fin effectiveness, -
    k: float = 2.0         # vehicle/water density ratio, -
    rho: float = 1000.0    # water density, kg/m^3
    fin_arm: float = 0.75  # fin moment arm l_f as a fraction of L, - (0.75: eq. 13; 1.0: eqs. 6-7)


class PlantMatrices(NamedTuple):
    """Matrices of eq. (13): dx/dt = A x + B u + Cg + Dp * F_p.

    Returned by ``plant_matrices``; every field may carry the trailing batch axes of the
    ``PlantParams`` leaves it was computed from (A (4, 4, ...)). Units per row of x = [z, theta,
    w, q]: dx/dt in [m/s, rad/s, m/s^2, rad/s^2].
    """

    A: jnp.ndarray   # (4, 4) state matrix, 1/s (row 0 has -V in m/(s rad))
    B: jnp.ndarray   # (4, 2) input matrix, (m/s^2)/rad and (rad/s^2)/rad
    Cg: jnp.ndarray  # (4,)   gravity term [0, 0, g, 0], m/s^2
    Dp: jnp.ndarray  # (4,)   planing-force coupling [0, 0, d3, d4]; d3 in 1/kg, d4 in 1/(kg m)


class CavityGeometry(NamedTuple):
    """Cavity at the transom (eqs. 10-12), derived from PlantParams.

    Returned by ``cavity_geometry``; the body touches the cavity wall (planing, eq. 9) when
    |w| > ``w_threshold``.
    """

    Rc: jnp.ndarray          # cavity radius at the transom, m (eq. 11)
    Rc_dot: jnp.ndarray      # rate of change of the cavity radius, m/s (eq. 12), negative
    R_prime: jnp.ndarray     # R' = (Rc - R)/R, -
    w_threshold: jnp.ndarray  # immersion threshold V (Rc - R)/L, m/s


class PlaningConstants(NamedTuple):
    """Everything F_p(w) needs, precomputed once per rollout."""

    q_ref: jnp.ndarray        # rho pi R^2 V^2, N
    V: jnp.ndarray            # m/s
    L_over_R: jnp.ndarray     # -
    R_prime: jnp.ndarray      # -
    Rc_dot: jnp.ndarray       # m/s
    w_threshold: jnp.ndarray  # m/s
    inv_V: jnp.ndarray        # 1/V, s/m (multiplications instead of divisions in the loop)


def shape_constants(p: PlantParams):
    """Normalised shape constants (a, b, S) of eq. (1) for a cone L/3 + cylinder 2L/3.

    m = a k rho pi R^2 L, -m x_g = b k rho pi R^2 L, J = S k rho pi R^2 L, with
    a = 7/9, b = (17/36) L (m), S = (11/60) R^2 + (133/405) L^2 (m^2).
    """
    a = 7.0 / 9.0
    b = (17.0 / 36.0) * p.L
    S = (11.0 / 60.0) * p.R**2 + (133.0 / 405.0) * p.L**2
    return a, b, S


def plant_matrices(p: PlantParams) -> PlantMatrices:
    """Coefficients of eq. (13) as closed forms of the physical constants.

    With C = 0.5 cx0 (1 + sigma) (Rn/R)^2, K = n C V / (k (a S - b^2)) and l = fin_arm:
      a33 = K (b l - S/L),            a34 = K L (b l^2 - S l / L) + V,
      a43 = K (b/L - a l),            a44 = K L (b l - a l^2),
      b31 = V a33,  b41 = V a43,      b32 = S C V^2/(k (aS - b^2) L),  b42 = -b C V^2/(k (aS - b^2) L),
      d3 = (S - b L) / (k (aS - b^2) rho pi R^2 L),  d4 = (a L - b) / (k (aS - b^2) rho pi R^2 L).
    (a, b, S: the shape constants of eq. 1 for a cone L/3 + cylinder 2L/3.) Pure and
    differentiable (jit / vmap / grad).

    Arguments:
      p: the plant's constants; scalar leaves, or leaves with (common, broadcastable) trailing
        batch axes.

    Returns:
      ``PlantMatrices``: A (4, 4, ...) with row 0 [0, -V, 1, 0] and row 1 [0, 0, 0, 1]; B (4, 2,
      ...) with rows 2-3 [b31, b32], [b41, b42]; Cg (4, ...) = [0, 0, g, 0]; Dp (4, ...) =
      [0, 0, d3, d4]; ``...`` the broadcast batch shape of the leaves.

    Not validated (constants outside the model's range give inf or NaN; ``rollout`` refuses them).
    """
    a, b, S = shape_constants(p)
    C = 0.5 * p.cx0 * (1.0 + p.sigma) * (p.Rn / p.R) ** 2
    den = p.k * (a * S - b**2)
    K = p.n * C * p.V / den
    lf = p.fin_arm * p.L  # fin moment arm, m
    a33 = K * (b * lf / p.L - S / p.L)
    a34 = K * (b * lf**2 / p.L - S * lf / p.L) + p.V
    a43 = K * (b / p.L - a * lf / p.L)
    a44 = K * (b * lf / p.L - a * lf**2 / p.L)
    b31 = p.V * a33
    b41 = p.V * a43
    b32 = S * C * p.V**2 / (den * p.L)
    b42 = -b * C * p.V**2 / (den * p.L)
    mass_scale = p.rho * jnp.pi * p.R**2 * p.L  # kg per unit normalised mass
    d3 = (S - b * p.L) / (den * mass_scale)
    d4 = (a * p.L - b) / (den * mass_scale)
    # Common (batch) shape of all constants: leaves may carry trailing batch axes.
    bshape = jnp.broadcast_shapes(*(jnp.shape(getattr(p, f)) for f in PlantParams._fields))
    dtype = jnp.result_type(a33)
    zero = jnp.zeros(bshape, dtype)
    one = jnp.ones(bshape, dtype)
    V = p.V * one
    A = jnp.stack(
        [
            jnp.stack([zero, -V, one, zero]),
            jnp.stack([zero, zero, zero, one]),
            jnp.stack([zero, zero, a33 * one, a34 * one]),
            jnp.stack([zero, zero, a43 * one, a44 * one]),
        ]
    )
    B = jnp.stack(
        [
            jnp.stack([zero, zero]),
            jnp.stack([zero, zero]),
            jnp.stack([b31 * one, b32 * one]),
            jnp.stack([b41 * one, b42 * one]),
        ]
    )
    Cg = jnp.stack([zero, zero, p.g * one, zero])
    Dp = jnp.stack([zero, zero, d3 * one, d4 * one])
    return PlantMatrices(A=A, B=B, Cg=Cg, Dp=Dp)


def cavity_geometry(p: PlantParams) -> CavityGeometry:
    """Cavity radius at the transom and its rate (eqs. 11-12, exponent of kappa_2 per notes).

    kappa_1 = (L/Rn) (1.92/sigma - 3)^-1 - 1,
    kappa_2 = [1 - (1 - 4.5 sigma/(1 + sigma)) kappa_1^(40/17)]^(1/2),
    R_c = Rn (cx0 (1 + sigma)/sigma)^(1/2) kappa_2,
    dR_c/dt = -(20/17) (cx0 (1+sigma)/sigma)^(1/2) V (1 - 4.5 sigma/(1+sigma)) kappa_1^(23/17)
              / (kappa_2 (1.92/sigma - 3)).

    Arguments:
      p: the plant's constants (leaves may carry batch axes; every output then has them).

    Returns:
      ``CavityGeometry``: Rc (m), Rc_dot (m/s, negative), R_prime = (Rc - R)/R (-) and the
      immersion threshold w_threshold = V (Rc - R)/L (m/s).

    Not validated: outside the model's range (sigma >= 0.64, kappa_1 <= 0, ...) the result is
    NaN (``rollout`` refuses such constants with a ``ValueError``).
    """
    beta = 1.92 / p.sigma - 3.0
    kappa1 = (p.L / p.Rn) / beta - 1.0
    c1 = 1.0 - 4.5 * p.sigma / (1.0 + p.sigma)
    kappa2 = jnp.sqrt(1.0 - c1 * kappa1 ** (40.0 / 17.0))
    root = jnp.sqrt(p.cx0 * (1.0 + p.sigma) / p.sigma)
    Rc = p.Rn * root * kappa2
    Rc_dot = -(20.0 / 17.0) * root * p.V * c1 * kappa1 ** (23.0 / 17.0) / (kappa2 * beta)
    R_prime = (Rc - p.R) / p.R
    w_threshold = p.V * (Rc - p.R) / p.L
    return CavityGeometry(Rc=Rc, Rc_dot=Rc_dot, R_prime=R_prime, w_threshold=w_threshold)


def planing_constants(p: PlantParams) -> PlaningConstants:
    cav = cavity_geometry(p)
    return PlaningConstants(
        q_ref=p.rho * jnp.pi * p.R**2 * p.V**2,
        V=jnp.asarray(p.V),
        L_over_R=jnp.asarray(p.L / p.R),
        R_prime=cav.R_prime,
        Rc_dot=cav.Rc_dot,
        w_threshold=cav.w_threshold,
        inv_V=1.0 / jnp.asarray(p.V),
    )


def planing_force_from(w, c: PlaningConstants):
    """F_p (N) for vertical speed w (m/s) from precomputed constants; see ``planing_force``."""
    aw = jnp.abs(w)
    immersed = aw > c.w_threshold
    h = jnp.where(immersed, c.L_over_R * aw * c.inv_V - c.R_prime, 0.0)  # immersion depth h', -
    alpha = (w - jnp.where(w > 0, c.Rc_dot, -c.Rc_dot)) * c.inv_V  # alpha', rad
    # [1 - (R'/(R'+h'))^2] (1+h')/(1+2h') = h' (2R'+h') (1+h') / ((R'+h')^2 (1+2h')): one division
    # (fewer expensive operations lets XLA fuse the closed-loop step into fewer kernels).
    Rh = c.R_prime + h
    return -c.q_ref * alpha * (h * (c.R_prime + Rh) * (1.0 + h)) / (Rh * Rh * (1.0 + 2.0 * h))


def planing_force(w, p: PlantParams = PlantParams()):
    """Planing force F_p in newtons for vertical speed ``w`` (m/s), eqs. (9)-(10).

    h' = 0 for |w| <= V (R_c - R)/L (no contact), else (L/R)|w/V| - R';
    alpha' = (w - dR_c/dt)/V for w > 0 and (w + dR_c/dt)/V for w <= 0;
    F_p = -rho pi R^2 V^2 [1 - (R'/(R' + h'))^2] (1 + h')/(1 + 2 h') alpha'.
    F_p is zero inside the threshold, continuous at it, and odd in w.

    Arguments:
      w: vertical speed, m/s: a scalar or an array (broadcast against the leaves of ``p``).
      p: the plant's constants (default the nominal ``PlantParams()``).

    Returns:
      F_p, N, of the broadcast shape of ``w`` and the leaves of ``p``. Pure and differentiable.

    Examples:
      >>> import scvjax
      >>> round(float(scvjax.cavity_geometry(scvjax.PlantParams()).w_threshold), 3)   # m/s
      1.641
      >>> bool(scvjax.planing_force(1.0) == 0), round(float(scvjax.planing_force(2.0)))   # N: none below it
      (True, -920)
    """
    return planing_force_from(w, planing_constants(p))


def rhs(m: PlantMatrices, x, u, F):
    """A x + B u + C_g + D_p F of eq. (13), written on the fixed sparsity of eq. (13).

    A = [[0, a12, a13, 0], [0, 0, 0, a24], [0, 0, a33, a34], [0, 0, a43, a44]] (a12 = -V,
    a13 = a24 = 1), B has rows 2-3 only, C_g = [0, 0, g, 0], D_p = [0, 0, d3, d4]
    (``plant_matrices``). The structural zeros are skipped (exactly the dense product for a
    finite x); trailing batch axes allowed. ``tests/test_plant.py`` checks it against
    ``la.mv``.
    """
    A, B = m.A, m.B
    th, w, q = x[1], x[2], x[3]  # dx/dt does not depend on z
    dz = A[0, 1] * th + A[0, 2] * w
    dth = A[1, 3] * q
    dw = ((A[2, 2] * w + A[2, 3] * q) + (B[2, 0] * u[0] + B[2, 1] * u[1]) + m.Cg[2]) + m.Dp[2] * F
    dq = ((A[3, 2] * w + A[3, 3] * q) + (B[3, 0] * u[0] + B[3, 1] * u[1])) + m.Dp[3] * F
    return jnp.stack([dz, dth, dw, dq])


def dynamics(t, x, u, p: PlantParams = PlantParams()):
    """dx/dt of the nominal plant with planing and no disturbance, eq. (13). Shapes (4,),(2,)->(4,).

    Trailing batch axes are allowed everywhere (x (4, ...), u (2, ...), PlantParams leaves (...)).

    Arguments:
      t: time, s (unused: the plant is time-invariant; kept for an ODE solver's signature).
      x: state (4, ...) [z m, theta rad, w m/s, q rad/s].
      u: input (2, ...) [delta_f, delta_c], rad.
      p: the plant's constants (default the nominal ``PlantParams()``).

    Returns:
      dx/dt = A x + B u + C_g + D_p F_p(w), (4, ...) in [m/s, rad/s, m/s^2, rad/s^2].
    """
    del t  # time-invariant
    m = plant_matrices(p)
    return la.mv(m.A, x) + la.mv(m.B, u) + m.Cg + m.Dp * planing_force(x[2], p)


def _first(bad, batched: bool):
    """(index of the first bad sample, its ' (sample i)' suffix or '' for one sample)."""
    i = int(np.argmax(bad))
    return i, v.first_bad(~np.asarray(bad)) if batched else ""


def validate_plant_params(p: PlantParams, name: str = "plant", *, batched: bool = False) -> None:
    """Raise ValueError for non-physical constants (before compilation).

    ``batched``: a field may also be a 1-D array (one value per sample); the message then
    names the first offending sample.
    """
    if not isinstance(p, PlantParams):
        raise ValueError(f"{name}: expected PlantParams, got {type(p).__name__}")
    for field in PlantParams._fields:
        val = getattr(p, field)
        if np.ndim(val) != 0 and not (batched and np.ndim(val) == 1):
            what = "a scalar or a 1-D array (one value per sample)" if batched else "a scalar"
            raise ValueError(f"{name}.{field}: expected {what}, got shape {np.shape(val)}")
        v.check_finite(f"{name}.{field}", val)
    for field in ("V", "sigma", "cx0", "Rn", "R", "L", "n", "k", "rho"):
        v.check_positive(f"{name}.{field}", getattr(p, field))
    v.check_nonnegative(f"{name}.g", p.g)
    v.check_interval(f"{name}.fin_arm", p.fin_arm, 0.0, 1.0, closed="(]")
    if all(v.is_concrete(getattr(p, f)) for f in PlantParams._fields):
        q = PlantParams(*(np.asarray(getattr(p, f), float) for f in PlantParams._fields))
        n = max([1] + [a.shape[0] for a in q if a.ndim == 1])
        q = PlantParams(*(np.broadcast_to(a, (n,)) for a in q))  # element-wise checks, one row per sample
        beta = 1.92 / q.sigma - 3.0
        if np.any(beta <= 0):
            i, at = _first(beta <= 0, batched and n > 1)
            raise ValueError(f"{name}.sigma: 1.92/sigma - 3 must be > 0 (sigma < 0.64), got sigma={q.sigma[i]}{at}")
        kappa1 = (q.L / q.Rn) / beta - 1.0
        c1 = 1.0 - 4.5 * q.sigma / (1.0 + q.sigma)
        with np.errstate(invalid="ignore"):
            bad = (kappa1 <= 0) | ~(1.0 - c1 * np.abs(kappa1) ** (40.0 / 17.0) > 0)
        if np.any(bad):
            i, at = _first(bad, batched and n > 1)
            raise ValueError(
                f"{name}: cavity model (eqs. 11-12) undefined for L/Rn={q.L[i] / q.Rn[i]:.4g}, sigma={q.sigma[i]}: "
                f"need kappa_1 > 0 and kappa_2^2 > 0{at}"
            )
        with jax.ensure_compile_time_eval():  # concrete values: evaluate now, even under a user's jit
            Rc = np.asarray(cavity_geometry(q).Rc, float)
        if np.any(Rc <= q.R):
            i, at = _first(Rc <= q.R, batched and n > 1)
            raise ValueError(
                f"{name}: cavity radius R_c={Rc[i]:.6g} m must exceed body radius R={q.R[i]} m "
                f"(eq. 10 needs R' = (R_c - R)/R > 0){at}"
            )

"""RBF adaptive sliding-mode controller (paper eqs. 17-37) and its fixed-gain baseline.

Per control sample, with e = x - x_d (eq. 17):

    s = G e - G A_d  int_0^t e dt                                       (eq. 19)
    gamma_hat = w^T phi(v)        (RBF, eqs. 28-29)  or a fixed gamma  (baseline, Fig. 11)
    u = M1_hat^T x + M2_hat u_d - (GB)^-1 ||G|| gamma_hat sgn(s)/||sgn(s)||   (eq. 23)
    dM1_hat^T/dt = -Gamma B_d^T G^T s x^T,  dM2_hat/dt = -Gamma B_d^T G^T s u_d^T   (eq. 35)
    dw/dt = xi ||s|| phi(v)                                             (eq. 37)
    centres and widths: eq. (30), see ``scvjax.control.rbf``.

Readings of the paper (``docs/paper_notes.md``), each also in ``docs/model.md``:
  * eq. (16) cannot hold (B_d has rank 1, so Gamma = M_2 Q cannot be SPD); Gamma is a 2x2
    SPD adaptation gain used in place of Q^T in eq. (35) (point 1);
  * M1_hat, M2_hat start at their nominal values (GB)^-1 G (A_d - A), (GB)^-1 G B_d, from
    the controller's own (nominal) model ``params.model``;
  * the switching term uses ||G|| gamma (the stability proof's form; eq. 22 is
    non-conforming) with the spectral norm of G (point 2);
  * the adaptive laws and the integral of e are advanced with explicit Euler at the control
    period dt (a digital controller).

Options (``SMCConfig``, static) beyond the paper, all off in the ``paper`` preset:
  * ``integral=False`` drops the integral term of eq. (19) (point 4 of the notes);
  * ``switching``: 'sign' (the paper's sgn(s)/||sgn(s)||); 'sat' or 'tanh', smooth
    surrogates with boundary-layer width ``boundary_layer``: psi = sat(s/Phi) or
    tanh(s/Phi) element-wise, normalised by max(1, ||psi||) so that they equal the exact law
    (1/sqrt(2), 1/sqrt(2)) outside the layer in both channels and are Lipschitz inside it;
  * ``feedforward=True`` adds -(GB)^-1 G (C_g + D_p F_p(w)) from the nominal model: the
    gravity and planing terms the reference model (15) omits (point 3);
  * ``rbf_input``: 'state' (the paper) or 'error' (e); scaled element-wise by
    ``input_scale`` either way (point 6);
  * actuator saturation |u_i| <= u_max_i and rate limit |du_i/dt| <= rate_max_i (inf: none);
  * ``use_rbf=False``: the fixed-gain baseline with gamma = ``fixed_gamma``;
  * ``adaptation='gb'`` uses (G B)^T s instead of B_d^T G^T s in eq. (35): the regressor
    that makes the Lyapunov cross term s^T G B M1_tilde^T x cancel when eq. (16) fails
    (with eq. 16, Q^T B_d^T = Gamma B^T, so the two coincide only where the paper's
    matching holds);
  * ``adapt_M=False`` freezes M1_hat, M2_hat at their nominal values;
    ``adapt_rbf_shape=False`` freezes the centres and widths (eq. 30 off).

Robust adaptive laws (``SMCConfig``, static; values in ``SMCParams``), each
off by default and in every preset but the ``recommended_<law>`` ones (``docs/model.md``,
"Robust adaptive laws"). With theta any adapted quantity (M1_hat^T, M2_hat, w, c_i,
sigma_i) and theta0 its starting value:
  * ``leakage='sigma'``: d theta/dt = (law) - leak (theta - theta0) (sigma-modification,
    Ioannou & Kokotovic 1983); ``leakage='e'``: - leak ||s|| (theta - theta0)
    (e-modification, Narendra & Annaswamy 1987);
  * ``dead_zone=True``: every s of eqs. (30), (35), (37) replaced by
    s_D = s max(0, 1 - d0/||s||), d0 = ``dead_zone_width`` (||s_D|| = max(||s|| - d0, 0));
  * ``projection=True``: after each Euler step w is clipped to [0, ``w_max``] and
    [M1_hat^T  M2_hat] (2 x 6) is projected onto the Frobenius ball of radius ``m_radius``
    about its nominal value (Ioannou & Sun 1996, ch. 8);
  * ``freeze_on_saturation=True``: no adaptation at a sample where any |u_raw_i| >
    ``adapt_limit_i`` (conditional integration of the adaptive law).
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from scvjax import _linalg as la
from scvjax import validation as v
from scvjax.control import rbf
from scvjax.model.plant import PlantParams, plant_matrices, planing_constants, planing_force_from, validate_plant_params

SWITCHING = ("sign", "sat", "tanh")
RBF_INPUTS = ("state", "error")
GAIN_NORMS = ("spectral", "frobenius")
ADAPTATION = ("paper", "gb")
LEAKAGE = ("none", "sigma", "e")
# The robust adaptive laws' static options and traced parameters (appended to the paper's; absent
# from older gains files, which load with these defaults: ``scvjax.control.gains_io``).
ROBUST_OPTIONS = ("leakage", "dead_zone", "projection", "freeze_on_saturation")
ROBUST_FIELDS = ("leak", "dead_zone_width", "w_max", "m_radius", "adapt_limit")


@dataclasses.dataclass(frozen=True)
class SMCConfig:
    """Static structure of the controller (not a pytree node: changing it recompiles).

    The sliding-mode family ('smc') of ``scvjax.control.control_law``: the ``config`` of
    ``rollout`` paired with ``SMCParams``. Every option is described in the module docstring
    (``scvjax.control.smc``); all at their defaults is the paper's controller (the ``paper`` preset).
    Implements the control-law interface (``shapes``, ``validate``, ``prepare``, ``init``,
    ``step``, ``record``, ``for_training``: ``scvjax.control.control_law``). Raises ``ValueError``
    (naming the field) for a non-bool flag or an unknown option.
    """

    integral: bool = True          # integral term of the sliding surface, eq. (19)
    switching: str = "sign"        # 'sign' (eq. 23), 'sat' or 'tanh' (boundary layer)
    feedforward: bool = False      # cancel nominal C_g + D_p F_p (not in the paper)
    rbf_input: str = "state"       # 'state' (paper, Fig. 3) or 'error'
    use_rbf: bool = True           # False: fixed-gain SMC baseline (Fig. 11)
    adapt_M: bool = True           # eq. (35) on/off
    adapt_rbf_shape: bool = True   # eq. (30) on/off
    gain_norm: str = "spectral"    # norm of G in ||G|| gamma
    adaptation: str = "paper"      # regressor of eq. (35): 'paper' B_d^T G^T s, 'gb' (G B)^T s
    # Robust adaptive laws (not in the paper; all off = the paper's laws, bit for bit):
    leakage: str = "none"          # 'none', 'sigma' (rate params.leak) or 'e' (rate params.leak ||s||)
    dead_zone: bool = False        # adapt on s_D (width params.dead_zone_width)
    projection: bool = False       # w in [0, params.w_max], [M1T M2] within params.m_radius of nominal
    freeze_on_saturation: bool = False  # no adaptation while any |u_raw_i| > params.adapt_limit_i

    def __post_init__(self):
        for f in ("integral", "feedforward", "use_rbf", "adapt_M", "adapt_rbf_shape", "dead_zone", "projection",
                  "freeze_on_saturation"):
            if not isinstance(getattr(self, f), bool):
                raise ValueError(f"SMCConfig.{f}: must be a bool, got {getattr(self, f)!r}")
        v.check_option("SMCConfig.switching", self.switching, SWITCHING)
        v.check_option("SMCConfig.rbf_input", self.rbf_input, RBF_INPUTS)
        v.check_option("SMCConfig.gain_norm", self.gain_norm, GAIN_NORMS)
        v.check_option("SMCConfig.adaptation", self.adaptation, ADAPTATION)
        v.check_option("SMCConfig.leakage", self.leakage, LEAKAGE)

    @property
    def robust(self) -> bool:
        """Whether any robust modification of the adaptive laws is on."""
        return (self.leakage != "none" or self.dead_zone or self.projection or self.freeze_on_saturation)

    # -- the control-law interface (scvjax.control.control_law): the sliding-mode family --
    family = "smc"

    def shapes(self, params: "SMCParams") -> dict:
        """Shapes of one sample's tunable quantities (``SHAPES`` with N = the number of centres)."""
        N = int(np.shape(params.centres)[-1]) if np.ndim(params.centres) >= 2 else 0
        return {f: tuple(N if d == "N" else d for d in shp) for f, shp in SHAPES.items()}

    def validate(self, params: "SMCParams", name: str = "controller", *, batched: bool = False) -> None:
        validate_controller_params(params, self, name, batched=batched)

    def prepare(self, params: "SMCParams", reference, dt) -> "ControllerConstants":
        del dt
        return constants(params, self, reference.A_d, reference.B_d)

    def init(self, params: "SMCParams", consts: "ControllerConstants", reference, u0=None) -> "ControllerState":
        del consts
        return init(params, self, reference.A_d, reference.B_d, u0=u0)

    def step(self, state, x, x_d, u_d, params, consts, dt):
        return step(state, None, x, x_d, u_d, params, self, consts, dt)

    def record(self, state: "ControllerState", out: "ControlOutput") -> "SMCRecord":
        return SMCRecord(s=out.s, gamma_hat=out.gamma_hat, M1_hat=la.transpose(state.M1T), M2_hat=state.M2,
                         weights=state.rbf.weights, centres=state.rbf.centres, widths=state.rbf.widths)

    def for_training(self, surrogate: str) -> "SMCConfig":
        """The structure trained with the smooth switching surrogate ``surrogate`` ('tanh' / 'sat')."""
        return dataclasses.replace(self, switching=surrogate)


# The one shape table of the tunable quantities (one sample; N = number of RBF centres). Read by
# validation, the batch layout (``scvjax.sim.layout``) and the gains files (``scvjax.control.gains_io``).
SHAPES = dict(G=(2, 4), Gamma=(2, 2), xi=(), centres=(4, "N"), widths=("N",), eta=(), alpha=(), w0=("N",),
              boundary_layer=(), fixed_gamma=(), input_scale=(4,), u_max=(2,), rate_max=(2,),
              leak=(), dead_zone_width=(), w_max=(), m_radius=(), adapt_limit=(2,))
GB_COND_MAX = 1.0e6  # bound on cond(G B): validation here, and the range of tuning.parameterization
_INF2 = np.full(2, np.inf)  # default adapt_limit (a NumPy leaf: no JAX computation at import)
_INF2.flags.writeable = False  # shared by every default construction


class SMCParams(NamedTuple):
    """Tunable quantities (traced leaves: differentiable, never static).

    The ``controller`` of ``rollout`` for an ``SMCConfig``; e.g. ``get_preset('recommended').params``
    or a gains file (``load_gains``). N is the number of RBF centres (9 in the paper's 4-9-1
    network). A rollout validates them (``ValueError`` naming the field: shapes, finiteness, Gamma
    SPD, xi, widths, boundary_layer, input_scale > 0, eta, fixed_gamma >= 0, alpha in [0, 1), and
    G B invertible with cond(G B) <= 1e6). In ``rollout_batch`` each leaf may carry a leading sample
    axis. The last five fields are read only when their robust-law option of ``SMCConfig`` is on.
    """

    G: jnp.ndarray              # (2, 4) sliding matrix, [1/m... mixed]: s in units of G e
    Gamma: jnp.ndarray          # (2, 2) SPD adaptation gain of eq. (35)
    xi: jnp.ndarray             # () weight adaptation gain of eq. (37), > 0
    centres: jnp.ndarray        # (4, N) initial RBF centres, units of the scaled input
    widths: jnp.ndarray         # (N,) initial RBF widths, > 0
    eta: jnp.ndarray            # () learning rate of eq. (30), 1/s, >= 0
    alpha: jnp.ndarray          # () momentum factor of eq. (30), in [0, 1)
    w0: jnp.ndarray             # (N,) initial RBF weights
    boundary_layer: jnp.ndarray  # () Phi of 'sat'/'tanh', units of s, > 0
    fixed_gamma: jnp.ndarray    # () gamma of the fixed-gain baseline, >= 0
    input_scale: jnp.ndarray    # (4,) element-wise scaling of the RBF input, > 0
    u_max: jnp.ndarray          # (2,) actuator saturation, rad (inf: none)
    rate_max: jnp.ndarray       # (2,) actuator rate limit, rad/s (inf: none)
    model: PlantParams          # the controller's nominal model of the plant
    # Robust adaptive laws (read only when their SMCConfig option is on); defaults so that
    # the 14-field constructions of the paper's quantities keep working:
    leak: jnp.ndarray = 0.0             # () leakage rate, >= 0: 1/s ('sigma'), 1/(s [s]) ('e')
    dead_zone_width: jnp.ndarray = 0.0  # () d0 of the dead zone, units of s, >= 0
    w_max: jnp.ndarray = math.inf       # () upper bound of every RBF weight, units of gamma, > 0 (inf: none)
    m_radius: jnp.ndarray = math.inf    # () radius of the ball of [M1T M2] about nominal, Frobenius, > 0 (inf)
    adapt_limit: jnp.ndarray = _INF2    # (2,) |u_raw| beyond which adaptation freezes, rad, > 0 (inf: never)


class ControllerState(NamedTuple):
    """The sliding-mode controller's internal state between control samples (``scvjax.control.smc``).

    Starts at e_int = 0, the nominal M1_hat^T, M2_hat (eq. 21) and the RBF network of ``SMCParams``
    (w0, centres, widths); advanced by eqs. (35), (37), (30) with explicit Euler at the control
    period. Shapes for one sample; the loop adds trailing batch axes.
    """

    e_int: jnp.ndarray   # (4,) int_0^t e dt, [m s, rad s, m, rad]
    M1T: jnp.ndarray     # (2, 4) M1_hat^T
    M2: jnp.ndarray      # (2, 2) M2_hat
    rbf: rbf.RBFState    # weights, centres, widths (+ previous values for momentum)
    u_prev: jnp.ndarray  # (2,) last applied input, rad (rate limiter)


class ControlOutput(NamedTuple):
    """What the sliding-mode controller computes at one control sample (shapes of one sample).

    A recorded rollout keeps ``u`` (as ``Trajectory.u``), ``u_raw`` (``Trajectory.u_cmd``) and,
    in ``Trajectory.controller`` (an ``SMCRecord``), s and gamma_hat.
    """

    u: jnp.ndarray          # (2,) output after the controller's own saturation/rate limit, rad
    u_raw: jnp.ndarray      # (2,) the command before them (eq. 23), rad
    s: jnp.ndarray          # (2,) sliding variable
    gamma_hat: jnp.ndarray  # () switching gain gamma (RBF estimate or fixed)
    e: jnp.ndarray          # (4,) tracking error x - x_d


class SMCRecord(NamedTuple):
    """The sliding-mode controller's recorded internals (time-major, T samples at t[:-1])."""

    s: jnp.ndarray          # (T, 2) sliding variable
    gamma_hat: jnp.ndarray  # (T,) switching gain
    M1_hat: jnp.ndarray     # (T, 4, 2)
    M2_hat: jnp.ndarray     # (T, 2, 2)
    weights: jnp.ndarray    # (T, N)
    centres: jnp.ndarray    # (T, 4, N)
    widths: jnp.ndarray     # (T, N)


class ControllerConstants(NamedTuple):
    """Quantities that depend only on the (traced) parameters: computed once per rollout."""

    GB_inv: jnp.ndarray     # (2, 2) (G B)^-1 of the nominal model
    G_norm: jnp.ndarray     # () ||G||
    GAd: jnp.ndarray        # (2, 4) G A_d
    adapt_T: jnp.ndarray    # (2, 2) B_d^T G^T ('paper') or (G B)^T ('gb'): eq. (35) uses adapt_T s
    ff_gain: jnp.ndarray    # (2, 4) -(GB)^-1 G, multiplies C_g + D_p F_p
    Cg: jnp.ndarray         # (4,)
    Dp: jnp.ndarray         # (4,)
    planing: object         # PlaningConstants of the nominal model
    M1T0: object = None     # (2, 4) nominal M1_hat^T (the prior of leakage / centre of projection), else None
    M20: object = None      # (2, 2) nominal M2_hat, likewise


def gain_norm(G, kind: str = "spectral"):
    """||G||: spectral norm (largest singular value, closed form for 2 rows) or Frobenius."""
    if kind == "frobenius":
        return jnp.sqrt(la.lsum(la.sumsq(G)))
    P = la.mm(G, la.transpose(G))
    trace = P[0, 0] + P[1, 1]
    det = P[0, 0] * P[1, 1] - P[0, 1] * P[1, 0]
    disc = jnp.maximum((0.5 * trace) ** 2 - det, 0.0)
    return jnp.sqrt(0.5 * trace + jnp.sqrt(disc))


def constants(params: SMCParams, config: SMCConfig, A_d, B_d) -> ControllerConstants:
    """The quantities of ``ControllerConstants`` (once per rollout)."""
    m = plant_matrices(params.model)
    GB = la.mm(params.G, m.B)
    GB_inv = la.inv2(GB)
    priors = {}
    if config.adapt_M and (config.leakage != "none" or config.projection):
        priors["M1T0"], priors["M20"] = nominal_M(params, A_d, B_d)  # exactly init's starting values
    return ControllerConstants(
        GB_inv=GB_inv,
        G_norm=gain_norm(params.G, config.gain_norm),
        GAd=la.mm(params.G, A_d),
        adapt_T=la.transpose(la.mm(params.G, B_d)) if config.adaptation == "paper" else la.transpose(GB),
        ff_gain=-la.mm(GB_inv, params.G),
        Cg=m.Cg,
        Dp=m.Dp,
        planing=planing_constants(params.model),
        **priors,
    )


def nominal_M(params: SMCParams, A_d, B_d):
    """M1^T = (GB)^-1 G (A_d - A), M2 = (GB)^-1 G B_d of the nominal model (eq. 21)."""
    m = plant_matrices(params.model)
    GB_inv = la.inv2(la.mm(params.G, m.B))
    GBG = la.mm(GB_inv, params.G)
    return la.mm(GBG, A_d - m.A), la.mm(GBG, B_d)


def init(params: SMCParams, config: SMCConfig, A_d, B_d, u0=None) -> ControllerState:
    """Initial state; ``u0`` (2,) is the last input before t = 0 (rate limiter; default 0, the trim of
    the actuators when there are any)."""
    M1T, M2 = nominal_M(params, A_d, B_d)
    dtype = M1T.dtype
    bshape = M1T.shape[2:]  # trailing batch axes, if any
    return ControllerState(
        e_int=jnp.zeros((4,) + bshape, dtype),
        M1T=M1T,
        M2=M2,
        rbf=rbf.init(jnp.asarray(params.w0, dtype), jnp.asarray(params.centres, dtype),
                     jnp.asarray(params.widths, dtype)),
        u_prev=jnp.zeros((2,) + bshape, dtype) + (0.0 if u0 is None else jnp.asarray(u0, dtype)),
    )


def switching_direction(s, config: SMCConfig, boundary_layer):
    """sgn(s)/||sgn(s)|| (exact, 0 at s = 0) or its boundary-layer surrogate."""
    if config.switching == "sign":
        sg = jnp.sign(s)
        n2 = la.sumsq(sg)
        return sg / jnp.sqrt(jnp.where(n2 > 0, n2, 1.0))
    r = s / boundary_layer
    psi = jnp.clip(r, -1.0, 1.0) if config.switching == "sat" else jnp.tanh(r)
    return psi / jnp.sqrt(jnp.maximum(1.0, la.sumsq(psi)))


def safe_norm(s):
    """||s|| over the leading axis, with a zero (not NaN) gradient at s = 0, where d||s||/ds is undefined."""
    s_sq = la.sumsq(s)
    return jnp.where(s_sq > 0, jnp.sqrt(jnp.where(s_sq > 0, s_sq, 1.0)), 0.0)


def dead_zone(s, s_norm, width):
    """(s_D, ||s_D||) of the continuous dead zone: s_D = s max(0, 1 - d0/||s||), d0 = ``width``.

    ||s_D|| = max(||s|| - d0, 0): s_D is zero inside the band ||s|| <= d0, continuous at its edge,
    and s itself for d0 = 0. Both branches are evaluated safely, so the gradient is finite
    everywhere (zero inside the band and at s = 0; -s/||s|| with respect to d0 outside it).
    """
    active = s_norm > width
    factor = jnp.where(active, 1.0 - width / jnp.where(active, s_norm, 1.0), 0.0)
    return s * factor, jnp.where(active, s_norm - width, 0.0)


def project_ball(M1T, M2, M1T0, M20, radius):
    """The Euclidean projection of [M1T M2] (2 x 6) onto the Frobenius ball of ``radius`` about
    [M1T0 M20]: the deviation scaled by min(1, radius / ||deviation||_F) (radius = inf: identity)."""
    d1, d2 = M1T - M1T0, M2 - M20
    n_sq = la.lsum(la.sumsq(d1)) + la.lsum(la.sumsq(d2))
    out = n_sq > radius * radius
    scale = jnp.where(out, radius / jnp.sqrt(jnp.where(out, n_sq, 1.0)), 1.0)
    return M1T0 + scale * d1, M20 + scale * d2


def robust_adaptation(state: ControllerState, s, x, u_d, u_raw, rin, phi, params: SMCParams,
                      config: SMCConfig, consts: ControllerConstants, dt):
    """Eqs. (35), (37) and (30) with the robust modifications that ``config`` selects (Euler at dt).

    In order: the dead zone replaces s by s_D (and ||s|| by ||s_D||) in every law, the e-
    modification's ||s|| included; the leakage term -k (theta - theta0), k = leak ('sigma') or
    leak ||s_D|| ('e'), is added to every law, theta0 the starting value (M: nominal_M, kept in
    ``consts``; w, c, sigma: params.w0, params.centres, params.widths); after the Euler step the
    projection clips w to [0, w_max] and pulls [M1T M2] into its ball; a sample where any
    |u_raw_i| > adapt_limit_i keeps every adaptive quantity (M1T, M2 and the whole RBF state,
    its momentum included) as it was. Returns (M1T, M2, RBFState).
    """
    s_norm = safe_norm(s) if (config.use_rbf or config.dead_zone or config.leakage == "e") else None
    if config.dead_zone:
        s, s_norm = dead_zone(s, s_norm, params.dead_zone_width)
    if config.leakage == "none":
        k = None
    else:
        k = params.leak if config.leakage == "sigma" else params.leak * s_norm
    if config.adapt_M:
        g = la.mv(params.Gamma, la.mv(consts.adapt_T, s))
        dM1 = -la.outer(g, x)                                 # eq. (35)
        dM2 = -la.outer(g, u_d)
        if k is not None:
            dM1 = dM1 - k * (state.M1T - consts.M1T0)
            dM2 = dM2 - k * (state.M2 - consts.M20)
        M1T = state.M1T + dt * dM1
        M2 = state.M2 + dt * dM2
        if config.projection:
            M1T, M2 = project_ball(M1T, M2, consts.M1T0, consts.M20, params.m_radius)
    else:
        M1T, M2 = state.M1T, state.M2
    if config.use_rbf:
        dtype = state.rbf.weights.dtype
        prior = None if k is None else rbf.init(jnp.asarray(params.w0, dtype), jnp.asarray(params.centres, dtype),
                                                jnp.asarray(params.widths, dtype))
        new_rbf = rbf.update(state.rbf, rin, phi, s_norm, params.xi, params.eta, params.alpha, dt,
                             adapt_shape=config.adapt_rbf_shape, leak=k, prior=prior,
                             w_max=params.w_max if config.projection else None)
    else:
        new_rbf = state.rbf
    if config.freeze_on_saturation:
        over = jnp.abs(u_raw) > params.adapt_limit
        frozen = over[0] | over[1]                              # (...) any channel beyond its limit
        keep = lambda old, new: jnp.where(frozen, old, new)
        M1T, M2 = keep(state.M1T, M1T), keep(state.M2, M2)
        new_rbf = jax.tree_util.tree_map(keep, state.rbf, new_rbf)
    return M1T, M2, new_rbf


def step(state: ControllerState, t, x, x_d, u_d, params: SMCParams, config: SMCConfig,
         consts: ControllerConstants, dt):
    """One control sample: returns (next state, output). Pure; dt in s.

    Shapes as in the class definitions, each optionally followed by the same trailing batch
    axes (x (4, ...), params.G (2, 4, ...), ...; see ``scvjax._linalg``).
    """
    del t
    e = x - x_d
    s = la.mv(params.G, e)
    if config.integral:
        s = s - la.mv(consts.GAd, state.e_int)

    if config.use_rbf:
        rin = (x if config.rbf_input == "state" else e) * params.input_scale
        gamma_hat, phi = rbf.output(state.rbf, rin)
    else:
        rin = phi = None
        gamma_hat = jnp.asarray(params.fixed_gamma, x.dtype)

    direction = switching_direction(s, config, params.boundary_layer)
    u = la.mv(state.M1T, x) + la.mv(state.M2, u_d) - la.mv(consts.GB_inv, consts.G_norm * gamma_hat * direction)
    if config.feedforward:
        F_nom = planing_force_from(x[2], consts.planing)
        u = u + la.mv(consts.ff_gain, consts.Cg + consts.Dp * F_nom)
    u_raw = u
    u = jnp.clip(u, -params.u_max, params.u_max)
    u = jnp.clip(u, state.u_prev - params.rate_max * dt, state.u_prev + params.rate_max * dt)

    # Adaptive laws, explicit Euler at the control period.
    e_int = state.e_int + dt * e
    if config.robust:
        M1T, M2, new_rbf = robust_adaptation(state, s, x, u_d, u_raw, rin, phi, params, config, consts, dt)
        new_state = ControllerState(e_int=e_int, M1T=M1T, M2=M2, rbf=new_rbf, u_prev=u)
        return new_state, ControlOutput(u=u, u_raw=u_raw, s=s, gamma_hat=gamma_hat, e=e)
    # The paper's laws (every robust option off: this path is the one of the faithful presets).
    if config.adapt_M:
        g = la.mv(params.Gamma, la.mv(consts.adapt_T, s))       # (2,)
        M1T = state.M1T - dt * la.outer(g, x)              # eq. (35)
        M2 = state.M2 - dt * la.outer(g, u_d)
    else:
        M1T, M2 = state.M1T, state.M2
    if config.use_rbf:
        s_norm = safe_norm(s)
        new_rbf = rbf.update(state.rbf, rin, phi, s_norm, params.xi, params.eta, params.alpha, dt,
                             adapt_shape=config.adapt_rbf_shape)
    else:
        new_rbf = state.rbf
    new_state = ControllerState(e_int=e_int, M1T=M1T, M2=M2, rbf=new_rbf, u_prev=u)
    return new_state, ControlOutput(u=u, u_raw=u_raw, s=s, gamma_hat=gamma_hat, e=e)


def validate_controller_params(p: SMCParams, config: SMCConfig, name: str = "controller", *,
                               batched: bool = False) -> None:
    """Shapes, finiteness and constraints of the tunable quantities (before compilation).

    ``batched``: every field may also carry one leading sample axis (``rollout_batch``).
    """
    if not isinstance(p, SMCParams):
        raise ValueError(f"{name}: expected SMCParams, got {type(p).__name__}")
    if not isinstance(config, SMCConfig):
        raise ValueError(f"config: expected SMCConfig, got {type(config).__name__}")
    b = batched
    c_shape = np.shape(p.centres)
    nat = c_shape[1:] if (b and len(c_shape) == 3) else c_shape
    if len(nat) != 2 or nat[0] != 4 or nat[1] < 1:
        raise ValueError(f"{name}.centres: expected shape (4, N) with N >= 1{' or (B, 4, N)' if b else ''}, "
                         f"got {c_shape}")
    for f, shp in config.shapes(p).items():
        v.check_shape(f"{name}.{f}", getattr(p, f), shp, batched=b)
    for f in ("G", "Gamma", "xi", "centres", "widths", "eta", "alpha", "w0", "boundary_layer",
              "fixed_gamma", "input_scale"):
        v.check_finite(f"{name}.{f}", getattr(p, f))
    v.check_spd(f"{name}.Gamma", p.Gamma)
    v.check_positive(f"{name}.xi", p.xi)
    v.check_positive(f"{name}.widths", p.widths)
    v.check_nonnegative(f"{name}.eta", p.eta)
    v.check_interval(f"{name}.alpha", p.alpha, 0.0, 1.0, closed="[)")
    v.check_positive(f"{name}.boundary_layer", p.boundary_layer)
    v.check_nonnegative(f"{name}.fixed_gamma", p.fixed_gamma)
    v.check_positive(f"{name}.input_scale", p.input_scale)
    v.check_positive(f"{name}.u_max", p.u_max, allow_inf=True)
    v.check_positive(f"{name}.rate_max", p.rate_max, allow_inf=True)
    v.check_nonnegative(f"{name}.leak", p.leak)
    v.check_nonnegative(f"{name}.dead_zone_width", p.dead_zone_width)
    for f in ("w_max", "m_radius", "adapt_limit"):
        v.check_positive(f"{name}.{f}", getattr(p, f), allow_inf=True)
    validate_plant_params(p.model, f"{name}.model", batched=b)
    if v.is_concrete(p.G) and all(v.is_concrete(getattr(p.model, f)) for f in PlantParams._fields):
        with jax.ensure_compile_time_eval():  # concrete values: evaluate now, even under a user's jit
            Bm = np.asarray(plant_matrices(p.model).B)         # (4, 2) or (4, 2, B): batch last
        Bm = np.moveaxis(Bm, -1, 0) if Bm.ndim == 3 else Bm
        GB = np.matmul(np.asarray(p.G), Bm)                     # (2, 2) or (B, 2, 2)
        cond = np.linalg.cond(GB)
        bad = ~np.isfinite(cond) | (cond > GB_COND_MAX * (1 + 1e-6))
        if np.any(bad):
            i = int(np.argmax(np.atleast_1d(bad)))
            GBi, ci = (GB[i], np.atleast_1d(cond)[i]) if GB.ndim == 3 else (GB, cond)
            at = f" (sample {i})" if GB.ndim == 3 else ""
            raise ValueError(
                f"{name}.G: G B must be invertible (eq. 21 uses (GB)^-1); G B = {GBi.tolist()} "
                f"has condition number {ci:.3g} (> {GB_COND_MAX:.0e}){at}"
            )

SMCConfig.params_type = SMCParams  # the control-law interface (scvjax.control.control_law)

# the names before the families were several: kept as aliases of the same classes
ControllerConfig = SMCConfig
"""The former name of ``SMCConfig`` (the same class), kept so that older code works."""
ControllerParams = SMCParams
"""The former name of ``SMCParams`` (the same class), kept so that older code works."""

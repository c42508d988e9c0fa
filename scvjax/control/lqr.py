"""LQR with integral action on depth: a linear baseline for the sliding-mode controllers.

Design (once per rollout, in ``prepare``; differentiable): the controller's nominal model
``params.model`` linearised about trim. Below the immersion threshold F_p = 0, so eq. (13)
is linear and its linearisation is (A, B) itself. The error e = x - x_d of a reference
that satisfies the nominal model (``scvjax.model.reference.dive``: A_d = A, B_d = B, u_d the
nominal feedforward) obeys de/dt = A e + B (u - u_d). With the integral of the depth error
the design state is xa = [e (4), int e_z dt (1)] (units [m, rad, m/s, rad/s, m s]),

    dxa/dt = Aa xa + Ba (u - u_d),   Aa = [[A, 0], [1 0 0 0, 0]],   Ba = [B; 0].

It is discretised with a zero-order hold at the control period dt (the controller is
digital) and the DARE is solved in JAX (``scvjax.riccati``) with Q = diag(q) (5,) and
R = diag(r) (2,):

    u = u_ff - K xa,   K = dlqr(Phi, Gam, diag(q), diag(r))   (K (2, 5)),

with the nominal feedforward u_ff = u_d - B_2^-1 (C_g2 + D_p2 F_p(w_d)): the reference's u_d
plus the gravity and planing terms its model leaves out (``scvjax.model.trim.model_terms_input``;
the sliding-mode controller's ``feedforward`` option does the same).

Tunables: q and r (7 positive numbers; tuned in log space), not K. The choice: every (q, r)
gives a gain that stabilises the nominal linear model by construction, the 7 weights are
interpretable (Bryson's rule: 1/q_i is the square of the acceptable error of component i),
and the tuner can still reach the robust gains that matter through them. A gain matrix
tuned directly (10 free numbers) can leave the stabilising set; through Q and R it cannot.

Anti-windup: conditional integration. The integral is frozen while the command exceeds
``u_max`` in either channel (the actuators' amplitude limit; inf: no anti-windup), so it
does not wind up while the servos are saturated.

Notation and layout as in ``scvjax.control.smc``: each array may be followed by the same
trailing batch axes (``scvjax._linalg``).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from scvjax import _linalg as la
from scvjax import validation as v
from scvjax import riccati
from scvjax.model.plant import PlantParams, plant_matrices, validate_plant_params
from scvjax.model.trim import Feedforward, feedforward_constants, model_terms_input

# The one shape table of the tunable quantities (one sample; 'model' is a PlantParams of scalars).
SHAPES = dict(q=(5,), r=(2,), u_max=(2,))


class LQRParams(NamedTuple):
    """Traced quantities of the LQR (differentiable).

    The ``controller`` of ``rollout`` for an ``LQRConfig`` (e.g. ``get_preset('lqr').params``:
    Bryson's rule). The gain K is designed from (q, r) and ``model`` once per rollout
    (module docstring of ``scvjax.control.lqr``). Validated by a rollout (``ValueError``: shapes,
    q, r finite and > 0, u_max > 0 or inf).
    """

    q: jnp.ndarray       # (5,) diag of Q on [e_z 1/m^2, e_theta 1/rad^2, e_w s^2/m^2, e_q s^2/rad^2, int e_z 1/(m s)^2]
    r: jnp.ndarray       # (2,) diag of R on [delta_f, delta_c], 1/rad^2
    u_max: jnp.ndarray   # (2,) rad, anti-windup threshold of the command (inf: none)
    model: PlantParams   # the controller's nominal model (design model)


class LQRState(NamedTuple):
    e_int: jnp.ndarray   # () int e_z dt, m s


class LQROutput(NamedTuple):
    u: jnp.ndarray       # (2,) command, rad
    u_raw: jnp.ndarray   # (2,) the same (the LQR has no saturation of its own), rad
    e: jnp.ndarray       # (4,) tracking error x - x_d
    windup: jnp.ndarray  # () bool, the integral was frozen this sample


class LQRConstants(NamedTuple):
    K: jnp.ndarray       # (2, 5) discrete LQR gain on xa = [e, int e_z]
    ff: Feedforward      # nominal gravity / planing feedforward


class LQRRecord(NamedTuple):
    e_int: jnp.ndarray   # (T,) int e_z dt, m s
    windup: jnp.ndarray  # (T,) bool, integral frozen


def augmented(model: PlantParams):
    """(Aa (..., 5, 5), Ba (..., 5, 2)) of the nominal model, batch axes leading."""
    m = plant_matrices(model)
    A, B = m.A, m.B
    nb = A.ndim - 2
    A = jnp.moveaxis(A, tuple(range(2, 2 + nb)), tuple(range(nb))) if nb else A
    B = jnp.moveaxis(B, tuple(range(2, 2 + nb)), tuple(range(nb))) if nb else B
    batch = A.shape[:-2]
    row = jnp.broadcast_to(jnp.asarray([1.0, 0.0, 0.0, 0.0, 0.0], A.dtype), batch + (1, 5))
    Aa = jnp.concatenate([jnp.concatenate([A, jnp.zeros(batch + (4, 1), A.dtype)], axis=-1), row], axis=-2)
    Ba = jnp.concatenate([B, jnp.zeros(batch + (1, 2), B.dtype)], axis=-2)
    return Aa, Ba


def _lead(a, nat):
    """Trailing batch axes of ``a`` (natural rank ``nat``) moved to the front."""
    nb = a.ndim - nat
    return jnp.moveaxis(a, tuple(range(nat, nat + nb)), tuple(range(nb))) if nb else a


def design_gain(params: LQRParams, dt):
    """K (2, 5, ...) of the discrete design at control period dt (s): trailing batch layout."""
    Aa, Ba = augmented(params.model)
    Phi, Gam = riccati.zoh(Aa, Ba, dt)
    q, r = _lead(jnp.asarray(params.q), 1), _lead(jnp.asarray(params.r), 1)
    Q = q[..., :, None] * jnp.eye(5, dtype=q.dtype)
    R = r[..., :, None] * jnp.eye(2, dtype=r.dtype)
    K, _ = riccati.dlqr(Phi, Gam, Q, R)
    nb = K.ndim - 2
    return jnp.moveaxis(K, tuple(range(nb)), tuple(range(2, 2 + nb))) if nb else K


@dataclasses.dataclass(frozen=True)
class LQRConfig:
    """Static structure of the LQR family (not a pytree node).

    Family 'lqr' of ``scvjax.control.control_law``, paired with ``LQRParams``: LQR with integral
    action on depth, u = u_ff - K [e, int e_z dt]. Implements the control-law interface. Raises
    ``ValueError`` for a non-bool ``anti_windup``.
    """

    anti_windup: bool = True   # freeze int e_z while |u| > u_max

    family = "lqr"
    params_type = LQRParams

    def __post_init__(self):
        if not isinstance(self.anti_windup, bool):
            raise ValueError(f"LQRConfig.anti_windup: must be a bool, got {self.anti_windup!r}")

    # -- the control-law interface (scvjax.control.control_law) --
    def shapes(self, params: LQRParams) -> dict:
        return dict(SHAPES)

    def validate(self, p: LQRParams, name: str = "controller", *, batched: bool = False) -> None:
        if not isinstance(p, LQRParams):
            raise ValueError(f"{name}: expected LQRParams for LQRConfig, got {type(p).__name__}")
        for f, shp in SHAPES.items():
            v.check_shape(f"{name}.{f}", getattr(p, f), shp, batched=batched)
        v.check_finite(f"{name}.q", p.q)
        v.check_finite(f"{name}.r", p.r)
        v.check_positive(f"{name}.q", p.q)
        v.check_positive(f"{name}.r", p.r)
        v.check_positive(f"{name}.u_max", p.u_max, allow_inf=True)
        validate_plant_params(p.model, f"{name}.model", batched=batched)

    def prepare(self, params: LQRParams, reference, dt) -> LQRConstants:
        del reference
        return LQRConstants(K=design_gain(params, dt), ff=feedforward_constants(params.model))

    def init(self, params: LQRParams, consts: LQRConstants, reference=None, u0=None) -> LQRState:
        return LQRState(e_int=jnp.zeros(consts.K.shape[2:], consts.K.dtype))

    def step(self, state: LQRState, x, x_d, u_d, params: LQRParams, consts: LQRConstants, dt):
        e = x - x_d
        xa = jnp.concatenate([e, state.e_int[None]], axis=0)
        u = u_d + model_terms_input(x_d, consts.ff) - la.mv(consts.K, xa)
        windup = jnp.zeros(state.e_int.shape, bool)
        if self.anti_windup:
            windup = (jnp.abs(u[0]) > params.u_max[0]) | (jnp.abs(u[1]) > params.u_max[1])
        e_int = state.e_int + jnp.where(windup, 0.0, dt * e[0])
        return LQRState(e_int=e_int), LQROutput(u=u, u_raw=u, e=e, windup=windup)

    def record(self, state: LQRState, out: LQROutput) -> LQRRecord:
        return LQRRecord(e_int=state.e_int, windup=out.windup)

    def for_training(self, surrogate: str) -> "LQRConfig":
        return self  # no non-smooth law of its own (the actuator's clip has its own surrogate)


def default_params(model: PlantParams | None = None, dtype=None) -> LQRParams:
    """The documented start (Bryson's rule): acceptable errors 1 cm of depth, 0.02 rad of pitch,
    0.5 m/s of w, 0.5 rad/s of q, 1 cm s of integrated depth error; 0.05 rad of each deflection."""
    f = lambda a: jnp.asarray(a, dtype=dtype)
    return LQRParams(q=f(1.0 / np.square([0.01, 0.02, 0.5, 0.5, 0.01])), r=f(1.0 / np.square([0.05, 0.05])),
                     u_max=f(np.full(2, np.inf)), model=PlantParams() if model is None else model)

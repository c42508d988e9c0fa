"""Cascade PID: depth -> pitch -> pitch rate -> fins, with anti-windup. A simple baseline.

With e = x - x_d = [e_z, e_theta, e_w, e_q] (eq. 17) and the nominal kinematics of row 0 of
eq. (13), dz/dt = w - V theta, so de_z/dt = e_w - V e_theta (no differentiator is needed):

  depth loop (PID, output a pitch offset, rad, limited to +-theta_max):
      theta_c = theta_d + clip(kp_z e_z + ki_z int e_z dt + kd_z (e_w - V e_theta), +-theta_max)
  pitch loop (P, output a pitch-rate command, rad/s):
      q_c = q_d + kp_theta (theta_c - theta)
  pitch-rate loop (P, output a pitch acceleration, rad/s^2):
      a_q = kp_q (q_c - q)
  angle-of-attack loop (P on w, output a vertical acceleration, m/s^2):
      a_w = -kp_w e_w
  allocation (the "fins" step: two deflections for two accelerations, through the rows of
  w and q of the nominal B, B_2 (2, 2), invertible for every valid plant):
      u = u_ff + B_2^-1 [a_w, a_q]

u_ff = u_d - B_2^-1 (C_g2 + D_p2 F_p(w_d)) is the nominal feedforward: the reference's u_d plus
the gravity and planing terms its model leaves out (``scvjax.model.trim.model_terms_input``).
Pitch down is positive theta here: a deeper vehicle (e_z > 0) pitches up (theta_c > theta_d)
so that dz/dt = w - V theta < 0.

Anti-windup: conditional integration. int e_z is frozen while the depth loop's output is
clipped at +-theta_max or the command exceeds ``u_max`` in either channel (inf: only the
first).

Tunables: the six gains and theta_max, all > 0 (tuned in log space). Layout as in
``scvjax.control.smc`` (optional trailing batch axes).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from scvjax import _linalg as la
from scvjax import validation as v
from scvjax.model.plant import PlantParams, validate_plant_params
from scvjax.model.trim import Feedforward, feedforward_constants, model_terms_input

# The one shape table of the tunable quantities (one sample).
SHAPES = dict(kp_z=(), ki_z=(), kd_z=(), theta_max=(), kp_theta=(), kp_q=(), kp_w=(), u_max=(2,))
GAINS = ("kp_z", "ki_z", "kd_z", "theta_max", "kp_theta", "kp_q", "kp_w")


class PIDParams(NamedTuple):
    """Traced quantities of the cascade PID (differentiable).

    The ``controller`` of ``rollout`` for a ``PIDConfig`` (e.g. ``get_preset('pid').params``: loop
    separation). The loops are in the module docstring of ``scvjax.control.pid``. Validated by a
    rollout (``ValueError``: shapes, the seven gains finite and > 0, u_max > 0 or inf).
    """

    kp_z: jnp.ndarray       # () rad/m, depth -> pitch offset
    ki_z: jnp.ndarray       # () rad/(m s)
    kd_z: jnp.ndarray       # () rad s/m
    theta_max: jnp.ndarray  # () rad, limit of the depth loop's pitch offset
    kp_theta: jnp.ndarray   # () 1/s, pitch -> pitch-rate command
    kp_q: jnp.ndarray       # () 1/s, pitch rate -> pitch acceleration
    kp_w: jnp.ndarray       # () 1/s, w -> vertical acceleration
    u_max: jnp.ndarray      # (2,) rad, anti-windup threshold of the command (inf: none)
    model: PlantParams      # nominal model (V, B_2)


class PIDState(NamedTuple):
    e_int: jnp.ndarray      # () int e_z dt, m s


class PIDOutput(NamedTuple):
    u: jnp.ndarray          # (2,) command, rad
    u_raw: jnp.ndarray      # (2,) the same (no saturation of its own), rad
    e: jnp.ndarray          # (4,) tracking error
    theta_c: jnp.ndarray    # () pitch command of the depth loop, rad
    windup: jnp.ndarray     # () bool, the integral was frozen this sample


class PIDConstants(NamedTuple):
    ff: Feedforward         # B_2^-1 (allocation) and the nominal gravity / planing feedforward
    V: jnp.ndarray          # () nominal forward speed, m/s


class PIDRecord(NamedTuple):
    theta_c: jnp.ndarray    # (T,) rad
    e_int: jnp.ndarray      # (T,) m s
    windup: jnp.ndarray     # (T,) bool


@dataclasses.dataclass(frozen=True)
class PIDConfig:
    """Static structure of the cascade PID (not a pytree node).

    Family 'pid' of ``scvjax.control.control_law``, paired with ``PIDParams``: depth -> pitch ->
    pitch rate -> fins. Implements the control-law interface. Raises ``ValueError`` for a non-bool
    ``anti_windup``.
    """

    anti_windup: bool = True   # freeze int e_z while the depth loop is clipped or |u| > u_max

    family = "pid"
    params_type = PIDParams

    def __post_init__(self):
        if not isinstance(self.anti_windup, bool):
            raise ValueError(f"PIDConfig.anti_windup: must be a bool, got {self.anti_windup!r}")

    # -- the control-law interface (scvjax.control.control_law) --
    def shapes(self, params: PIDParams) -> dict:
        return dict(SHAPES)

    def validate(self, p: PIDParams, name: str = "controller", *, batched: bool = False) -> None:
        if not isinstance(p, PIDParams):
            raise ValueError(f"{name}: expected PIDParams for PIDConfig, got {type(p).__name__}")
        for f, shp in SHAPES.items():
            v.check_shape(f"{name}.{f}", getattr(p, f), shp, batched=batched)
        for f in GAINS:
            v.check_finite(f"{name}.{f}", getattr(p, f))
            v.check_positive(f"{name}.{f}", getattr(p, f))
        v.check_positive(f"{name}.u_max", p.u_max, allow_inf=True)
        validate_plant_params(p.model, f"{name}.model", batched=batched)

    def prepare(self, params: PIDParams, reference, dt) -> PIDConstants:
        del reference, dt
        ff = feedforward_constants(params.model)
        return PIDConstants(ff=ff, V=jnp.asarray(params.model.V, ff.B2_inv.dtype))

    def init(self, params: PIDParams, consts: PIDConstants, reference=None, u0=None) -> PIDState:
        return PIDState(e_int=jnp.zeros(consts.ff.B2_inv.shape[2:], consts.ff.B2_inv.dtype))

    def step(self, state: PIDState, x, x_d, u_d, p: PIDParams, consts: PIDConstants, dt):
        e = x - x_d
        v_z = p.kp_z * e[0] + p.ki_z * state.e_int + p.kd_z * (e[2] - consts.V * e[1])
        offset = jnp.clip(v_z, -p.theta_max, p.theta_max)
        theta_c = x_d[1] + offset
        q_c = x_d[3] + p.kp_theta * (theta_c - x[1])
        acc = jnp.stack([-p.kp_w * e[2], p.kp_q * (q_c - x[3])])
        u = u_d + model_terms_input(x_d, consts.ff) + la.mv(consts.ff.B2_inv, acc)
        windup = jnp.zeros(state.e_int.shape, bool)
        if self.anti_windup:
            windup = (jnp.abs(v_z) > p.theta_max) | (jnp.abs(u[0]) > p.u_max[0]) | (jnp.abs(u[1]) > p.u_max[1])
        e_int = state.e_int + jnp.where(windup, 0.0, dt * e[0])
        return PIDState(e_int=e_int), PIDOutput(u=u, u_raw=u, e=e, theta_c=theta_c, windup=windup)

    def record(self, state: PIDState, out: PIDOutput) -> PIDRecord:
        return PIDRecord(theta_c=out.theta_c, e_int=state.e_int, windup=out.windup)

    def for_training(self, surrogate: str) -> "PIDConfig":
        return self


def default_params(model: PlantParams | None = None, dtype=None) -> PIDParams:
    """The documented start, by loop separation on the nominal model (each loop several times
    slower than the one inside it), not tuned on any scenario: pitch-rate loop 20 1/s (below
    the 50 rad/s of the 20 ms servo lag), pitch loop 8 1/s, w loop 20 1/s, depth loop
    V kp_z = 1.5 rad/s (kp_z = 0.02 rad/m at V = 75 m/s), integral at ki_z / kp_z = 0.375 1/s,
    kd_z = 0.002 rad s/m, pitch offset limit theta_max = 0.1 rad."""
    f = lambda a: jnp.asarray(a, dtype=dtype)
    return PIDParams(kp_z=f(0.02), ki_z=f(0.0075), kd_z=f(0.002), theta_max=f(0.1), kp_theta=f(8.0), kp_q=f(20.0),
                     kp_w=f(20.0), u_max=f(np.full(2, np.inf)), model=PlantParams() if model is None else model)

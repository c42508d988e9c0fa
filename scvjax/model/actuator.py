"""Physical actuators: amplitude saturation, rate limit and first-order servo lag (not in the paper).

The paper gives no actuator model: its inputs u = [delta_f, delta_c] act on the plant as
commanded. A real fin or cavitator has a servo: its position delta (rad) follows the
command c with a rate limit R (rad/s) and a first-order lag tau (s), and cannot leave
|delta| <= U (rad). Per input, with the command saturated first, c = sat_U(u_cmd):

    d delta/dt = sat_R((c - delta) / tau)      (tau > 0)
    d delta/dt = R sgn(c - delta) until delta = c   (tau = 0: a pure rate limit)

The digital controller holds c constant over each control interval [t_k, t_k + dt]
(zero-order hold), so the position has a closed form there, used at every RK4 stage time
(``position``): with d0 = c - delta_k, a = |d0|, s = sgn(d0),

    a <= R tau:  delta(h) = c - d0 exp(-h / tau)                           (linear lag)
    a >  R tau:  delta(h) = delta_k + s R h                  for h <= t1 = (a - R tau)/R
                 delta(h) = c - s R tau exp(-(h - t1) / tau) for h > t1    (ramp, then lag)

This is the exact response of the servo ODE; ``tests/test_actuator.py`` checks it against
those closed forms. Since |c| <= U and delta moves monotonically towards c, |delta| <= U.
The peak rate over an interval is at its start: min(R, a / tau) (``start_rate``).

Training can replace sat_U by a smooth surrogate (``saturate`` with ``smooth=True``):
  softclip(u) = u - w softplus((u - U)/w) + w softplus((-u - U)/w),
which tends to the exact clip as the width w -> 0 (error <= w log 2) and has a gradient
everywhere (the exact clip's is zero outside the limits). Evaluation always uses the
exact clip (``SimConfig.saturation = 'exact'``, the default).

Units: delta, c, U in rad; R in rad/s; tau, h in s.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from scvjax import validation as v

# The `admissible` actuator set (docs/model.md, "Actuators"): fins and cavitators of this class
# saturate near 0.3-0.5 rad and move at 5-15 rad/s; a 20 ms lag is an 8 Hz servo bandwidth.
ADMISSIBLE_U_MAX = 0.35     # rad
ADMISSIBLE_RATE_MAX = 10.0  # rad/s
ADMISSIBLE_TAU = 0.02       # s


class Actuator(NamedTuple):
    """Servo of each input (traced leaves: changing them does not recompile).

    The servo model of the module docstring: the command saturated at ``u_max``, then followed at
    most at ``rate_max`` with the lag ``tau`` (exact response over each control interval). Build it
    with ``actuator``; a rollout given one validates it (``ValueError`` naming the field: u_max and
    rate_max > 0 or inf, tau >= 0, |u0| <= u_max, smooth > 0). In ``rollout_batch`` every field may
    carry a leading sample axis (e.g. each sample's servos starting at its own trim).
    """

    u_max: jnp.ndarray     # (2,) amplitude limit U, rad (inf: none)
    rate_max: jnp.ndarray  # (2,) rate limit R, rad/s (inf: none)
    tau: jnp.ndarray       # (2,) first-order lag time constant, s (0: none)
    u0: jnp.ndarray        # (2,) initial position, rad (trim, ``scvjax.model.trim``)
    smooth: jnp.ndarray    # () width w of the training surrogate of sat_U, rad (used only with
                           #    SimConfig.saturation = 'smooth')


def actuator(u_max=(math.inf, math.inf), rate_max=(math.inf, math.inf), tau=(0.0, 0.0), u0=(0.0, 0.0),
             smooth=0.02) -> Actuator:
    """An Actuator from numbers or sequences (scalars are used for both inputs).

    Arguments:
      u_max: amplitude limit U, rad: a number or (fin, cavitator); inf: none.
      rate_max: rate limit R, rad/s; inf: none.
      tau: first-order lag time constant, s; 0: none.
      u0: initial servo position, rad (e.g. the trim input, ``Scenario.initial_state``).
      smooth: width w of the smooth surrogate of the clip, rad (used only with
        ``SimConfig.saturation = 'smooth'``, for training).

    Returns:
      ``Actuator`` with (2,) leaves in the default float dtype and a () ``smooth``.

    Not validated here: ``rollout`` checks it (``ValueError``) before it runs.

    Examples:
      >>> import scvjax
      >>> a = scvjax.actuator(0.35, 10.0, 0.02)   # the 'admissible' servos
      >>> a.u_max.tolist(), a.rate_max.tolist(), a.tau.tolist()
      ([0.35, 0.35], [10.0, 10.0], [0.02, 0.02])
    """
    two = lambda a: jnp.broadcast_to(jnp.asarray(a, dtype=jnp.result_type(float)), (2,))
    return Actuator(u_max=two(u_max), rate_max=two(rate_max), tau=two(tau), u0=two(u0),
                    smooth=jnp.asarray(smooth, dtype=jnp.result_type(float)))


def admissible(u0=(0.0, 0.0)) -> Actuator:
    """|delta| <= 0.35 rad, |d delta/dt| <= 10 rad/s, lag 20 ms, on both inputs."""
    return actuator(ADMISSIBLE_U_MAX, ADMISSIBLE_RATE_MAX, ADMISSIBLE_TAU, u0)


def softclip(u, limit, width):
    """Smooth surrogate of clip(u, -limit, limit) with width ``width`` (> 0); exact for limit = inf."""
    finite = jnp.isfinite(limit)
    lim = jnp.where(finite, limit, 0.0)
    sp = lambda r: width * jax.nn.softplus(r / width)
    out = u - sp(u - lim) + sp(-u - lim)
    return jnp.where(finite, out, u)


def saturate(u, act: Actuator, *, smooth: bool = False):
    """sat_U(u): the exact clip, or its smooth surrogate of width ``act.smooth``."""
    if smooth:
        return softclip(u, act.u_max, act.smooth)
    return jnp.clip(u, -act.u_max, act.u_max)


def _phases(delta0, c, act: Actuator):
    d0 = c - delta0
    a = jnp.abs(d0)
    s = jnp.sign(d0)
    R = act.rate_max
    tau = act.tau
    has_lag = tau > 0
    R_fin = jnp.isfinite(R)
    Rtau = jnp.where(has_lag, jnp.where(R_fin, R, 0.0) * tau, 0.0)
    Rtau = jnp.where(has_lag & ~R_fin, jnp.inf, Rtau)           # no rate limit: linear lag only
    ramp_dist = jnp.maximum(a - Rtau, 0.0)                      # distance covered at the full rate
    t1 = jnp.where(R_fin, ramp_dist / jnp.where(R_fin, R, 1.0), 0.0)
    return d0, a, s, R, R_fin, tau, has_lag, Rtau, ramp_dist, t1


def position(delta0, c, h, act: Actuator):
    """Servo position at time h in [0, dt] after the sample, from delta0 with command c held.

    delta0, c (2, ...); h scalar (s). Pure and differentiable in delta0 and c.
    """
    d0, a, s, R, R_fin, tau, has_lag, Rtau, ramp_dist, t1 = _phases(delta0, c, act)
    ramping = h < t1
    ramp = delta0 + s * jnp.where(ramping, jnp.where(R_fin, R, 0.0) * h, ramp_dist)
    tail = jnp.minimum(a, Rtau)                                 # distance left when the lag phase starts
    safe_tau = jnp.where(has_lag, tau, 1.0)
    decay = jnp.where(has_lag, jnp.exp(-jnp.maximum(h - t1, 0.0) / safe_tau), 0.0)
    lag = c - s * tail * decay
    return jnp.where(ramping, ramp, lag)


def start_rate(delta0, c, act: Actuator, dt):
    """|d delta/dt| at the start of the interval (its peak over the interval), rad/s.

    With no lag and no rate limit the servo jumps: the rate is reported as a / dt.
    """
    d0, a, s, R, R_fin, tau, has_lag, Rtau, ramp_dist, t1 = _phases(delta0, c, act)
    safe_tau = jnp.where(has_lag, tau, 1.0)
    lag_rate = jnp.where(has_lag, a / safe_tau, a / dt)
    return jnp.where(t1 > 0, R, jnp.minimum(lag_rate, jnp.where(R_fin, R, jnp.inf)))


def validate_actuator(act: Actuator, name: str = "actuator", *, batched: bool = False) -> None:
    """Shapes and constraints (before compilation); ``batched``: a leading sample axis is allowed."""
    if not isinstance(act, Actuator):
        raise ValueError(f"{name}: expected an Actuator (see scvjax.model.actuator.actuator), got {type(act).__name__}")
    for f in ("u_max", "rate_max", "tau", "u0"):
        v.check_shape(f"{name}.{f}", getattr(act, f), (2,), batched=batched)
    v.check_shape(f"{name}.smooth", act.smooth, (), batched=batched)
    v.check_positive(f"{name}.u_max", act.u_max, allow_inf=True)
    v.check_positive(f"{name}.rate_max", act.rate_max, allow_inf=True)
    v.check_nonnegative(f"{name}.tau", act.tau)
    v.check_finite(f"{name}.u0", act.u0)
    v.check_positive(f"{name}.smooth", act.smooth)
    if v.is_concrete(act.u0) and v.is_concrete(act.u_max):
        import numpy as np
        u0, U = np.asarray(act.u0, float), np.asarray(act.u_max, float)
        inside = np.abs(u0) <= U * (1 + 1e-12)
        if not np.all(inside):
            raise ValueError(f"{name}.u0: the initial position must lie within |u0| <= u_max = {U.tolist()}, "
                             f"got {u0.tolist() if u0.ndim == 1 else u0[int(np.argmin(inside.all(-1)))].tolist()}"
                             f"{v.first_bad(inside.all(-1)) if u0.ndim == 2 else ''}")

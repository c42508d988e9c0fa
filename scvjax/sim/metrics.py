"""Closed-loop performance metrics, accumulated inside the scan (exact at every step).

Errors are e_z = z - z_d (m) and e_theta = theta - theta_d (rad), sampled at the control
instants t_k = k dt, k = 0..T-1, and integrated with the rectangle rule (dt e_k), so the
metrics are independent of how much of the trajectory is recorded. Only steps before a
divergence count (a diverged run is flagged, its metrics cover the valid part).

  iae = sum |e| dt,  ise = sum e^2 dt,  itae = sum t |e| dt      (z in m, theta in rad)
  reach_time: first t after which |e_z| < reach_tol for every later sample (s);
              equals the horizon (and reached = False) when that never happens
  rms_z_settled: RMS of e_z over t >= settle_time (m); NaN when undefined (the run diverged,
              or the window is empty because settle_time >= horizon)
  u_max_abs, u_abs_int = sum |u| dt, u_sq_int = sum u^2 dt, u_tv = sum |u_k - u_(k-1)|
  (per input, rad, rad s, rad^2 s, rad)
  u_dev_sq_int = sum (u_k - u_0)^2 dt (per input, rad^2 s): the effort above the starting input
              (the trim deflection with servos started at trim), which every controller must
              hold and which dominates u_sq_int under gravity
  u_excess_sq = sum relu(|u_cmd| - u_soft_limit)^2 dt (per input, rad^2 s): a smooth penalty
              on the controller's command *before* any saturation, so that it still sees a
              command beyond a hard limit (zero with the default infinite limits)
  rate_max_abs: peak |d delta/dt| (per input, rad/s): the servo's rate at the start of each
              interval (its peak there); without a servo |u_k - u_(k-1)| / dt
  theta_max_abs, w_over_V_max: peak |theta| (rad) and |w|/V (-): the small-angle model of
              eq. (13) holds only for |theta| <= THETA_VALID and |w|/V <= W_OVER_V_VALID
  in_validity: both peaks within those bounds (bool)
  planing_time: fraction of the valid steps with |w| above the immersion threshold (planing)
  u_rate_sq_int = sum ((u_k - u_(k-1)) / dt)^2 dt (per input, rad^2/s): the servo's mean rate over
              each plant step, squared and integrated over the run (servo activity: the cost of
              noise and of servo wear)
  rate_rms_settled: RMS of that rate over t >= settle_time (per input, rad/s); NaN when undefined
              (as rms_z_settled)
  ise_z_settled = sum_{t >= settle_time} e_z^2 dt (m^2 s): the ISE of the settling window, defined
              (finite, 0 for an empty window) for every run, so that an objective can weigh it and
              differentiate it where rms_z_settled is NaN
  x_excess_sq = sum_j sum relu(|x_j| - x_soft_limit_j)^2 / x_soft_limit_j^2 dt (s): a smooth
              barrier on the state approaching the divergence bounds; it counts the valid
              part of a diverging run too, so it gives a gradient away from divergence
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax.numpy as jnp

from scvjax import _linalg as la
from scvjax import validation as cc


THETA_VALID = 0.35    # rad (20 deg): sin(theta), cos(theta) within 2 %, 6 % of theta, 1
W_OVER_V_VALID = 0.15  # - (8.6 deg angle of attack): atan(w/V) within 0.75 % of w/V, linear fin lift


@dataclasses.dataclass(frozen=True)
class MetricConfig:
    """Static thresholds of the metrics (``SimConfig.metric_config``; not a pytree: changing them
    recompiles). They define what is measured, not how the loop is simulated."""

    reach_tol: float = 0.1      # m, threshold of the reach-time metric
    settle_time: float = 2.0    # s, start of the window of rms_z_settled
    u_soft_limit: tuple = (math.inf, math.inf)  # rad, limits of the u_excess_sq metric
    x_soft_limit: tuple = (math.inf, math.inf, math.inf, math.inf)  # m, rad, m/s, rad/s: x_excess_sq

    def __post_init__(self):
        cc.coerce_scalars(self, ("reach_tol", "settle_time"))  # accept NumPy / JAX scalars as numbers
        for f in ("u_soft_limit", "x_soft_limit"):
            if isinstance(getattr(self, f), list):
                object.__setattr__(self, f, tuple(getattr(self, f)))
        cc.check_number("MetricConfig.reach_tol", self.reach_tol)
        cc.check_number("MetricConfig.settle_time", self.settle_time, strict=False)
        cc.check_numbers("MetricConfig.x_soft_limit", self.x_soft_limit, n=4, allow_inf=True)
        cc.check_numbers("MetricConfig.u_soft_limit", self.u_soft_limit, n=2, allow_inf=True)


class Metrics(NamedTuple):
    """The closed-loop metrics of one rollout (definitions in ``scvjax.sim.metrics``' module docstring).

    ``Rollout.metrics``. Shapes for one sample ((2,): per input [fin, cavitator]);
    ``rollout_batch`` adds a leading (B,). Accumulated over the valid steps only: a diverged run's
    metrics cover the steps before its divergence (and rms_z_settled, rate_rms_settled are NaN).
    The errors are those of the true state, whatever the controller measures.
    """

    iae_z: jnp.ndarray          # m s
    ise_z: jnp.ndarray          # m^2 s
    itae_z: jnp.ndarray         # m s^2
    iae_theta: jnp.ndarray      # rad s
    ise_theta: jnp.ndarray      # rad^2 s
    itae_theta: jnp.ndarray     # rad s^2
    reach_time: jnp.ndarray     # s
    reached: jnp.ndarray        # bool
    rms_z_settled: jnp.ndarray  # m
    u_max_abs: jnp.ndarray      # (2,) rad
    u_abs_int: jnp.ndarray      # (2,) rad s
    u_sq_int: jnp.ndarray       # (2,) rad^2 s
    u_tv: jnp.ndarray           # (2,) rad
    u_excess_sq: jnp.ndarray    # (2,) rad^2 s
    x_excess_sq: jnp.ndarray    # () s
    rate_max_abs: jnp.ndarray   # (2,) rad/s
    theta_max_abs: jnp.ndarray  # () rad
    w_over_V_max: jnp.ndarray   # () -
    in_validity: jnp.ndarray    # () bool
    planing_time: jnp.ndarray   # () fraction of valid steps, -
    u_dev_sq_int: jnp.ndarray   # (2,) rad^2 s, effort above the starting input
    u_rate_sq_int: jnp.ndarray  # (2,) rad^2/s, integrated squared servo rate
    rate_rms_settled: jnp.ndarray  # (2,) rad/s, RMS servo rate in the settling window
    ise_z_settled: jnp.ndarray  # m^2 s, ISE of e_z in the settling window (valid steps)


class MetricAccumulator(NamedTuple):
    iae: jnp.ndarray        # (2,) [z, theta]
    ise: jnp.ndarray        # (2,)
    itae: jnp.ndarray       # (2,)
    last_violation: jnp.ndarray  # () int32, last step with |e_z| >= tol (-1: none)
    settled_sq: jnp.ndarray     # ()
    settled_n: jnp.ndarray      # ()
    u_max_abs: jnp.ndarray  # (2,)
    u_abs: jnp.ndarray      # (2,)
    u_sq: jnp.ndarray       # (2,)
    u_tv: jnp.ndarray       # (2,)
    u_last: jnp.ndarray     # (2,)
    u_excess: jnp.ndarray   # (2,)
    x_excess: jnp.ndarray   # ()
    n_valid: jnp.ndarray    # () int32, number of valid steps
    rate_max: jnp.ndarray   # (2,)
    theta_max: jnp.ndarray  # ()
    wv_max: jnp.ndarray     # ()
    planing_n: jnp.ndarray  # ()
    u_first: jnp.ndarray    # (2,) the first valid input
    u_dev_sq: jnp.ndarray   # (2,)
    u_rate_sq: jnp.ndarray  # (2,) sum (du)^2 / dt
    settled_rate_sq: jnp.ndarray  # (2,) the same over the settling window


def init(dtype, batch_shape: tuple = ()) -> MetricAccumulator:
    """Zero accumulator; ``batch_shape`` trailing batch axes (structure of arrays)."""
    z2 = jnp.zeros((2,) + batch_shape, dtype)
    z0 = jnp.zeros(batch_shape, dtype)
    return MetricAccumulator(iae=z2, ise=z2, itae=z2, last_violation=jnp.full(batch_shape, -1, jnp.int32),
                             settled_sq=z0, settled_n=z0, u_max_abs=z2, u_abs=z2, u_sq=z2, u_tv=z2,
                             u_last=z2, u_excess=z2, x_excess=z0, n_valid=jnp.zeros(batch_shape, jnp.int32),
                             rate_max=z2, theta_max=z0, wv_max=z0, planing_n=z0, u_first=z2, u_dev_sq=z2,
                             u_rate_sq=z2, settled_rate_sq=z2)


def accumulate(acc: MetricAccumulator, k, t, e, u, dt, valid, *, reach_tol, settle_time,
               u_soft_limit=jnp.inf, x=None, x_soft_limit=jnp.inf, u_cmd=None, rate=None, planing=None,
               inv_V=None) -> MetricAccumulator:
    """Add sample k (time t, error e (4,), applied input u (2,)) when ``valid``.

    u_cmd: the command before saturation (default u); rate: |d delta/dt| (default
    |u - u_last| / dt); planing: bool, |w| above the immersion threshold; inv_V: 1/V.

    e, u, x and ``valid`` may carry trailing batch axes; the soft limits then need matching
    (size-1) trailing axes, e.g. ``x_soft_limit`` of shape (4, 1).
    """
    ez = jnp.stack([e[0], e[1]])
    a = jnp.abs(ez)
    w = jnp.where(valid, dt, 0.0)
    first = acc.n_valid == 0
    if x is None:
        x_exc = jnp.zeros_like(acc.x_excess)
    else:
        x_exc = la.lsum(jnp.maximum(jnp.abs(x) - x_soft_limit, 0.0) ** 2 / x_soft_limit**2)
    u_cmd = u if u_cmd is None else u_cmd
    if rate is None:
        rate = jnp.where(first, 0.0, jnp.abs(u - acc.u_last) / dt)
    theta_abs = jnp.abs(x[1]) if x is not None else jnp.zeros_like(acc.theta_max)
    wv = jnp.abs(x[2]) * inv_V if (x is not None and inv_V is not None) else jnp.zeros_like(acc.wv_max)
    pl = jnp.where(valid & planing, 1.0, 0.0) if planing is not None else jnp.zeros_like(acc.planing_n)
    u_first = jnp.where(valid & first, u, acc.u_first)
    violation = valid & (a[0] >= reach_tol)
    settled = valid & (t >= settle_time - 1e-9 * dt)
    du = u - acc.u_last
    moved = valid & ~first
    du_sq = jnp.where(moved, du * du, 0.0) * (1.0 / dt)
    return MetricAccumulator(
        iae=acc.iae + w * a,
        ise=acc.ise + w * ez**2,
        itae=acc.itae + w * t * a,
        last_violation=jnp.where(violation, k, acc.last_violation).astype(jnp.int32),
        settled_sq=acc.settled_sq + jnp.where(settled, ez[0] ** 2, 0.0),
        settled_n=acc.settled_n + jnp.where(settled, 1.0, 0.0),
        u_max_abs=jnp.where(valid, jnp.maximum(acc.u_max_abs, jnp.abs(u)), acc.u_max_abs),
        u_abs=acc.u_abs + w * jnp.abs(u),
        u_sq=acc.u_sq + w * u**2,
        u_tv=acc.u_tv + jnp.where(moved, jnp.abs(du), 0.0),
        u_last=jnp.where(valid, u, acc.u_last),
        u_excess=acc.u_excess + w * jnp.maximum(jnp.abs(u_cmd) - u_soft_limit, 0.0) ** 2,
        x_excess=acc.x_excess + w * x_exc,
        n_valid=acc.n_valid + valid.astype(jnp.int32),
        rate_max=jnp.where(valid, jnp.maximum(acc.rate_max, rate), acc.rate_max),
        theta_max=jnp.where(valid, jnp.maximum(acc.theta_max, theta_abs), acc.theta_max),
        wv_max=jnp.where(valid, jnp.maximum(acc.wv_max, wv), acc.wv_max),
        planing_n=acc.planing_n + pl,
        u_first=u_first,
        u_dev_sq=acc.u_dev_sq + w * (u - u_first) ** 2,
        u_rate_sq=acc.u_rate_sq + du_sq,
        settled_rate_sq=acc.settled_rate_sq + jnp.where(settled, du_sq, 0.0),
    )


def finalize(acc: MetricAccumulator, n_steps: int, dt, diverged) -> Metrics:
    reached = (~diverged) & (acc.last_violation < n_steps - 1)
    reach_time = jnp.where(reached, (acc.last_violation + 1) * dt, n_steps * dt)
    defined = (~diverged) & (acc.settled_n > 0)
    rms = jnp.where(defined, jnp.sqrt(acc.settled_sq / jnp.maximum(acc.settled_n, 1.0)), jnp.nan)
    return Metrics(
        iae_z=acc.iae[0], ise_z=acc.ise[0], itae_z=acc.itae[0],
        iae_theta=acc.iae[1], ise_theta=acc.ise[1], itae_theta=acc.itae[1],
        reach_time=reach_time, reached=reached, rms_z_settled=rms,
        u_max_abs=acc.u_max_abs, u_abs_int=acc.u_abs, u_sq_int=acc.u_sq, u_tv=acc.u_tv,
        u_excess_sq=acc.u_excess, x_excess_sq=acc.x_excess,
        rate_max_abs=acc.rate_max, theta_max_abs=acc.theta_max, w_over_V_max=acc.wv_max,
        in_validity=(acc.theta_max <= THETA_VALID) & (acc.wv_max <= W_OVER_V_VALID),
        planing_time=acc.planing_n / jnp.maximum(acc.n_valid, 1).astype(acc.planing_n.dtype),
        u_dev_sq_int=acc.u_dev_sq,
        u_rate_sq_int=acc.u_rate_sq,
        rate_rms_settled=jnp.where(defined, jnp.sqrt(acc.settled_rate_sq / jnp.maximum(acc.settled_n * dt, dt)),
                                   jnp.nan),
        ise_z_settled=acc.settled_sq * dt,
    )

"""Can a scenario be flown at all? The path's needs on the nominal model and each sample's authority.

* ``feasibility_of(sc, model, n)`` (``Scenario.feasibility``): the nominal feedforward along the path
  (``scvjax.model.reference.feedforward``) against the amplitude and rate limits, and whether the path
  itself needs planing (|w_d| above the immersion threshold), angle of attack (w_d != 0) or leaves the
  small-angle range of eq. 13;
* ``authority_of(sc, samples, n)`` (``Scenario.authority``): per sample, whether its true plant (its
  faulted plant from t_fault on) can fly the path within the servo limits;
* ``trim_within_limits`` / ``trim_limit_message``: the level trim of the starts against the servo
  amplitude limit (every CLI refuses such a run before any work).

The functions take the scenario as their first argument (any object with the ``Scenario`` fields
they read), so this module does not import ``scvjax.study.scenario``.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from scvjax.model.fault import after, fault as _fault
from scvjax.model.plant import PlantParams, cavity_geometry
from scvjax.model.reference import feedforward, reference_at
from scvjax.sim.metrics import THETA_VALID, W_OVER_V_VALID

INPUTS = ("fin", "cavitator")


class Authority(NamedTuple):
    """Per sample of a batch (``Scenario.authority``): can its true plant fly the path in the servos' limits?

    n samples; NumPy arrays. ``within`` False: no controller can track the path exactly on that
    plant (``TuneConfig.within_authority`` trains only on the samples within).
    """

    u_ff_peak: np.ndarray       # (n, 2) peak |exact-tracking feedforward| on the sample's true plant, rad
    u_ff_rate_peak: np.ndarray  # (n, 2) its peak rate away from a fault instant, rad/s
    within: np.ndarray          # (n,) bool: both within u_max and rate_max on both inputs


class Feasibility(NamedTuple):
    """What the scenario's path needs on the nominal model (``Scenario.feasibility``), plain numbers.

    ``warnings()`` words each problem as a sentence (the CLIs print them before they run).
    """

    u_ff_peak: tuple            # (2,) peak |nominal feedforward|, rad
    u_ff_rate_peak: tuple       # (2,) its peak rate, rad/s
    within_amplitude: bool      # u_ff_peak <= u_max
    within_rate: bool           # u_ff_rate_peak <= rate_max
    w_d_peak: float             # m/s, peak |w_d| of the path
    needs_angle_of_attack: bool  # w_d != 0 somewhere
    needs_planing: bool         # |w_d| above the immersion threshold somewhere
    theta_d_peak: float         # rad
    in_validity: bool           # the path stays in the small-angle range of eq. (13)
    window_empty: bool          # horizon <= start of the RMS window

    def warnings(self) -> list:
        """The problems of the path, one sentence each (empty: none): a feedforward beyond the
        amplitude or rate limit, a path that planes or is flown on angle of attack, leaves the
        small-angle range, or an empty RMS window.

        Returns:
          list of str.
        """
        out = []
        if not self.within_amplitude:
            out.append(f"the nominal feedforward needs {max(self.u_ff_peak):.3g} rad, beyond the amplitude limit: "
                       "only planing or angle of attack can supply the rest")
        if not self.within_rate:
            out.append(f"the nominal feedforward moves at up to {max(self.u_ff_rate_peak):.3g} rad/s, beyond the "
                       "rate limit")
        if self.needs_planing:
            out.append(f"the path itself planes (|w_d| up to {self.w_d_peak:.3g} m/s, above the immersion threshold)")
        elif self.needs_angle_of_attack:
            out.append(f"the path is flown on angle of attack (|w_d| up to {self.w_d_peak:.3g} m/s)")
        if not self.in_validity:
            out.append("the path leaves the small-angle range of eq. (13)")
        if self.window_empty:
            out.append("the horizon ends before the RMS window starts: RMS e_z and success are undefined (NaN)")
        return out


def feasibility_of(sc, model: PlantParams = PlantParams(), n: int = 2001) -> Feasibility:
    """``Scenario.feasibility``: what the path of ``sc`` needs on ``model`` (``n`` instants)."""
    ref = sc.reference(model)
    t_end = sc.horizon
    ts = jnp.linspace(0.0, t_end, n)
    with jax.ensure_compile_time_eval():
        uff, xd = (np.asarray(a) for a in _path_curves(ts, ref, model))               # (n, 2), (n, 4)
        thr = float(cavity_geometry(model).w_threshold)
    rate = np.abs(np.diff(uff, axis=0)) / float(ts[1] - ts[0])
    peak = np.abs(uff).max(axis=0)
    U = np.asarray(sc.u_max, float) if sc.actuators else np.full(2, np.inf)
    R = np.asarray(sc.rate_max, float) if sc.actuators else np.full(2, np.inf)
    w_peak = float(np.abs(xd[:, 2]).max())
    theta_peak = float(np.abs(xd[:, 1]).max())
    return Feasibility(
        u_ff_peak=tuple(float(x) for x in peak), u_ff_rate_peak=tuple(float(x) for x in rate.max(axis=0)),
        within_amplitude=bool(np.all(peak <= U)), within_rate=bool(np.all(rate.max(axis=0) <= R)),
        w_d_peak=w_peak, needs_angle_of_attack=w_peak > 1e-9, needs_planing=w_peak > thr,
        theta_d_peak=theta_peak, in_validity=bool(theta_peak <= THETA_VALID and w_peak / model.V <= W_OVER_V_VALID),
        window_empty=sc.window_empty)


def authority_of(sc, samples, n: int = 601) -> Authority:
    """``Scenario.authority``: whether each of ``samples``' true plants can fly the path of ``sc``."""
    if not (isinstance(n, int) and n >= 3):
        raise ValueError(f"Scenario.authority: n must be an int >= 3, got {n!r}")
    ts = jnp.linspace(0.0, sc.horizon, n)
    fault = samples.fault
    if fault is None:
        m = int(jnp.shape(samples.plant.V)[0]) if jnp.ndim(samples.plant.V) else 1
        fault = jax.tree_util.tree_map(lambda a: jnp.full((m,), a), _fault())  # no fault: t_fault = inf
    plant = samples.plant
    if jnp.ndim(plant.V) == 0:
        plant = jax.tree_util.tree_map(lambda a: jnp.reshape(a, (1,)), plant)
        fault = jax.tree_util.tree_map(lambda a: jnp.reshape(a, (1,)), fault)
    uff, jump = _authority_curves(ts, sc.reference(), plant, fault)
    uff, jump = np.asarray(uff), np.asarray(jump)                                  # (m, n, 2), (m, n - 1)
    rate = np.abs(np.diff(uff, axis=1)) / float(ts[1] - ts[0])
    rate = np.where(jump[..., None], 0.0, rate)
    peak, rate_peak = np.abs(uff).max(axis=1), rate.max(axis=1)
    U = np.asarray(sc.u_max, float) if sc.actuators else np.full(2, np.inf)
    R = np.asarray(sc.rate_max, float) if sc.actuators else np.full(2, np.inf)
    within = np.all(peak <= U * (1 + 1e-12), axis=-1) & np.all(rate_peak <= R * (1 + 1e-12), axis=-1)
    return Authority(u_ff_peak=peak, u_ff_rate_peak=rate_peak, within=within)


@jax.jit
def _path_curves(ts, ref, model):
    """The nominal feedforward (n, 2) and the desired state (n, 4) at the times ``ts``: one compiled
    program (evaluated eagerly, its few dozen operations were each compiled on first use)."""
    return (jax.vmap(lambda t: feedforward(t, ref, model))(ts), jax.vmap(lambda t: reference_at(t, ref).x_d)(ts))


@jax.jit
def _authority_curves(ts, ref, plants, faults):
    """The exact-tracking feedforward (m, n, 2) of each true plant (its faulted plant from t_fault
    on) at the times ``ts``, and (m, n - 1) whether the interval [ts[i], ts[i+1]] contains the fault."""
    def one(p, f):
        pf = after(p, f)
        u = jax.vmap(lambda t: jnp.where(t >= f.t_fault, feedforward(t, ref, pf), feedforward(t, ref, p)))(ts)
        return u, (ts[:-1] < f.t_fault) & (ts[1:] >= f.t_fault)
    return jax.vmap(one)(plants, faults)


# ---- trim against the servo limits: every CLI refuses such a run before any work ----------------

def _ceil_sig(x: float, digits: int = 3) -> float:
    """``x`` rounded up to ``digits`` significant digits (a limit quoted as "at least" must suffice)."""
    if x <= 0 or not math.isfinite(x):
        return x
    e = math.floor(math.log10(x)) - digits + 1
    return math.ceil(x / 10.0 ** e - 1e-9) * 10.0 ** e


def trim_within_limits(sc, u0) -> np.ndarray:
    """(n,) bool: whether each start's trim inputs ``u0`` (..., 2) lie within the scenario's servo limits."""
    a = np.abs(np.asarray(u0, float)).reshape(-1, 2)
    if not sc.actuators:
        return np.ones(a.shape[0], bool)
    return np.all(a <= np.asarray(sc.u_max, float) * (1 + 1e-12), axis=-1)


def trim_limit_message(sc, u0, what: str) -> str | None:
    """One line naming the Scenario field, the value needed and the value given, when the level trim
    ``u0`` (..., 2) of ``what`` (e.g. "the nominal plant", "the Monte Carlo samples") lies beyond the
    servo amplitude limit ``Scenario.u_max`` (the servos start at the trim: such a run cannot start);
    None when it lies within (or the scenario has no actuators)."""
    if not sc.actuators:
        return None
    a = np.abs(np.asarray(u0, float)).reshape(-1, 2)
    U = np.asarray(sc.u_max, float)
    bad = a > U * (1 + 1e-12)
    if not bad.any():
        return None
    i = int(np.argmax(bad.any(axis=0)))  # the first input over its limit
    need = float(a[:, i].max())
    n_bad = int(bad[:, i].sum())
    where = what if a.shape[0] == 1 else f"{n_bad} of {a.shape[0]} {what}"
    return (f"scenario {sc.name}: Scenario.u_max[{i}] ({INPUTS[i]}) is {U[i]:.4g} rad, but the level trim of {where} "
            f"needs up to {need:.4g} rad; give u_max[{i}] >= {_ceil_sig(need):.3g} rad"
            + ("" if a.shape[0] == 1 else " (or narrow the uncertainty)"))

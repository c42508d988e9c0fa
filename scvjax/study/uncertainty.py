"""Uncertainty sets and seeded samplers: batches of scenarios (true plant, disturbance, x0).

A ``Samples`` is one closed-loop situation the controller must handle (true plant,
disturbance, initial state and, with actuators, their initial positions); a batch of them
is a ``Samples`` whose leaves carry a leading sample axis (``n``), ready for
``scvjax.rollout_batch``. (``scvjax.study.scenario.Scenario`` is the whole study setting:
manoeuvre, actuators, this uncertainty set, horizon.)

``UncertaintySpec`` declares the distribution (uniform on each range, independent):

  cx0_rel            relative change of the cavitator drag c_x0 (the paper's model uncertainty)
  planing_fraction   extra fraction of F_p acting through D_p (the paper's disturbance)
  V_rel, sigma_rel, n_rel   relative changes of speed, cavitation number, fin effectiveness
  k_rel              relative change of the vehicle/water density ratio k: mass and pitch inertia
                     together (m = a k rho pi R^2 L, J = S k rho pi R^2 L, eq. 1)
  x0_halfwidth       (4,) half-width of the uniform perturbation of x0 [m, rad, m/s, rad/s]
  noise_rms          (4,) RMS of band-limited process noise per state channel (units of dx/dt)
  noise_fmax         its bandwidth, Hz

``sample_scenarios(key, n, spec)`` is reproducible: the same key gives the same batch.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from scvjax import validation as v
from scvjax.model.actuator import Actuator
from scvjax.model.reference import PAPER_X0
from scvjax.model.disturbance import Disturbance, band_limited_noise, no_disturbance
from scvjax.model.fault import Fault
from scvjax.model.sensing import Sensors
from scvjax.model.plant import PlantParams

N_NOISE = 8  # sinusoids per band-limited noise realisation


class Samples(NamedTuple):
    """Closed-loop situations: true plant, disturbance, start and optional servos, sensors, fault.

    One sample (leaves of their natural shapes) or a batch of n (every leaf with a leading (n,)),
    from ``sample_scenarios`` or ``Scenario.samples``; its fields are the matching arguments of
    ``rollout_batch`` (``sweep`` and the tuner take it whole).
    """

    plant: PlantParams        # true plant (leaves (n,) in a batch)
    disturbance: Disturbance  # (leaves with a leading (n,) in a batch)
    x0: jnp.ndarray           # (4,) or (n, 4)
    actuator: Optional[Actuator] = None  # servos (leaves with a leading (n,) in a batch), None: none
    sensors: Optional[Sensors] = None    # what the controller measures (scvjax.model.sensing), None: the true state
    fault: Optional[Fault] = None        # a change of the plant at t_fault (scvjax.model.fault), None: none


def _range(name, r):
    if not (isinstance(r, tuple) and len(r) == 2 and all(isinstance(x, (int, float)) and math.isfinite(x) for x in r)
            and r[0] <= r[1]):
        raise ValueError(f"UncertaintySpec.{name}: must be a (lo, hi) tuple of finite numbers with lo <= hi, got {r!r}")


@dataclasses.dataclass(frozen=True)
class UncertaintySpec:
    """An uncertainty set: independent uniform ranges (lo, hi) of the true plant and disturbance.

    The default is the paper's set (c_x0 +-10 %, planing disturbance 0-10 %). Relative changes
    multiply the nominal value by (1 + change). Checked on construction (``ValueError`` naming
    the field: pairs of finite numbers with lo <= hi, relative lower ends > -1, 4 finite numbers
    >= 0 for the vectors, noise_fmax > 0). ``sample_scenarios`` draws from it.
    """

    cx0_rel: tuple = (-0.1, 0.1)        # relative change of the cavitator drag c_x0 (the paper's model uncertainty)
    planing_fraction: tuple = (0.0, 0.1)  # extra fraction of F_p acting through D_p (the paper's disturbance)
    V_rel: tuple = (0.0, 0.0)           # relative change of the speed V
    sigma_rel: tuple = (0.0, 0.0)       # relative change of the cavitation number sigma
    n_rel: tuple = (0.0, 0.0)           # relative change of the fin effectiveness n
    k_rel: tuple = (0.0, 0.0)           # relative change of the density ratio k: mass and pitch inertia (eq. 1)
    x0_halfwidth: tuple = (0.0, 0.0, 0.0, 0.0)  # half-width of the uniform perturbation of x0, [m, rad, m/s, rad/s]
    noise_rms: tuple = (0.0, 0.0, 0.0, 0.0)     # RMS of band-limited process noise per channel, units of dx/dt
    noise_fmax: float = 5.0             # bandwidth of that noise, Hz

    def __post_init__(self):
        for f in ("cx0_rel", "planing_fraction", "V_rel", "sigma_rel", "n_rel", "k_rel"):
            _range(f, getattr(self, f))
        for f in ("cx0_rel", "V_rel", "sigma_rel", "n_rel", "k_rel"):
            if getattr(self, f)[0] <= -1.0:
                raise ValueError(f"UncertaintySpec.{f}: lower end must be > -1 (the parameter stays positive), "
                                 f"got {getattr(self, f)}")
        for f in ("x0_halfwidth", "noise_rms"):
            val = getattr(self, f)
            if not (isinstance(val, tuple) and len(val) == 4 and all(isinstance(x, (int, float)) and math.isfinite(x)
                                                                      and x >= 0 for x in val)):
                raise ValueError(f"UncertaintySpec.{f}: must be a tuple of 4 finite numbers >= 0, got {val!r}")
        if not (isinstance(self.noise_fmax, (int, float)) and math.isfinite(self.noise_fmax) and self.noise_fmax > 0):
            raise ValueError(f"UncertaintySpec.noise_fmax: must be a finite number > 0, got {self.noise_fmax!r}")


PAPER_SPEC = UncertaintySpec()  # c_x0 +-10 %, planing disturbance 0-10 %
TUNING_SPEC = UncertaintySpec(x0_halfwidth=(1.0, 0.0, 0.5, 0.0))  # + perturbed initial state


def _stack_dist(n, fraction, key, spec: UncertaintySpec) -> Disturbance:
    base = no_disturbance(N_NOISE)
    keys = jax.random.split(key, n)
    if any(spec.noise_rms):
        d = jax.vmap(lambda k: band_limited_noise(k, jnp.asarray(spec.noise_rms), spec.noise_fmax, N_NOISE))(keys)
    else:
        d = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(jnp.asarray(a), (n,) + jnp.shape(a)), base)
    return d._replace(planing_fraction=jnp.asarray(fraction))


def check_draw(n, spec) -> None:
    """A draw of ``n`` samples (an int >= 1) from ``spec`` (an UncertaintySpec); named ValueErrors."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n: must be an int >= 1, got {n!r}")
    if not isinstance(spec, UncertaintySpec):
        raise ValueError(f"spec: expected UncertaintySpec, got {type(spec).__name__}")


def sample_scenarios(key, n: int, spec: UncertaintySpec = PAPER_SPEC, *, nominal: PlantParams = PlantParams(),
                     x0: Sequence[float] = PAPER_X0) -> Samples:
    """``n`` scenarios drawn from ``spec`` with PRNG ``key`` (reproducible).

    Each range uniform and independent; the noise (when ``spec.noise_rms`` is not zero) is
    ``band_limited_noise`` of 8 components per sample. ``Scenario.samples`` also sets each
    sample's start (its trim), servos, sensors and fault.

    Arguments:
      key: a ``jax.random.PRNGKey``.
      n: the number of samples (an int >= 1).
      spec: the uncertainty set (default the paper's: c_x0 +-10 %, planing 0-10 %).
      nominal: the nominal plant the relative changes apply to.
      x0: the nominal start (4,) [z m, theta rad, w m/s, q rad/s], perturbed by
        ``spec.x0_halfwidth``.

    Returns:
      ``Samples``: plant leaves (n,), disturbance leaves with a leading (n,), x0 (n, 4); actuator,
      sensors and fault None.

    Raises:
      ValueError: ``n`` not an int >= 1, ``spec`` not an ``UncertaintySpec``, or ``x0`` not 4
        finite numbers.
    """
    check_draw(n, spec)
    v.check_shape("x0", x0, (4,))
    v.check_finite("x0", x0)
    ks = jax.random.split(key, 7)
    u = lambda k, r: r[0] + (r[1] - r[0]) * jax.random.uniform(k, (n,))
    plant = nominal._replace(
        cx0=nominal.cx0 * (1.0 + u(ks[0], spec.cx0_rel)),
        V=nominal.V * (1.0 + u(ks[1], spec.V_rel)),
        sigma=nominal.sigma * (1.0 + u(ks[2], spec.sigma_rel)),
        n=nominal.n * (1.0 + u(ks[3], spec.n_rel)),
    )
    if spec.k_rel != (0.0, 0.0):  # a separate stream: the draws of the other fields stay as they were
        plant = plant._replace(k=nominal.k * (1.0 + u(jax.random.fold_in(key, 7), spec.k_rel)))
    plant = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(jnp.asarray(a, float), (n,)), plant)
    hw = jnp.asarray(spec.x0_halfwidth, float)
    x0s = jnp.asarray(x0, float) + hw * jax.random.uniform(ks[4], (n, 4), minval=-1.0, maxval=1.0)
    dist = _stack_dist(n, u(ks[5], spec.planing_fraction), ks[6], spec)
    return Samples(plant=plant, disturbance=dist, x0=x0s)


def grid_scenarios(cx0_rel: Sequence[float], planing_fraction: Sequence[float] = (0.1,), *,
                   nominal: PlantParams = PlantParams(), x0: Sequence[float] = PAPER_X0) -> Samples:
    """The Cartesian grid cx0_rel x planing_fraction (cx0_rel varies slowest)."""
    c = np.asarray(cx0_rel, float)
    f = np.asarray(planing_fraction, float)
    if c.ndim != 1 or f.ndim != 1 or c.size == 0 or f.size == 0:
        raise ValueError("cx0_rel, planing_fraction: must be non-empty 1-D sequences")
    if not (np.all(np.isfinite(c)) and np.all(c > -1)):
        raise ValueError(f"cx0_rel: must be finite and > -1, got {c.tolist()}")
    if not np.all(np.isfinite(f)):
        raise ValueError(f"planing_fraction: must be finite, got {f.tolist()}")
    C, F = np.meshgrid(c, f, indexing="ij")
    n = C.size
    plant = jax.tree_util.tree_map(lambda a: jnp.full((n,), float(a)), nominal)._replace(
        cx0=jnp.asarray(nominal.cx0 * (1.0 + C.ravel())))
    dist = _stack_dist(n, jnp.asarray(F.ravel()), jax.random.PRNGKey(0), UncertaintySpec())
    return Samples(plant=plant, disturbance=dist, x0=jnp.broadcast_to(jnp.asarray(x0, float), (n, 4)))


def scenario_count(s: Samples) -> int:
    return int(np.shape(s.x0)[0]) if np.ndim(s.x0) == 2 else 1


def take(s: Samples, idx) -> Samples:
    """Sub-batch (or single scenario for an int index)."""
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a)[idx], s)

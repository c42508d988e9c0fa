"""Time-varying faults of the true plant (not in the paper): at t_fault the plant's constants change
once, and stay changed.

    t <  t_fault:  the sample's plant p
    t >= t_fault:  p with n -> n (1 - fin_loss)     (loss of fin effectiveness: lift and its damping)
                         V -> V (1 + V_step)       (a step in speed: thrust loss, a change of trim)
                         sigma -> sigma (1 + sigma_step)  (a step in cavitation number: depth, ventilation)

Every quantity of eq. (13) and the planing force that depends on them is recomputed from the new
constants (``scvjax.model.plant``). The switch acts on whole plant steps: the plant step that starts at
t_k >= t_fault (the step containing t_fault, if t_fault is not a multiple of dt, runs on the old
plant). A fault is never seen by the controller, whose nominal model is its own.

``Fault`` leaves are traced (changing them does not recompile); t_fault = inf is no fault.
``FaultSpec`` draws one fault per sample (uniform on each range) for scenarios.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from scvjax import validation as v
from scvjax.model.plant import PlantParams


class Fault(NamedTuple):
    """One change of the true plant's constants at ``t_fault`` (module docstring), traced.

    Build it with ``fault`` (one sample) or ``FaultSpec.draw`` (a batch, leaves (n,)); a rollout
    given one validates it (``ValueError``: t_fault >= 0 and inside the horizon unless inf,
    fin_loss in [0, 1), the steps finite and > -1). The controller never sees the fault.
    """

    t_fault: jnp.ndarray     # () s, onset; inf: no fault
    fin_loss: jnp.ndarray    # () fraction of the fin effectiveness n lost, in [0, 1)
    V_step: jnp.ndarray      # () relative step of the speed V, > -1
    sigma_step: jnp.ndarray  # () relative step of the cavitation number sigma, > -1


def fault(t_fault=math.inf, fin_loss=0.0, V_step=0.0, sigma_step=0.0) -> Fault:
    """A Fault from numbers (validated: ValueError naming the field).

    Arguments:
      t_fault: onset, s (>= 0); inf (the default): no fault.
      fin_loss: fraction of the fin effectiveness n lost from the onset on, in [0, 1).
      V_step: relative step of the speed V, > -1 (e.g. -0.05: 5 % slower).
      sigma_step: relative step of the cavitation number sigma, > -1.

    Returns:
      ``Fault`` of () leaves in the default float dtype.

    Raises:
      ValueError: a value outside its range (the horizon is checked by ``rollout``).

    Examples:
      >>> import scvjax
      >>> f = scvjax.fault(2.0, fin_loss=0.3)
      >>> float(f.t_fault), float(f.fin_loss), float(f.V_step)
      (2.0, 0.3, 0.0)
    """
    f = jnp.result_type(float)
    out = Fault(*(jnp.asarray(a, f) for a in (t_fault, fin_loss, V_step, sigma_step)))
    validate_fault(out)
    return out


def after(plant: PlantParams, f: Fault) -> PlantParams:
    """The plant's constants after the fault."""
    return plant._replace(n=plant.n * (1.0 - f.fin_loss), V=plant.V * (1.0 + f.V_step),
                          sigma=plant.sigma * (1.0 + f.sigma_step))


def active(t, f: Fault):
    """True from the onset on (t the start of a plant step, s)."""
    return t >= f.t_fault


def validate_fault(f: Fault, name: str = "fault", *, batched: bool = False, horizon: float | None = None) -> None:
    if not isinstance(f, Fault):
        raise ValueError(f"{name}: expected a Fault (see scvjax.model.fault.fault), got {type(f).__name__}")
    for fld in Fault._fields:
        v.check_shape(f"{name}.{fld}", getattr(f, fld), (), batched=batched)
    if v.is_concrete(f.t_fault):
        t = np.asarray(f.t_fault, float)
        if np.any(np.isnan(t)) or np.any(t < 0) or np.any(t == -np.inf):
            raise ValueError(f"{name}.t_fault: must be >= 0 s (inf: no fault), got {t.tolist()}")
        if horizon is not None:
            bad = np.isfinite(t) & (t >= horizon)
            if np.any(bad):
                raise ValueError(f"{name}.t_fault: {t[bad].ravel()[0]!r} s lies outside the horizon [0, {horizon}) s "
                                 f"(use inf for no fault){v.first_bad(~bad)}")
    v.check_interval(f"{name}.fin_loss", f.fin_loss, 0.0, 1.0, closed="[)")
    for fld in ("V_step", "sigma_step"):
        val = getattr(f, fld)
        if v.is_concrete(val):
            a = np.asarray(val, float)
            if not np.all(np.isfinite(a)) or np.any(a <= -1):
                raise ValueError(f"{name}.{fld}: must be a finite relative change > -1, got {a.tolist()}")


def _range(name, r, lo=-math.inf, hi=math.inf, lo_open=False, hi_open=False):
    if isinstance(r, list):
        r = tuple(r)
    num = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
    ok = (isinstance(r, tuple) and len(r) == 2 and all(num(x) for x in r) and r[0] <= r[1]
          and (r[0] > lo if lo_open else r[0] >= lo) and (r[1] < hi if hi_open else r[1] <= hi))
    if not ok:
        raise ValueError(f"FaultSpec.{name}: must be a (lo, hi) pair of finite numbers with lo <= hi within "
                         f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}, got {r!r}")
    return r


@dataclasses.dataclass(frozen=True)
class FaultSpec:
    """One fault per sample: onset uniform on ``t_range`` (s), each change uniform on its range.

    Plain numbers (``Scenario.faults``, JSON); each field a (lo, hi) pair with lo <= hi, checked on
    construction (``ValueError`` naming the field). ``NO_FAULTS = FaultSpec()`` changes nothing.
    """

    t_range: tuple = (0.0, 0.0)        # s, onset
    fin_loss: tuple = (0.0, 0.0)       # fraction in [0, 1)
    V_step: tuple = (0.0, 0.0)         # relative, > -1
    sigma_step: tuple = (0.0, 0.0)     # relative, > -1

    def __post_init__(self):
        object.__setattr__(self, "t_range", _range("t_range", self.t_range, lo=0.0))
        object.__setattr__(self, "fin_loss", _range("fin_loss", self.fin_loss, lo=0.0, hi=1.0, hi_open=True))
        for f in ("V_step", "sigma_step"):
            object.__setattr__(self, f, _range(f, getattr(self, f), lo=-1.0, lo_open=True))

    @property
    def active(self) -> bool:
        """Whether any change is possible (a range of fin_loss, V_step or sigma_step not (0, 0));
        False: the samples get no fault (``Scenario.start``)."""
        return any(self.fin_loss) or any(self.V_step) or any(self.sigma_step)

    def check_horizon(self, horizon: float) -> None:
        """Refuse onsets at or beyond the end of a run.

        Arguments:
          horizon: the run's horizon, s.

        Raises:
          ValueError: the spec is active and ``t_range[1] >= horizon``.
        """
        if self.active and self.t_range[1] >= horizon:
            raise ValueError(f"FaultSpec.t_range: onsets up to {self.t_range[1]} s lie outside the horizon "
                             f"[0, {horizon}) s")

    def draw(self, key, n: int) -> Fault:
        """``n`` faults, each field uniform on its range (independent draws).

        Arguments:
          key: a ``jax.random.PRNGKey``.
          n: the number of samples.

        Returns:
          ``Fault`` with (n,) leaves.
        """
        ks = jax.random.split(key, 4)
        f = jnp.result_type(float)
        u = lambda k, r: r[0] + (r[1] - r[0]) * jax.random.uniform(k, (n,), f)
        return Fault(t_fault=u(ks[0], self.t_range), fin_loss=u(ks[1], self.fin_loss), V_step=u(ks[2], self.V_step),
                     sigma_step=u(ks[3], self.sigma_step))


NO_FAULTS = FaultSpec()

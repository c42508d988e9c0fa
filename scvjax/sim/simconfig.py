"""Static simulation settings of the closed loop (``SimConfig``; not a pytree node)."""
from __future__ import annotations

import dataclasses
import math


from scvjax import validation as cc
from scvjax.sim.integrators import INTEGRATORS
from scvjax.sim.metrics import MetricConfig
from scvjax.model.sensing import SensingConfig

DT_MAX = 5.0e-3      # s: RK4 resolves the 10 ms planing time scale below this (dt study: docs/model.md)
MAX_STEPS = 2_000_000  # default limit on horizon / dt
SATURATION = ("exact", "smooth")
DEFAULT_STATE_BOUND = (1.0e3, 0.5 * math.pi, 1.0e3, 1.0e3)  # |z| m, |theta| rad, |w| m/s, |q| rad/s


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static simulation settings (not a pytree node: changing them recompiles).

    dt: control period and ZOH interval, s. The default 1 ms resolves the fastest plant
      dynamics: the planing region has real eigenvalues of order +100 1/s at w = 2 m/s
      (notes, point 9), i.e. a 10 ms time scale. See docs/model.md for the dt study.
    horizon: simulated time, s; the number of steps is ceil(horizon/dt) (the last step may
      overrun a non-multiple horizon by less than dt).
    record_every: the scan runs in blocks of this many steps and records the first sample of
      each block; with ``checkpoint=True`` every block is recomputed in the backward pass
      (``jax.checkpoint``), so reverse-mode memory grows with T / record_every + record_every
      instead of T (use record=False and record_every ~ sqrt(T) for gradients of long runs).

    Every field is checked on construction (``ValueError`` naming the field): dt in (0, 5 ms] and
    <= horizon, n_steps <= max_steps, record_every dividing n_steps, known integrator and
    saturation options, ints >= 1, bools. ``Scenario.sim()`` builds the one of a scenario.
    """

    dt: float = 1.0e-3          # s, control period and ZOH interval (<= DT_MAX = 5 ms; see above)
    horizon: float = 10.0       # s, simulated time: n_steps = ceil(horizon / dt)
    integrator: str = "rk4"     # 'rk4' or 'euler' (scvjax.sim.integrators)
    substeps: int = 1           # integrator sub-steps per control interval (h = dt / substeps)
    state_bound: tuple = DEFAULT_STATE_BOUND  # |z| m, |theta| rad, |w| m/s, |q| rad/s: leaving it is a
    #                                           divergence (the run is frozen; inf allowed)
    record: bool = True         # keep the trajectory (Rollout.trajectory); False: metrics only
    record_every: int = 1       # record every K-th step, and the block length of ``checkpoint`` (see above)
    metric_config: MetricConfig = MetricConfig()  # (or a dict of its fields) thresholds of the metrics
    checkpoint: bool = False    # rematerialise each block of record_every steps in the backward pass
    unroll: int = 1             # lax.scan unroll factor (speed only; results are identical)
    saturation: str = "exact"   # actuator amplitude law: 'exact' clip, or 'smooth' (training surrogate)
    max_steps: int = MAX_STEPS  # refuse longer runs unless raised explicitly
    sensing: SensingConfig = SensingConfig()  # (or a dict of its fields) estimator and delay line, used
    #                                           when a rollout is given ``sensors`` (scvjax.model.sensing)

    def __post_init__(self):
        cc.coerce_scalars(self, ("dt", "horizon"))  # accept NumPy / JAX scalars as numbers
        for f in ("dt", "horizon"):
            cc.check_number(f"SimConfig.{f}", getattr(self, f))
        for f, typ in (("metric_config", MetricConfig), ("sensing", SensingConfig)):
            val = getattr(self, f)
            if isinstance(val, dict):
                try:
                    object.__setattr__(self, f, typ(**val))
                except TypeError as e:
                    raise ValueError(f"SimConfig.{f}: {e}") from None
            elif not isinstance(val, typ):
                raise ValueError(f"SimConfig.{f}: must be a {typ.__name__} or a mapping of its fields, got {val!r}")
        cc.check_option("SimConfig.integrator", self.integrator, INTEGRATORS)
        cc.check_option("SimConfig.saturation", self.saturation, SATURATION)
        if self.dt > DT_MAX:
            raise ValueError(f"SimConfig.dt: must be <= {DT_MAX} s to resolve the planing dynamics (eigenvalues "
                             f"of order 100 1/s, a 10 ms time scale; docs/model.md), got {self.dt!r}")
        if self.dt > self.horizon:
            raise ValueError(f"SimConfig.dt: must not exceed the horizon {self.horizon!r} s, got {self.dt!r}")
        cc.check_int("SimConfig.max_steps", self.max_steps, 1)
        if self.n_steps > self.max_steps:
            raise ValueError(f"SimConfig: horizon {self.horizon} s / dt {self.dt} s is {self.n_steps} steps, more than "
                             f"max_steps = {self.max_steps}; raise SimConfig.max_steps to allow it")
        for f in ("substeps", "record_every", "unroll"):
            cc.check_int(f"SimConfig.{f}", getattr(self, f), 1)
        for f in ("record", "checkpoint"):
            cc.check_bool(f"SimConfig.{f}", getattr(self, f))
        cc.check_numbers("SimConfig.state_bound", self.state_bound, n=4, allow_inf=True,
                         what="bounds on |z|, |theta|, |w|, |q|:")
        if self.n_steps % self.record_every:
            raise ValueError(
                f"SimConfig.record_every: must divide the number of steps {self.n_steps} "
                f"(horizon {self.horizon} s / dt {self.dt} s), got {self.record_every}")

    def with_metrics(self, **kw) -> "SimConfig":
        """A copy with the given ``MetricConfig`` fields replaced.

        Arguments:
          **kw: ``MetricConfig`` fields (reach_tol, settle_time, u_soft_limit, x_soft_limit).

        Returns:
          ``SimConfig``.

        Raises:
          TypeError: an unknown field name; ValueError: a value ``MetricConfig`` refuses.
        """
        return dataclasses.replace(self, metric_config=dataclasses.replace(self.metric_config, **kw))

    @property
    def n_steps(self) -> int:
        """T, the number of control steps: ceil(horizon / dt), at least 1."""
        return max(1, int(math.ceil(self.horizon / self.dt - 1e-9)))

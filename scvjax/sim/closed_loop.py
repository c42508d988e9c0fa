"""The public entry points of the closed loop: ``rollout`` (one sample) and ``rollout_batch``
(many), each validating its inputs before anything is compiled.

The engine is ``scvjax.sim.loop`` (one ``lax.scan``: controller + zero-order hold + RK4 plant, the
divergence freeze); the batch layout is ``scvjax.sim.layout``; the static settings are
``scvjax.sim.simconfig.SimConfig``. The controller may be of any family of
``scvjax.control.control_law`` (its ``config`` says which): the paper's sliding-mode controller by
default, or the LQR and PID baselines.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from scvjax import validation as v
from scvjax.control import control_law
from scvjax.control import smc as ctl
from scvjax.sim import layout
from scvjax.model.actuator import Actuator, validate_actuator
from scvjax.model.disturbance import Disturbance, no_disturbance, validate_disturbance
from scvjax.model.fault import Fault, validate_fault
from scvjax.model.sensing import Sensors, validate_sensors
from scvjax.sim.loop import Rollout, Trajectory, cast_floats, simulate
from scvjax.model.plant import PlantParams, validate_plant_params
from scvjax.model.reference import PAPER_X0, Reference, paper_reference, validate_reference
from scvjax.sim.simconfig import DT_MAX, MAX_STEPS, SimConfig

__all__ = ["rollout", "rollout_batch", "validate_inputs", "SimConfig", "Rollout", "Trajectory", "cast_floats",
           "PAPER_X0", "DT_MAX", "MAX_STEPS"]


def _rollout_impl(plant, cparams, x0, reference, disturbance, actuator=None, sensors=None, fault=None, *, config,
                  sim: SimConfig):
    """One sample (every leaf has its natural shape)."""
    return simulate(plant, cparams, x0, reference, disturbance, actuator, sensors, fault, config=config, sim=sim)


_rollout_jit = jax.jit(_rollout_impl, static_argnames=("config", "sim"))


def _rollout_batch_impl(plant, cparams, x0, reference, disturbance, actuator=None, sensors=None, fault=None, *,
                        config, sim: SimConfig):
    args = (plant, cparams, x0, reference, disturbance, actuator, sensors, fault)
    B = layout.batch_size_of(*args, config=config)
    minor = [layout.to_minor(a, layout.natural(n, a, config)) for n, a in zip(layout.ARGS, args)]
    out = simulate(*minor, config=config, sim=sim, batch_shape=(B,))
    return layout.to_major(out, B)


_rollout_batch_jit = jax.jit(_rollout_batch_impl, static_argnames=("config", "sim"))


def validate_inputs(plant, controller, x0, reference, disturbance, config, sim, actuator=None, sensors=None,
                    fault=None, *, batched: bool = False) -> None:
    """Named ValueErrors for bad inputs; ``batched``: leaves may carry a leading sample axis.

    Checks of values run only on concrete inputs (inside a user's ``jit``/``vmap``/``grad``
    the values are tracers: only shapes and types are checked there).
    """
    if not isinstance(sim, SimConfig):
        raise ValueError(f"sim: expected SimConfig, got {type(sim).__name__}")
    control_law.check_config(config)
    v.check_dtypes(dict(plant=plant, controller=controller, x0=x0, reference=reference, disturbance=disturbance,
                        actuator=actuator, sensors=sensors, fault=fault))
    # reference and disturbance first: the rank and batch-size check needs their fields set
    validate_reference(reference, "reference", batched=batched)
    validate_disturbance(disturbance, "disturbance", batched=batched)
    if actuator is not None:
        validate_actuator(actuator, "actuator", batched=batched)
    if sensors is not None:
        validate_sensors(sensors, "sensors", batched=batched, sim=sim)
        if v.is_concrete(sensors.control_every) and np.unique(np.asarray(sensors.control_every)).size > 1:
            raise ValueError(f"sensors.control_every: must be the same for every sample of a batch (one control "
                             f"period per compiled loop), got {np.unique(np.asarray(sensors.control_every)).tolist()}")
        if sim.sensing.estimator == "kalman" and batched:  # one filter design per batch (scvjax.model.sensing)
            for f, a in [("kf_q", sensors.kf_q), ("kf_r", sensors.kf_r)] + [
                    (f"model.{k}", getattr(sensors.model, k)) for k in PlantParams._fields]:
                a = np.asarray(a) if v.is_concrete(a) else None
                nat = 1 if f in ("kf_q", "kf_r") else 0
                if a is not None and a.ndim == nat + 1 and np.any(a != a[:1]):
                    raise ValueError(f"sensors.{f}: the Kalman filter is designed once per batch, so it must be the "
                                     f"same for every sample (a per-sample design: one rollout_batch call per design)")
    if fault is not None:
        validate_fault(fault, "fault", batched=batched, horizon=sim.n_steps * sim.dt)
    if batched:  # ranks and a common batch size before the per-field checks, which assume them
        layout.batch_size_of(plant, controller, x0, reference, disturbance, actuator, sensors, fault, config=config)
    else:
        control_law.check_pair(config, controller)
    validate_plant_params(plant, "plant", batched=batched)
    config.validate(controller, "controller", batched=batched)
    v.check_shape("x0", x0, (4,), batched=batched)
    v.check_finite("x0", x0)
    if v.is_concrete(x0):
        x0a = np.asarray(x0)
        inside = np.all(np.abs(x0a) <= np.asarray(sim.state_bound), axis=-1)
        if not np.all(inside):
            bad = x0a if x0a.ndim == 1 else x0a[int(np.argmin(inside))]
            raise ValueError(f"x0: must lie within SimConfig.state_bound {sim.state_bound}, got {bad.tolist()}"
                             f"{v.first_bad(inside)}")


def _with_defaults(x0, reference, disturbance, config, sim):
    """The defaults of ``rollout`` / ``rollout_batch``; a non-float x0 becomes the default float."""
    config = ctl.SMCConfig() if config is None else config
    sim = SimConfig() if sim is None else sim
    reference = paper_reference() if reference is None else reference
    disturbance = no_disturbance() if disturbance is None else disturbance
    if x0 is None:
        x0 = jnp.asarray(PAPER_X0)
    elif not isinstance(x0, jax.core.Tracer):
        v.check_dtypes(dict(x0=x0))
        x0 = jnp.asarray(x0)
        if not jnp.issubdtype(x0.dtype, jnp.floating):
            x0 = x0.astype(jnp.asarray(0.0).dtype)
    return x0, reference, disturbance, config, sim


def rollout(plant: PlantParams, controller, x0=None, *,
            reference: Reference | None = None, disturbance: Disturbance | None = None,
            actuator: Actuator | None = None, sensors: Sensors | None = None, fault: Fault | None = None,
            config=None, sim: SimConfig | None = None, check: bool = True) -> Rollout:
    """Simulate the closed loop (jitted; compiled once per (config, sim, shapes, dtype)).

    Arguments:
      plant: the true plant's constants (``PlantParams``); e.g. ``cx0`` +-10 % for the
        paper's model uncertainty.
      controller: tunable quantities of the controller's family: ``SMCParams`` (e.g. from
        ``scvjax.get_preset``), ``LQRParams`` or ``PIDParams``.
      x0: initial state (4,) float, [z m, theta rad, w m/s, q rad/s]; default the paper's
        [0, 0, 2, 0] (``PAPER_X0``). Its dtype sets the precision of the whole rollout (float32
        or float64; an integer x0 becomes the default float).
      reference: default ``paper_reference()`` (z_d = 2 sin t + 20).
      disturbance: default none; ``planing_disturbance(0.1)`` is the paper's 10 % F_p.
      actuator: default none (the paper: the command acts directly); an ``Actuator``
        (``scvjax.model.actuator``: saturation, rate limit, servo lag, initial position).
      sensors: default none (the paper: the controller knows the true state at every plant step);
        a ``Sensors`` (``scvjax.model.sensing``: noise, bias, drift, latency, control rate, estimator of w;
        its static structure is ``sim.sensing``).
      fault: default none; a ``Fault`` (``scvjax.model.fault``): fin loss, a step in V or sigma at t_fault.
      config: controller structure and family (``SMCConfig``, default the paper's;
        ``LQRConfig``; ``PIDConfig``: ``scvjax.control.control_law``).
      sim: ``SimConfig`` (dt, horizon, integrator, recording).
      check: validate the inputs first (default). ``False`` skips it, for hot loops whose
        inputs were validated once (``tuning``, ``sweep``).

    Returns:
      ``Rollout``: ``metrics`` (``Metrics``: () per metric, (2,) per input), ``diverged`` () bool,
      ``diverged_step`` () int32 (the step whose update failed, -1 if none) and, with
      ``sim.record``, the time-major ``trajectory`` (t (T/K + 1,), x and x_d (T/K + 1, 4), u and
      u_cmd (T/K, 2), with T = ``sim.n_steps``, K = ``sim.record_every``); ``out.x`` etc. read it
      (None without a record). A diverged run is frozen at its last valid state: no NaN or inf
      leaves it.

    Raises:
      ValueError: an input of the wrong type, shape or dtype, a non-finite or out-of-range value,
        ``controller`` not of ``config``'s family, x0 outside ``sim.state_bound``, a latency beyond
        ``sim.sensing.max_latency`` or a fault onset outside the horizon; the message names the
        parameter. Inputs are validated before compilation; inside ``jax.jit``/``jax.vmap``/
        ``jax.grad`` only shapes and types can be checked (the values are tracers).

    ``rollout`` composes with ``jax.vmap`` (over any traced leaf, e.g. ``PlantParams(cx0=c)``; for
    batches ``rollout_batch`` is faster) and ``jax.grad`` (of a metric with respect to the
    controller's parameters: the README's example, ``tests/test_composability.py``).

    Examples:
      >>> import scvjax
      >>> preset = scvjax.get_preset("paper")
      >>> sim = scvjax.SimConfig(horizon=0.1)
      >>> out = scvjax.rollout(scvjax.PlantParams(), preset.params, config=preset.config, sim=sim,
      ...                      disturbance=scvjax.planing_disturbance(0.1))
      >>> out.x.shape, out.u.shape, bool(out.diverged)   # the faithful preset diverges within 60 ms
      ((101, 4), (100, 2), True)
    """
    x0, reference, disturbance, config, sim = _with_defaults(x0, reference, disturbance, config, sim)
    if check:
        validate_inputs(plant, controller, x0, reference, disturbance, config, sim, actuator, sensors, fault)
    return _rollout_jit(plant, controller, x0, reference, disturbance, actuator, sensors, fault, config=config, sim=sim)


def rollout_batch(plant: PlantParams, controller, x0=None, *,
                  reference: Reference | None = None, disturbance: Disturbance | None = None,
                  actuator: Actuator | None = None, sensors: Sensors | None = None, fault: Fault | None = None,
                  config=None, sim: SimConfig | None = None, check: bool = True) -> Rollout:
    """Simulate B closed loops at once (jitted; the fast path for batches).

    Every input leaf either has its one-sample shape (shared by all samples) or one extra
    leading axis of size B (one value per sample), e.g. ``PlantParams(cx0=jnp.array([...]))``
    with everything else shared, or a batch of ``Samples`` leaves. The result is what
    ``jax.vmap(rollout)`` over the batched leaves returns: every Rollout field with a leading
    batch axis (``t`` included), equal to it to rounding. Internally the samples are stepped as a
    structure of arrays, the batch being the minor axis of every array (``scvjax._linalg``),
    which is several times faster than vmap on CPU (docs/BENCHMARKS.md).

    Defaults as in ``rollout``. Inputs are validated before compilation (ValueError naming the
    parameter and, for a per-sample value, the first offending sample).

    Arguments:
      plant: ``PlantParams``, each field a scalar (shared) or (B,) (one per sample).
      controller: the family's parameters (``SMCParams``, ...), each leaf of its one-sample shape
        (shared: one controller flown on every sample, the usual case) or with a leading (B,).
      x0: (4,) or (B, 4) float, [z m, theta rad, w m/s, q rad/s]; default ``PAPER_X0`` for every
        sample.
      reference, disturbance, actuator, sensors, fault: as in ``rollout``, each leaf shared or
        with a leading (B,) (e.g. the fields of a ``Samples`` batch). ``sensors.control_every``,
        and with the Kalman estimator the filter's design (kf_q, kf_r, model), must be the same
        for every sample.
      config, sim, check: as in ``rollout`` (one structure and one set of static settings for the
        whole batch).

    Returns:
      ``Rollout`` whose every leaf has a leading (B,): metrics (B,) or (B, 2), diverged (B,),
      diverged_step (B,) and, with ``sim.record``, t (B, T/K + 1), x (B, T/K + 1, 4), u (B, T/K, 2),
      ... B is the common size of the batched leaves (1 when no leaf is batched).

    Raises:
      ValueError: as ``rollout``, and batched leaves of different sizes B, a leaf with more than
        one extra axis, or a per-sample ``control_every`` / filter design; the message names the
        parameter and the first offending sample.

    Examples:
      >>> import jax.numpy as jnp, scvjax
      >>> pre = scvjax.get_preset("recommended")
      >>> out = scvjax.rollout_batch(scvjax.PlantParams(cx0=jnp.array([0.738, 0.902])), pre.params,
      ...                            config=pre.config, sim=scvjax.SimConfig(horizon=0.1, record=False))
      >>> out.metrics.ise_z.shape, out.diverged.shape, out.x is None
      ((2,), (2,), True)
    """
    x0, reference, disturbance, config, sim = _with_defaults(x0, reference, disturbance, config, sim)
    if check:
        validate_inputs(plant, controller, x0, reference, disturbance, config, sim, actuator, sensors, fault,
                        batched=True)
    return _rollout_batch_jit(plant, controller, x0, reference, disturbance, actuator, sensors, fault, config=config,
                              sim=sim)

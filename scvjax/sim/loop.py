"""The closed loop in one ``lax.scan``: digital controller + zero-order hold + RK4 plant.

At each control sample t_k = k dt (k = 0..T-1):
  1. the reference gives x_d(t_k), u_d(t_k);
  2. the controller (any family of ``scvjax.control.control_law``) maps (x_k, x_d, u_d) to u_k and
     advances its own states;
  3. u_k is held over [t_k, t_k + dt] while the true plant
     dx/dt = A x + B u_k + C_g + D_p F_p(w) + f(t, x) is integrated with RK4 (or Euler)
     in ``substeps`` sub-steps; with actuators the plant sees the servo position instead.
The true plant (``plant``) and the controller's model (``params.model``) are separate: the
paper's model uncertainty is ``plant.cx0`` differing from the controller's ``model.cx0``.
The scan carries a ``LoopCarry``; each step is ``control_tick`` (measurement and controller),
``plant_step`` (hold and integration), ``freeze`` (the divergence check) and the metrics' update.

Divergence: if the new state leaves ``SimConfig.state_bound`` or anything becomes
non-finite, the run is frozen at its last valid state (every later output repeats it), the
flag ``diverged`` is set and ``diverged_step`` records the step k whose update failed. No NaN
or inf leaves the rollout, and the frozen state is finite, so gradients stay finite too.

This module is the engine; the public, validated entry points are ``scvjax.rollout`` and
``scvjax.rollout_batch`` (``scvjax.sim.closed_loop``).
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from scvjax import _linalg as la
from scvjax.model import actuator as act
from scvjax.model import fault as flt
from scvjax.model import sensing as sen
from scvjax.sim import metrics as met
from scvjax.model.disturbance import time_constants, time_signal
from scvjax.sim.integrators import integrate_interval
from scvjax.model.plant import plant_matrices, planing_constants, planing_force_from
from scvjax.model.plant import rhs as plant_rhs
from scvjax.model.reference import reference_at
from scvjax.sim.simconfig import SimConfig


class Trajectory(NamedTuple):
    """Time-major record of a rollout (``SimConfig.record``).

    With T = n_steps and K = record_every: t, x, x_d, F_p have T/K + 1 samples
    (t = 0, K dt, ..., T dt); u, u_cmd and the controller's record have T/K samples at t[:-1]
    (the value used over [t_k, t_k + dt)).
    """

    t: jnp.ndarray         # (T+1,) s
    x: jnp.ndarray         # (T+1, 4) [z m, theta rad, w m/s, q rad/s]
    x_d: jnp.ndarray       # (T+1, 4) reference state
    F_p: jnp.ndarray       # (T+1,) planing force of the true plant, N (from its constants before any fault)
    u: jnp.ndarray         # (T, 2) [delta_f, delta_c] applied (servo position at t_k), rad
    u_cmd: jnp.ndarray     # (T, 2) the controller's command before any saturation, rad
    controller: object     # the family's record (``config.record``): e.g. SMCRecord (s, gamma_hat, ...)
    x_seen: Optional[jnp.ndarray] = None  # (T, 4) what the controller saw at t[:-1] (with sensors; else None)


class Rollout(NamedTuple):
    """A closed-loop run: metrics, the divergence flag, and the trajectory if recorded.

    ``t``, ``x``, ``x_d``, ``F_p``, ``u`` and ``u_cmd`` read the trajectory (None when
    ``record=False``); the controller's internals are ``trajectory.controller``.
    """

    metrics: met.Metrics                   # the run's metrics (over its valid steps)
    diverged: jnp.ndarray                  # () bool
    diverged_step: jnp.ndarray             # () int32, step whose update failed; -1 if none
    trajectory: Optional[Trajectory] = None  # the record (SimConfig.record=True), else None

    def _traj(self, name):
        return None if self.trajectory is None else getattr(self.trajectory, name)

    t = property(lambda self: self._traj("t"))
    x = property(lambda self: self._traj("x"))
    x_d = property(lambda self: self._traj("x_d"))
    F_p = property(lambda self: self._traj("F_p"))
    u = property(lambda self: self._traj("u"))
    u_cmd = property(lambda self: self._traj("u_cmd"))


def all_finite(tree, nb: int = 0):
    """Per sample: every inexact leaf finite (reduced over all but the ``nb`` trailing batch axes)."""
    # One (M, ...) matrix of every entry times 0, contracted with ones by a single dot: the sum is
    # NaN iff one entry is inf or NaN. A dot is one library kernel that reads the matrix once.
    # The earlier form (unrolled element-wise sums of every leaf's slices) was one XLA fusion of
    # about 450 ops that XLA also duplicated for ``diverged_step``: two thirds of the forward's
    # time per step at batch 256 (docs/BENCHMARKS.md).
    rows = []
    for l in jax.tree_util.tree_leaves(tree):
        l = jnp.asarray(l)
        if jnp.issubdtype(l.dtype, jnp.inexact):
            rows.append(l.reshape((-1,) + l.shape[l.ndim - nb:]))
    if not rows:
        return jnp.asarray(True)
    dtype = jnp.result_type(*rows)
    bs = jnp.broadcast_shapes(*(r.shape[1:] for r in rows))
    X = jnp.concatenate([jnp.broadcast_to(r.astype(dtype), r.shape[:1] + bs) for r in rows], axis=0)
    return jnp.isfinite(jnp.tensordot(jnp.ones(X.shape[0], dtype), X * 0, axes=1))


def _like(tree, ref):
    """``tree`` with each leaf broadcast to the shape and cast to the dtype of ``ref``'s."""
    return jax.tree_util.tree_map(lambda a, r: jnp.broadcast_to(a, r.shape).astype(r.dtype), tree, ref)


def _tree_where(c, a, b):
    return jax.tree_util.tree_map(lambda p, q: jnp.where(c, p, q), a, b)


def cast_floats(tree, dtype):
    """Every floating-point leaf of ``tree`` as ``dtype`` (float32 / float64); other leaves unchanged.

    How a rollout takes the precision of its ``x0`` (and the tuner its ``precision``): every input
    is cast first.

    Arguments:
      tree: any pytree (NamedTuples, dicts, ...; None leaves stay None).
      dtype: the floating dtype, e.g. ``jnp.float32``.

    Returns:
      The tree with every leaf as a JAX array: floating ones cast to ``dtype``, the others (ints,
      bools) with their own values and dtypes.

    Examples:
      >>> import jax.numpy as jnp, scvjax
      >>> out = scvjax.cast_floats({"x": 1.5, "n": 3}, jnp.float32)
      >>> out["x"].dtype, out["n"].dtype == jnp.asarray(3).dtype
      (dtype('float32'), True)
    """
    def f(l):
        a = jnp.asarray(l)
        return a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a
    return jax.tree_util.tree_map(f, tree)


def _not_broadcasts(prim, *_, **__):
    """Remat policy of the scan body: save every intermediate but the outputs of broadcasts."""
    return prim is not jax.lax.broadcast_in_dim_p


class LoopCarry(NamedTuple):
    """What ``simulate``'s scan carries from control step k to k + 1 (leaves end in the batch axes).

    Shapes are per sample; the batch axes follow them. A pytree: the scan carries its leaves, in
    this field order. Once a sample has diverged, its x, cs, delta, last_out, sensing and seen keep
    their last valid values (the freeze) and acc adds nothing more. ``sensing`` and ``seen`` are
    None without sensors.
    """

    x: jnp.ndarray              # (4,) true plant state at t_k: [z m, theta rad, w m/s, q rad/s]
    cs: object                  # the controller's state (its family's ``init``/``step`` pytree)
    delta: jnp.ndarray          # (2,) rad: the servo position at t_k (with an actuator), else the last command
    diverged: jnp.ndarray       # () bool: the sample is frozen
    diverged_step: jnp.ndarray  # () int32: the step k whose update failed; -1 if none
    acc: met.MetricAccumulator  # the metrics' running sums over the valid steps
    last_out: object            # the controller's output of the last valid step, u = the input applied, rad
    #                             (what a frozen run keeps recording; zeros and the initial input before step 0)
    sensing: Optional[sen.SensorState] = None  # noise draws, delay line, drift, estimate (with sensors)
    seen: Optional[tuple] = None  # (x_seen (4,), out): what the controller saw at its last tick and its
    #                               output then, held until the next tick (with sensors)


def simulate(plant, cparams, x0, reference, disturbance, actuator=None, sensors=None, fault=None, *, config,
             sim: SimConfig, batch_shape: tuple = ()) -> Rollout:
    """The closed loop on inputs whose leaves end in ``batch_shape`` (or size-1 axes: shared).

    ``batch_shape = ()`` is one sample; ``(B,)`` steps B samples with the batch as the minor
    axis of every array (structure of arrays, ``scvjax._linalg``). Returns a Rollout whose
    leaves keep the batch axes last (``scvjax.sim.layout`` reorders them).

    ``config`` is any family of ``scvjax.control.control_law`` and ``cparams`` its parameters.
    ``actuator=None``: the controller's output drives the plant directly, held over the
    interval (the paper). An ``Actuator``: the plant sees the servo position of
    ``scvjax.model.actuator`` (its exact response at every RK4 stage), which starts at
    ``actuator.u0`` and follows the saturated command.
    ``sensors=None``: the controller sees the true state at every plant step (the paper). A
    ``Sensors`` (``scvjax.model.sensing``, structure ``sim.sensing``): it sees noisy, biased, delayed
    measurements (and an estimate of w) every ``control_every`` plant steps, its command held
    between them. ``fault=None``: the plant is time-invariant; a ``Fault`` (``scvjax.model.fault``)
    changes its constants from ``t_fault`` on. The metrics always measure the true state.
    """
    dtype = jnp.asarray(x0).dtype
    plant, cparams, x0, reference, disturbance, actuator, sensors, fault = cast_floats(
        (plant, cparams, x0, reference, disturbance, actuator, sensors, fault), dtype)
    nb = len(batch_shape)
    ones = (1,) * nb
    full = lambda a, natural: jnp.broadcast_to(a, natural + batch_shape)
    dt = jnp.asarray(sim.dt, dtype)
    T, K = sim.n_steps, sim.record_every
    pm = plant_matrices(plant)
    pc = planing_constants(plant)
    sensing = sensors is not None
    scfg = sim.sensing
    if sensing:
        every = jnp.reshape(sensors.control_every, (-1,))[0]   # the same for the whole batch (validated)
        dt_c = every.astype(dtype) * dt                   # the control period, s
        est = sen.design(sen.shared_design(sensors), dt_c) if scfg.estimator == "kalman" else None
    else:
        dt_c = dt
    consts = config.prepare(cparams, reference, dt_c)
    if fault is not None:
        plant_f = flt.after(plant, fault)
        pm_f, pc_f = plant_matrices(plant_f), planing_constants(plant_f)
    dsig = time_constants(disturbance)
    dist_Dp0 = disturbance.planing_fraction * pm.Dp
    bound = jnp.asarray(sim.state_bound, dtype).reshape((4,) + ones)
    mc = sim.metric_config
    u_soft = jnp.asarray(mc.u_soft_limit, dtype).reshape((2,) + ones)
    x_soft = jnp.asarray(mc.x_soft_limit, dtype).reshape((4,) + ones)
    servo = actuator is not None
    smooth = sim.saturation == "smooth"
    if servo:  # the excess of the command over the physical limit is always measured (a traced value)
        u_soft = jnp.minimum(u_soft, actuator.u_max)
    w_hint = reference_at(jnp.zeros((), dtype), reference).x_d[2]

    def plant_at(t):
        """The true plant's matrices and planing constants at t (after the fault's onset, the faulted ones)."""
        if fault is None:
            return pm, pc
        on = flt.active(t, fault)
        return _tree_where(on, pm_f, pm), _tree_where(on, pc_f, pc)

    def control_tick(c, k, rp):
        """The controller's step at t_k: (sensing state, x_seen, tick, controller state, output).

        Without sensors it sees the true state every step (x_seen and tick None)."""
        if not sensing:
            cs_new, out = config.step(c.cs, c.x, rp.x_d, rp.u_d, cparams, consts, dt)
            return c.sensing, None, None, cs_new, out
        # The measurement and the controller run at the control instants only, each in a lax.cond
        # on the batch's shared tick: the command is held in between (zero-order hold), the
        # controller's work is done once per control period, and the conditionals' outputs are
        # materialised, so XLA does not fuse the measurement chain (noise, delay line, filter)
        # into each of the controller's consumers and recompute it there.
        x_held, held = c.seen
        j = k // every
        tick = (k - j * every) == 0
        ss_new, x_seen = jax.lax.cond(
            tick, lambda ss_, x_: sen.measure(ss_, x_, j, k == 0, w_hint, sensors, est, scfg, dt_c, batch_shape),
            lambda ss_, x_: (ss_, x_held), c.sensing, c.x)
        # (the step's outputs broadcast to the held ones' shapes: a shared quantity, e.g. the
        # fixed-gain family's gamma, comes out of the step with a size-1 batch axis)
        cs_new, out = jax.lax.cond(
            tick, lambda cs_, xs_: _like(config.step(cs_, xs_, rp.x_d, rp.u_d, cparams, consts, dt_c), (cs_, held)),
            lambda cs_, xs_: (cs_, held), c.cs, x_seen)
        return ss_new, x_seen, tick, cs_new, out

    def plant_step(x, delta, u, t, pm_t, pc_t):
        """The true plant over [t_k, t_k + dt] under the held input u (with an actuator, the servo's response
        to the saturated u): (x_new, delta_new, u_applied, servo rate at t_k or None)."""
        dist_Dp = dist_Dp0 if fault is None else disturbance.planing_fraction * pm_t.Dp
        if servo:
            c = act.saturate(u, actuator, smooth=smooth)

            def f(h, xx):
                F = planing_force_from(xx[2], pc_t)
                u_h = act.position(delta, c, h, actuator)
                return plant_rhs(pm_t, xx, u_h, F) + (dist_Dp * F + time_signal(t + h, dsig))

            x_new = integrate_interval(f, jnp.zeros((), dtype), x, dt, method=sim.integrator,
                                       substeps=sim.substeps)
            return x_new, act.position(delta, c, dt, actuator), delta, act.start_rate(delta, c, actuator, dt)

        def f(tt, xx):
            F = planing_force_from(xx[2], pc_t)
            # eq. (13) + f(t, x) of eq. (14): extra planing fraction + time signal
            return plant_rhs(pm_t, xx, u, F) + (dist_Dp * F + time_signal(tt, dsig))

        x_new = integrate_interval(f, t, x, dt, method=sim.integrator, substeps=sim.substeps)
        return x_new, u, u, None

    def freeze(c, k, x_new, cs_new, delta_new, out, u_applied, ss_new, x_seen):
        """The next carry but its metrics: the step's update, or, once it failed (a non-finite value or a state
        outside ``state_bound``), the last valid values for good."""
        # the sensing state needs no check of its own: a non-finite estimate reaches the controller's
        # output, which is checked, and the draws, delay line and drift are finite by construction
        ok = all_finite((x_new, cs_new, out, delta_new), nb) & la.lall(jnp.abs(x_new) <= bound)
        failed_now = (~ok) & (~c.diverged)
        div_new = c.diverged | (~ok)
        div_step = jnp.where(failed_now, k, c.diverged_step).astype(jnp.int32)
        x_next = jnp.where(div_new, c.x, x_new)
        cs_next = _tree_where(div_new, c.cs, cs_new)
        delta_next = jnp.where(div_new, c.delta, delta_new)
        rec = _tree_where(div_new, c.last_out, out._replace(u=u_applied))
        if sensing:
            ss_next = _tree_where(div_new, c.sensing, ss_new)
            seen_next = _tree_where(div_new, c.seen, (x_seen, out))
        else:
            ss_next, seen_next = c.sensing, c.seen
        return c._replace(x=x_next, cs=cs_next, delta=delta_next, diverged=div_new, diverged_step=div_step,
                          last_out=rec, sensing=ss_next, seen=seen_next)

    def one_step(c: LoopCarry, k):
        """Control step k: (next carry, this step's record (u, u_raw, the controller's record, x_seen))."""
        t = k.astype(dtype) * dt
        rp = reference_at(t, reference)
        pm_t, pc_t = plant_at(t)
        ss_new, x_seen, tick, cs_new, out = control_tick(c, k, rp)
        x_new, delta_new, u_applied, rate = plant_step(c.x, c.delta, out.u, t, pm_t, pc_t)
        if sensing:  # the estimator's next input: the servo position (or the command) at the tick
            ss_new = ss_new._replace(u_prev=jnp.where(tick, u_applied, ss_new.u_prev))
        e_true = c.x - rp.x_d if sensing else out.e  # the metrics measure the true state
        nxt = freeze(c, k, x_new, cs_new, delta_new, out, u_applied, ss_new, x_seen)
        planing = jnp.abs(c.x[2]) > pc_t.w_threshold
        acc = met.accumulate(c.acc, k, t, e_true, u_applied, dt, ~nxt.diverged, reach_tol=mc.reach_tol,
                             settle_time=mc.settle_time, u_soft_limit=u_soft, x=c.x, x_soft_limit=x_soft,
                             u_cmd=out.u_raw, rate=rate, planing=planing, inv_V=pc_t.inv_V)
        rec = nxt.last_out
        snap = (rec.u, rec.u_raw, config.record(c.cs, rec), x_seen)
        return nxt._replace(acc=acc), snap

    # Reverse mode saves every intermediate of a step for the backward pass (one stacked array,
    # one store per step each) except the outputs of broadcasts (shared, size-1 batch axes
    # expanded to the batch; masks of jnp.where): those are recomputed in the backward pass,
    # where XLA fuses them into their consumers for free. Fewer stores, the same numbers.
    one_step = jax.checkpoint(one_step, prevent_cse=False, policy=_not_broadcasts)

    def block(carry, b):
        k0 = b * K
        carry, snap = one_step(carry, k0)
        if K > 1:
            carry, _ = jax.lax.scan(lambda c, k: (one_step(c, k)[0], None), carry, k0 + jnp.arange(1, K),
                                    unroll=min(sim.unroll, K - 1))
        out = (carry.x, snap) if sim.record else None
        return carry, out

    if sim.checkpoint:
        block = jax.checkpoint(block)
    u0 = None if actuator is None else actuator.u0
    cs0 = config.init(cparams, consts, reference, u0)
    cs0 = jax.tree_util.tree_map(lambda a: full(a, a.shape[:a.ndim - nb]), cs0)
    x0 = full(x0, (4,))
    delta0 = jnp.zeros((2,) + batch_shape, dtype) if actuator is None else full(actuator.u0, (2,))
    # the output recorded when a run diverges at its first step: zeros, and the initial input
    rp0 = reference_at(jnp.zeros((), dtype), reference)
    out_shape = jax.eval_shape(lambda: config.step(cs0, x0, full(rp0.x_d, (4,)), rp0.u_d, cparams, consts, dt)[1])
    zero_out = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape[:s.ndim - nb] + batch_shape, s.dtype), out_shape)
    zero_out = zero_out._replace(u=delta0, u_raw=delta0)
    ss0 = sen.init(sensors, scfg, x0, batch_shape) if sensing else None
    carry0 = LoopCarry(x=x0, cs=cs0, delta=delta0, diverged=jnp.zeros(batch_shape, bool),
                       diverged_step=jnp.full(batch_shape, -1, jnp.int32), acc=met.init(dtype, batch_shape),
                       last_out=zero_out, sensing=ss0, seen=(x0, zero_out) if sensing else None)
    carry, outs = jax.lax.scan(block, carry0, jnp.arange(T // K), unroll=min(sim.unroll, T // K) if K == 1 else 1)
    diverged, div_step = carry.diverged, carry.diverged_step
    metrics = met.finalize(carry.acc, T, dt, diverged)
    if not sim.record:
        return Rollout(metrics=metrics, diverged=diverged, diverged_step=div_step)
    xs_after, (u, u_raw, internals, x_seen) = outs
    x = jnp.concatenate([x0[None], xs_after], axis=0)
    t = jnp.arange(T // K + 1, dtype=dtype) * (K * dt)
    x_d = jax.vmap(lambda tt: full(reference_at(tt, reference).x_d, (4,)))(t)
    F_p = planing_force_from(x[:, 2], jax.tree_util.tree_map(lambda a: a[None], pc))
    traj = Trajectory(t=t, x=x, x_d=x_d, F_p=F_p, u=u, u_cmd=u_raw, controller=internals, x_seen=x_seen)
    return Rollout(metrics=metrics, diverged=diverged, diverged_step=div_step, trajectory=traj)

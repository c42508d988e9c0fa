"""Closed-loop rollout: digital controller + zero-order hold + RK4 plant, in one ``lax.scan``.

At each control sample t_k = k dt (k = 0..T-1):
  1. the reference gives x_d(t_k), u_d(t_k);
  2. the controller maps (x_k, x_d, u_d) to u_k and advances its own states
     (int e, M1_hat, M2_hat, RBF weights, centres and widths);
  3. u_k is held over [t_k, t_k + dt] while the true plant
     dx/dt = A x + B u_k + C_g + D_p F_p(w) + f(t, x) is integrated with RK4 (or Euler)
     in ``substeps`` sub-steps.
The true plant (``plant``) and the controller's model (``controller.model``) are separate:
the paper's model uncertainty is ``plant.cx0`` differing from ``controller.model.cx0``.

Divergence: if the new state leaves ``SimConfig.state_bound`` or anything becomes
non-finite, the run is frozen at its last valid state (every later output repeats it), the
flag ``diverged`` is set and ``diverged_step`` records the step k whose update failed. No NaN
or inf leaves the rollout, and the frozen state is finite, so gradients stay finite too.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from scvjax import _linalg as la
from scvjax import _validation as v
from scvjax import actuator as act
from scvjax import controller as ctl
from scvjax import metrics as met
from scvjax.actuator import Actuator, validate_actuator
from scvjax.disturbance import Disturbance, no_disturbance, validate_disturbance
from scvjax.disturbance import prepare as prepare_disturbance, time_signal as dist_signal
from scvjax.integrators import INTEGRATORS, integrate_interval
from scvjax.plant import PlantParams, plant_matrices, planing_constants, planing_force_from, validate_plant_params
from scvjax.plant import rhs as plant_rhs
from scvjax.reference import PAPER_X0, Reference, paper_reference, reference_at, validate_reference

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
    """

    dt: float = 1.0e-3
    horizon: float = 10.0
    integrator: str = "rk4"
    substeps: int = 1
    state_bound: tuple = DEFAULT_STATE_BOUND
    record: bool = True
    record_every: int = 1
    reach_tol: float = 0.1      # m, threshold of the reach-time metric
    settle_time: float = 2.0    # s, start of the window of rms_z_settled
    u_soft_limit: tuple = (math.inf, math.inf)  # rad, limits of the u_excess_sq metric
    x_soft_limit: tuple = (math.inf, math.inf, math.inf, math.inf)  # limits of the x_excess_sq metric
    checkpoint: bool = False    # rematerialise each block of record_every steps in the backward pass
    unroll: int = 1             # lax.scan unroll factor (speed only; results are identical)
    saturation: str = "exact"   # actuator amplitude law: 'exact' clip, or 'smooth' (training surrogate)
    max_steps: int = MAX_STEPS  # refuse longer runs unless raised explicitly

    def __post_init__(self):
        for f in ("dt", "horizon", "reach_tol", "settle_time"):  # accept NumPy / JAX scalars as numbers
            val = getattr(self, f)
            if not isinstance(val, (bool, int, float)) and np.ndim(val) == 0 and v.is_concrete(val):
                a = np.asarray(val)
                if np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer):
                    object.__setattr__(self, f, float(a))
        for f in ("dt", "horizon", "reach_tol"):
            val = getattr(self, f)
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val) or val <= 0:
                raise ValueError(f"SimConfig.{f}: must be a finite number > 0, got {val!r}")
        if not isinstance(self.settle_time, (int, float)) or not math.isfinite(self.settle_time) or self.settle_time < 0:
            raise ValueError(f"SimConfig.settle_time: must be a finite number >= 0, got {self.settle_time!r}")
        v.check_choice("SimConfig.integrator", self.integrator, INTEGRATORS)
        v.check_choice("SimConfig.saturation", self.saturation, SATURATION)
        if self.dt > DT_MAX:
            raise ValueError(f"SimConfig.dt: must be <= {DT_MAX} s to resolve the planing dynamics (eigenvalues "
                             f"of order 100 1/s, a 10 ms time scale; docs/model.md), got {self.dt!r}")
        if self.dt > self.horizon:
            raise ValueError(f"SimConfig.dt: must not exceed the horizon {self.horizon!r} s, got {self.dt!r}")
        if isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ValueError(f"SimConfig.max_steps: must be an int >= 1, got {self.max_steps!r}")
        if self.n_steps > self.max_steps:
            raise ValueError(f"SimConfig: horizon {self.horizon} s / dt {self.dt} s is {self.n_steps} steps, more than "
                             f"max_steps = {self.max_steps}; raise SimConfig.max_steps to allow it")
        for f in ("substeps", "record_every", "unroll"):
            val = getattr(self, f)
            if isinstance(val, bool) or not isinstance(val, int) or val < 1:
                raise ValueError(f"SimConfig.{f}: must be an int >= 1, got {val!r}")
        for f in ("record", "checkpoint"):
            if not isinstance(getattr(self, f), bool):
                raise ValueError(f"SimConfig.{f}: must be a bool, got {getattr(self, f)!r}")
        xl = self.x_soft_limit
        if (not isinstance(xl, tuple) or len(xl) != 4
                or not all(isinstance(b, (int, float)) and not math.isnan(b) and b > 0 for b in xl)):
            raise ValueError(f"SimConfig.x_soft_limit: must be a tuple of 4 numbers > 0 (inf allowed), got {xl!r}")
        ul = self.u_soft_limit
        if (not isinstance(ul, tuple) or len(ul) != 2
                or not all(isinstance(b, (int, float)) and not math.isnan(b) and b > 0 for b in ul)):
            raise ValueError(f"SimConfig.u_soft_limit: must be a tuple of 2 numbers > 0 (inf allowed), got {ul!r}")
        sb = self.state_bound
        if (not isinstance(sb, tuple) or len(sb) != 4
                or not all(isinstance(b, (int, float)) and b > 0 for b in sb)):
            raise ValueError(f"SimConfig.state_bound: must be a tuple of 4 numbers > 0 (|z|, |theta|, |w|, |q|), got {sb!r}")
        if self.n_steps % self.record_every:
            raise ValueError(
                f"SimConfig.record_every: must divide the number of steps {self.n_steps} "
                f"(horizon {self.horizon} s / dt {self.dt} s), got {self.record_every}")

    @property
    def n_steps(self) -> int:
        return max(1, int(math.ceil(self.horizon / self.dt - 1e-9)))


class Rollout(NamedTuple):
    """Time-major closed-loop trajectory and its metrics.

    With T = n_steps and K = record_every: t, x, x_d, F_p have T/K + 1 samples
    (t = 0, K dt, ..., T dt); u, s, gamma_hat and the adaptive estimates have T/K samples at
    t[:-1] (the value used over [t_k, t_k + dt)). All are None when ``record=False``.
    """

    t: Optional[jnp.ndarray]          # (T+1,) s
    x: Optional[jnp.ndarray]          # (T+1, 4) [z m, theta rad, w m/s, q rad/s]
    x_d: Optional[jnp.ndarray]        # (T+1, 4) reference state
    F_p: Optional[jnp.ndarray]        # (T+1,) planing force of the true plant, N
    u: Optional[jnp.ndarray]          # (T, 2) [delta_f, delta_c] applied (servo position at t_k), rad
    s: Optional[jnp.ndarray]          # (T, 2) sliding variable
    gamma_hat: Optional[jnp.ndarray]  # (T,) switching gain
    M1_hat: Optional[jnp.ndarray]     # (T, 4, 2)
    M2_hat: Optional[jnp.ndarray]     # (T, 2, 2)
    weights: Optional[jnp.ndarray]    # (T, N)
    centres: Optional[jnp.ndarray]    # (T, 4, N)
    widths: Optional[jnp.ndarray]     # (T, N)
    metrics: met.Metrics
    diverged: jnp.ndarray             # () bool
    diverged_step: jnp.ndarray        # () int32, step whose update failed; -1 if none
    u_cmd: Optional[jnp.ndarray] = None  # (T, 2) the controller's command before any saturation, rad


def _all_finite(tree, nb: int = 0):
    """Per sample: every inexact leaf finite (reduced over all but the ``nb`` trailing batch axes)."""
    # sum of x * 0 over a sample is NaN iff one of its entries is inf or NaN; the sums are
    # unrolled element-wise adds (``la.lsum``), which XLA vectorises along the batch.
    ok = jnp.asarray(True)
    for l in jax.tree_util.tree_leaves(tree):
        l = jnp.asarray(l)
        if jnp.issubdtype(l.dtype, jnp.inexact):
            z = l * 0
            while z.ndim > nb:
                z = la.lsum(z)
            ok = ok & jnp.isfinite(z)
    return ok


def _tree_where(c, a, b):
    return jax.tree_util.tree_map(lambda p, q: jnp.where(c, p, q), a, b)


def cast_floats(tree, dtype):
    """Every floating-point leaf of ``tree`` as ``dtype`` (float32 / float64); other leaves unchanged."""
    def f(l):
        a = jnp.asarray(l)
        return a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a
    return jax.tree_util.tree_map(f, tree)


_cast = cast_floats


def _simulate(plant, cparams, x0, reference, disturbance, actuator=None, *, config: ctl.ControllerConfig,
              sim: SimConfig, batch_shape: tuple = ()):
    """The closed loop on inputs whose leaves end in ``batch_shape`` (or size-1 axes: shared).

    ``batch_shape = ()`` is one sample; ``(B,)`` steps B samples with the batch as the minor
    axis of every array (structure of arrays, ``scvjax._linalg``). Returns a Rollout whose
    leaves keep the batch axes last (the public entry points reorder them).

    ``actuator=None``: the controller's output drives the plant directly, held over the
    interval (the paper). An ``Actuator``: the plant sees the servo position of
    ``scvjax.actuator`` (its exact response at every RK4 stage), which starts at
    ``actuator.u0`` and follows the saturated command.
    """
    dtype = jnp.asarray(x0).dtype
    plant, cparams, x0, reference, disturbance, actuator = _cast(
        (plant, cparams, x0, reference, disturbance, actuator), dtype)
    nb = len(batch_shape)
    ones = (1,) * nb
    full = lambda a, natural: jnp.broadcast_to(a, natural + batch_shape)
    dt = jnp.asarray(sim.dt, dtype)
    T, K = sim.n_steps, sim.record_every
    pm = plant_matrices(plant)
    pc = planing_constants(plant)
    consts = ctl.prepare(cparams, config, reference.A_d, reference.B_d)
    dsig = prepare_disturbance(disturbance)
    dist_Dp = disturbance.planing_fraction * pm.Dp
    bound = jnp.asarray(sim.state_bound, dtype).reshape((4,) + ones)
    u_soft = jnp.asarray(sim.u_soft_limit, dtype).reshape((2,) + ones)
    x_soft = jnp.asarray(sim.x_soft_limit, dtype).reshape((4,) + ones)
    servo = actuator is not None
    smooth = sim.saturation == "smooth"
    if servo:  # the excess of the command over the physical limit is always measured (a traced value)
        u_soft = jnp.minimum(u_soft, actuator.u_max)

    def one_step(carry, k):
        x, cs, delta, diverged, div_step, acc, last_out = carry
        t = k.astype(dtype) * dt
        rp = reference_at(t, reference)
        cs_new, out = ctl.step(cs, t, x, rp.x_d, rp.u_d, cparams, config, consts, dt)

        if servo:
            c = act.saturate(out.u, actuator, smooth=smooth)

            def f(h, xx):
                F = planing_force_from(xx[2], pc)
                u_h = act.position(delta, c, h, actuator)
                return plant_rhs(pm, xx, u_h, F) + (dist_Dp * F + dist_signal(t + h, dsig))

            x_new = integrate_interval(f, jnp.zeros((), dtype), x, dt, method=sim.integrator,
                                       substeps=sim.substeps)
            delta_new = act.position(delta, c, dt, actuator)
            u_applied = delta
            rate = act.start_rate(delta, c, actuator, dt)
        else:
            def f(tt, xx):
                F = planing_force_from(xx[2], pc)
                # eq. (13) + f(t, x) of eq. (14): extra planing fraction + time signal
                return plant_rhs(pm, xx, out.u, F) + (dist_Dp * F + dist_signal(tt, dsig))

            x_new = integrate_interval(f, t, x, dt, method=sim.integrator, substeps=sim.substeps)
            delta_new = out.u
            u_applied = out.u
            rate = None
        ok = _all_finite((x_new, cs_new, out, delta_new), nb) & la.lall(jnp.abs(x_new) <= bound)
        failed_now = (~ok) & (~diverged)
        div_new = diverged | (~ok)
        div_step = jnp.where(failed_now, k, div_step).astype(jnp.int32)
        x_next = jnp.where(div_new, x, x_new)
        cs_next = _tree_where(div_new, cs, cs_new)
        delta_next = jnp.where(div_new, delta, delta_new)
        rec = _tree_where(div_new, last_out, out._replace(u=u_applied))
        planing = jnp.abs(x[2]) > pc.w_threshold
        acc = met.accumulate(acc, k, t, out.e, u_applied, dt, ~div_new, reach_tol=sim.reach_tol,
                             settle_time=sim.settle_time, u_soft_limit=u_soft, x=x, x_soft_limit=x_soft,
                             u_cmd=out.u_raw, rate=rate, planing=planing, inv_V=pc.inv_V)
        snap = (rec.u, rec.u_raw, rec.s, rec.gamma_hat, la.tr(cs.M1T), cs.M2, cs.rbf.weights, cs.rbf.centres,
                cs.rbf.widths)
        return (x_next, cs_next, delta_next, div_new, div_step, acc, rec), snap

    def block(carry, b):
        k0 = b * K
        carry, snap = one_step(carry, k0)
        if K > 1:
            carry, _ = jax.lax.scan(lambda c, k: (one_step(c, k)[0], None), carry, k0 + jnp.arange(1, K),
                                    unroll=min(sim.unroll, K - 1))
        out = (carry[0], snap) if sim.record else None
        return carry, out

    if sim.checkpoint:
        block = jax.checkpoint(block)
    u0 = None if actuator is None else actuator.u0
    cs0 = ctl.init(cparams, config, reference.A_d, reference.B_d, u0=u0)
    cs0 = jax.tree_util.tree_map(lambda a: full(a, a.shape[:a.ndim - nb]), cs0)
    x0 = full(x0, (4,))
    z2 = jnp.zeros((2,) + batch_shape, dtype)
    delta0 = z2 if actuator is None else full(actuator.u0, (2,))
    zero_out = ctl.ControlOutput(u=delta0, u_raw=delta0, s=z2, gamma_hat=jnp.zeros(batch_shape, dtype),
                                 e=jnp.zeros((4,) + batch_shape, dtype))
    carry0 = (x0, cs0, delta0, jnp.zeros(batch_shape, bool), jnp.full(batch_shape, -1, jnp.int32),
              met.init(dtype, batch_shape), zero_out)
    carry, outs = jax.lax.scan(block, carry0, jnp.arange(T // K), unroll=min(sim.unroll, T // K) if K == 1 else 1)
    _, _, _, diverged, div_step, acc, _ = carry
    metrics = met.finalize(acc, T, dt, diverged)
    if not sim.record:
        return Rollout(None, None, None, None, None, None, None, None, None, None, None, None,
                       metrics, diverged, div_step, None)
    xs_after, (u, u_raw, s, gam, M1, M2, w, c, sg) = outs
    x = jnp.concatenate([x0[None], xs_after], axis=0)
    t = jnp.arange(T // K + 1, dtype=dtype) * (K * dt)
    x_d = jax.vmap(lambda tt: full(reference_at(tt, reference).x_d, (4,)))(t)
    F_p = planing_force_from(x[:, 2], jax.tree_util.tree_map(lambda a: a[None], pc))
    return Rollout(t=t, x=x, x_d=x_d, F_p=F_p, u=u, s=s, gamma_hat=gam, M1_hat=M1, M2_hat=M2,
                   weights=w, centres=c, widths=sg, metrics=metrics, diverged=diverged, diverged_step=div_step,
                   u_cmd=u_raw)


def _rollout_impl(plant, cparams, x0, reference, disturbance, actuator=None, *, config: ctl.ControllerConfig,
                  sim: SimConfig):
    """One sample (every leaf has its natural shape)."""
    return _simulate(plant, cparams, x0, reference, disturbance, actuator, config=config, sim=sim)


_rollout_jit = jax.jit(_rollout_impl, static_argnames=("config", "sim"))


# Natural number of axes of every input leaf (one sample); a batched leaf has one more, leading.
_NATURAL_NDIM = dict(
    plant=PlantParams(*([0] * len(PlantParams._fields))),
    controller=ctl.ControllerParams(G=2, Gamma=2, xi=0, centres=2, widths=1, eta=0, alpha=0, w0=1,
                                    boundary_layer=0, fixed_gamma=0, input_scale=1, u_max=1, rate_max=1,
                                    model=PlantParams(*([0] * len(PlantParams._fields)))),
    x0=1,
    reference=Reference(*([0] * 6), A_d=2, B_d=2, pitch=0, V=0, U_d=2),
    disturbance=Disturbance(planing_fraction=0, sine_amplitude=1, sine_freq=0, sine_phase=0, noise_amplitude=1,
                            noise_freqs=1, noise_phases=2),
    actuator=Actuator(u_max=1, rate_max=1, tau=1, u0=1, smooth=0),
)
_ARGS = ("plant", "controller", "x0", "reference", "disturbance", "actuator")


def _natural(arg, tree):
    """The natural-rank table of ``arg``, with the optional (None) parts of ``tree`` left out."""
    nat = _NATURAL_NDIM[arg]
    if arg == "reference" and isinstance(tree, Reference) and tree.U_d is None:
        nat = nat._replace(U_d=None)
    if arg == "actuator" and tree is None:
        return None
    return nat


def batch_size_of(plant, controller, x0, reference, disturbance, actuator=None) -> int:
    """The common leading batch size B of the batched leaves (1 if none is batched).

    A leaf is batched when it has one axis more than its natural (one-sample) shape; the
    natural ranks are in ``_NATURAL_NDIM``. Raises ValueError naming the leaf on any other rank
    or on a batch size that differs from the others'.
    """
    sizes = {}
    for arg, tree in zip(_ARGS, (plant, controller, x0, reference, disturbance, actuator)):
        if arg == "actuator" and tree is None:
            continue
        typ = type(_NATURAL_NDIM[arg])
        if typ is not int and not isinstance(tree, typ):
            raise ValueError(f"{arg}: expected {typ.__name__}, got {type(tree).__name__}")
        paths = jax.tree_util.tree_flatten_with_path(tree)[0]
        nats = jax.tree_util.tree_leaves(_natural(arg, tree))
        if len(paths) != len(nats):
            raise ValueError(f"{arg}: unexpected structure (expected the fields of {type(_NATURAL_NDIM[arg]).__name__})")
        for (path, leaf), nat in zip(paths, nats):
            name = arg + "".join(f".{getattr(k, 'name', getattr(k, 'idx', k))}" for k in path)
            nd = np.ndim(leaf)
            if nd == nat + 1:
                sizes[name] = int(np.shape(leaf)[0])
            elif nd != nat:
                raise ValueError(f"{name}: expected {nat} axes (shared by all samples) or {nat + 1} (leading batch "
                                 f"axis), got shape {np.shape(leaf)}")
    if not sizes:
        return 1
    B = next(iter(sizes.values()))
    for name, b in sizes.items():
        if b != B:
            first = next(iter(sizes))
            raise ValueError(f"{name}: batch size {b} differs from {first}'s {B} (leading axes must agree)")
    return B


def _to_minor(tree, natural, B):
    """Leading batch axis -> trailing (batched leaves); a trailing size-1 axis (shared leaves)."""
    if tree is None:
        return None

    def f(leaf, nat):
        a = jnp.asarray(leaf)
        return jnp.moveaxis(a, 0, -1) if a.ndim == nat + 1 else a[..., None]
    return jax.tree_util.tree_map(f, tree, natural)


def _to_major(out: Rollout, B: int) -> Rollout:
    """Batch axis last -> first (the layout ``jax.vmap`` of ``rollout`` gives)."""
    def f(a):
        return None if a is None else jnp.moveaxis(jnp.broadcast_to(a, a.shape[:-1] + (B,)), -1, 0)
    t = None if out.t is None else jnp.broadcast_to(out.t, (B,) + out.t.shape)
    fields = {k: jax.tree_util.tree_map(f, getattr(out, k)) for k in Rollout._fields if k != "t"}
    return Rollout(t=t, **fields)


def _rollout_batch_impl(plant, cparams, x0, reference, disturbance, actuator=None, *,
                        config: ctl.ControllerConfig, sim: SimConfig):
    args = (plant, cparams, x0, reference, disturbance, actuator)
    B = batch_size_of(*args)
    minor = [_to_minor(a, _natural(n, a), B) for n, a in zip(_ARGS, args)]
    out = _simulate(*minor, config=config, sim=sim, batch_shape=(B,))
    return _to_major(out, B)


_rollout_batch_jit = jax.jit(_rollout_batch_impl, static_argnames=("config", "sim"))


def validate_inputs(plant, controller, x0, reference, disturbance, config, sim, actuator=None, *,
                    batched: bool = False) -> None:
    """Named ValueErrors for bad inputs; ``batched``: leaves may carry a leading sample axis.

    Checks of values run only on concrete inputs (inside a user's ``jit``/``vmap``/``grad``
    the values are tracers: only shapes and types are checked there).
    """
    if not isinstance(sim, SimConfig):
        raise ValueError(f"sim: expected SimConfig, got {type(sim).__name__}")
    if not isinstance(config, ctl.ControllerConfig):
        raise ValueError(f"config: expected ControllerConfig, got {type(config).__name__}")
    v.check_dtypes(dict(plant=plant, controller=controller, x0=x0, reference=reference, disturbance=disturbance,
                        actuator=actuator))
    # reference and disturbance first: the rank and batch-size check needs their fields set
    validate_reference(reference, "reference", batched=batched)
    validate_disturbance(disturbance, "disturbance", batched=batched)
    if actuator is not None:
        validate_actuator(actuator, "actuator", batched=batched)
    if batched:  # ranks and a common batch size before the per-field checks, which assume them
        batch_size_of(plant, controller, x0, reference, disturbance, actuator)
    validate_plant_params(plant, "plant", batched=batched)
    ctl.validate_controller_params(controller, config, "controller", batched=batched)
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
    config = ctl.ControllerConfig() if config is None else config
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


def rollout(plant: PlantParams, controller: ctl.ControllerParams, x0=None, *,
            reference: Reference | None = None, disturbance: Disturbance | None = None,
            actuator: Actuator | None = None, config: ctl.ControllerConfig | None = None,
            sim: SimConfig | None = None, check: bool = True) -> Rollout:
    """Simulate the closed loop (jitted; compiled once per (config, sim, shapes, dtype)).

    Args:
      plant: the true plant's constants (``PlantParams``); e.g. ``cx0`` +-10 % for the
        paper's model uncertainty.
      controller: tunable quantities (``ControllerParams``, e.g. from ``scvjax.get_preset``).
      x0: initial state (4,) [z, theta, w, q]; default the paper's [0, 0, 2, 0]. Its dtype
        sets the precision of the whole rollout (float32 or float64).
      reference: default ``paper_reference()`` (z_d = 2 sin t + 20).
      disturbance: default none; ``planing_disturbance(0.1)`` is the paper's 10 % F_p.
      actuator: default none (the paper: the command acts directly); an ``Actuator``
        (``scvjax.actuator``: saturation, rate limit, servo lag, initial position).
      config: controller structure (``ControllerConfig``), default the paper's.
      sim: ``SimConfig`` (dt, horizon, integrator, recording).
      check: validate the inputs first (default). ``False`` skips it, for hot loops whose
        inputs were validated once (``tuning``, ``sweep``).

    Returns a ``Rollout`` (time-major arrays, ``metrics``, ``diverged``, ``diverged_step``).
    Inputs are validated before compilation (``ValueError`` naming the parameter); inside
    ``jax.vmap``/``jax.grad`` only shapes can be checked.

    Example::

        >>> import jax, scvjax
        >>> preset = scvjax.get_preset("paper")
        >>> sim = scvjax.SimConfig(horizon=0.5)
        >>> out = scvjax.rollout(scvjax.PlantParams(), preset.params, config=preset.config, sim=sim,
        ...                      disturbance=scvjax.planing_disturbance(0.1))
        >>> out.x.shape, bool(out.diverged)   # the faithful preset diverges within 60 ms
        ((501, 4), True)
        >>> cx0s = jax.numpy.array([0.738, 0.82, 0.902])   # paper's -10 %, nominal, +10 %
        >>> batch = jax.vmap(lambda c: scvjax.rollout(scvjax.PlantParams(cx0=c), preset.params,
        ...                  config=preset.config, sim=sim).metrics.iae_z)(cx0s)
        >>> batch.shape
        (3,)
    """
    x0, reference, disturbance, config, sim = _with_defaults(x0, reference, disturbance, config, sim)
    if check:
        validate_inputs(plant, controller, x0, reference, disturbance, config, sim, actuator)
    return _rollout_jit(plant, controller, x0, reference, disturbance, actuator, config=config, sim=sim)


def rollout_batch(plant: PlantParams, controller: ctl.ControllerParams, x0=None, *,
                  reference: Reference | None = None, disturbance: Disturbance | None = None,
                  actuator: Actuator | None = None, config: ctl.ControllerConfig | None = None,
                  sim: SimConfig | None = None, check: bool = True) -> Rollout:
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

    Example::

        >>> import jax.numpy as jnp, scvjax
        >>> pre = scvjax.get_preset("recommended")
        >>> out = scvjax.rollout_batch(scvjax.PlantParams(cx0=jnp.array([0.738, 0.82, 0.902])), pre.params,
        ...                            config=pre.config, sim=scvjax.SimConfig(horizon=0.2, record=False))
        >>> out.metrics.ise_z.shape, out.diverged.shape
        ((3,), (3,))
    """
    x0, reference, disturbance, config, sim = _with_defaults(x0, reference, disturbance, config, sim)
    if check:
        validate_inputs(plant, controller, x0, reference, disturbance, config, sim, actuator, batched=True)
    return _rollout_batch_jit(plant, controller, x0, reference, disturbance, actuator, config=config, sim=sim)

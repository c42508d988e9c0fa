"""Robust tuning objective over a batch of uncertainty samples, simulated in one batched call.

Per sample i (metrics from ``scvjax.sim.metrics``, accumulated over the horizon H):

  c_i = w_ise_z ISE_z + w_ise_theta ISE_theta + w_iae_z IAE_z          (tracking)
      + w_ise_z_settled ISE_z(t >= settle_time)                         (settled tracking: the
                                                                        error in the RMS window
                                                                        that success is judged on)
      + w_effort sum_j int u_j^2 dt                                     (control effort; with
                                                                        effort_about_start, of
                                                                        u_j - u_j(0): above trim)
      + w_tv sum_j TV(u_j)                                              (chattering)
      + w_rate sum_j int (d delta_j/dt)^2 dt                            (servo activity: the
                                                                        mean servo rate per plant
                                                                        step; the cost of sensor
                                                                        noise and of servo wear)
      + w_excess sum_j int relu(|u_j| - u_soft_limit_j)^2 dt            (actuator limits; u_j the
                                                                        command before the clip, and
                                                                        with servos the soft limit is
                                                                        at most their amplitude limit)
      + w_state x_excess_sq                                             (smooth state barrier)

A sample that diverges at step k gets the bounded cost P (1 + (T - k)/T) + w_state
x_excess_sq, P = ``divergence_penalty``, in place of c_i: larger than any tracked sample's
cost and finite. The penalty is constant in the parameters; the state-barrier term, which
accumulates over the valid part of the run, is what gives a diverging sample a gradient
(away from the state bounds). The soft limits are carried to the rollout by ``sim_for``.

Aggregation over the batch: ``mean``; ``cvar`` (mean of the worst ceil(alpha n) costs);
``smooth_max`` (tau logsumexp(c / tau) - tau log n, between the mean and the max).
``log_loss`` returns log(aggregate).
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.sharding import PartitionSpec as P

from scvjax.sim import closed_loop
from scvjax.study import sharding
from scvjax import validation as cc
from scvjax.model.reference import Reference, paper_reference
from scvjax.study.uncertainty import Samples

AGGREGATIONS = ("mean", "cvar", "smooth_max")
SCALED_TERMS = ("effort", "servo")  # the term a Pareto weighting's factor multiplies


@dataclasses.dataclass(frozen=True)
class ObjectiveConfig:
    """The weights and aggregation of the robust objective (the cost c_i of the module docstring).

    Static (hashable: part of the compiled loss). Checked on construction (``ValueError`` naming
    the field: finite weights >= 0, a penalty > 0, a known aggregation, cvar_alpha in (0, 1],
    tau > 0, soft limits of 2 and 4 numbers > 0 or inf, written "inf" in JSON as in scenario
    files). ``TuneConfig.objective_config`` picks
    the scenario's weights when none are given.
    """

    w_ise_z: float = 1.0          # 1/(m^2 s)
    w_ise_theta: float = 0.0      # 1/(rad^2 s)
    w_iae_z: float = 0.0          # 1/(m s)
    w_ise_z_settled: float = 0.0  # 1/(m^2 s): weight of the ISE of e_z in the RMS window (t >= settle_time)
    w_effort: float = 1.0         # 1/(rad^2 s)
    w_tv: float = 0.0             # 1/rad
    w_rate: float = 0.0           # s/rad^2: weight of the integrated squared servo rate
    w_excess: float = 0.0         # 1/(rad^2 s)
    w_state: float = 10.0         # 1/s
    u_soft_limit: tuple = (math.inf, math.inf)  # rad
    x_soft_limit: tuple = (math.inf, 0.5, 60.0, 20.0)  # m, rad, m/s, rad/s
    divergence_penalty: float = 1.0e3  # P: a sample diverging at step k costs P (1 + (T - k)/T) + the barrier
    aggregation: str = "cvar"     # over the batch: 'mean', 'cvar' or 'smooth_max' (AGGREGATIONS)
    cvar_alpha: float = 0.25      # cvar: the mean of the worst ceil(alpha n) costs, alpha in (0, 1]
    smooth_max_tau: float = 1.0   # smooth_max: temperature tau of tau logsumexp(c / tau) - tau log n
    log_loss: bool = False        # minimise log(aggregate) instead
    effort_about_start: bool = False  # effort of u - u(0) (above the trim the servos start at), not of u
    scaled_term: str = "effort"   # what a Pareto factor (``effort_scale``) multiplies: 'effort' or 'servo' (w_rate)

    def __post_init__(self):
        for f in WEIGHTS:
            cc.check_number(f"ObjectiveConfig.{f}", getattr(self, f), strict=False)
        cc.check_number("ObjectiveConfig.divergence_penalty", self.divergence_penalty)
        cc.check_option("ObjectiveConfig.aggregation", self.aggregation, AGGREGATIONS)
        cc.check_option("ObjectiveConfig.scaled_term", self.scaled_term, SCALED_TERMS)
        if self.scaled_term == "servo" and not self.w_rate > 0:
            raise ValueError("ObjectiveConfig.scaled_term: 'servo' scales the servo-activity term, which needs "
                             f"w_rate > 0, got w_rate={self.w_rate!r}")
        if not (isinstance(self.cvar_alpha, (int, float)) and 0 < self.cvar_alpha <= 1):
            raise ValueError(f"ObjectiveConfig.cvar_alpha: must lie in (0, 1], got {self.cvar_alpha!r}")
        cc.check_number("ObjectiveConfig.smooth_max_tau", self.smooth_max_tau)
        for f, n in (("u_soft_limit", 2), ("x_soft_limit", 4)):
            if isinstance(getattr(self, f), (list, tuple)):  # "inf" as in scenario files: JSON has no infinity
                object.__setattr__(self, f, tuple(math.inf if x == "inf" else x for x in getattr(self, f)))
            cc.check_numbers(f"ObjectiveConfig.{f}", getattr(self, f), n=n, allow_inf=True)
        for f in ("log_loss", "effort_about_start"):
            cc.check_bool(f"ObjectiveConfig.{f}", getattr(self, f))

    def to_dict(self) -> dict:
        """The fields as a dict (``ObjectiveConfig(**d)`` reads it back), less ``w_ise_z_settled`` at
        its default 0: the dict, and a tuning run's fingerprint, of an objective without that term
        are those of objectives before the field existed."""
        d = dataclasses.asdict(self)
        if not d["w_ise_z_settled"]:
            d.pop("w_ise_z_settled")
        return d


WEIGHTS = tuple(f.name for f in dataclasses.fields(ObjectiveConfig) if f.name.startswith("w_"))
"""The weight fields of ``ObjectiveConfig`` (each >= 0), in the order of the cost's terms."""


def sim_for(obj: ObjectiveConfig, sim: closed_loop.SimConfig) -> closed_loop.SimConfig:
    """``sim`` with the objective's soft limits (the metrics they need are accumulated in the scan).

    Arguments:
      obj: the objective (its ``u_soft_limit`` and ``x_soft_limit``).
      sim: the ``SimConfig`` to copy.

    Returns:
      ``SimConfig`` (``sim.with_metrics(u_soft_limit=..., x_soft_limit=...)``).
    """
    return sim.with_metrics(u_soft_limit=tuple(obj.u_soft_limit), x_soft_limit=tuple(obj.x_soft_limit))


class CostTerms(NamedTuple):
    """Each sample's cost and its terms, weighted (``sample_costs``; n the batch size).

    ``cost`` is what is aggregated; the terms are those of a tracked sample (a diverged one's cost
    is the penalty plus ``state``).
    """

    tracking: jnp.ndarray    # (n,)
    effort: jnp.ndarray      # (n,)
    chattering: jnp.ndarray  # (n,)
    excess: jnp.ndarray      # (n,)
    state: jnp.ndarray       # (n,)
    cost: jnp.ndarray        # (n,) total per sample (penalty for diverged ones)
    diverged: jnp.ndarray    # (n,) bool
    servo: jnp.ndarray = None  # (n,) servo activity w_rate int rate^2 dt


def sample_costs(out: closed_loop.Rollout, obj: ObjectiveConfig, n_steps: int, effort_scale=None) -> CostTerms:
    """Per-sample costs; ``effort_scale`` (traced, optional) multiplies the weight of the term
    ``obj.scaled_term`` names (the effort, or the servo activity: Pareto fronts).

    Arguments:
      out: a batched ``Rollout`` (metrics (n,) / (n, 2), diverged and diverged_step (n,)), run with
        ``sim_for(obj, sim)`` so that the soft-limit metrics are measured.
      obj: the objective.
      n_steps: T, the rollout's number of steps (the divergence penalty's time weight).
      effort_scale: a factor on the effort term, or on the servo term with
        ``obj.scaled_term == 'servo'`` (None: 1).

    Returns:
      ``CostTerms`` of (n,) arrays.
    """
    m = out.metrics
    tracking = obj.w_ise_z * m.ise_z + obj.w_ise_theta * m.ise_theta + obj.w_iae_z * m.iae_z
    if obj.w_ise_z_settled:  # a Python-level switch, as w_rate's: with 0 the cost is exactly what it was
        tracking = tracking + obj.w_ise_z_settled * m.ise_z_settled
    effort = obj.w_effort * jnp.sum(m.u_dev_sq_int if obj.effort_about_start else m.u_sq_int, axis=-1)
    if effort_scale is not None and obj.scaled_term == "effort":
        effort = effort * effort_scale
    chatter = obj.w_tv * jnp.sum(m.u_tv, axis=-1)
    excess = obj.w_excess * jnp.sum(m.u_excess_sq, axis=-1)
    state = obj.w_state * m.x_excess_sq
    normal = tracking + effort + chatter + excess
    servo = obj.w_rate * jnp.sum(m.u_rate_sq_int, axis=-1)
    if effort_scale is not None and obj.scaled_term == "servo":
        servo = servo * effort_scale
    if obj.w_rate:  # a Python-level switch: with w_rate = 0 the cost is exactly what it was
        normal = normal + servo
    remaining = (n_steps - out.diverged_step.astype(normal.dtype)) / n_steps
    penalty = obj.divergence_penalty * (1.0 + remaining)
    cost = jnp.where(out.diverged, penalty, normal) + state
    return CostTerms(tracking, effort, chatter, excess, state, cost, out.diverged, servo)


def aggregate(costs, obj: ObjectiveConfig):
    """The robust loss of a batch: ``obj.aggregation`` of the per-sample costs (log with ``log_loss``).

    Arguments:
      costs: (n,) per-sample costs (``CostTerms.cost``).
      obj: the objective: 'mean'; 'cvar' (the mean of the worst ceil(cvar_alpha n)); 'smooth_max'
        (tau logsumexp(c / tau) - tau log n).

    Returns:
      () the aggregate. Differentiable.

    Examples:
      >>> import jax.numpy as jnp
      >>> from tuning.objective import ObjectiveConfig, aggregate
      >>> c = jnp.array([1.0, 2.0, 3.0, 10.0])
      >>> float(aggregate(c, ObjectiveConfig(aggregation="mean"))), float(aggregate(c, ObjectiveConfig(cvar_alpha=0.5)))
      (4.0, 6.5)
    """
    n = costs.shape[0]
    if obj.aggregation == "mean":
        val = jnp.mean(costs)
    elif obj.aggregation == "cvar":
        k = max(1, int(math.ceil(obj.cvar_alpha * n)))
        val = jnp.mean(jax.lax.top_k(costs, k)[0])
    else:
        tau = obj.smooth_max_tau
        val = tau * (jax.scipy.special.logsumexp(costs / tau) - math.log(n))
    return jnp.log(val) if obj.log_loss else val


def batch_rollout(params, scenarios: Samples, *, config, sim: closed_loop.SimConfig, reference: Reference | None = None) -> closed_loop.Rollout:
    """The closed loop over a batch of samples in one call (``scvjax.rollout_batch``, unchecked:
    callers validate once; inside the tuner's jit the values are tracers anyway).

    Arguments:
      params: the controller's parameters (any family), shared by every sample.
      scenarios: a batch of ``Samples`` (leaves with a leading (n,)).
      config: the controller's structure.
      sim: ``SimConfig``.
      reference: default ``paper_reference()``.

    Returns:
      ``Rollout`` with a leading (n,) on every leaf.
    """
    reference = paper_reference() if reference is None else reference
    return closed_loop.rollout_batch(scenarios.plant, params, scenarios.x0, reference=reference,
                                     disturbance=scenarios.disturbance, actuator=scenarios.actuator,
                                     sensors=scenarios.sensors, fault=scenarios.fault, config=config, sim=sim,
                                     check=False)


def robust_loss(params, scenarios: Samples, *, config, sim: closed_loop.SimConfig, obj: ObjectiveConfig,
                reference: Reference | None = None, effort_scale=None, mesh=None):
    """(aggregate loss, CostTerms) for ``params`` (any controller family) over ``scenarios``.

    ``mesh`` (a 1-D ``scvjax.study.sharding`` mesh; static): data parallel. Each device runs the
    closed loop of its own block of samples with no communication inside the scan
    (``jax.shard_map``); the per-sample costs are all-gathered (B numbers) and aggregated on
    every device, and the gradient of the replicated parameters is summed over the devices
    once, by the transpose of the shard_map. The samples must be split over the mesh.

    Arguments:
      params: the controller's parameters (any family), shared by every sample.
      scenarios: a batch of ``Samples`` (leaves (n,)).
      config: the controller's structure (static).
      sim: ``SimConfig`` (static; the objective's soft limits are added, ``sim_for``).
      obj: the objective (static).
      reference: default ``paper_reference()``.
      effort_scale: a factor on the effort term, or on the servo term (``obj.scaled_term``;
        ``tuning.pareto``); None: 1.
      mesh: a 1-D device mesh to split the samples over, or None (one device).

    Returns:
      (loss, ``CostTerms``): the aggregate () and the per-sample terms (n,). Differentiable in
      ``params`` (``jax.grad`` with ``has_aux=True``).
    """
    return _aggregated(params, scenarios, lambda c: aggregate(c, obj), config=config, sim=sim, obj=obj,
                       reference=reference, effort_scale=effort_scale, mesh=mesh, params_per_sample=False)


def population_loss(params, scenarios: Samples, *, members: int, config, sim: closed_loop.SimConfig,
                    obj: ObjectiveConfig, reference: Reference | None = None, effort_scales=None, mesh=None):
    """(per-member losses (K,), CostTerms (K B,)) of K members' parameters, member k flown on its own
    block of B samples (samples k B .. (k + 1) B - 1), as one flat batch of K B closed loops.

    The same numbers as K calls of ``robust_loss`` (member k's parameters on its block), to rounding,
    in one batched rollout whose controller parameters are per sample (each member's repeated over
    its block): a flat batch keeps the samples on the batch's minor axis (``scvjax.rollout_batch``),
    which on CPU is about twice as fast as a vmap over members of a vmap over samples
    (docs/BENCHMARKS.md). The gradient of ``sum(losses)`` in ``params`` is every member's own.

    Arguments:
      params: the members' controller parameters, every leaf with a leading (K,).
      scenarios: ``Samples`` of K B (leaves (K B, ...)), member after member.
      members: K (static).
      config, sim, obj, reference: as ``robust_loss`` (one structure and objective for every member).
      effort_scales: (K,) factors, member k's on the term ``obj.scaled_term`` names (``robust_loss``'s
        ``effort_scale`` per member: ``tuning.pareto``'s weightings), or None (1 for every member).
      mesh: a 1-D device mesh to split the K B samples over, or None (one device).

    Returns:
      (losses, ``CostTerms``): the K aggregates (K,) and the per-sample terms (K B,).

    Raises:
      ValueError: ``members`` not an int >= 1, the samples not ``members`` blocks of equal size, or
        ``effort_scales`` not of shape (members,).
    """
    cc.check_int("population_loss.members", members, 1)
    n = jax.tree_util.tree_leaves(scenarios)[0].shape[0]
    if n % members:
        raise ValueError(f"population_loss: the {n} samples must be {members} (members) blocks of equal size")
    block = n // members
    if effort_scales is not None and jnp.shape(effort_scales) != (members,):
        raise ValueError(f"population_loss.effort_scales: one factor per member, shape ({members},), got shape "
                         f"{jnp.shape(effort_scales)}")
    per_sample = jax.tree_util.tree_map(lambda a: jnp.repeat(a, block, axis=0), params)
    scales = None if effort_scales is None else jnp.repeat(jnp.asarray(effort_scales), block, axis=0)
    by_member = jax.vmap(lambda c: aggregate(c, obj))
    return _aggregated(per_sample, scenarios, lambda c: by_member(c.reshape(members, block)), config=config,
                       sim=sim, obj=obj, reference=reference, effort_scale=scales, mesh=mesh, params_per_sample=True)


def _aggregated(params, scenarios, agg, *, config, sim, obj, reference, effort_scale, mesh, params_per_sample):
    """(agg(per-sample costs), CostTerms) of one batched rollout; with a mesh the samples (and with
    ``params_per_sample`` the parameters and ``effort_scale``, then one factor per sample) are split over
    its devices and ``agg`` runs on every device."""
    sim = sim_for(obj, sim)

    def local(params, scenarios, reference, effort_scale):
        out = batch_rollout(params, scenarios, config=config, sim=sim, reference=reference)
        return sample_costs(out, obj, sim.n_steps, effort_scale)

    if mesh is None:
        terms = local(params, scenarios, reference, effort_scale)
        return agg(terms.cost), terms

    def sharded(params, scenarios, reference, effort_scale):
        terms = local(params, scenarios, reference, effort_scale)
        terms = jax.tree_util.tree_map(lambda a: jax.lax.all_gather(a, sharding.AXIS, tiled=True), terms)
        return agg(terms.cost), terms

    per_sample = P(sharding.AXIS) if params_per_sample else P()
    return jax.shard_map(sharded, mesh=mesh, in_specs=(per_sample, P(sharding.AXIS), P(),
                                                       P() if effort_scale is None else per_sample),
                         out_specs=(P(), P()), check_vma=False)(
        params, scenarios, reference, effort_scale)

"""The trade-off between tracking and control effort, traced in one run: K objective weightings
tuned at once.

For weighting k the objective of ``tuning.objective`` has its effort weight multiplied by
lambda_k (``factors``): J_k = aggregate_i [tracking_i + lambda_k effort_i + chattering_i +
excess_i + servo_i] (+ the divergence penalty and the state barrier, unchanged). With the
objective's ``scaled_term = 'servo'`` lambda_k multiplies the servo-activity term instead
(w_rate int rate^2 dt): a front of tracking against servo activity, the price of sensor noise
and of servo wear. The K raw parameter
sets and their optimiser states are stacked along a leading axis and advanced together inside one
``jax.jit``: one compilation, one dispatch per step. The K x batch closed loops are the population's
flat batch (``tuning.train.population_training_loss``, as in ``tuning.train.tune_population``:
per-sample controller parameters and effort factors, the samples split over the host devices); the
gradient of the sum of the K losses is every weighting's own, and the optax updates are a
``jax.vmap`` over the weightings; the validation is one flat batch too. (With a tuned estimator,
whose filter design differs between weightings, the step is a ``jax.vmap`` of value-and-gradient
and update over the weightings instead.) Every weighting sees the
same training samples at every step (the ``tuning.train`` sampler), the same surrogate
annealing and the same limit continuation.

Keep-best per weighting (``cfg.keep_best``): every ``cfg.val_every`` steps each weighting is
evaluated under the exact laws on the fixed validation batch with its own weighting; each
returns its best (without keep-best: its last). The
cliff back-off of ``tuning.train`` is not used here (the keep-best rule already returns the best
validated gains).

Stop on convergence per weighting (``cfg.plateau_patience`` > 0): the plateau criterion of
``tuning.train`` (``train.plateau_of``: the same ``Plateau``, on each weighting's own validation
cost) multiplies that weighting's step size (its own learning-rate scale) by ``cfg.plateau_factor``
after a plateau, and declares it converged after ``cfg.plateau_reductions`` reductions without an
improvement; a converged weighting is frozen (its gains and optimiser state no longer move) while
the others go on, and the run stops when every weighting has converged or after ``cfg.steps``
steps (the guard). ``converged`` / ``converged_step`` per weighting say which.
"""
from __future__ import annotations

import time
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from scvjax.study import sharding
from tuning import train
from tuning.parameterization import from_raw


class ParetoResult(NamedTuple):
    """What ``pareto_front`` returns: K weightings of the effort term and each one's tuned gains."""

    factors: np.ndarray        # (K,) multipliers of the effort weight
    params: list               # K tuned parameter sets (the best validation gains of each weighting)
    best_step: list            # K steps whose gains are returned
    history: list              # per step: {step, loss (K,), tracking (K,), effort (K,), servo (K,), diverged (K,)}
    config: object             # the exact structure of the family (evaluation)
    wall_s: float              # wall time of the steps (compilation included)
    converged: Optional[list] = None       # K bools: the plateau criterion declared the weighting converged
    converged_step: Optional[list] = None  # K steps at which it was (None: not converged)
    steps_used: Optional[int] = None       # steps the run took (every weighting converged, or cfg.steps)


def pareto_front(cfg: train.TuneConfig, factors, *, on_progress: Optional[Callable[[dict], None]] = None
                 ) -> ParetoResult:
    """Tune ``len(factors)`` weightings of ``cfg``'s objective at once (see the module docstring).

    Arguments:
      cfg: the run's settings (``TuneConfig``: scenario, start, budget, keep-best, plateau, ...;
        ``backtrack`` is not used). No checkpoint is written.
      factors: K multipliers lambda_k > 0 of the effort weight, or of the servo weight with
        ``cfg``'s objective ``scaled_term='servo'`` (``geometric_factors``).
      on_progress: ``on_progress(entry)`` with each step's history entry (lists of K values).

    Returns:
      ``ParetoResult``.

    Raises:
      ValueError: ``factors`` not a non-empty list of finite numbers > 0, or what
        ``tuning.train.make_problem`` raises.
    """
    factors = np.asarray(factors, float)
    if factors.ndim != 1 or factors.size < 1 or not np.all(np.isfinite(factors)) or np.any(factors <= 0):
        raise ValueError(f"factors: must be a non-empty list of finite numbers > 0, got {factors.tolist()}")
    prob = train.make_problem(cfg)
    K = factors.size
    base = prob.base.params
    lam = jnp.asarray(factors)
    raws = _host(jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (K,) + jnp.shape(a)), prob.raw0))
    states = _host(jax.vmap(prob.opt.init)(raws))

    def update(g, state, raw, lr_k, active_k):
        upd, new_state = prob.opt.update(g, state, raw)
        upd = jax.tree_util.tree_map(lambda u: u * lr_k, upd)
        new_raw = optax.apply_updates(raw, upd)
        # a converged weighting is frozen: its gains and optimiser state stay as they were
        keep = lambda new, old: jnp.where(active_k, new, old)
        return jax.tree_util.tree_map(keep, new_raw, raw), jax.tree_util.tree_map(keep, new_state, state)

    if train.ESTIMATOR not in prob.raw0:
        # the K weightings' closed loops as one flat batch (every weighting on the same samples), split over
        # the devices: tune_population's loss (train.population_training_loss) with one effort factor per member
        t_mesh, v_mesh = train.mesh_dividing(K * cfg.batch), train.mesh_dividing(K * cfg.val_batch)
        train_sim = train.training_sim(cfg, K * cfg.batch // (1 if t_mesh is None else sharding.size(t_mesh)))
        statics = dict(config=prob.train_config, sim=train_sim, obj=prob.objective, precision=prob.precision)

        def step_all(raws, states, samples, scale, lf, width, lam, lr, active):
            def total(raws):
                losses, terms = train.population_training_loss(raws, base, samples, prob.reference, scale, lf, width,
                                                               lam, members=K, mesh=t_mesh, **statics)
                return jnp.sum(losses), (losses, terms)
            (_, (losses, terms)), g = jax.value_and_grad(total, has_aux=True)(raws)
            new_raws, new_states = jax.vmap(update)(g, states, raws, lr, active)
            per = lambda a: a.reshape(K, -1)
            return (new_raws, new_states, losses, jnp.mean(per(terms.tracking), 1), jnp.mean(per(terms.effort), 1),
                    jnp.mean(per(terms.servo), 1), jnp.sum(per(terms.diverged), 1))

        step_fn = jax.jit(step_all)
        val_samples = train.flat_batch([prob.val_samples] * K, v_mesh)
        val_all = jax.jit(lambda raws, lam: train.population_validation_cost(
            raws, base, val_samples, prob.reference, lam, members=K, config=prob.base.config, sim=prob.eval_sim,
            obj=prob.objective, mesh=v_mesh))
        drawn = {}

        def batch(step):  # the sampler's batch, tiled for the K weightings (once per resampling block)
            s = prob.sampler(step)
            if "of" not in drawn or drawn["of"] is not s:
                drawn.update(of=s, flat=train.flat_batch([s] * K, t_mesh))
            return drawn["flat"]
    else:  # a tuned estimator: one filter design per weighting, so a vmap over the weightings
        statics = dict(config=prob.train_config, sim=prob.train_sim, obj=prob.objective, precision=prob.precision)

        def one(raw, state, samples, scale, lf, width, lam_k, lr_k, active_k):
            (loss, terms), g = jax.value_and_grad(train.training_loss, has_aux=True)(
                raw, base, samples, prob.reference, scale, lf, width, lam_k, **statics)
            return update(g, state, raw, lr_k, active_k) + (
                loss, jnp.mean(terms.tracking), jnp.mean(terms.effort), jnp.mean(terms.servo), jnp.sum(terms.diverged))

        step_fn = jax.jit(jax.vmap(one, in_axes=(0, 0, None, None, None, None, 0, 0, 0)))
        val_all = jax.jit(jax.vmap(lambda raw, lam_k: train.validation_cost(
            raw, base, prob.val_samples, prob.reference, lam_k, config=prob.base.config, sim=prob.eval_sim,
            obj=prob.objective), in_axes=(0, 0)))
        batch = prob.sampler

    best = dict(raw=raws, cost=np.full(K, np.inf), step=np.zeros(K, int))
    plateau = train.plateau_of(cfg) if cfg.keep_best else None  # TuneConfig refuses a plateau without keep-best
    pstates = [None if plateau is None else plateau.init() for _ in range(K)]
    lr_scale = np.ones(K)
    conv_step = [None] * K

    def validate(done):
        if not cfg.keep_best:
            return
        cost, _ = (np.asarray(x) for x in val_all(raws, lam))
        cost = np.where(np.isfinite(cost), cost, np.inf)
        if plateau is not None:  # tune's rule per weighting, on its own validation cost
            for k in range(K):
                if conv_step[k] is not None:
                    continue
                pstates[k] = plateau.update(pstates[k], float(cost[k]))
                if pstates[k].reduce:
                    lr_scale[k] *= cfg.plateau_factor
                elif pstates[k].converged:
                    conv_step[k] = done
        better = cost < best["cost"]
        if better.any():
            best["raw"] = jax.tree_util.tree_map(
                lambda new, old: np.where(better.reshape((K,) + (1,) * (np.ndim(new) - 1)), new, old), raws, best["raw"])
            best["cost"] = np.where(better, cost, best["cost"])
            best["step"] = np.where(better, done, best["step"])

    history = []
    t0 = time.perf_counter()
    validate(0)
    for step in range(cfg.steps):
        if all(c is not None for c in conv_step):
            break
        lf, width = train.limit_factor(cfg, step), train.smooth_width(cfg, step)
        active = np.asarray([c is None for c in conv_step])
        raws, states, loss, track, eff, servo, ndiv = step_fn(raws, states, batch(step),
                                                              jnp.asarray(train.anneal_scale(cfg, step)),
                                                              jnp.asarray(lf), jnp.asarray(width), lam,
                                                              jnp.asarray(lr_scale), jnp.asarray(active))
        raws, states = _host(raws), _host(states)
        done = step + 1
        if done % cfg.val_every == 0 or done == cfg.steps:
            validate(done)
        entry = dict(step=step, loss=np.asarray(loss).tolist(), tracking=np.asarray(track).tolist(),
                     effort=np.asarray(eff).tolist(), servo=np.asarray(servo).tolist(), diverged=np.asarray(ndiv).tolist(),
                     active=active.tolist(), lr_scale=lr_scale.tolist())
        history.append(entry)
        if on_progress is not None:
            on_progress(entry)
    wall = time.perf_counter() - t0
    final = best["raw"] if cfg.keep_best else raws
    steps = best["step"].tolist() if cfg.keep_best else [cfg.steps] * K
    params = [from_raw(jax.tree_util.tree_map(lambda a: a[k], final), base) for k in range(K)]
    return ParetoResult(factors=factors, params=params, best_step=steps, history=history,
                        config=prob.base.config, wall_s=wall, converged=[c is not None for c in conv_step],
                        converged_step=conv_step, steps_used=len(history))


def _host(tree):
    """``tree`` as host (NumPy) arrays: the step's outputs, committed to the device mesh, would change its
    input shardings when fed back and compile it a second time (as ``tuning.train.tune_population``)."""
    return jax.tree_util.tree_map(np.asarray, tree)


def dominated(points) -> np.ndarray:
    """(K,) bool: point k = (tracking, effort) is dominated by another (both no larger, one smaller).

    A point with a non-finite coordinate counts as dominated (and dominates none).

    Arguments:
      points: (K, 2) (tracking, effort) per weighting (any number of columns works the same way).

    Returns:
      (K,) bool NumPy array.

    Examples:
      >>> from tuning.pareto import dominated
      >>> dominated([[1.0, 3.0], [2.0, 2.0], [2.0, 4.0]]).tolist()
      [False, False, True]
    """
    p = np.asarray(points, float)
    out = np.zeros(len(p), bool)
    for k in range(len(p)):
        if not np.all(np.isfinite(p[k])):
            out[k] = True
            continue
        others = np.delete(p, k, axis=0)
        others = others[np.all(np.isfinite(others), axis=1)]
        out[k] = bool(np.any(np.all(others <= p[k], axis=1) & np.any(others < p[k], axis=1)))
    return out


def geometric_factors(lo: float, hi: float, k: int) -> list:
    """k multipliers spaced geometrically from lo to hi.

    Arguments:
      lo: the first multiplier (> 0).
      hi: the last (> 0).
      k: how many (k = 1: [lo]).

    Returns:
      list of k floats.

    Examples:
      >>> from tuning.pareto import geometric_factors
      >>> geometric_factors(0.1, 10.0, 3)
      [0.1, 1.0, 10.0]
    """
    if k == 1:
        return [float(lo)]
    return [float(lo * (hi / lo) ** (i / (k - 1))) for i in range(k)]


__all__ = ["ParetoResult", "pareto_front", "dominated", "geometric_factors"]

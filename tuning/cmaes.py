"""Derivative-free baseline: CMA-ES (the ``cma`` package) on exactly the tuning objective.

The search space is the same flattened raw parameter vector as the gradient tuner's
(``tuning.parameterization``), the objective the same robust loss on the same samples, and
every population is evaluated in one vmapped call (population x samples rollouts).
Requires the optional ``cma`` package (``pip install -e ".[bench]"``).
"""
from __future__ import annotations

import time
from typing import Callable, NamedTuple

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np


class CMAResult(NamedTuple):
    """What ``run_cmaes`` and ``tuning.cmaes_jax.run_cmaes_jax`` return."""

    best_x: np.ndarray  # (d,) the best point of any generation's population (x0 itself is not scored), float64
    best_loss: float    # its loss (a non-finite loss counts as 1e30)
    trace: list  # dicts: generation, wall_s, rollouts, best_loss, mean_loss


def run_cmaes(loss_flat: Callable, x0: np.ndarray, *, sigma0: float = 0.3, popsize: int | None = None,
              budget_s: float = 60.0, max_generations: int = 10_000, samples_per_eval: int = 1, seed: int = 0,
              progress: Callable[[dict], None] | None = None) -> CMAResult:
    """Minimise ``loss_flat`` (a function of a flat vector) from ``x0`` within ``budget_s`` seconds.

    The clock starts after the population evaluator is compiled (the compile time is reported
    in the first trace entry as ``compile_s``).

    Arguments:
      loss_flat: a jittable function of a flat (d,) vector to a scalar loss (vmapped over the
        population), e.g. the robust loss of ``tuning.parameterization.from_raw`` of the
        unflattened raw parameters.
      x0: (d,) the start (a float array).
      sigma0: the initial step size of CMA-ES, in raw units.
      popsize: the population per generation; None: pycma's default 4 + floor(3 ln d).
      budget_s: wall-clock budget in seconds; the run stops after the generation that exceeds it.
      max_generations: the most generations.
      samples_per_eval: rollouts per loss evaluation (the batch size), only for the ``rollouts``
        count of the trace.
      seed: pycma's seed is ``seed + 1``.
      progress: ``progress(entry)`` with each generation's trace entry.

    Returns:
      ``CMAResult``; its trace has one dict per generation: generation, wall_s, rollouts,
      best_loss, mean_loss, compile_s (first entry only, else None).

    Raises:
      ImportError: the ``cma`` package is not installed (``pip install -e '.[bench]'``).
    """
    try:
        import cma
    except ImportError as e:  # pragma: no cover
        raise ImportError("the CMA-ES baseline needs the 'cma' package: pip install -e '.[bench]'") from e
    es = cma.CMAEvolutionStrategy(np.asarray(x0, float), sigma0,
                                  {"seed": seed + 1, "verbose": -9, **({"popsize": popsize} if popsize else {})})
    lam = es.popsize
    evaluate = jax.jit(jax.vmap(loss_flat))
    t0 = time.perf_counter()
    jax.block_until_ready(evaluate(jnp.asarray(np.tile(x0, (lam, 1)))))
    compile_s = time.perf_counter() - t0
    trace = []
    best_loss, best_x = np.inf, np.asarray(x0, float)
    start = time.perf_counter()
    rollouts = 0
    for gen in range(max_generations):
        X = np.asarray(es.ask())
        f = np.asarray(evaluate(jnp.asarray(X)), float)
        f_cma = np.where(np.isfinite(f), f, 1e30)
        es.tell(list(X), f_cma.tolist())
        rollouts += lam * samples_per_eval
        best_loss, best_x, done = record_generation(trace, gen, X, f_cma, best_loss, best_x, start=start,
                                                    rollouts=rollouts, compile_s=compile_s, budget_s=budget_s,
                                                    progress=progress)
        if done:
            break
    return CMAResult(best_x=best_x, best_loss=best_loss, trace=trace)


def record_generation(trace: list, gen: int, X, f, best_loss: float, best_x, *, start: float, rollouts: int,
                      compile_s: float, budget_s: float, progress=None):
    """One generation's bookkeeping, shared by the CMA-ES runners: the best so far updated from the
    population ``X`` (lam, d) and its losses ``f`` (lam,), the trace entry appended (and passed to
    ``progress``). Returns (best_loss, best_x, whether the wall-clock budget is spent)."""
    X, f = np.asarray(X, float), np.asarray(f, float)
    i = int(np.argmin(f))
    if f[i] < best_loss:
        best_loss, best_x = float(f[i]), X[i].copy()
    entry = dict(generation=gen + 1, wall_s=time.perf_counter() - start, rollouts=rollouts,
                 best_loss=best_loss, mean_loss=float(np.mean(f)), compile_s=compile_s if gen == 0 else None)
    trace.append(entry)
    if progress is not None:
        progress(entry)
    return best_loss, best_x, entry["wall_s"] >= budget_s

"""Derivative-free baseline in JAX: evosax's CMA-ES on exactly the tuning objective.

The same interface and result (``tuning.cmaes.CMAResult``) as ``tuning.cmaes.run_cmaes``:
the flattened raw parameter vector, the same robust loss, sigma0 and the same default
population (4 + floor(3 ln n)). Each population is evaluated as one jitted, vmapped call
(population x samples rollouts); ask and tell are jitted too, so a generation never leaves
JAX except to read the population's losses. Deterministic for a seed.
Requires the optional ``evosax`` package (``pip install -e ".[bench]"``)::

    from tuning.cmaes_jax import run_cmaes_jax
    res = run_cmaes_jax(loss_flat, x0, sigma0=0.3, budget_s=60.0)
"""
from __future__ import annotations

import math
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from tuning.cmaes import CMAResult, record_generation

# losses that are not finite rank last, as in run_cmaes (pycma is told 1e30 for them)
_WORST = 1e30


def default_popsize(n: int) -> int:
    """pycma's default population for ``n`` parameters: 4 + floor(3 ln n).

    Arguments:
      n: the number of parameters (>= 1).

    Returns:
      int.

    Examples:
      >>> from tuning.cmaes_jax import default_popsize
      >>> default_popsize(1), default_popsize(30)
      (4, 14)
    """
    return 4 + int(math.floor(3 * math.log(n)))


def run_cmaes_jax(loss_flat: Callable, x0: np.ndarray, *, sigma0: float = 0.3, popsize: int | None = None,
                  budget_s: float = 60.0, max_generations: int = 10_000, samples_per_eval: int = 1, seed: int = 0,
                  progress: Callable[[dict], None] | None = None) -> CMAResult:
    """Minimise ``loss_flat`` (a function of a flat vector) from ``x0`` within ``budget_s`` seconds.

    The clock starts after the population evaluator, ask and tell are compiled (the compile
    time is reported in the first trace entry as ``compile_s``).

    Arguments:
      loss_flat, sigma0, budget_s, max_generations, samples_per_eval, progress: as in
        ``tuning.cmaes.run_cmaes``.
      x0: (d,) the start, a non-empty flat vector (its dtype is the search's).
      popsize: the population; None: ``default_popsize(d)``.
      seed: the seed of ``jax.random.key`` (the run is deterministic for a seed).

    Returns:
      ``tuning.cmaes.CMAResult`` (its trace as in ``run_cmaes``).

    Raises:
      ImportError: the ``evosax`` package is not installed; ValueError: ``x0`` not a non-empty
        flat vector.
    """
    try:
        from evosax.algorithms import CMA_ES
    except ImportError as e:  # pragma: no cover
        raise ImportError("the evosax CMA-ES baseline needs the 'evosax' package: pip install -e '.[bench]'") from e
    x0 = jnp.asarray(x0)
    if x0.ndim != 1 or x0.size < 1:
        raise ValueError(f"x0 must be a non-empty flat vector, got shape {x0.shape}")
    lam = int(popsize) if popsize else default_popsize(int(x0.size))
    es = CMA_ES(population_size=lam, solution=x0)
    params = es.default_params.replace(std_init=jnp.asarray(sigma0, x0.dtype))
    evaluate = jax.jit(jax.vmap(loss_flat))

    @jax.jit
    def ask(key, state):  # the keys are split inside: no eager op (each would compile) in the loop
        key, k_ask, k_tell = jax.random.split(key, 3)
        X, state = es.ask(k_ask, state, params)
        return key, k_tell, X, state

    @jax.jit
    def tell(key, X, f, state):
        f = jnp.where(jnp.isfinite(f), f, _WORST)
        state, _ = es.tell(key, X, f, state, params)
        return state, f

    key, k_init = jax.random.split(jax.random.key(seed))
    t0 = time.perf_counter()
    # strong dtypes throughout, so that the state after a tell matches the one compiled against
    state = jax.tree.map(lambda a: jnp.asarray(a, dtype=a.dtype), es.init(k_init, x0, params))
    _, k, X, s = ask(key, state)  # compile ask, evaluate and tell on a first population (discarded)
    jax.block_until_ready(tell(k, X, evaluate(X), s))
    compile_s = time.perf_counter() - t0
    trace = []
    best_loss, best_x = np.inf, np.asarray(x0, float)
    start = time.perf_counter()
    rollouts = 0
    for gen in range(max_generations):
        key, k_tell, X, state = ask(key, state)
        state, f = tell(k_tell, X, evaluate(X), state)
        rollouts += lam * samples_per_eval
        best_loss, best_x, done = record_generation(trace, gen, X, f, best_loss, best_x, start=start,
                                                    rollouts=rollouts, compile_s=compile_s, budget_s=budget_s,
                                                    progress=progress)
        if done:
            break
    return CMAResult(best_x=best_x, best_loss=best_loss, trace=trace)

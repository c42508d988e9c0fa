"""evosax's CMA-ES runner (tuning.cmaes_jax) on a quadratic: no rollouts, skipped without evosax."""
import math

import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("evosax")

from tuning.cmaes import CMAResult  # noqa: E402
from tuning.cmaes_jax import default_popsize, run_cmaes_jax  # noqa: E402

TARGET = jnp.arange(5.0)


def quadratic(x):
    return jnp.sum((x - TARGET) ** 2)


def test_evosax_cmaes_minimises_a_quadratic_deterministically():
    kw = dict(sigma0=1.0, budget_s=5.0, max_generations=200, samples_per_eval=3, seed=1)
    res = run_cmaes_jax(quadratic, np.zeros(5), **kw)
    assert isinstance(res, CMAResult)
    assert res.best_loss < 1e-6
    np.testing.assert_allclose(res.best_x, np.arange(5.0), atol=1e-3)
    lam = default_popsize(5)
    assert lam == 4 + math.floor(3 * math.log(5))
    assert [e["rollouts"] for e in res.trace] == [lam * 3 * (g + 1) for g in range(len(res.trace))]
    assert res.trace[0]["compile_s"] > 0 and all(e["compile_s"] is None for e in res.trace[1:])
    assert set(res.trace[0]) == {"generation", "wall_s", "rollouts", "best_loss", "mean_loss", "compile_s"}
    again = run_cmaes_jax(quadratic, np.zeros(5), **kw)
    assert again.best_loss == res.best_loss
    np.testing.assert_array_equal(again.best_x, res.best_x)
    assert [e["best_loss"] for e in again.trace] == [e["best_loss"] for e in res.trace]
    other = run_cmaes_jax(quadratic, np.zeros(5), **{**kw, "seed": 2, "max_generations": 5})
    assert [e["best_loss"] for e in other.trace] != [e["best_loss"] for e in res.trace[:5]]


def test_evosax_cmaes_ranks_non_finite_losses_last():
    res = run_cmaes_jax(lambda x: jnp.where(x[1] > 0.5, jnp.nan, quadratic(x)), np.zeros(5), sigma0=1.0,
                        budget_s=5.0, max_generations=150, popsize=12)
    assert res.trace[0]["rollouts"] == 12
    assert res.best_x[1] <= 0.5
    assert 0.25 <= res.best_loss < 0.25 + 1e-2  # the constrained minimum: x1 = 0.5

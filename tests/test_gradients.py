"""jax.grad of a scalar rollout loss against central finite differences (float64)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scvjax
from scvjax.sim import closed_loop
from helpers import SMOOTH_CONFIG, short_sim, smooth_params

SIM = short_sim(0.15)
PLANT = scvjax.PlantParams(cx0=0.9)
DIST = scvjax.planing_disturbance(0.1)


def loss(params):
    # Call the jitted core directly: finite-difference perturbations (e.g. of Gamma) need not
    # be SPD-symmetric, and validation is not what is being differentiated.
    out = closed_loop._rollout_jit(PLANT, params, jnp.asarray(scvjax.PAPER_X0), scvjax.paper_reference(), DIST,
                                   config=SMOOTH_CONFIG, sim=SIM)
    m = out.metrics
    return m.ise_z + 10.0 * m.ise_theta + 1e-2 * jnp.sum(m.u_sq_int) + jnp.sum(out.x[-1] ** 2) * 1e-3


FIELDS = ["G", "Gamma", "xi", "centres", "widths", "eta", "alpha", "w0", "boundary_layer", "input_scale"]


@pytest.fixture(scope="module")
def grads():
    p = smooth_params()
    val, g = jax.jit(jax.value_and_grad(loss))(p)
    assert not bool(scvjax.rollout(PLANT, p, config=SMOOTH_CONFIG, sim=SIM, disturbance=DIST).diverged)
    return p, val, g


@pytest.mark.parametrize("field", FIELDS)
def test_gradient_matches_central_differences(grads, field):
    p, _, g = grads
    f = jax.jit(loss)
    rng = np.random.default_rng(FIELDS.index(field))
    leaf = np.asarray(getattr(p, field))
    scale = np.abs(leaf).mean() if np.abs(leaf).mean() > 0 else 1.0
    for _ in range(2):
        d = rng.standard_normal(leaf.shape) * scale
        if field == "Gamma":
            d = 0.5 * (d + d.T)
        eps = 1e-5
        plus = f(p._replace(**{field: jnp.asarray(leaf + eps * d)}))
        minus = f(p._replace(**{field: jnp.asarray(leaf - eps * d)}))
        fd = float(plus - minus) / (2 * eps)
        ad = float(np.sum(np.asarray(getattr(g, field)) * d))
        assert abs(ad) > 1e-12, f"{field}: gradient vanishes, the test would be vacuous"
        assert abs(ad - fd) <= 1e-5 * abs(fd), (field, ad, fd)


def test_gradient_wrt_true_plant_cx0():
    p = smooth_params()

    def lc(c):
        out = closed_loop._rollout_jit(PLANT._replace(cx0=c), p, jnp.asarray(scvjax.PAPER_X0),
                                       scvjax.paper_reference(), DIST, config=SMOOTH_CONFIG, sim=SIM)
        return out.metrics.ise_z
    g = float(jax.grad(lc)(0.9))
    fd = float(lc(0.9 + 1e-6) - lc(0.9 - 1e-6)) / 2e-6
    assert g == pytest.approx(fd, rel=1e-5)

"""The public entry points compose with a user's jit, vmap, grad, jacfwd and lax.scan (issue: composability).

Under a transformation the inputs are tracers: value checks that need concrete numbers are
skipped there (shapes and types are still checked); concrete inputs are validated as always.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scvjax
from scvjax.study.scenario import ADMISSIBLE

PRE = scvjax.get_preset("recommended")
P = PRE.params
SIM = scvjax.SimConfig(horizon=0.05)
SC = ADMISSIBLE
X0, U0 = SC.initial_state(scvjax.PlantParams())


def one(G, cx0=0.82):
    return scvjax.rollout(scvjax.PlantParams(cx0=cx0), P._replace(G=G), X0, reference=SC.reference(),
                          actuator=SC.actuator(U0), config=PRE.config, sim=SIM).metrics.ise_z


def batch(G):
    return scvjax.rollout_batch(scvjax.PlantParams(cx0=jnp.asarray([0.8, 0.85])), P._replace(G=G),
                                config=PRE.config, sim=SIM).metrics.ise_z.sum()


@pytest.mark.parametrize("transform", ["jit", "grad", "jit_grad", "jacfwd"])
@pytest.mark.parametrize("fn", [one, batch], ids=["rollout", "rollout_batch"])
def test_transforms_over_gains(fn, transform):
    T = dict(jit=jax.jit, grad=jax.grad, jit_grad=lambda f: jax.jit(jax.grad(f)), jacfwd=jax.jacfwd)[transform]
    got = T(fn)(P.G)
    want = fn(P.G) if transform == "jit" else jax.grad(fn)(P.G)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-9, atol=1e-14)
    assert np.all(np.isfinite(np.asarray(got)))


def test_jit_and_vmap_over_a_plant_parameter():
    c = jnp.asarray([0.8, 0.82])
    f = lambda cx: one(P.G, cx)
    v = jax.vmap(f)(c)
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(f))(c)), np.asarray(v), rtol=1e-12)
    np.testing.assert_allclose(float(jax.jit(f)(0.8)), float(v[0]), rtol=1e-12)


def test_inside_a_users_lax_scan():
    Gs = jnp.stack([P.G, P.G * 1.01])
    total, per = jax.lax.scan(lambda c, G: (c + one(G), one(G)), 0.0, Gs)
    np.testing.assert_allclose(np.asarray(per), [float(one(P.G)), float(one(P.G * 1.01))], rtol=1e-12)


def test_objective_under_jit_grad():
    from tuning.objective import ObjectiveConfig, robust_loss
    s = SC.samples(jax.random.PRNGKey(0), 2)
    f = lambda G: robust_loss(P._replace(G=G), s, config=PRE.config, sim=SIM, obj=ObjectiveConfig(),
                              reference=SC.reference())[0]
    g = np.asarray(jax.jit(jax.grad(f))(P.G))
    # against a central difference along one direction (forward runs only: cheaper than a second gradient program)
    d = np.random.default_rng(0).standard_normal(P.G.shape)
    d /= np.linalg.norm(d)
    h = 1e-4
    fd = (float(f(P.G + h * d)) - float(f(P.G - h * d))) / (2 * h)
    assert abs(float(np.sum(g * d)) - fd) <= 1e-6 * abs(fd) and abs(fd) > 0


def test_concrete_inputs_are_still_validated_under_jit():
    bad = scvjax.PlantParams(R=0.5)  # cavity narrower than the body
    with pytest.raises(ValueError, match="cavity radius"):
        jax.jit(lambda G: scvjax.rollout(bad, P._replace(G=G), config=PRE.config, sim=SIM).metrics.ise_z)(P.G)

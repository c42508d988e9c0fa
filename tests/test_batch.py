"""The structure-of-arrays batched rollout (scvjax.rollout_batch) against vmap of the single rollout,
and the hand-expanded pieces it is built from."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scvjax
from scvjax import _linalg as la
from scvjax.sim import closed_loop
from scvjax.model.disturbance import _signal, band_limited_noise, sinusoidal_disturbance, time_constants, time_signal
from scvjax.model.plant import plant_matrices, rhs
from scvjax.study.uncertainty import UncertaintySpec, sample_scenarios

PRE = scvjax.get_preset("recommended")
SPEC = UncertaintySpec(noise_rms=(0.1, 0.0, 0.5, 0.1), x0_halfwidth=(1.0, 0.0, 0.5, 0.0), V_rel=(-0.05, 0.05))


def _vmapped(plant, params, x0, dist, config, sim):
    return jax.vmap(lambda p, d, x: scvjax.rollout(p, params, x, disturbance=d, config=config, sim=sim))(plant, dist, x0)


def _max_rel(a, b):
    errs = jax.tree_util.tree_map(
        lambda u, v: float(np.max(np.abs(np.asarray(u, float) - np.asarray(v, float)) / (1.0 + np.abs(np.asarray(v, float))),
                                  initial=0.0)), a, b)
    return max(jax.tree_util.tree_leaves(errs))


CONFIGS = {
    "recommended": PRE.config,
    "paper": scvjax.get_preset("paper").config,  # diverges: frozen states and flags must agree too
    "baseline_gb_tanh": dataclasses.replace(PRE.config, use_rbf=False, adaptation="gb", switching="tanh"),
    "integral_error_input_sign": dataclasses.replace(PRE.config, integral=True, rbf_input="error", switching="sign"),
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_rollout_batch_equals_vmap_of_rollout(name):
    cfg = CONFIGS[name]
    sc = sample_scenarios(jax.random.PRNGKey(3), 4, SPEC)
    params = PRE.params._replace(u_max=jnp.array([0.5, jnp.inf]), rate_max=jnp.array([jnp.inf, 50.0]))
    sim = scvjax.SimConfig(horizon=0.12, record_every=2)
    got = scvjax.rollout_batch(sc.plant, params, sc.x0, disturbance=sc.disturbance, config=cfg, sim=sim)
    want = _vmapped(sc.plant, params, sc.x0, sc.disturbance, cfg, sim)
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        assert a.shape == b.shape and a.dtype == b.dtype
    assert _max_rel(got, want) < 1e-10
    np.testing.assert_array_equal(got.diverged, want.diverged)
    np.testing.assert_array_equal(got.diverged_step, want.diverged_step)


def test_shared_and_batched_leaves_mix():
    cx0 = jnp.array([0.738, 0.82, 0.902])
    sim = scvjax.SimConfig(horizon=0.1)
    got = scvjax.rollout_batch(scvjax.PlantParams(cx0=cx0), PRE.params, config=PRE.config, sim=sim,
                               disturbance=scvjax.planing_disturbance(0.1))
    for i, c in enumerate(np.asarray(cx0)):
        one = scvjax.rollout(scvjax.PlantParams(cx0=float(c)), PRE.params, config=PRE.config, sim=sim,
                             disturbance=scvjax.planing_disturbance(0.1))
        np.testing.assert_allclose(got.x[i], one.x, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(got.metrics.ise_z[i], one.metrics.ise_z, rtol=1e-10)
    # a batched controller gain (one G per sample) as well
    Gs = jnp.stack([PRE.params.G, 1.1 * PRE.params.G, 0.9 * PRE.params.G])
    got = scvjax.rollout_batch(scvjax.PlantParams(), PRE.params._replace(G=Gs), config=PRE.config, sim=sim)
    one = scvjax.rollout(scvjax.PlantParams(), PRE.params._replace(G=Gs[1]), config=PRE.config, sim=sim)
    np.testing.assert_allclose(got.u[1], one.u, rtol=1e-9, atol=1e-9)


@pytest.mark.slow  # 25 s; the forward equality is checked for every configuration in the default suite
def test_gradient_through_rollout_batch_matches_vmap():
    cfg = dataclasses.replace(PRE.config, switching="tanh")
    sc = sample_scenarios(jax.random.PRNGKey(1), 3)
    sim = scvjax.SimConfig(horizon=0.05, record=False)

    def loss(G, batched):
        p = PRE.params._replace(G=G)
        out = (closed_loop._rollout_batch_jit(sc.plant, p, sc.x0, scvjax.paper_reference(), sc.disturbance,
                                              config=cfg, sim=sim) if batched
               else _vmapped(sc.plant, p, sc.x0, sc.disturbance, cfg, sim))
        return jnp.sum(out.metrics.ise_z + 1e-3 * jnp.sum(out.metrics.u_sq_int, axis=-1))

    g1 = jax.grad(lambda G: loss(G, True))(PRE.params.G)
    g2 = jax.grad(lambda G: loss(G, False))(PRE.params.G)
    np.testing.assert_allclose(g1, g2, rtol=1e-8, atol=1e-12)


def test_batch_errors_name_the_leaf_and_sample_before_compiling():
    n = closed_loop._rollout_batch_jit._cache_size()
    with pytest.raises(ValueError, match=r"plant.cx0: batch size 3 differs from plant.V's 2"):
        scvjax.rollout_batch(scvjax.PlantParams(cx0=jnp.ones(3) * 0.8, V=jnp.ones(2) * 75.0), PRE.params,
                             config=PRE.config)
    with pytest.raises(ValueError, match=r"controller.G: expected 2 axes \(shared by all samples\) or 3"):
        scvjax.rollout_batch(scvjax.PlantParams(), PRE.params._replace(G=jnp.ones((2, 3, 2, 4))), config=PRE.config)
    with pytest.raises(ValueError, match=r"controller.G: expected shape \(2, 4\) or \(B, 2, 4\), got \(3, 2, 3\)"):
        scvjax.rollout_batch(scvjax.PlantParams(), PRE.params._replace(G=jnp.ones((3, 2, 3))), config=PRE.config)
    with pytest.raises(ValueError, match=r"plant.sigma: 1.92/sigma - 3 must be > 0.*\(sample 2\)"):
        scvjax.rollout_batch(scvjax.PlantParams(sigma=jnp.array([0.03, 0.03, 0.7])), PRE.params, config=PRE.config)
    bad_gamma = jnp.stack([jnp.eye(2), -jnp.eye(2)])
    with pytest.raises(ValueError, match=r"controller.Gamma: must be symmetric positive definite.*\(sample 1\)"):
        scvjax.rollout_batch(scvjax.PlantParams(), PRE.params._replace(Gamma=bad_gamma), config=PRE.config)
    x0 = jnp.array([[0.0, 0.0, 2.0, 0.0], [0.0, 0.0, 2e3, 0.0]])
    with pytest.raises(ValueError, match=r"x0: must lie within SimConfig.state_bound.*\(sample 1\)"):
        scvjax.rollout_batch(scvjax.PlantParams(), PRE.params, x0, config=PRE.config)
    assert closed_loop._rollout_batch_jit._cache_size() == n, "validation must fail before compiling"


def test_structured_plant_rhs_equals_dense_product():
    rng = np.random.default_rng(0)
    p = scvjax.PlantParams(cx0=jnp.asarray(rng.uniform(0.6, 1.0, 7)), V=jnp.asarray(rng.uniform(60, 90, 7)),
                           fin_arm=1.0)
    m = plant_matrices(p)
    x, u, F = (jnp.asarray(rng.normal(size=s)) for s in ((4, 7), (2, 7), (7,)))
    dense = la.mv(m.A, x) + la.mv(m.B, u) + m.Cg + m.Dp * F
    np.testing.assert_allclose(rhs(m, x, u, F), dense, rtol=1e-13, atol=1e-12)
    # and the structural zeros it skips are zeros
    A = np.asarray(m.A)
    for i, j in [(0, 0), (0, 3), (1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (3, 0), (3, 1)]:
        assert np.all(A[i, j] == 0)
    assert np.all(np.asarray(m.B)[:2] == 0) and np.all(np.asarray(m.Cg)[[0, 1, 3]] == 0)


def test_linalg_helpers_match_numpy_with_batch_axes():
    rng = np.random.default_rng(1)
    A, Bm, x = rng.normal(size=(3, 4, 5)), rng.normal(size=(4, 2, 5)), rng.normal(size=(4, 5))
    np.testing.assert_allclose(la.mv(A, x), np.einsum("ijb,jb->ib", A, x), rtol=1e-13)
    np.testing.assert_allclose(la.mm(A, Bm), np.einsum("ikb,knb->inb", A, Bm), rtol=1e-13)
    np.testing.assert_allclose(la.outer(x[:2], x), np.einsum("ib,jb->ijb", x[:2], x), rtol=1e-13)
    M = rng.normal(size=(2, 2, 5)) + 3 * np.eye(2)[:, :, None]
    np.testing.assert_allclose(la.mm(la.inv2(M), M), np.broadcast_to(np.eye(2)[:, :, None], M.shape), atol=1e-12)
    np.testing.assert_allclose(la.lsum(A), A.sum(axis=0), rtol=1e-13)
    np.testing.assert_array_equal(la.lall(A > 0), np.all(A > 0, axis=0))


def test_time_signal_identity_and_skip():
    d = band_limited_noise(jax.random.PRNGKey(4), jnp.array([0.2, 0.1, 1.0, 0.3]), 5.0, 8)
    d = sinusoidal_disturbance(jnp.array([0.0, 0.0, 0.7, 0.0]), 2.0, 0.3, base=d)
    t = jnp.linspace(0.0, 3.0, 41)
    got = jax.vmap(lambda tt: time_signal(tt, time_constants(d)))(t)
    K = d.noise_freqs.shape[0]
    direct = (d.sine_amplitude * jnp.sin(2 * jnp.pi * d.sine_freq * t[:, None] + d.sine_phase)
              + d.noise_amplitude * jnp.sqrt(2.0 / K)
              * jnp.sum(jnp.sin(2 * jnp.pi * d.noise_freqs[None, :, None] * t[:, None, None] + d.noise_phases), axis=1))
    np.testing.assert_allclose(got, direct, rtol=1e-10, atol=1e-12)
    zero = scvjax.no_disturbance(8)
    c = time_constants(zero)
    assert not bool(c.active)
    np.testing.assert_array_equal(time_signal(jnp.asarray(1.3), c), 0.0)
    np.testing.assert_array_equal(_signal(jnp.asarray(1.3), c), 0.0)

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scvjax
from scvjax.sim import closed_loop as rollout_mod
from helpers import SMOOTH_CONFIG, short_sim, smooth_params


def test_shapes_and_named_fields():
    pre = scvjax.get_preset("paper")
    out = scvjax.rollout(scvjax.PlantParams(), pre.params, config=pre.config, sim=short_sim(0.05))
    T = 50
    assert out.t.shape == (T + 1,) and out.x.shape == (T + 1, 4) and out.x_d.shape == (T + 1, 4)
    assert out.F_p.shape == (T + 1,) and out.u.shape == (T, 2) and out.trajectory.controller.s.shape == (T, 2)
    assert out.trajectory.controller.gamma_hat.shape == (T,) and out.trajectory.controller.M1_hat.shape == (T, 4, 2) and out.trajectory.controller.M2_hat.shape == (T, 2, 2)
    assert out.trajectory.controller.weights.shape == (T, 9) and out.trajectory.controller.centres.shape == (T, 4, 9) and out.trajectory.controller.widths.shape == (T, 9)
    np.testing.assert_allclose(np.asarray(out.x[0]), scvjax.PAPER_X0)
    np.testing.assert_allclose(np.asarray(out.x_d[0]), [20, 0, 2, 0])
    assert float(out.t[-1]) == pytest.approx(0.05)
    # initial M estimates are the nominal values (GB)^-1 G (A_d - A), (GB)^-1 G B_d
    m = scvjax.plant_matrices(pre.params.model)
    G = np.asarray(pre.params.G)
    ref = scvjax.paper_reference()
    GBi = np.linalg.inv(G @ np.asarray(m.B))
    np.testing.assert_allclose(np.asarray(out.trajectory.controller.M1_hat[0]).T, GBi @ G @ (np.asarray(ref.A_d) - np.asarray(m.A)), rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(np.asarray(out.trajectory.controller.M2_hat[0]), GBi @ G @ np.asarray(ref.B_d), rtol=1e-10, atol=1e-14)


def test_first_step_matches_hand_computation():
    """u_0 of eq. (23) and x_1 of one RK4 step, computed independently in numpy."""
    pre = scvjax.get_preset("paper")
    p = pre.params._replace(w0=jnp.full(9, 0.7))
    out = scvjax.rollout(scvjax.PlantParams(), p, config=pre.config, sim=short_sim(0.002))
    x0 = np.array(scvjax.PAPER_X0)
    xd = np.array([20.0, 0, 2, 0])
    G = np.asarray(p.G)
    m = scvjax.plant_matrices(p.model)
    A, B = np.asarray(m.A), np.asarray(m.B)
    Ad = np.asarray(scvjax.paper_reference().A_d)
    Bd = np.asarray(scvjax.paper_reference().B_d)
    GBi = np.linalg.inv(G @ B)
    s = G @ (x0 - xd)
    phi = np.exp(-np.sum((x0[:, None] - np.asarray(p.centres)) ** 2, 0) / (2 * 25.0))
    gamma = 0.7 * phi.sum()
    normG = np.linalg.norm(G, 2)
    u = GBi @ G @ (Ad - A) @ x0 + GBi @ G @ Bd @ np.array([20.0, 0]) - GBi @ (normG * gamma * np.sign(s) / np.linalg.norm(np.sign(s)))
    np.testing.assert_allclose(np.asarray(out.trajectory.controller.s[0]), s, rtol=1e-12)
    np.testing.assert_allclose(float(out.trajectory.controller.gamma_hat[0]), gamma, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(out.u[0]), u, rtol=1e-10)
    # one RK4 step of the true plant with 10 % extra planing force (no disturbance here)
    f = lambda x: A @ x + B @ u + np.asarray(m.Cg) + np.asarray(m.Dp) * float(scvjax.planing_force(x[2]))
    h = 1e-3
    k1 = f(x0); k2 = f(x0 + h / 2 * k1); k3 = f(x0 + h / 2 * k2); k4 = f(x0 + h * k3)
    np.testing.assert_allclose(np.asarray(out.x[1]), x0 + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), rtol=1e-12)


def test_vmap_equals_stacked_single_rollouts():
    p = smooth_params()
    sim = short_sim(0.1)
    cx0s = jnp.array([0.738, 0.82, 0.902])
    fracs = jnp.array([0.0, 0.05, 0.1])
    f = lambda c, fr: scvjax.rollout(scvjax.PlantParams(cx0=c), p, config=SMOOTH_CONFIG, sim=sim,
                                     disturbance=scvjax.planing_disturbance(fr))
    batch = jax.vmap(f)(cx0s, fracs)
    for i in range(3):
        single = scvjax.rollout(scvjax.PlantParams(cx0=float(cx0s[i])), p, config=SMOOTH_CONFIG, sim=sim,
                                disturbance=scvjax.planing_disturbance(float(fracs[i])))
        for a, b in zip(jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(batch)):
            np.testing.assert_allclose(np.asarray(b[i]), np.asarray(a), rtol=1e-12, atol=1e-12)


def test_second_call_with_new_values_does_not_recompile():
    p = smooth_params()
    sim = short_sim(0.03)
    scvjax.rollout(scvjax.PlantParams(), p, config=SMOOTH_CONFIG, sim=sim)
    n = rollout_mod._rollout_jit._cache_size()
    p2 = p._replace(G=p.G * 1.1, xi=jnp.asarray(0.7), widths=p.widths + 1.0)
    out2 = scvjax.rollout(scvjax.PlantParams(cx0=0.9, V=70.0), p2, x0=[0.0, 0.0, 1.0, 0.0], config=SMOOTH_CONFIG,
                          sim=sim, disturbance=scvjax.planing_disturbance(0.07))
    jax.block_until_ready(out2)
    assert rollout_mod._rollout_jit._cache_size() == n
    scvjax.rollout(scvjax.PlantParams(), p, config=SMOOTH_CONFIG, sim=short_sim(0.04))
    assert rollout_mod._rollout_jit._cache_size() == n + 1  # a new horizon is a new program


def test_float32_close_to_float64():
    p = smooth_params()
    sim = short_sim(0.3)
    out64 = scvjax.rollout(scvjax.PlantParams(), p, config=SMOOTH_CONFIG, sim=sim)
    out32 = scvjax.rollout(scvjax.PlantParams(), p, x0=np.asarray(scvjax.PAPER_X0, np.float32),
                           config=SMOOTH_CONFIG, sim=sim)
    assert out32.x.dtype == jnp.float32 and out32.u.dtype == jnp.float32 and out64.x.dtype == jnp.float64
    assert not bool(out32.diverged) and not bool(out64.diverged)
    np.testing.assert_allclose(np.asarray(out32.x), np.asarray(out64.x), rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(np.asarray(out32.u), np.asarray(out64.u), rtol=1e-3, atol=1e-3)


def test_divergence_is_flagged_and_frozen_without_nan():
    pre = scvjax.get_preset("paper")  # the faithful preset leaves the state bounds within 0.1 s
    out = scvjax.rollout(scvjax.PlantParams(), pre.params, config=pre.config, sim=short_sim(0.2),
                         disturbance=scvjax.planing_disturbance(0.1))
    assert bool(out.diverged)
    k = int(out.diverged_step)
    assert 0 <= k < 200
    # no NaN in the trajectory or any defined metric; the RMS values after settling of a diverged run
    # are undefined, and reported as NaN (never 0)
    assert np.isnan(float(out.metrics.rms_z_settled))
    assert np.all(np.isnan(np.asarray(out.metrics.rate_rms_settled)))
    for leaf in jax.tree_util.tree_leaves(out._replace(metrics=out.metrics._replace(rms_z_settled=0.0,
                                                                                    rate_rms_settled=0.0))):
        a = np.asarray(leaf)
        if np.issubdtype(a.dtype, np.floating):
            assert np.all(np.isfinite(a))
    x = np.asarray(out.x)
    np.testing.assert_array_equal(x[k + 1:], np.broadcast_to(x[k], x[k + 1:].shape))  # frozen
    assert np.all(np.abs(x) <= np.asarray(scvjax.SimConfig().state_bound))
    assert not bool(out.metrics.reached)


def test_an_overflowing_rbf_shape_adaptation_is_flagged_and_nothing_non_finite_leaves():
    # a huge centre learning rate sends the RBF centres (eq. 30) to ~1e302 in one step while the
    # plant state is still small
    pre = scvjax.get_preset("recommended")
    p = pre.params._replace(eta=jnp.asarray(1e307))
    out = scvjax.rollout(scvjax.PlantParams(), p, config=pre.config, sim=short_sim(0.05))
    assert bool(out.diverged)
    k = int(out.diverged_step)
    assert 0 <= k < 10
    for leaf in jax.tree_util.tree_leaves(out.trajectory):
        a = np.asarray(leaf)
        if np.issubdtype(a.dtype, np.floating):
            assert np.all(np.isfinite(a))


@pytest.mark.parametrize("batch", [(), (3,)])
def test_the_divergence_check_sees_every_entry_of_every_leaf(batch):
    from scvjax.sim.loop import all_finite
    nb = len(batch)
    tree = dict(x=jnp.ones((4,) + batch), c=jnp.ones((4, 9) + batch), shared=jnp.ones((2,) + (1,) * nb),
                k=jnp.zeros(batch, jnp.int32), w=jnp.ones(batch))
    f = jax.jit(lambda t: all_finite(t, nb))
    assert np.all(np.asarray(f(tree)))
    for name, idx in (("x", (3,)), ("c", (2, 8)), ("w", ()), ("shared", (1,))):
        for bad in (np.nan, np.inf, -np.inf):
            a = np.array(tree[name])
            a[idx + ((1,) if nb and name != "shared" else (0,) * nb)] = bad
            got = np.asarray(f({**tree, name: jnp.asarray(a)}))
            if nb == 0 or name == "shared":  # a shared leaf is every sample's
                assert not np.any(got), (name, bad)
            else:
                np.testing.assert_array_equal(got, [True, False, True])


def test_huge_gains_flag_divergence_and_keep_gradients_finite():
    p = smooth_params()._replace(fixed_gamma=jnp.asarray(1e6))
    cfg = dataclasses.replace(SMOOTH_CONFIG, use_rbf=False)
    sim = short_sim(0.05)
    out = scvjax.rollout(scvjax.PlantParams(), p, config=cfg, sim=sim)
    assert bool(out.diverged)
    g = jax.grad(lambda G: scvjax.rollout(scvjax.PlantParams(), p._replace(G=G), config=cfg, sim=sim).metrics.ise_z)(p.G)
    assert np.all(np.isfinite(np.asarray(g)))


def test_deterministic():
    p = smooth_params()
    dist = scvjax.band_limited_noise(jax.random.PRNGKey(3), [0.0, 0.0, 0.5, 0.1])
    a = scvjax.rollout(scvjax.PlantParams(), p, config=SMOOTH_CONFIG, sim=short_sim(0.1), disturbance=dist)
    b = scvjax.rollout(scvjax.PlantParams(), p, config=SMOOTH_CONFIG, sim=short_sim(0.1), disturbance=dist)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


RECORD_METRICS = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, "tests")
import numpy as np
import scvjax
from helpers import SMOOTH_CONFIG, short_sim, smooth_params
p = smooth_params()
out = {}
for name, sim in (("full", short_sim(0.1)), ("none", short_sim(0.1, record=False))):
    m = scvjax.rollout(scvjax.PlantParams(), p, config=SMOOTH_CONFIG, sim=sim).metrics
    out[name] = [[float(v).hex() for v in np.ravel(np.asarray(x, float))] for x in jax.tree_util.tree_leaves(m)]
print(json.dumps(out))
"""

def test_record_every_and_no_record_keep_metrics():
    p = smooth_params()
    full = scvjax.rollout(scvjax.PlantParams(), p, config=SMOOTH_CONFIG, sim=short_sim(0.1))
    dec = scvjax.rollout(scvjax.PlantParams(), p, config=SMOOTH_CONFIG, sim=short_sim(0.1, record_every=10))
    none = scvjax.rollout(scvjax.PlantParams(), p, config=SMOOTH_CONFIG, sim=short_sim(0.1, record=False))
    assert dec.x.shape == (11, 4) and dec.u.shape == (10, 2) and none.x is None
    np.testing.assert_allclose(np.asarray(dec.x), np.asarray(full.x[::10]), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(dec.u), np.asarray(full.u[::10]), rtol=1e-13)
    # under the suite's fast-compile flags the two programs may round differently (seen: 1.4e-13 relative
    # on ise_theta, whose errors are ~1e-4 rad), so the bit-for-bit equality is checked below, under the
    # compiler settings the library runs with
    for a, b in zip(full.metrics, none.metrics):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=0)
    root = Path(__file__).resolve().parents[1]
    test_flags = os.environ["SCVJAX_TEST_XLA_FLAGS"].split()  # the suite's fast-compile flags (conftest.py)
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if f not in test_flags)
    r = subprocess.run([sys.executable, "-c", RECORD_METRICS], cwd=root, capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, XLA_FLAGS=flags, PYTHONPATH=str(root)))
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["full"] == out["none"]  # recording changes no metric, to the last bit


def test_metrics_against_trajectory():
    p = smooth_params()
    sim = short_sim(0.5, metric_config=scvjax.MetricConfig(reach_tol=15.0, settle_time=0.25))
    out = scvjax.rollout(scvjax.PlantParams(), p, config=SMOOTH_CONFIG, sim=sim)
    e = np.asarray(out.x - out.x_d)[:-1]
    u = np.asarray(out.u)
    t = np.asarray(out.t)[:-1]
    dt = 1e-3
    m = out.metrics
    assert float(m.iae_z) == pytest.approx(np.sum(np.abs(e[:, 0])) * dt, rel=1e-12)
    assert float(m.ise_theta) == pytest.approx(np.sum(e[:, 1] ** 2) * dt, rel=1e-12)
    assert float(m.itae_z) == pytest.approx(np.sum(t * np.abs(e[:, 0])) * dt, rel=1e-12)
    np.testing.assert_allclose(np.asarray(m.u_max_abs), np.abs(u).max(0), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(m.u_sq_int), (u**2).sum(0) * dt, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(m.u_dev_sq_int), ((u - u[0]) ** 2).sum(0) * dt, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(m.u_tv), np.abs(np.diff(u, axis=0)).sum(0), rtol=1e-12)
    viol = np.nonzero(np.abs(e[:, 0]) >= 15.0)[0]
    want = (viol[-1] + 1) * dt if len(viol) else 0.0
    assert bool(m.reached) == (len(viol) == 0 or viol[-1] < len(t) - 1)
    if bool(m.reached):
        assert float(m.reach_time) == pytest.approx(want)
    assert float(m.rms_z_settled) == pytest.approx(np.sqrt(np.mean(e[t >= 0.25 - 1e-12, 0] ** 2)), rel=1e-12)


@pytest.mark.parametrize("switching", ["sign", "sat", "tanh"])
@pytest.mark.parametrize("rbf_input", ["state", "error"])
def test_options_run(switching, rbf_input):
    p = smooth_params()._replace(u_max=jnp.array([0.3, 0.2]), rate_max=jnp.array([50.0, 50.0]),
                                 input_scale=jnp.array([0.1, 10.0, 1.0, 1.0]))
    cfg = dataclasses.replace(SMOOTH_CONFIG, switching=switching, rbf_input=rbf_input)
    out = scvjax.rollout(scvjax.PlantParams(), p, config=cfg, sim=short_sim(0.05))
    u = np.asarray(out.u)
    assert np.all(np.abs(u) <= np.array([0.3, 0.2]) + 1e-12)
    assert np.all(np.abs(np.diff(np.r_[np.zeros((1, 2)), u], axis=0)) <= 50.0 * 1e-3 + 1e-12)


def test_fixed_gain_baseline_uses_constant_gamma():
    p = smooth_params()._replace(fixed_gamma=jnp.asarray(0.8))
    cfg = dataclasses.replace(SMOOTH_CONFIG, use_rbf=False)
    out = scvjax.rollout(scvjax.PlantParams(), p, config=cfg, sim=short_sim(0.05))
    np.testing.assert_array_equal(np.asarray(out.trajectory.controller.gamma_hat), 0.8)
    np.testing.assert_array_equal(np.asarray(out.trajectory.controller.weights), np.asarray(out.trajectory.controller.weights[0])[None].repeat(50, 0))


def test_disturbance_models_enter_the_plant():
    p = smooth_params()
    sim = short_sim(0.1)
    base = scvjax.rollout(scvjax.PlantParams(), p, config=SMOOTH_CONFIG, sim=sim)
    for d in (scvjax.planing_disturbance(0.1),
              scvjax.sinusoidal_disturbance([0, 0, 1.0, 0.1], 2.0),
              scvjax.band_limited_noise(jax.random.PRNGKey(0), [0, 0, 1.0, 0.1], f_max=5.0)):
        out = scvjax.rollout(scvjax.PlantParams(), p, config=SMOOTH_CONFIG, sim=sim, disturbance=d)
        assert not np.allclose(np.asarray(out.x), np.asarray(base.x))
    n1 = scvjax.band_limited_noise(jax.random.PRNGKey(0), [0, 0, 1.0, 0.0])
    n2 = scvjax.band_limited_noise(jax.random.PRNGKey(1), [0, 0, 1.0, 0.0])
    assert not np.allclose(np.asarray(n1.noise_phases), np.asarray(n2.noise_phases))
    assert float(jnp.max(n1.noise_freqs)) <= 5.0


def test_noise_is_band_limited_with_unit_rms():
    from scvjax.model.disturbance import disturbance_at
    d = scvjax.band_limited_noise(jax.random.PRNGKey(0), [0, 0, 2.0, 0], f_max=3.0, n_components=32)
    t = jnp.arange(0, 200.0, 0.01)
    f = jax.vmap(lambda tt: disturbance_at(tt, 0.0, d, jnp.zeros(4)))(t)[:, 2]
    assert float(jnp.sqrt(jnp.mean(f**2))) == pytest.approx(2.0, rel=0.1)
    spec = np.abs(np.fft.rfft(np.asarray(f)))
    freqs = np.fft.rfftfreq(len(t), 0.01)
    assert spec[freqs > 3.2].max() < 0.02 * spec.max()

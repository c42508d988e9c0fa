"""Sensing in the loop (scvjax.model.sensing), faults (scvjax.model.fault), the servo-rate metrics and the
sensed scenarios: the acceptance tests of sensors, latency, control rate, estimator and faults."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scvjax
from scvjax.sim import closed_loop
from scvjax.model import fault as flt, sensing
from scvjax.study.scenario import SCENARIOS, Scenario, get_scenario
from scvjax.study.uncertainty import UncertaintySpec, sample_scenarios

SC = get_scenario("admissible")
PRE = scvjax.get_preset("recommended")
H = 0.3  # s: short horizons (compilation dominates)


def _samples(n=2, seed=0):
    return SC.samples(jax.random.PRNGKey(seed), n)


def _run(s, sensors=None, fault=None, *, horizon=H, sensing_cfg=None, record=True):
    sim = SC.sim(horizon=horizon, record=record, **({} if sensing_cfg is None else dict(sensing=sensing_cfg)))
    return scvjax.rollout_batch(s.plant, PRE.params, s.x0, reference=SC.reference(), disturbance=s.disturbance,
                                actuator=s.actuator, sensors=sensors, fault=fault, config=PRE.config, sim=sim)


S2 = _samples()
SHARED_CFG = sensing.SensingConfig(max_latency=3)


@pytest.fixture(scope="module")
def base():
    return _run(S2)


def test_ideal_sensors_reproduce_the_true_state_loop(base):
    # zero noise, bias and drift, no latency, full rate: the controller sees x itself. The compiled
    # program differs from the one without sensors, so the results agree to rounding (the first
    # difference, 1e-16, is in the last bits), and the controller's input is the true state exactly.
    out = _run(S2, sensing.sensors())
    np.testing.assert_allclose(out.x, base.x, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(out.u, base.u, rtol=1e-12, atol=1e-13)
    np.testing.assert_array_equal(out.trajectory.x_seen, out.x[:, :-1])
    assert base.trajectory.x_seen is None


def test_no_sensors_is_the_loop_without_sensing(base):
    # sensors=None compiles the loop without any sensing code: the same numbers as a second program
    # with every sensing input left out (bit for bit)
    again = scvjax.rollout_batch(S2.plant, PRE.params, S2.x0, reference=SC.reference(), disturbance=S2.disturbance,
                                 actuator=S2.actuator, config=PRE.config, sim=SC.sim(horizon=H))
    np.testing.assert_array_equal(again.x, base.x)
    for a, b in zip(again.metrics, base.metrics):
        np.testing.assert_array_equal(a, b)


def test_latency_shifts_the_measurement_by_whole_samples():
    # noise-free: what the controller sees is the true state d samples earlier (x_0 before that)
    for d in (1, 3):
        out = _run(S2, sensing.sensors(latency=d), sensing_cfg=SHARED_CFG)
        seen, x = np.asarray(out.trajectory.x_seen), np.asarray(out.x[:, :-1])
        np.testing.assert_array_equal(seen[:, d:], x[:, :-d])
        np.testing.assert_array_equal(seen[:, :d], np.repeat(x[:, :1], d, axis=1))


def test_latency_on_a_known_input_sequence():
    # the pure measurement step on a known sequence: output_j = input_(j - d)
    s = sensing.sensors(latency=2)
    cfg = sensing.SensingConfig(max_latency=4)
    st = sensing.init(s, cfg, jnp.zeros(4))
    outs = []
    for j in range(8):
        x = jnp.full(4, float(j + 1))
        st, seen = sensing.measure(st, x, j, j == 0, 0.0, s, None, cfg, 1e-3)
        outs.append(float(seen[0]))
    assert outs == [1.0, 1.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]


def test_control_rate_holds_the_command():
    r = 4
    out = _run(S2, sensing.sensors(control_every=r))
    u = np.asarray(out.u_cmd)
    T = u.shape[1]
    held = u[:, (np.arange(T) // r) * r]
    np.testing.assert_array_equal(u, held)
    assert np.any(u[:, r] != u[:, 0])  # and it does change at the control instants


def test_noise_statistics_and_common_random_numbers():
    key = jax.random.PRNGKey(7)
    n = jax.vmap(lambda j: sensing.draws(key, j, (), jnp.float64))(jnp.arange(20000))
    n = np.asarray(n)                                          # (20000, 8)
    assert abs(n.mean()) < 0.02 and abs(n.std() - 1.0) < 0.02
    # the counter-based generator: no correlation across channels or with the next sample, normal tails
    c = np.corrcoef(n.T)
    assert np.abs(c - np.eye(8)).max() < 0.03
    lag = [np.corrcoef(n[:-1, i], n[1:, i])[0, 1] for i in range(8)]
    assert np.abs(lag).max() < 0.03
    assert 0.002 < np.mean(np.abs(n) > 3.0) < 0.004            # P(|N| > 3) = 0.0027
    other = np.asarray(sensing.draws(jax.random.PRNGKey(8), 5, (), jnp.float64))
    assert np.abs(other - n[5]).min() > 0                     # another key, another realisation
    # in the loop: white noise of the given RMS on the channel, per-sample keys
    rms = (0.01, 1e-3, 0.02, 2e-3)
    keys = jnp.stack([jax.random.PRNGKey(1), jax.random.PRNGKey(2)])
    sen = sensing.sensors(noise_rms=rms)._replace(key=keys)
    out = _run(S2, sen, horizon=1.0, record=True)
    err = np.asarray(out.trajectory.x_seen) - np.asarray(out.x[:, :-1])
    np.testing.assert_allclose(err.std(axis=1), np.broadcast_to(rms, (2, 4)), rtol=0.1)
    assert np.all(np.abs(err.mean(axis=1)) < 0.15 * np.asarray(rms))
    # the same key gives the same realisation, wherever the sample sits in the batch
    again = _run(S2, sen, horizon=1.0)
    np.testing.assert_array_equal(again.trajectory.x_seen, out.trajectory.x_seen)
    one = scvjax.rollout(jax.tree_util.tree_map(lambda a: a[1], S2.plant), PRE.params, S2.x0[1],
                         reference=SC.reference(), disturbance=jax.tree_util.tree_map(lambda a: a[1], S2.disturbance),
                         actuator=jax.tree_util.tree_map(lambda a: a[1], S2.actuator),
                         sensors=sensing.sensors(noise_rms=rms, key=jax.random.PRNGKey(2)), config=PRE.config,
                         sim=SC.sim(horizon=1.0))
    np.testing.assert_allclose(np.asarray(one.trajectory.x_seen) - np.asarray(one.x[:-1]), err[1], atol=1e-12)


def test_bias_and_drift():
    sen = sensing.sensors(bias=(0.02, 0.0, 0.0, 0.0), drift_rms=(0.0, 1e-3, 0.0, 0.0), key=jax.random.PRNGKey(3))
    out = _run(S2, sen, horizon=1.0)
    err = np.asarray(out.trajectory.x_seen) - np.asarray(out.x[:, :-1])
    np.testing.assert_allclose(err[:, :, 0], 0.02, atol=1e-12)     # a constant bias on z
    d = err[:, :, 1]                                                 # a random walk on theta
    inc = np.diff(d, axis=1)
    np.testing.assert_allclose(inc.std(), 1e-3 * np.sqrt(1e-3), rtol=0.1)
    np.testing.assert_allclose(err[:, :, 2:], 0.0, atol=1e-12)


def test_estimator_converges_without_noise_and_is_bounded_with_noise():
    cfg = sensing.SensingConfig(estimator="kalman")
    nominal = SC.nominal()               # the filter's model is the true plant: the estimate converges
    out = _run(nominal, sensing.sensors(), horizon=1.0, sensing_cfg=cfg)
    err_w = np.abs(np.asarray(out.trajectory.x_seen)[:, :, 2] - np.asarray(out.x[:, :-1, 2]))
    assert err_w[:, 500:].max() < 1e-3 and err_w.max() < 2e-3      # m/s, the w estimate from z, theta and q
    out = _run(S2, sensing.sensors(), horizon=1.0, sensing_cfg=cfg)  # c_x0 +-10 % away from the filter's model
    err_w = np.abs(np.asarray(out.trajectory.x_seen)[:, :, 2] - np.asarray(out.x[:, :-1, 2]))
    assert err_w.max() < 0.02
    np.testing.assert_array_equal(np.asarray(out.trajectory.x_seen)[:, :, [0, 1, 3]],
                                  np.asarray(out.x[:, :-1])[:, :, [0, 1, 3]])
    noisy = _run(S2, sensing.sensors(noise_rms=(0.01, 1e-3, 0.0, 2e-3), key=jax.random.PRNGKey(4)), horizon=1.0,
                 sensing_cfg=cfg)
    err_n = np.asarray(noisy.trajectory.x_seen)[:, :, 2] - np.asarray(noisy.x[:, :-1, 2])
    assert not np.any(np.asarray(noisy.diverged))
    assert np.sqrt(np.mean(err_n ** 2)) < 0.1 and np.abs(err_n).max() < 0.5   # m/s: bounded
    # 'all': the controller sees the whole estimate
    allx = _run(S2, sensing.sensors(noise_rms=(0.01, 1e-3, 0.0, 2e-3), key=jax.random.PRNGKey(4)), horizon=1.0,
                sensing_cfg=sensing.SensingConfig(estimator="kalman", feed="all"))
    e = np.asarray(allx.trajectory.x_seen)[:, 50:, 0] - np.asarray(allx.x[:, 50:-1, 0])
    assert np.std(e) < 0.01   # filtered depth: below the 1 cm sensor noise


def test_kalman_gain_is_the_steady_state_filter():
    # the gain against SciPy's DARE on the same discrete model (the filter is the LQR's dual)
    from scipy.linalg import solve_discrete_are
    s = sensing.sensors(noise_rms=(0.01, 1e-3, 0.0, 2e-3))
    c = sensing.design(s, jnp.asarray(2e-3))
    Phi, K = np.asarray(c.Phi), np.asarray(c.K)
    C = np.zeros((3, 4))
    C[[0, 1, 2], [0, 1, 3]] = 1.0
    Q = np.diag(np.asarray(s.kf_q)) * 2e-3
    R = np.diag(np.asarray(s.kf_r))
    P = solve_discrete_are(Phi.T, C.T, Q, R)
    K_ref = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
    np.testing.assert_allclose(K, K_ref, rtol=1e-6, atol=1e-9)


def test_sensing_levels_are_traced_no_recompilation():
    cfg = sensing.SensingConfig(estimator="kalman", max_latency=2)
    _run(S2, sensing.sensors(noise_rms=0.001), sensing_cfg=cfg, horizon=0.05)
    n0 = closed_loop._rollout_batch_jit._cache_size()
    _run(S2, sensing.sensors(noise_rms=0.002, latency=2, control_every=3, bias=0.01, kf_q=(1, 1, 1, 1)),
         sensing_cfg=cfg, horizon=0.05)
    assert closed_loop._rollout_batch_jit._cache_size() == n0


def test_gradient_through_sensing_matches_finite_differences():
    cfg = sensing.SensingConfig(estimator="kalman")
    s0 = jax.tree_util.tree_map(lambda a: a[:1], S2)
    sim = SC.sim(horizon=0.05, record=False, sensing=cfg)

    def f(log_q):
        sen = sensing.sensors(noise_rms=(0.01, 1e-3, 0.0, 2e-3), key=jax.random.PRNGKey(5))
        sen = sen._replace(kf_q=jnp.exp(log_q) * jnp.ones(4))
        out = scvjax.rollout_batch(s0.plant, PRE.params, s0.x0, reference=SC.reference(), disturbance=s0.disturbance,
                                   actuator=s0.actuator, sensors=sen, config=PRE.config, sim=sim, check=False)
        return out.metrics.ise_z[0] + 1e-3 * jnp.sum(out.metrics.u_rate_sq_int)

    x = jnp.asarray(np.log(1e-2))
    g = jax.grad(f)(x)
    h = 1e-4
    fd = (f(x + h) - f(x - h)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-14)
    assert float(g) != 0.0


def test_sensing_composes_with_jit_and_vmap():
    s1 = jax.tree_util.tree_map(lambda a: a[0], S2)
    sim = SC.sim(horizon=0.05, record=False)

    @jax.jit
    def f(rms):
        return scvjax.rollout(s1.plant, PRE.params, s1.x0, reference=SC.reference(), disturbance=s1.disturbance,
                              actuator=s1.actuator, sensors=sensing.sensors(noise_rms=rms), config=PRE.config,
                              sim=sim).metrics.ise_z

    vals = jax.vmap(f)(jnp.asarray([0.0, 0.01]))
    assert vals.shape == (2,) and np.all(np.isfinite(vals))


def test_a_fault_changes_nothing_before_its_onset():
    # against the same compiled loop with no fault (t_fault = inf): equal to the last bit up to t_f
    t_f = 0.15
    out = _run(S2, fault=flt.fault(t_f, fin_loss=0.5, V_step=-0.05, sigma_step=0.1))
    k = int(round(t_f / SC.dt))
    none = _run(S2, fault=flt.fault())
    np.testing.assert_array_equal(out.x[:, :k + 1], none.x[:, :k + 1])
    np.testing.assert_array_equal(out.u[:, :k], none.u[:, :k])
    assert np.abs(np.asarray(out.x[:, -1]) - np.asarray(none.x[:, -1])).max() > 1e-6
    # no fault equals the loop compiled without faults, to rounding
    base = _run(S2)
    np.testing.assert_allclose(none.x, base.x, rtol=1e-12, atol=1e-13)


def test_fault_after_is_the_changed_plant():
    p = scvjax.PlantParams()
    a = flt.after(p, flt.fault(1.0, fin_loss=0.25, V_step=0.1, sigma_step=-0.5))
    assert a.n == pytest.approx(0.375) and a.V == pytest.approx(82.5) and a.sigma == pytest.approx(0.015)


def test_servo_rate_metrics_against_the_trajectory():
    out = _run(S2, horizon=1.0)
    u = np.asarray(out.u)                     # (B, T, 2) servo positions
    du = np.diff(u, axis=1) / SC.dt
    np.testing.assert_allclose(out.metrics.u_rate_sq_int, (du ** 2).sum(axis=1) * SC.dt, rtol=1e-10)
    sim = SC.sim(horizon=1.0, metric_config=scvjax.MetricConfig(settle_time=0.5))
    o2 = scvjax.rollout_batch(S2.plant, PRE.params, S2.x0, reference=SC.reference(), disturbance=S2.disturbance,
                              actuator=S2.actuator, config=PRE.config, sim=sim)
    k0 = 500
    ref = np.sqrt(((np.diff(u, axis=1)[:, k0 - 1:] / SC.dt) ** 2).mean(axis=1))
    np.testing.assert_allclose(o2.metrics.rate_rms_settled, ref, rtol=1e-10)


@pytest.mark.parametrize("make, field", [
    (lambda: sensing.sensors(noise_rms=-0.01), "sensors.noise_rms"),
    (lambda: sensing.sensors(latency=1.5), "sensors.latency"),
    (lambda: sensing.sensors(control_every=2.5), "sensors.control_every"),
    (lambda: sensing.sensors(control_every=0), "sensors.control_every"),
    (lambda: sensing.sensors(noise_rms={"z": 0.01, "depth": 0.1}), "unknown sensor channel 'depth'"),
    (lambda: sensing.SensorSpec(noise_rms={"x": 1.0}), "unknown sensor channel 'x'"),
    (lambda: sensing.control_every_for(300.0, 1e-3), "control_rate"),
    (lambda: sensing.latency_samples(3e-3, 2e-3), "latency"),
    (lambda: sensing.SensingConfig(estimator="luenberger"), "SensingConfig.estimator"),
    (lambda: flt.fault(-1.0), "fault.t_fault"),
    (lambda: flt.fault(1.0, fin_loss=1.0), "fault.fin_loss"),
    (lambda: flt.FaultSpec(t_range=(1.0, 0.5)), "FaultSpec.t_range"),
    (lambda: dataclasses.replace(SCENARIOS["sensed_faults"], horizon=2.0), "Scenario.faults"),
])
def test_bad_sensing_input_is_refused_naming_the_field(make, field):
    with pytest.raises(ValueError, match=field.replace("(", r"\(")):
        make()


def test_rollout_refuses_bad_sensing_before_compiling():
    with pytest.raises(ValueError, match="sensors.latency: 2 control samples exceeds SimConfig.sensing.max_latency"):
        _run(S2, sensing.sensors(latency=2))
    with pytest.raises(ValueError, match="fault.t_fault: .* outside the horizon"):
        _run(S2, fault=flt.fault(5.0))
    sen = sensing.sensors()._replace(control_every=jnp.asarray([1, 2], jnp.int32))
    with pytest.raises(ValueError, match="sensors.control_every: must be the same for every sample"):
        _run(S2, sen)
    sen = sensing.sensors()._replace(kf_q=jnp.asarray([[1.0, 1, 1, 1], [2.0, 1, 1, 1]]))
    with pytest.raises(ValueError, match="sensors.kf_q: the Kalman filter is designed once per batch"):
        _run(S2, sen, sensing_cfg=sensing.SensingConfig(estimator="kalman"))
    assert sensing.control_every_for(500.0, 1e-3) == 2 and sensing.latency_samples(4e-3, 2e-3) == 2


def test_sensed_scenarios_draw_sensors_and_faults_and_round_trip(tmp_path):
    sc = get_scenario("sensed_faults")
    s = sc.samples(jax.random.PRNGKey(0), 3)
    assert s.sensors.key.shape == (3, 2) and s.sensors.bias.shape == (3, 4) and s.fault.t_fault.shape == (3,)
    assert np.all((np.asarray(s.fault.t_fault) >= 1.0) & (np.asarray(s.fault.t_fault) <= 4.0))
    assert sc.sim().sensing == sensing.SensingConfig(estimator="kalman", feed="w", max_latency=1)
    again = sc.samples(jax.random.PRNGKey(0), 3)
    for a, b in zip(jax.tree_util.tree_leaves(s), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(a, b)
    p = tmp_path / "s.json"
    sc.save(p)
    assert Scenario.from_dict(json.loads(p.read_text())) == sc
    # the scenarios without sensing or faults keep their former dict (and run fingerprints)
    d = get_scenario("admissible").to_dict()
    assert "sensing" not in d and "faults" not in d and "k_rel" not in d["uncertainty"]
    assert get_scenario("admissible").samples(jax.random.PRNGKey(0), 2).sensors is None


def test_k_rel_scales_mass_and_inertia_only():
    spec = UncertaintySpec(k_rel=(-0.05, 0.05))
    base = sample_scenarios(jax.random.PRNGKey(0), 4, UncertaintySpec())
    s = sample_scenarios(jax.random.PRNGKey(0), 4, spec)
    k = np.asarray(s.plant.k)
    assert np.all((k >= 1.9) & (k <= 2.1)) and np.unique(k).size == 4
    np.testing.assert_array_equal(s.plant.cx0, base.plant.cx0)   # the other draws are unchanged


@pytest.mark.slow  # 17 s: compiles the tuner's value-and-grad of the sensed loop
def test_the_estimator_is_tuned_with_the_gains():
    from tuning.train import ESTIMATOR, TuneConfig, make_problem, split_estimator, with_estimator
    with pytest.raises(ValueError, match="TuneConfig.tune_estimator: the scenario 'admissible' has no Kalman"):
        TuneConfig(scenario="admissible", tune_estimator=True)
    cfg = TuneConfig(scenario="sensed", tune_estimator=True, batch=2, val_batch=2, horizon=0.05, holdout=2)
    prob = make_problem(cfg)
    assert ESTIMATOR in prob.raw0
    np.testing.assert_allclose(np.exp(prob.raw0[ESTIMATOR]["log_kf_q"]), SCENARIOS["sensed"].sensing.kf_q)
    s = prob.sampler(0)
    (loss, _), g = prob.loss_fn.value_and_grad(prob.raw0, s, 1.0, 1.0, 0.01)
    assert np.isfinite(float(loss))
    gq = np.asarray(g[ESTIMATOR]["log_kf_q"])
    assert np.all(np.isfinite(gq)) and np.any(gq != 0)   # the filter's design reaches the loss
    raw_c, est = split_estimator(prob.raw0)
    assert ESTIMATOR not in raw_c
    s2 = with_estimator(s, {"log_kf_q": jnp.zeros(4)})
    np.testing.assert_array_equal(s2.sensors.kf_q, np.ones((2, 4)))
    assert "tune_estimator" not in TuneConfig().settings()   # the default leaves old fingerprints alone


@pytest.mark.parametrize("family", ["fixed", "rbf", "lqr", "pid"])
def test_every_family_flies_with_sensors(family):
    # each family's committed gains through the sensed loop (500 Hz, latency, Kalman w), a short run:
    # shared quantities (e.g. the fixed gain's gamma) broadcast in the held control output
    from scvjax.control.gains_io import load_gains
    from pathlib import Path
    pre = load_gains(Path(__file__).resolve().parents[1] / f"docs/figures/controllers/admissible/{family}/gains.json")
    sc = get_scenario("sensed")
    s = sc.samples(jax.random.PRNGKey(0), 2)
    out = scvjax.rollout_batch(s.plant, pre.params, s.x0, reference=sc.reference(), disturbance=s.disturbance,
                               actuator=s.actuator, sensors=s.sensors, config=pre.config, sim=sc.sim(horizon=0.05))
    u = np.asarray(out.u_cmd)
    np.testing.assert_array_equal(u[:, 1::2], u[:, 0::2])     # held over each 2-step control period
    assert np.all(np.isfinite(u))


def test_a_robust_adaptive_law_is_switched_on_in_the_start():
    from tuning.train import TuneConfig, default_tuned_fields, starting_preset
    with pytest.raises(ValueError, match="TuneConfig.adaptive_law: unknown option 'lasso'"):
        TuneConfig(adaptive_law="lasso")
    with pytest.raises(ValueError, match="TuneConfig.adaptive_law: the preset 'lqr' is not a sliding-mode"):
        TuneConfig(preset="lqr", adaptive_law="sigma")
    pre = starting_preset(TuneConfig(adaptive_law="dead_zone"))
    assert pre.config.dead_zone and float(pre.params.dead_zone_width) > 0
    assert "dead_zone_width" in default_tuned_fields(pre)
    assert "adaptive_law" not in TuneConfig().settings()


BEFORE_SENSING = r"""
import hashlib, json, numpy as np, jax
jax.config.update("jax_enable_x64", True)
import scvjax
from scvjax.study.scenario import get_scenario
from scvjax.control.gains_io import load_gains
out = {}
for scn, g in [("admissible", "tests/data/gains_version1.json"), ("paper", None)]:
    sc = get_scenario(scn)
    pre = load_gains(g) if g else scvjax.get_preset("recommended")
    s = sc.samples(jax.random.PRNGKey(3), 4)
    o = scvjax.rollout_batch(s.plant, pre.params, s.x0, reference=sc.reference(), disturbance=s.disturbance,
                             actuator=s.actuator, config=pre.config, sim=sc.sim(horizon=2.0))
    for k, a in (("x", o.x), ("u", o.u), ("ise", o.metrics.ise_z)):
        out[f"{scn}_{k}"] = hashlib.sha256(np.ascontiguousarray(np.asarray(a)).tobytes()).hexdigest()[:16]
print(json.dumps(out))
"""


# digests of the BEFORE_SENSING rollouts as 27eb51c's code computes them (its module paths), per processor:
# XLA compiles for the host's instruction set, so the last bits, and the paper rollout's digests with them,
# differ between an AVX2 and an AVX-512 host of the same model name. Key: (model name, AVX-512 or not).
BEFORE_SENSING_DIGESTS = {
    ("AMD EPYC", False): {"admissible_ise": "81e36971f1852032", "admissible_u": "df1e68114f15ff30",
                          "admissible_x": "ec9583b77f416c20", "paper_ise": "61d1a5082677a36e",
                          "paper_u": "5dc0701e9c769534", "paper_x": "a8f714129ae5ea9d"},
    # recorded on an AMD EPYC of CPU family 26, model 2
    ("AMD EPYC", True): {"admissible_ise": "81e36971f1852032", "admissible_u": "df1e68114f15ff30",
                         "admissible_x": "ec9583b77f416c20", "paper_ise": "04dc40aaf71b49a5",
                         "paper_u": "f3bbfb3759f41a30", "paper_x": "1a85067f71b6c504"},
}


def _processor():
    """(model name, whether the CPU has AVX-512F) from /proc/cpuinfo, or None where it cannot be read."""
    from pathlib import Path
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        model = next(ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name"))
        flags = next(ln.split(":", 1)[1].split() for ln in lines if ln.startswith("flags"))
    except (OSError, StopIteration):
        return None
    return model, "avx512f" in flags


def test_without_sensors_the_rollouts_are_those_before_sensing_existed():
    # digests of 2 s rollouts (4 samples, admissible with the gains tuned then, tests/data/gains_version1.json,
    # and paper with recommended),
    # computed by the code before sensing, faults and the servo-rate metrics were added (commit 27eb51c),
    # under the library's compiler settings (a subprocess without the suite's fast-compile flags);
    # they hold for the processors they were recorded on (BEFORE_SENSING_DIGESTS); elsewhere the test
    # says so and skips
    import os
    import subprocess
    import sys
    from pathlib import Path
    proc = _processor()
    if proc not in BEFORE_SENSING_DIGESTS:
        pytest.skip(f"digests recorded on {sorted(BEFORE_SENSING_DIGESTS)}, this processor is {proc!r}")
    root = Path(__file__).resolve().parents[1]
    test_flags = os.environ["SCVJAX_TEST_XLA_FLAGS"].split()
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if f not in test_flags)
    r = subprocess.run([sys.executable, "-c", BEFORE_SENSING], cwd=root, capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, XLA_FLAGS=flags, PYTHONPATH=str(root)))
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got == BEFORE_SENSING_DIGESTS[proc]


def test_a_scaled_suite_keeps_its_filter_design():
    """The noise frontier's scale changes the noise, bias and drift, not the Kalman filter's design
    (a default kf_r is pinned to the suite's white-noise variances)."""
    suite = SCENARIOS["sensed"].sensing
    assert suite.kf_r is None
    key = jax.random.PRNGKey(3)
    base = suite.draw(key, 2)
    for f in (0.0, 0.5, 2.0):
        d = suite.scaled(f).draw(key, 2)
        np.testing.assert_array_equal(np.asarray(d.kf_r), np.asarray(base.kf_r))
        np.testing.assert_allclose(np.asarray(d.noise_rms), f * np.asarray(base.noise_rms))
    same = suite.scaled(1.0).draw(key, 2)  # 1x: the suite itself, bit for bit
    for a, b in zip(jax.tree_util.tree_leaves(same), jax.tree_util.tree_leaves(base)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    pinned = dataclasses.replace(suite, kf_r=(1.0, 2.0, 3.0)).scaled(0.0)
    assert pinned.kf_r == (1.0, 2.0, 3.0)

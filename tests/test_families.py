"""Controller families behind one interface (scvjax.control.control_law): LQR (JAX Riccati), cascade PID."""
import dataclasses
from typing import NamedTuple

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

import scvjax
from scvjax import riccati
from scvjax.control import control_law, lqr, pid
from scvjax.study.scenario import ADMISSIBLE

SC = dataclasses.replace(ADMISSIBLE, horizon=0.3)
SIM = SC.sim(record=True)


def _samples(n=3):
    return SC.samples(jax.random.PRNGKey(0), n, SC.uncertainty)


def test_dare_matches_scipy_and_the_gain_is_stabilising():
    scipy_linalg = pytest.importorskip("scipy.linalg")
    p = lqr.default_params()
    Aa, Ba = lqr.augmented(p.model)
    Phi, Gam = riccati.zoh(Aa, Ba, 1e-3)
    Phi_ref = scipy_linalg.expm(np.asarray(Aa) * 1e-3)
    np.testing.assert_allclose(np.asarray(Phi), Phi_ref, rtol=1e-12, atol=1e-15)
    Q, R = np.diag(np.asarray(p.q)), np.diag(np.asarray(p.r))
    P_ref = scipy_linalg.solve_discrete_are(np.asarray(Phi), np.asarray(Gam), Q, R)
    K, P = riccati.dlqr(Phi, Gam, jnp.asarray(Q), jnp.asarray(R))
    np.testing.assert_allclose(np.asarray(P), P_ref, rtol=1e-8)
    K_ref = np.linalg.solve(R + np.asarray(Gam).T @ P_ref @ np.asarray(Gam), np.asarray(Gam).T @ P_ref @ np.asarray(Phi))
    np.testing.assert_allclose(np.asarray(K), K_ref, rtol=1e-8, atol=1e-12)
    eig = np.abs(np.linalg.eigvals(np.asarray(Phi) - np.asarray(Gam) @ np.asarray(K)))
    assert eig.max() < 1.0


def test_lqr_gain_gradient_matches_central_differences():
    p = lqr.default_params()

    def f(logq):
        K = lqr.design_gain(p._replace(q=jnp.exp(logq)), 1e-3)
        return jnp.sum(K * jnp.arange(1.0, 11.0).reshape(2, 5))

    x = jnp.log(p.q)
    g = np.asarray(jax.grad(f)(x))
    h = 1e-5
    fd = np.array([(f(x.at[i].add(h)) - f(x.at[i].add(-h))) / (2 * h) for i in range(5)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8 * np.abs(fd).max())


@pytest.mark.parametrize("name", ["lqr", "pid"])
def test_family_rollout_batch_equals_single_rollouts(name):
    pre = scvjax.get_preset(name)
    s = _samples()
    ref = SC.reference()
    out = scvjax.rollout_batch(s.plant, pre.params, s.x0, reference=ref, disturbance=s.disturbance,
                               actuator=s.actuator, config=pre.config, sim=SIM)
    assert not bool(out.diverged.any())
    assert out.x.shape == (3, SIM.n_steps + 1, 4) and out.trajectory.controller.e_int.shape == (3, SIM.n_steps)
    one = jax.tree_util.tree_map(lambda a: a[1], s)
    single = scvjax.rollout(one.plant, pre.params, one.x0, reference=ref, disturbance=one.disturbance,
                            actuator=one.actuator, config=pre.config, sim=SIM)
    np.testing.assert_allclose(np.asarray(single.x), np.asarray(out.x[1]), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(float(single.metrics.ise_z), float(out.metrics.ise_z[1]), rtol=1e-10)


def test_pid_anti_windup_freezes_the_integral_while_saturated():
    p = pid.default_params()._replace(u_max=jnp.full(2, 1e-6))  # every command exceeds it
    cfg = scvjax.PIDConfig()
    s = _samples(1)
    out = scvjax.rollout_batch(s.plant, p, s.x0, reference=SC.reference(), disturbance=s.disturbance,
                               actuator=s.actuator, config=cfg, sim=SIM)
    rec = out.trajectory.controller
    assert bool(np.all(rec.windup)) and np.all(np.asarray(rec.e_int) == 0.0)
    out2 = scvjax.rollout_batch(s.plant, p, s.x0, reference=SC.reference(), disturbance=s.disturbance,
                                actuator=s.actuator, config=scvjax.PIDConfig(anti_windup=False), sim=SIM)
    assert np.any(np.asarray(out2.trajectory.controller.e_int) != 0.0)


def test_validation_names_the_family_and_field():
    with pytest.raises(ValueError, match=r"controller.q: must be > 0"):
        scvjax.rollout(scvjax.PlantParams(), lqr.default_params()._replace(q=-jnp.ones(5)), config=scvjax.LQRConfig(),
                       sim=SIM)
    with pytest.raises(ValueError, match=r"controller: expected PIDParams for PIDConfig, got LQRParams"):
        scvjax.rollout(scvjax.PlantParams(), lqr.default_params(), config=scvjax.PIDConfig(), sim=SIM)
    with pytest.raises(ValueError, match=r"controller.kp_z: expected shape \(\)"):
        scvjax.rollout(scvjax.PlantParams(), pid.default_params()._replace(kp_z=jnp.ones(3)),
                       config=scvjax.PIDConfig(), sim=SIM)
    with pytest.raises(ValueError, match=r"config: expected one of"):
        scvjax.rollout(scvjax.PlantParams(), pid.default_params(), config="pid", sim=SIM)


class _HoldParams(NamedTuple):
    u: jnp.ndarray          # (2,) constant command, rad
    model: scvjax.PlantParams


class _HoldOut(NamedTuple):
    u: jnp.ndarray
    u_raw: jnp.ndarray
    e: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class _HoldConfig:
    """A family written in a test: a constant command (open loop)."""
    family = "hold"
    params_type = _HoldParams

    def shapes(self, params):
        return dict(u=(2,))

    def validate(self, params, name="controller", *, batched=False):
        pass

    def prepare(self, params, reference, dt):
        return ()

    def init(self, params, consts, reference, u0=None):
        return jnp.zeros(params.u.shape[1:], params.u.dtype)

    def step(self, state, x, x_d, u_d, params, consts, dt):
        return state + dt, _HoldOut(u=params.u + 0 * x[:2], u_raw=params.u + 0 * x[:2], e=x - x_d)

    def record(self, state, out):
        return state

    def for_training(self, surrogate):
        return self


def test_a_new_family_needs_no_change_to_the_loop(monkeypatch):
    monkeypatch.setitem(control_law.FAMILIES, "hold", (_HoldConfig, _HoldParams))
    from scvjax.model.trim import trim
    u0 = trim(scvjax.PlantParams()).u
    p = _HoldParams(u=jnp.asarray(u0), model=scvjax.PlantParams())
    sim = scvjax.SimConfig(horizon=0.05)
    out = scvjax.rollout(scvjax.PlantParams(), p, jnp.zeros(4), config=_HoldConfig(),
                         reference=scvjax.model.reference.dive(20.0, 3.0), sim=sim)
    # held at trim, level flight stays level: the state does not move
    np.testing.assert_allclose(np.asarray(out.x), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(out.trajectory.controller)[-1], 0.049, rtol=1e-9)
    batch = scvjax.rollout_batch(scvjax.PlantParams(cx0=jnp.array([0.8, 0.82])), p, jnp.zeros(4), config=_HoldConfig(),
                                 reference=scvjax.model.reference.dive(20.0, 3.0), sim=sim)
    assert batch.x.shape == (2, 51, 4)


@pytest.mark.parametrize("name", ["lqr", "pid"])
def test_gains_file_and_parameterisation_round_trip(name, tmp_path):
    from scvjax.control.gains_io import load_gains, save_gains
    from tuning.parameterization import from_raw, to_raw, tunable_fields
    pre = scvjax.get_preset(name)
    pre = pre._replace(params=pre.params._replace(u_max=jnp.asarray([0.35, 0.3])))
    save_gains(tmp_path / "g.json", pre)
    back = load_gains(tmp_path / "g.json")
    assert type(back.config) is type(pre.config) and back.config == pre.config
    for a, b in zip(jax.tree_util.tree_leaves(back.params), jax.tree_util.tree_leaves(pre.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    mask = {f: True for f in tunable_fields(type(pre.params))}
    again = from_raw(to_raw(pre.params, mask), pre.params)
    for f in mask:
        np.testing.assert_allclose(np.asarray(getattr(again, f)), np.asarray(getattr(pre.params, f)), rtol=1e-12)


def test_version_1_gains_file_still_loads():
    from scvjax.control.gains_io import load_gains
    pre = load_gains("tests/data/gains_version1.json")
    assert isinstance(pre.config, scvjax.SMCConfig)


def test_pareto_dominance_and_factors():
    from tuning.pareto import dominated, geometric_factors
    pts = [(1.0, 5.0), (2.0, 2.0), (3.0, 3.0), (0.5, 9.0), (float("nan"), 1.0)]
    assert dominated(pts).tolist() == [False, False, True, False, True]
    np.testing.assert_allclose(geometric_factors(0.1, 10.0, 3), [0.1, 1.0, 10.0])


@pytest.mark.slow  # 30 s; the default suite checks the Pareto bookkeeping (test_pareto_dominance_and_factors) and the quick Pareto CLI is slow too
def test_pareto_step_tunes_each_weighting_as_a_separate_run():
    """The vmapped step of tuning.pareto equals K separate runs of the same optimiser."""
    from tuning.pareto import pareto_front
    from tuning.train import TuneConfig, make_problem, training_loss
    cfg = TuneConfig(scenario=dataclasses.replace(SC, horizon=0.05).to_dict(), preset="lqr", steps=2, batch=2,
                     holdout=1, val_batch=2, keep_best=False)
    res = pareto_front(cfg, [0.5, 4.0])
    prob = make_problem(cfg)
    import optax
    for k, lam in enumerate((0.5, 4.0)):
        raw, st = prob.raw0, prob.opt.init(prob.raw0)
        for step in range(2):
            g = jax.grad(lambda r: training_loss(r, prob.base.params, prob.sampler(step), prob.reference, 1.0, 1.0,
                                         0.05 * (0.002 / 0.05) ** (step / 1), lam, config=prob.train_config,
                                         sim=prob.train_sim, obj=prob.objective)[0])(raw)
            upd, st = prob.opt.update(g, st, raw)
            raw = optax.apply_updates(raw, upd)
        for f in ("q", "r"):
            np.testing.assert_allclose(np.asarray(getattr(res.params[k], f)), np.exp(np.asarray(raw[f])), rtol=1e-9)


def test_riccati_solution_satisfies_its_equation():
    p = lqr.default_params()
    Aa, Ba = lqr.augmented(p.model)
    Phi, Gam = (np.asarray(a) for a in riccati.zoh(Aa, Ba, 1e-3))
    Q, R = np.diag(np.asarray(p.q)), np.diag(np.asarray(p.r))
    P = np.asarray(riccati.solve_dare(jnp.asarray(Phi), jnp.asarray(Gam), jnp.asarray(Q), jnp.asarray(R)))
    res = Phi.T @ P @ Phi - Phi.T @ P @ Gam @ np.linalg.solve(R + Gam.T @ P @ Gam, Gam.T @ P @ Phi) + Q - P
    assert np.abs(res).max() <= 1e-10 * np.abs(P).max()
    np.testing.assert_allclose(P, P.T, rtol=0, atol=1e-12 * np.abs(P).max())


def _one_step(config, params, x, x_d, u_d, dt=1e-3):
    consts = config.prepare(params, None, dt)
    st = config.init(params, consts, None)
    return config.step(st, x, x_d, u_d, params, consts, dt)


X = jnp.asarray([0.3, 0.01, 0.2, -0.05])
XD = jnp.asarray([0.1, -0.02, 0.0, 0.01])
UD = jnp.asarray([0.01, -0.002])


def _hand_feedforward(model):
    m = scvjax.plant_matrices(model)
    B2 = np.asarray(m.B)[2:4]
    F = float(scvjax.planing_force(jnp.asarray(float(XD[2])), model))
    return np.asarray(UD) - np.linalg.solve(B2, np.asarray(m.Cg)[2:4] + np.asarray(m.Dp)[2:4] * F), B2


def test_lqr_step_matches_a_hand_computation():
    scipy_linalg = pytest.importorskip("scipy.linalg")
    p = lqr.default_params()._replace(u_max=jnp.full(2, np.inf))
    st, out = _one_step(scvjax.LQRConfig(), p, X, XD, UD)
    Aa, Ba = (np.asarray(a) for a in lqr.augmented(p.model))
    E = scipy_linalg.expm(np.block([[Aa, Ba], [np.zeros((2, 7))]]) * 1e-3)
    Phi, Gam = E[:5, :5], E[:5, 5:]
    Q, R = np.diag(np.asarray(p.q)), np.diag(np.asarray(p.r))
    P = scipy_linalg.solve_discrete_are(Phi, Gam, Q, R)
    K = np.linalg.solve(R + Gam.T @ P @ Gam, Gam.T @ P @ Phi)
    uff, _ = _hand_feedforward(p.model)
    xa = np.concatenate([np.asarray(X - XD), [0.0]])
    np.testing.assert_allclose(np.asarray(out.u), uff - K @ xa, rtol=1e-8)
    np.testing.assert_allclose(float(st.e_int), 1e-3 * float(X[0] - XD[0]), rtol=1e-12)


def test_pid_step_matches_a_hand_computation():
    p = pid.default_params()
    st, out = _one_step(scvjax.PIDConfig(), p, X, XD, UD)
    e = np.asarray(X - XD)
    V = p.model.V
    v_z = float(p.kp_z) * e[0] + float(p.kd_z) * (e[2] - V * e[1])  # the integral starts at 0
    theta_c = float(XD[1]) + np.clip(v_z, -float(p.theta_max), float(p.theta_max))
    q_c = float(XD[3]) + float(p.kp_theta) * (theta_c - float(X[1]))
    acc = np.array([-float(p.kp_w) * e[2], float(p.kp_q) * (q_c - float(X[3]))])
    uff, B2 = _hand_feedforward(p.model)
    np.testing.assert_allclose(np.asarray(out.u), uff + np.linalg.solve(B2, acc), rtol=1e-10)
    np.testing.assert_allclose(float(out.theta_c), theta_c, rtol=1e-12)
    assert bool(out.windup) == (abs(v_z) > float(p.theta_max))


@pytest.mark.parametrize("name", ["lqr", "pid"])
def test_gradient_wrt_each_familys_tunables_matches_central_differences(name):
    from tuning.parameterization import from_raw, to_raw, tunable_fields
    pre = scvjax.get_preset(name)
    s = _samples(2)
    sim = dataclasses.replace(SC, horizon=0.1).sim(record=False)
    ref = SC.reference()
    mask = {f: True for f in tunable_fields(type(pre.params))}
    raw0 = to_raw(pre.params, mask)
    # a start away from the reference so that the error (and its gradient) is not ~0
    x0 = s.x0 + jnp.asarray([0.5, 0.0, 0.1, 0.0])

    def f(raw):
        out = scvjax.rollout_batch(s.plant, from_raw(raw, pre.params), x0, reference=ref, disturbance=s.disturbance,
                                   actuator=s.actuator, config=pre.config, sim=sim, check=False)
        return jnp.sum(out.metrics.ise_z) + 1e-3 * jnp.sum(out.metrics.u_sq_int)

    g = jax.grad(f)(raw0)
    flat, unravel = jax.flatten_util.ravel_pytree(raw0)
    gflat = np.asarray(jax.flatten_util.ravel_pytree(g)[0])
    fj = jax.jit(lambda v: f(unravel(v)))
    h = 1e-5
    fd = np.array([(fj(flat.at[i].add(h)) - fj(flat.at[i].add(-h))) / (2 * h) for i in range(flat.size)])
    assert np.abs(gflat).max() > 0
    np.testing.assert_allclose(gflat, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())

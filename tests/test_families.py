"""Controller families behind one interface (scvjax.control_law): LQR (JAX Riccati), cascade PID."""
import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scvjax
from scvjax import control_law, lqr, pid, riccati
from scvjax.scenario import ADMISSIBLE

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
    from scvjax.trim import trim
    u0 = trim(scvjax.PlantParams()).u
    p = _HoldParams(u=jnp.asarray(u0), model=scvjax.PlantParams())
    sim = scvjax.SimConfig(horizon=0.05)
    out = scvjax.rollout(scvjax.PlantParams(), p, jnp.zeros(4), config=_HoldConfig(),
                         reference=scvjax.reference.dive(20.0, 3.0), sim=sim)
    # held at trim, level flight stays level: the state does not move
    np.testing.assert_allclose(np.asarray(out.x), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(out.trajectory.controller)[-1], 0.049, rtol=1e-9)
    batch = scvjax.rollout_batch(scvjax.PlantParams(cx0=jnp.array([0.8, 0.82])), p, jnp.zeros(4), config=_HoldConfig(),
                                 reference=scvjax.reference.dive(20.0, 3.0), sim=sim)
    assert batch.x.shape == (2, 51, 4)


@pytest.mark.parametrize("name", ["lqr", "pid"])
def test_gains_file_and_parameterisation_round_trip(name, tmp_path):
    from scvjax.gains_io import load_gains, save_gains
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
    from scvjax.gains_io import load_gains
    pre = load_gains("docs/figures/admissible/gains.json")
    assert isinstance(pre.config, scvjax.ControllerConfig)

"""Admissible flight: trim, consistent references, actuators, the saturation surrogate, scenarios."""
import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scvjax
from scvjax.model import actuator as act
from scvjax.model.plant import PlantParams, cavity_geometry, plant_matrices
from scvjax.model.reference import depth_sine, dive, feedforward, reference_at, validate_reference
from scvjax.study.scenario import ADMISSIBLE, PAPER, Scenario, get_scenario, with_limits
from scvjax.model.trim import residual, trim


@pytest.mark.parametrize("w", [0.0, 1.0, 2.5])  # 2.5 m/s is inside the planing range (threshold 1.64)
def test_trim_residual_below_1e_10_on_a_grid_of_cx0(w):
    cx0 = jnp.linspace(0.82 * 0.5, 0.82 * 1.5, 21)
    p = PlantParams(cx0=cx0)
    tr = trim(p, w=w)
    r = np.asarray(residual(p, tr.x, tr.u))
    assert r.shape == (4, 21)
    assert np.max(np.abs(r)) < 1e-10
    np.testing.assert_allclose(np.asarray(tr.x[1]), w / 75.0)  # level flight: dz/dt = w - V theta = 0
    if w > float(cavity_geometry(PlantParams()).w_threshold):
        assert np.all(np.abs(np.asarray(scvjax.planing_force(tr.x[2], p))) > 0)  # trimmed with its planing force


def test_nominal_level_trim_values():
    tr = trim()
    np.testing.assert_allclose(np.asarray(tr.u), [0.13243529, -0.01558062], atol=1e-8)
    tr2 = trim(dz_dt=5.0)  # constant descent at zero angle of attack: theta = -5/V
    m = plant_matrices(PlantParams())
    dz = float(m.A[0, 1] * tr2.x[1] + tr2.x[2])
    assert abs(dz - 5.0) < 1e-12


@pytest.mark.parametrize("ref", [dive(20.0, 3.0), dive(-5.0, 1.5, t_start=0.5, z0=10.0), depth_sine(20.0, 2.0, 1.0)],
                         ids=["dive", "climb", "sine"])
def test_consistent_references_satisfy_kinematics_and_state_equation(ref):
    validate_reference(ref)
    V = 75.0
    for t in np.linspace(0.0, 5.0, 41):
        p = reference_at(jnp.asarray(t), ref)
        x, xd = np.asarray(p.x_d), np.asarray(p.xd_dot)
        assert abs(xd[0] - (x[2] - V * x[1])) < 1e-12       # dz/dt = w - V theta
        assert abs(xd[1] - x[3]) < 1e-12                     # dtheta/dt = q
        assert x[2] == 0.0                                   # zero angle of attack
        pred = np.asarray(ref.A_d) @ x + np.asarray(ref.B_d) @ np.asarray(p.u_d)
        np.testing.assert_allclose(pred, xd, atol=1e-10)     # its own state equation
        # xd_dot is the time derivative of x_d (central differences)
        h = 1e-5
        fd = (np.asarray(reference_at(jnp.asarray(t + h), ref).x_d) - np.asarray(reference_at(jnp.asarray(t - h), ref).x_d)) / (2 * h)
        if not any(abs(t - e) < 2 * h for e in (ref.t_start, ref.t_start + ref.duration)):
            np.testing.assert_allclose(xd, fd, atol=1e-6)
        # the feedforward makes the nominal plant follow the path: rows 2-3 of eq. (13) hold
        u = np.asarray(feedforward(jnp.asarray(t), ref))
        xdot = np.asarray(scvjax.dynamics(0.0, jnp.asarray(x), jnp.asarray(u)))
        np.testing.assert_allclose(xdot, xd, atol=1e-10)


def test_inconsistent_reference_is_refused_naming_it():
    bad = dive()._replace(V=50.0)  # theta_d = -(dz_d/dt)/50 against the kinematics of A_d (V = 75)
    with pytest.raises(ValueError, match=r"reference: x_d\(t\) must satisfy its state equation"):
        validate_reference(bad)


def test_reference_check_in_float32_accepts_the_dive_and_still_refuses_an_inconsistent_one():
    # JAX without x64 (``python -m experiments.robustness --float32``) evaluates the check in float32,
    # whose rounding (~5e-7 on the dive) a float64 bound refused: the documented float32 sweep failed
    with jax.enable_x64(False):
        validate_reference(dive())
        with pytest.raises(ValueError, match=r"reference: x_d\(t\) must satisfy its state equation"):
            validate_reference(dive()._replace(V=50.0))


A = act.actuator(u_max=0.35, rate_max=10.0, tau=0.02)


@pytest.mark.parametrize("d0,c,case", [(0.0, 0.1, "lag"), (0.0, 0.3, "ramp+lag"), (0.1, -0.3, "ramp+lag")])
def test_servo_gives_the_exact_response(d0, c, case):
    R, tau = 10.0, 0.02
    h = jnp.linspace(0.0, 0.1, 201)
    d0v, cv = jnp.full(2, d0), jnp.full(2, c)
    got = np.asarray(jax.vmap(lambda hh: act.position(d0v, cv, hh, A))(h))[:, 0]
    a, s = abs(c - d0), np.sign(c - d0)
    hn = np.asarray(h)
    if case == "lag":
        assert a <= R * tau
        exact = c - (c - d0) * np.exp(-hn / tau)
    else:
        t1 = (a - R * tau) / R
        exact = np.where(hn <= t1, d0 + s * R * hn, c - s * R * tau * np.exp(-(hn - t1) / tau))
    np.testing.assert_allclose(got, exact, atol=1e-14)
    # the rate never exceeds R; the peak rate is at the start
    rates = np.abs(np.diff(got)) / float(h[1] - h[0])
    assert rates.max() <= R * (1 + 1e-9)
    assert abs(float(act.start_rate(d0v, cv, A, 1e-3)[0]) - min(R, a / tau)) < 1e-12


def test_pure_rate_limit_and_no_servo():
    ramp = act.actuator(u_max=1.0, rate_max=2.0, tau=0.0)
    d = np.asarray(jax.vmap(lambda hh: act.position(jnp.zeros(2), jnp.full(2, 0.5), hh, ramp))(jnp.asarray([0.0, 0.1, 0.25, 0.5])))
    np.testing.assert_allclose(d[:, 0], [0.0, 0.2, 0.5, 0.5], atol=1e-15)
    ideal = act.actuator()
    assert float(act.position(jnp.zeros(2), jnp.full(2, 3.0), 0.0005, ideal)[0]) == 3.0


def test_rollout_applies_the_servo_to_the_saturated_command():
    """In a closed loop, the recorded positions follow delta_{k+1} = position(delta_k, clip(u_cmd_k), dt)."""
    sc = ADMISSIBLE
    pre = scvjax.get_preset("recommended_no_rbf")
    x0, u0 = sc.initial_state(PlantParams())
    out = scvjax.rollout(PlantParams(), pre.params, x0, reference=sc.reference(), actuator=sc.actuator(u0),
                         config=pre.config, sim=sc.sim(horizon=0.3))
    u, cmd = np.asarray(out.u), np.asarray(out.u_cmd)
    np.testing.assert_allclose(u[0], np.asarray(u0), atol=1e-15)     # starts at trim
    a = sc.actuator(u0)
    c = np.clip(cmd, -0.35, 0.35)
    nxt = np.asarray(jax.vmap(lambda d, cc: act.position(d, cc, 1e-3, a))(jnp.asarray(u[:-1]), jnp.asarray(c[:-1])))
    np.testing.assert_allclose(u[1:], nxt, atol=1e-13)
    assert np.all(np.abs(u) <= 0.35 + 1e-12)
    assert np.all(np.asarray(out.metrics.rate_max_abs) <= 10.0 + 1e-9)


def test_softclip_tends_to_the_clip_and_its_gradient_matches_finite_differences():
    u = jnp.linspace(-1.0, 1.0, 401)
    errs = [float(jnp.max(jnp.abs(act.softclip(u, 0.35, w) - jnp.clip(u, -0.35, 0.35)))) for w in (0.1, 0.01, 0.001)]
    assert errs[0] > errs[1] > errs[2] and errs[2] <= 0.001 * math.log(2) + 1e-12
    g = jax.grad(lambda x: act.softclip(x, 0.35, 0.02))
    for x in (-0.5, -0.34, 0.0, 0.3, 0.36, 0.8):
        fd = (act.softclip(x + 1e-6, 0.35, 0.02) - act.softclip(x - 1e-6, 0.35, 0.02)) / 2e-6
        assert abs(float(g(x)) - float(fd)) < 1e-7
        assert float(g(x)) > 0  # the surrogate has a gradient everywhere, the clip does not
    assert float(act.softclip(5.0, jnp.inf, 0.02)) == 5.0


def test_scenario_json_round_trips_and_validation_names_the_field(tmp_path):
    for s in (PAPER, ADMISSIBLE, with_limits(ADMISSIBLE, u_max=1.0, rate_max=30.0, duration=2.0)):
        d = s.to_dict()
        json.dumps(d, allow_nan=False)
        assert Scenario.from_dict(d) == s
        p = tmp_path / f"{s.name}.json"
        s.save(p)
        assert get_scenario(str(p)) == s
    with pytest.raises(ValueError, match=r"scenario.colour: unknown field"):
        Scenario.from_dict(dict(ADMISSIBLE.to_dict(), colour=1))
    with pytest.raises(ValueError, match=r"Scenario.u_max\[1\]: must be > 0"):
        Scenario.from_dict(dict(ADMISSIBLE.to_dict(), u_max=[0.3, -1.0]))
    short = dataclasses.replace(ADMISSIBLE, horizon=2.0)  # ends inside the dive: RMS window empty, flagged
    assert short.window_empty and any("undefined" in w for w in short.feasibility().warnings())
    with pytest.raises(ValueError, match=r"Scenario.manoeuvre: unknown option"):
        Scenario(manoeuvre="loop")
    with pytest.raises(ValueError, match=r"expected a JSON object"):
        Scenario.from_dict([1, 2])
    with pytest.raises(ValueError, match=r"unknown scenario"):
        get_scenario("nope")


def test_scenario_feasibility_flags_what_the_manoeuvre_needs():
    f = ADMISSIBLE.feasibility()
    assert f.within_amplitude and f.within_rate and not f.needs_planing and not f.needs_angle_of_attack
    assert abs(f.u_ff_peak[0] - 0.3027) < 1e-3   # the 0.30 rad for a 3 s dive
    f2 = with_limits(ADMISSIBLE, duration=2.0).feasibility()
    assert not f2.within_amplitude and abs(f2.u_ff_peak[0] - 0.516) < 2e-3
    assert any("amplitude limit" in w for w in f2.warnings())
    fp = PAPER.feasibility()
    assert fp.needs_angle_of_attack and fp.needs_planing  # the paper's reference flies on angle of attack


def test_scenario_samples_start_at_each_plants_trim():
    s = ADMISSIBLE.samples(jax.random.PRNGKey(0), 5)
    assert s.x0.shape == (5, 4) and s.actuator.u0.shape == (5, 2)
    for i in range(5):
        tr = trim(PlantParams(cx0=float(s.plant.cx0[i])))
        np.testing.assert_allclose(np.asarray(s.actuator.u0[i]), np.asarray(tr.u), atol=1e-14)
    g = ADMISSIBLE.grid([-0.1, 0.0, 0.1], [0.0, 0.1])
    assert g.x0.shape == (6, 4) and g.actuator.u0.shape == (6, 2)


def test_scenario_samples_are_one_compiled_draw_equal_to_the_eager_one_and_compose_with_jit():
    from scvjax.model.reference import PAPER_X0
    from scvjax.study.uncertainty import sample_scenarios
    for sc in (ADMISSIBLE, PAPER):
        key = jax.random.PRNGKey(5)
        got = sc.samples(key, 3)
        want = sc.start(sample_scenarios(key, 3, sc.uncertainty, x0=PAPER_X0 if sc.x0 == "trim" else sc.x0))
        for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=1e-15)
        inside = jax.jit(lambda k: sc.samples(k, 3).x0)(key)  # under a user's jit, traced key
        np.testing.assert_allclose(np.asarray(inside), np.asarray(got.x0), rtol=1e-13, atol=1e-15)
    with pytest.raises(ValueError, match="n: must be an int >= 1"):
        ADMISSIBLE.samples(jax.random.PRNGKey(0), 0)
    with pytest.raises(ValueError, match="spec: expected UncertaintySpec"):
        ADMISSIBLE.samples(jax.random.PRNGKey(0), 2, spec={"cx0_rel": (0, 0)})


def test_paper_scenario_is_the_papers_setting():
    ref = PAPER.reference()
    np.testing.assert_array_equal(np.asarray(ref.A_d), np.asarray(scvjax.paper_reference().A_d))
    assert ref.U_d is None and PAPER.actuator() is None
    assert PAPER.x0 == tuple(scvjax.PAPER_X0) and PAPER.sim().metric_config.settle_time == 2.0 and PAPER.horizon == 10.0


def test_validity_and_planing_metrics():
    pre = scvjax.get_preset("recommended")
    out = scvjax.rollout(PlantParams(), pre.params, config=pre.config, sim=scvjax.SimConfig(horizon=0.5))
    assert not bool(out.diverged)
    x = np.asarray(out.x[:-1])
    m = out.metrics
    np.testing.assert_allclose(float(m.theta_max_abs), np.abs(x[:, 1]).max(), rtol=1e-12)
    np.testing.assert_allclose(float(m.w_over_V_max), np.abs(x[:, 2]).max() / 75.0, rtol=1e-12)
    thr = float(cavity_geometry(PlantParams()).w_threshold)
    np.testing.assert_allclose(float(m.planing_time), np.mean(np.abs(x[:, 2]) > thr), rtol=1e-12)
    assert bool(m.in_validity) == (np.abs(x[:, 1]).max() <= 0.35 and np.abs(x[:, 2]).max() / 75 <= 0.15)

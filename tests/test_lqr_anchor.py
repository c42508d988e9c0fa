"""The NumPy/SciPy LQR anchor (experiments.lqr_anchor): feedforward, exact actuator, LQR, loop."""
import json

import numpy as np
import pytest
import scipy.integrate

from experiments import lqr_anchor as la


# --------------------------------------------------------------------------- feedforward


def test_feedforward_is_level_trim_where_the_dive_is_at_rest():
    man = la.dive(height=20.0, duration=3.0, t_start=1.0)
    t = np.array([0.0, 0.5, 4.0, 5.0, 10.0])  # before and after the dive: z_d'' = q_d = dq_d/dt = 0
    z, z1, z2, z3, z4 = man.z_derivatives(t)
    assert np.all(z1 == 0) and np.all(z2 == 0) and np.all(z3 == 0) and np.all(z4 == 0)
    x_d, _, _ = la.reference(t, man)
    assert np.all(x_d[:, 3] == 0.0)
    u_ff, v_ff = la.feedforward(t, man)
    np.testing.assert_allclose(u_ff[:, 0], 0.132, atol=1e-3)
    np.testing.assert_allclose(u_ff[:, 1], -0.0156, atol=1e-3)
    np.testing.assert_array_equal(v_ff, 0.0)
    np.testing.assert_allclose(z[2:], 20.0)


def test_feedforward_satisfies_rows_2_3_of_eq13_and_its_rate_is_its_derivative():
    man = la.dive()
    t = np.linspace(0.05, 2.95, 59)
    A, B, Cg, _ = la._nominal_matrices()
    x_d, dq, _ = la.reference(t, man)
    u_ff, v_ff = la.feedforward(t, man)
    xdot = x_d @ A.T + u_ff @ B.T + Cg
    np.testing.assert_allclose(xdot[:, 2], 0.0, atol=1e-10)  # dw_d/dt = 0
    np.testing.assert_allclose(xdot[:, 3], dq, atol=1e-10)
    # kinematics: dz_d/dt = w_d - V theta_d, dtheta_d/dt = q_d
    z, z1, z2, _, _ = man.z_derivatives(t)
    np.testing.assert_allclose(xdot[:, 0], z1, atol=1e-12)
    np.testing.assert_allclose(xdot[:, 1], -z2 / 75.0, atol=1e-12)
    h = 1e-6
    fd = (la.feedforward(t + h, man)[0] - la.feedforward(t - h, man)[0]) / (2 * h)
    np.testing.assert_allclose(v_ff, fd, atol=1e-6)


# --------------------------------------------------------------------------- actuator

H = np.linspace(0.0, 0.1, 201)


def test_actuator_lag_only():
    # a = 0.1 <= R tau = 0.2: exponential from the start
    got = la.actuator_position(0.0, 0.1, H, 10.0, 0.02)
    np.testing.assert_allclose(got, 0.1 * (1.0 - np.exp(-H / 0.02)), rtol=0, atol=1e-12)
    got = la.actuator_position(0.3, 0.25, H, 10.0, 0.02)
    np.testing.assert_allclose(got, 0.25 + 0.05 * np.exp(-H / 0.02), rtol=0, atol=1e-12)


def test_actuator_ramp_only():
    got = la.actuator_position(0.0, 0.5, H, 10.0, 0.0)
    np.testing.assert_allclose(got, np.minimum(10.0 * H, 0.5), rtol=0, atol=1e-12)
    got = la.actuator_position(0.2, -0.3, H, 8.0, 0.0)
    np.testing.assert_allclose(got, np.maximum(0.2 - 8.0 * H, -0.3), rtol=0, atol=1e-12)
    assert la.actuator_position(0.1, 0.1, 0.01, 10.0, 0.0) == 0.1


def test_actuator_ramp_then_lag():
    # a = 0.5 > R tau = 0.2: ramp at 10 rad/s until t1 = (0.5 - 0.2)/10 = 0.03 s, then the lag
    t1 = 0.03
    want = np.where(H <= t1, 10.0 * H, 0.5 - 0.2 * np.exp(-(H - t1) / 0.02))
    got = la.actuator_position(0.0, 0.5, H, 10.0, 0.02)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    want = np.where(H <= t1, 0.1 - 10.0 * H, -0.4 + 0.2 * np.exp(-(H - t1) / 0.02))
    got = la.actuator_position(0.1, -0.4, H, 10.0, 0.02)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("d0,c,R,tau", [(0.0, 0.5, 10.0, 0.02), (0.1, 0.05, 10.0, 0.02), (-0.2, 0.3, 4.0, 0.05)])
def test_actuator_is_the_rate_limited_lag_ode_and_a_semigroup(d0, c, R, tau):
    sol = scipy.integrate.solve_ivp(lambda t, y: np.clip((c - y) / tau, -R, R), (0.0, 0.2), [d0], t_eval=H,
                                    rtol=1e-11, atol=1e-13, method="DOP853")
    np.testing.assert_allclose(la.actuator_position(d0, c, H, R, tau), sol.y[0], atol=1e-8)
    mid = la.actuator_position(d0, c, 0.013, R, tau)
    np.testing.assert_allclose(la.actuator_position(mid, c, H, R, tau),
                               la.actuator_position(d0, c, H + 0.013, R, tau), atol=1e-12)
    # the peak rate of an interval is at its start
    np.testing.assert_allclose(la.actuator_peak_rate(d0, c, R, tau), min(abs(c - d0) / tau, R))


# --------------------------------------------------------------------------- LQR


def test_lqr_gain_solves_the_riccati_equation_and_stabilises():
    K, Aa, Ba, P = la.lqr_design()
    assert K.shape == (2, 7)
    Q = np.diag(la.Q_DIAG)
    res = Aa.T @ P + P @ Aa - P @ Ba @ Ba.T @ P + Q
    assert np.max(np.abs(res)) < 1e-8 * np.max(np.abs(P))
    np.testing.assert_allclose(K, Ba.T @ P)
    assert np.max(np.linalg.eigvals(Aa - Ba @ K).real) < 0
    np.testing.assert_array_equal(la.lqr_gain(), K)


def test_rate_gain_below_a_quarter_destabilises():
    """What the lag does to the 'increment' command: its rate loop acts with (1 - exp(-dt/tau)) K."""
    K, Aa, Ba, _ = la.lqr_design()
    g = 1.0 - np.exp(-1e-3 / 0.02)
    assert np.max(np.linalg.eigvals(Aa - g * Ba @ K).real) > 0
    assert np.max(np.linalg.eigvals(Aa - 0.3 * Ba @ K).real) < 0


# --------------------------------------------------------------------------- closed loop


def test_nominal_closed_loop_is_stable_on_the_dive():
    r = la.simulate_lqr(np.array([0.82]), np.array([0.0]), tau=0.0, horizon=4.0)
    assert not r.diverged[0] and r.diverged_step[0] == -1
    assert np.isfinite(r.rms_z_settled[0]) and r.rms_z_settled[0] < 0.05
    assert r.max_abs_z_err[0] < 0.1  # 20 m dive tracked within 10 cm
    assert np.all(r.max_abs_u <= 0.35 + 1e-15) and np.all(r.max_abs_rate <= 10.0 + 1e-12)
    np.testing.assert_allclose(r.u_trim[0], [0.132, -0.0156], atol=1e-3)
    assert r.u_ff_peak.shape == (2,) and r.planing_fraction_time[0] == 0.0


def test_integrated_command_with_lag_is_stable():
    r = la.simulate_lqr(np.array([0.82]), np.array([0.0]), tau=0.02, horizon=4.0, command="integrated")
    assert not r.diverged[0] and r.rms_z_settled[0] < 0.1


def test_increment_command_with_lag_diverges_and_is_frozen():
    r = la.simulate_lqr(np.array([0.82, 0.82]), np.array([0.0, 0.1]), tau=0.02, horizon=2.0)
    assert np.all(r.diverged) and np.all(r.diverged_step > 0)
    assert np.all(np.isnan(r.rms_z_settled)) and np.all(np.isfinite(r.ise_z))
    assert np.all(r.planing_fraction_time > 0)  # it reaches the cavity wall on the way out
    assert r.diverged_step[0] != r.diverged_step[1]  # and the extra planing force acts


def test_batch_equals_single_samples():
    cx0 = np.array([0.75, 0.82, 0.9])
    pf = np.array([0.05, 0.0, 0.1])
    kw = dict(tau=0.0, horizon=0.8, settle_time=0.3)
    rb = la.simulate_lqr(cx0, pf, **kw)
    for i in range(3):
        ri = la.simulate_lqr(cx0[i:i + 1], pf[i:i + 1], **kw)
        for f in ("rms_z_settled", "ise_z", "max_abs_u", "max_abs_rate", "theta_max_abs", "u_trim"):
            np.testing.assert_allclose(getattr(rb, f)[i], getattr(ri, f)[0], rtol=1e-12, atol=1e-15)


def test_cli_writes_json(tmp_path, capsys):
    rc = la.main(["--samples", "2", "--seed", "1", "--horizon", "0.6", "--duration", "0.5", "--height", "0.2",
                  "--tau", "0", "--out", str(tmp_path)])
    assert rc == 0
    assert "stable: 2/2" in capsys.readouterr().out
    s = json.loads((tmp_path / "lqr_anchor.json").read_text())
    assert set(s) >= {"settings", "K", "samples", "results", "summary"}
    assert len(s["samples"]["cx0"]) == 2 and np.array(s["K"]).shape == (2, 7)
    assert s["summary"]["stable"] == 2 and len(s["results"]["rms_z_settled"]) == 2


def test_every_flag_documents_its_default():
    ap = la.build_parser()
    flags = [a for a in ap._actions if a.option_strings and a.dest != "help"]
    assert {"samples", "seed", "duration", "out"} <= {a.dest for a in flags}
    for a in flags:
        assert a.help and "(default: %(default)s)" in a.help, a.option_strings


def test_samples_follow_the_uncertainty_set():
    cx0, pf = la.draw_samples(1000, 3)
    assert np.all(np.abs(cx0 / 0.82 - 1.0) <= 0.1) and np.all((pf >= 0) & (pf <= 0.1))
    np.testing.assert_array_equal(la.draw_samples(5, 3)[0], la.draw_samples(5, 3)[0])


def test_the_command_line_defaults_to_the_variant_that_flies():
    # the 'increment' variant (as specified) diverges with the default dt and tau (see above)
    assert la.build_parser().parse_args([]).command == "integrated"

"""The robust adaptive laws (leakage, dead zone, projection, freeze on saturation): one control
step against a hand computation in NumPy, gradients against central differences, the
invariants each law promises, the all-off path bit for bit, validation and gains files.

Float64 (tests/conftest.py). Single control steps, and one rollout of 0.05 s.
"""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scvjax
from scvjax.control import smc as ctl
from scvjax.control import rbf
from scvjax.control.gains_io import gains_from_dict, gains_to_dict, load_gains, save_gains
from scvjax.control.presets import ADAPTIVE_LAWS, with_adaptive_law

REF = scvjax.paper_reference()
DT = 1e-3
BASE_CONFIG = scvjax.SMCConfig(integral=False, switching="sat")   # no feedforward: a short hand computation
LAWS = {  # law -> config options, parameter values used by the hand computations
    "sigma": (dict(leakage="sigma"), dict(leak=0.7)),
    "e": (dict(leakage="e"), dict(leak=0.3)),
    "dead_zone": (dict(dead_zone=True), dict(dead_zone_width=0.1)),  # ||s|| = 0.175 at _inputs
    "projection": (dict(projection=True), dict(w_max=0.55, m_radius=0.02)),
    "freeze": (dict(freeze_on_saturation=True), dict(adapt_limit=jnp.asarray([40.0, 40.0]))),
}


def _params(**kw):
    p = scvjax.get_preset("recommended").params
    kw = {**dict(Gamma=jnp.asarray([[2e-3, 5e-4], [5e-4, 1e-3]]), xi=jnp.asarray(0.8), eta=jnp.asarray(0.3),
                 alpha=jnp.asarray(0.2), w0=jnp.linspace(0.1, 0.5, 9)), **kw}
    return p._replace(**kw)


def _inputs():
    """A state away from its prior (so that leakage and projection act) and a sample with ||s|| = 0.175."""
    p = _params()
    rng = np.random.default_rng(0)
    st = ctl.init(p, BASE_CONFIG, REF.A_d, REF.B_d)
    st = st._replace(M1T=st.M1T + 0.01 * jnp.asarray(rng.standard_normal((2, 4))),
                     M2=st.M2 + 0.01 * jnp.asarray(rng.standard_normal((2, 2))),
                     rbf=st.rbf._replace(weights=st.rbf.weights + 0.05, centres=st.rbf.centres + 0.1,
                                         widths=st.rbf.widths * 1.1,
                                         centres_step=jnp.full((4, 9), 1e-3), widths_step=jnp.full(9, -1e-3)))
    x = jnp.asarray([20.3, 0.01, 1.5, 0.05])
    x_d = jnp.asarray([20.1, 0.0, 1.7, 0.0])
    u_d = jnp.asarray([20.0, 0.0])
    return st, x, x_d, u_d


def _config(law):
    return dataclasses.replace(BASE_CONFIG, **LAWS[law][0])


def _step(config, p, st, x, x_d, u_d):
    consts = ctl.constants(p, config, REF.A_d, REF.B_d)
    return ctl.step(st, None, x, x_d, u_d, p, config, consts, DT)


def _np(a):
    return np.asarray(a, dtype=np.float64)


def hand_step(config, p, st, x, x_d, u_d):
    """The controller's sample in NumPy: eqs. 19 (no integral), 23 ('sat'), 28-30, 35, 37, and the
    robust laws as written in docs/model.md. Returns (u_raw, M1T, M2, weights, centres, widths)."""
    m = scvjax.plant_matrices(p.model)
    A, B, A_d, B_d = _np(m.A), _np(m.B), _np(REF.A_d), _np(REF.B_d)
    G, Gamma = _np(p.G), _np(p.Gamma)
    x, x_d, u_d = _np(x), _np(x_d), _np(u_d)
    M1T, M2 = _np(st.M1T), _np(st.M2)
    w, c, sg = _np(st.rbf.weights), _np(st.rbf.centres), _np(st.rbf.widths)
    c_step, sg_step = _np(st.rbf.centres_step), _np(st.rbf.widths_step)
    GB_inv = np.linalg.inv(G @ B)
    M10, M20 = GB_inv @ G @ (A_d - A), GB_inv @ G @ B_d
    s = G @ (x - x_d)
    v = x * _np(p.input_scale)
    diff = v[:, None] - c
    phi = np.exp(-np.sum(diff ** 2, axis=0) / (2 * sg ** 2))
    gamma = w @ phi
    psi = np.clip(s / float(p.boundary_layer), -1, 1)
    direction = psi / np.sqrt(max(1.0, psi @ psi))
    u_raw = M1T @ x + M2 @ u_d - GB_inv @ (np.linalg.norm(G, 2) * gamma * direction)
    if config.freeze_on_saturation and np.any(np.abs(u_raw) > _np(p.adapt_limit)):
        return u_raw, M1T, M2, w, c, sg
    sn = np.linalg.norm(s)
    if config.dead_zone:
        d0 = float(p.dead_zone_width)
        s = s * max(0.0, 1.0 - d0 / sn)
        sn = max(sn - d0, 0.0)
    k = {"none": 0.0, "sigma": float(p.leak), "e": float(p.leak) * sn}[config.leakage]
    g = Gamma @ (G @ B_d).T @ s
    M1T_n = M1T - DT * np.outer(g, x) - DT * k * (M1T - M10)
    M2_n = M2 - DT * np.outer(g, u_d) - DT * k * (M2 - M20)
    w_n = w + DT * float(p.xi) * sn * phi - DT * k * (w - _np(p.w0))
    gg = float(p.eta) * DT * sn * w * phi / sg ** 2
    c_n = c + gg * diff + float(p.alpha) * c_step - DT * k * (c - _np(p.centres))
    sg_n = sg + gg * np.sum(diff ** 2, axis=0) / sg + float(p.alpha) * sg_step - DT * k * (sg - _np(p.widths))
    if config.projection:
        w_n = np.clip(w_n, 0.0, float(p.w_max))
        dev = np.concatenate([M1T_n - M10, M2_n - M20], axis=1)
        n = np.linalg.norm(dev)
        if n > float(p.m_radius):
            dev = dev * float(p.m_radius) / n
        M1T_n, M2_n = M10 + dev[:, :4], M20 + dev[:, 4:]
    return u_raw, M1T_n, M2_n, w_n, c_n, sg_n


@pytest.mark.parametrize("law", list(LAWS))
def test_one_step_matches_a_hand_computation(law):
    cfg = _config(law)
    p = _params(**LAWS[law][1])
    st, x, x_d, u_d = _inputs()
    new, out = _step(cfg, p, st, x, x_d, u_d)
    u_raw, M1T, M2, w, c, sg = hand_step(cfg, p, st, x, x_d, u_d)
    np.testing.assert_allclose(_np(out.u_raw), u_raw, rtol=1e-12, atol=1e-12)
    for got, want in ((new.M1T, M1T), (new.M2, M2), (new.rbf.weights, w), (new.rbf.centres, c),
                      (new.rbf.widths, sg)):
        np.testing.assert_allclose(_np(got), want, rtol=1e-12, atol=1e-14)
    # the law changed something against the paper's laws (the comparison is not vacuous)
    ref, _ = _step(BASE_CONFIG, p, st, x, x_d, u_d)
    if law != "freeze":  # not saturated at this sample: the freeze law adapts as the paper's
        assert any(not np.allclose(_np(a), _np(b), rtol=1e-13, atol=0) for a, b in
                   zip(jax.tree_util.tree_leaves((new.M1T, new.M2, new.rbf)), jax.tree_util.tree_leaves((ref.M1T, ref.M2, ref.rbf))))


def test_dead_zone_reduces_to_the_paper_outside_and_stops_inside():
    st, x, x_d, u_d = _inputs()
    cfg = _config("dead_zone")
    s_norm = float(jnp.linalg.norm(_step(BASE_CONFIG, _params(), st, x, x_d, u_d)[1].s))
    off, _ = _step(BASE_CONFIG, _params(), st, x, x_d, u_d)
    zero, _ = _step(cfg, _params(dead_zone_width=jnp.asarray(0.0)), st, x, x_d, u_d)
    for a, b in zip(jax.tree_util.tree_leaves(zero), jax.tree_util.tree_leaves(off)):
        np.testing.assert_allclose(_np(a), _np(b), rtol=1e-15, atol=1e-15)
    inside, _ = _step(cfg, _params(dead_zone_width=jnp.asarray(1.01 * s_norm)), st, x, x_d, u_d)
    np.testing.assert_array_equal(_np(inside.M1T), _np(st.M1T))
    np.testing.assert_array_equal(_np(inside.rbf.weights), _np(st.rbf.weights))
    s, sn = ctl.dead_zone(jnp.asarray([3.0, 4.0]), jnp.asarray(5.0), jnp.asarray(2.0))
    np.testing.assert_allclose(_np(s), [1.8, 2.4], rtol=1e-15)
    assert float(sn) == 3.0


def _scalar_of_step(cfg, field, st, x, x_d, u_d):
    """A scalar of one step's new adaptive state, as a function of the parameter ``field``."""
    rng = np.random.default_rng(1)
    proj = [jnp.asarray(rng.standard_normal(np.shape(leaf))) for leaf in jax.tree_util.tree_leaves((st.M1T, st.M2, st.rbf))]

    def f(val):
        new, _ = _step(cfg, _params(**{field: val}), st, x, x_d, u_d)
        leaves = jax.tree_util.tree_leaves((new.M1T, new.M2, new.rbf))
        return sum(jnp.sum(a * b) for a, b in zip(leaves, proj))
    return jax.jit(f)


@pytest.mark.parametrize("law,field,val", [("sigma", "leak", 0.7), ("e", "leak", 0.3),
                                           ("dead_zone", "dead_zone_width", 0.1)])
def test_gradient_of_one_step_matches_central_differences(law, field, val):
    st, x, x_d, u_d = _inputs()
    f = _scalar_of_step(_config(law), field, st, x, x_d, u_d)
    g = float(jax.grad(f)(jnp.asarray(val)))
    # one step is affine in leak and in d0 (outside the band): a wide step has no truncation error
    h = 1e-3
    fd = (float(f(jnp.asarray(val + h))) - float(f(jnp.asarray(val - h)))) / (2 * h)
    assert abs(g) > 1e-9
    assert abs(g - fd) <= 1e-7 * abs(fd), (g, fd)


def test_dead_zone_gradient_is_finite_at_s_zero():
    st, x, _, u_d = _inputs()
    cfg = dataclasses.replace(_config("dead_zone"), leakage="e")
    p0 = _params(dead_zone_width=jnp.asarray(0.0), leak=jnp.asarray(0.3))

    def f(x, d0):  # x_d = x: e = 0 and s = 0 (no integral term)
        new, _ = _step(cfg, p0._replace(dead_zone_width=d0), st, x, jax.lax.stop_gradient(x), u_d)
        return jnp.sum(new.M1T) + jnp.sum(new.rbf.weights) + jnp.sum(new.rbf.centres)
    for d0 in (0.0, 0.4):
        gx, gd = jax.grad(f, argnums=(0, 1))(x, jnp.asarray(d0))
        assert np.all(np.isfinite(_np(gx))) and np.isfinite(float(gd))


def test_gradient_of_a_short_rollout_wrt_leak_and_dead_zone_width():
    cfg = dataclasses.replace(scvjax.SMCConfig(integral=False, feedforward=True, switching="tanh"),
                              leakage="sigma", dead_zone=True)
    base = _params()._replace(Gamma=1e-6 * jnp.eye(2), xi=jnp.asarray(0.3))
    sim = scvjax.SimConfig(horizon=0.05, record=False)
    plant = scvjax.PlantParams(cx0=0.9)

    def f(theta):
        p = base._replace(leak=theta[0], dead_zone_width=theta[1])
        m = scvjax.rollout(plant, p, config=cfg, sim=sim, disturbance=scvjax.planing_disturbance(0.1)).metrics
        return m.ise_z + 10.0 * m.ise_theta + 1e-2 * jnp.sum(m.u_sq_int)
    theta = jnp.asarray([2.0, 5.0])
    fj = jax.jit(f)
    g = _np(jax.jit(jax.grad(f))(theta))
    h = 1e-5
    for i in range(2):
        e = jnp.zeros(2).at[i].set(h)
        fd = (float(fj(theta + e)) - float(fj(theta - e))) / (2 * h)
        assert abs(g[i]) > 1e-12, i
        assert abs(g[i] - fd) <= 1e-5 * abs(fd), (i, g[i], fd)


def test_projection_keeps_weights_in_the_box_and_M_in_the_ball():
    cfg = _config("projection")
    st, x, x_d, u_d = _inputs()
    st = st._replace(rbf=st.rbf._replace(weights=st.rbf.weights.at[0].set(-0.3)))  # one below the box
    big = dict(Gamma=jnp.eye(2), xi=jnp.asarray(500.0))   # a step that leaves both sets
    p = _params(w_max=jnp.asarray(0.55), m_radius=jnp.asarray(0.02), **big)
    new, _ = _step(cfg, p, st, x, x_d, u_d)
    free, _ = _step(BASE_CONFIG, p, st, x, x_d, u_d)
    w, w_free = _np(new.rbf.weights), _np(free.rbf.weights)
    assert w.min() >= 0.0 and w.max() <= 0.55
    assert w_free.min() < 0.0 and w_free.max() > 0.55  # without projection the step leaves the box
    M10, M20 = ctl.nominal_M(p, REF.A_d, REF.B_d)
    dev = lambda a, b: float(np.sqrt(np.sum(_np(a - M10) ** 2) + np.sum(_np(b - M20) ** 2)))
    assert dev(free.M1T, free.M2) > 0.02
    assert dev(new.M1T, new.M2) <= 0.02 * (1 + 1e-12)
    np.testing.assert_allclose(dev(new.M1T, new.M2), 0.02, rtol=1e-12)  # onto the sphere, radially
    # inside both sets the projection changes nothing
    loose = p._replace(w_max=jnp.asarray(jnp.inf), m_radius=jnp.asarray(jnp.inf))
    st_pos = st._replace(rbf=st.rbf._replace(weights=jnp.abs(st.rbf.weights)))
    a, _ = _step(cfg, loose, st_pos, x, x_d, u_d)
    b, _ = _step(BASE_CONFIG, loose, st_pos, x, x_d, u_d)
    for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(_np(u), _np(v))


def test_freeze_holds_the_adaptive_state_when_saturated_and_adapts_when_not():
    cfg = _config("freeze")
    st, x, x_d, u_d = _inputs()
    _, out = _step(BASE_CONFIG, _params(), st, x, x_d, u_d)
    u_abs = np.abs(_np(out.u_raw))
    frozen, _ = _step(cfg, _params(adapt_limit=jnp.asarray([u_abs[0] * 2, u_abs[1] * 0.5])), st, x, x_d, u_d)
    for a, b in zip(jax.tree_util.tree_leaves((frozen.M1T, frozen.M2, frozen.rbf)),
                    jax.tree_util.tree_leaves((st.M1T, st.M2, st.rbf))):
        np.testing.assert_array_equal(_np(a), _np(b))
    np.testing.assert_allclose(_np(frozen.e_int), _np(st.e_int + DT * (x - x_d)), rtol=1e-15)  # not adaptation
    free, _ = _step(cfg, _params(adapt_limit=jnp.asarray(u_abs * 2)), st, x, x_d, u_d)
    paper, _ = _step(BASE_CONFIG, _params(), st, x, x_d, u_d)
    for a, b in zip(jax.tree_util.tree_leaves(free), jax.tree_util.tree_leaves(paper)):
        np.testing.assert_array_equal(_np(a), _np(b))
    assert not np.array_equal(_np(free.rbf.weights), _np(st.rbf.weights))


def _paper_laws(state, s, x, u_d, rin, phi, params, config, consts, dt):
    """The adaptive laws as they were before the robust options (a verbatim copy, for the test below)."""
    if config.adapt_M:
        g = ctl.la.mv(params.Gamma, ctl.la.mv(consts.adapt_T, s))
        M1T = state.M1T - dt * ctl.la.outer(g, x)
        M2 = state.M2 - dt * ctl.la.outer(g, u_d)
    else:
        M1T, M2 = state.M1T, state.M2
    s_sq = ctl.la.sumsq(s)
    s_norm = jnp.where(s_sq > 0, jnp.sqrt(jnp.where(s_sq > 0, s_sq, 1.0)), 0.0)
    w_new = state.rbf.weights + (dt * params.xi) * (s_norm * phi)
    r = state.rbf
    inv = 1.0 / r.widths
    inv2 = inv * inv
    diff = rin[:, None] - r.centres
    d2 = ctl.la.sumsq(diff)
    gg = (params.eta * dt) * (s_norm * r.weights * phi) * inv2
    c_new = r.centres + gg * diff + params.alpha * r.centres_step
    s_new = r.widths + (gg * d2) * inv + params.alpha * r.widths_step
    return M1T, M2, rbf.RBFState(w_new, c_new, s_new, c_new - r.centres, s_new - r.widths)


@pytest.mark.parametrize("name", ["paper", "recommended"])
def test_all_options_off_is_the_paper_step_bit_for_bit(name):
    pre = scvjax.get_preset(name)
    assert not pre.config.robust
    st, x, x_d, u_d = _inputs()
    p = pre.params
    st = st._replace(e_int=jnp.asarray([0.1, -0.02, 0.3, 0.01]))
    consts = ctl.constants(p, pre.config, REF.A_d, REF.B_d)
    assert consts.M1T0 is None and consts.M20 is None  # nothing extra computed

    def both(st, x):
        new, out = ctl.step(st, None, x, x_d, u_d, p, pre.config, consts, DT)
        rin = x * p.input_scale
        _, phi = rbf.output(st.rbf, rin)
        return (new.M1T, new.M2, new.rbf), _paper_laws(st, out.s, x, u_d, rin, phi, p, pre.config, consts, DT)
    for fn in (both, jax.jit(both)):
        got, want = fn(st, x)
        for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
            np.testing.assert_array_equal(_np(a), _np(b))
    # and the option objects: the new fields default off, the presets' new parameters neutral
    assert pre.params.leak == 0 and pre.params.dead_zone_width == 0
    assert np.all(np.isinf(_np(pre.params.w_max))) and np.all(np.isinf(_np(pre.params.adapt_limit)))


def test_fourteen_field_construction_gets_neutral_defaults_and_batches():
    p = scvjax.get_preset("recommended").params
    q = ctl.SMCParams(*p[:14])
    assert q.leak == 0.0 and q.dead_zone_width == 0.0 and q.w_max == np.inf and q.m_radius == np.inf
    np.testing.assert_array_equal(q.adapt_limit, [np.inf, np.inf])
    nat = scvjax.control.control_law.natural_ndims(scvjax.SMCConfig(), q)
    assert (nat.leak, nat.dead_zone_width, nat.w_max, nat.m_radius, nat.adapt_limit) == (0, 0, 0, 0, 1)
    from scvjax.sim import layout
    qb = q._replace(leak=jnp.asarray([0.0, 0.1]), adapt_limit=jnp.full((2, 2), 0.35))
    B = layout.batch_size_of(scvjax.PlantParams(), qb, jnp.zeros(4), REF, scvjax.planing_disturbance(0.0),
                             config=ctl.SMCConfig())
    assert B == 2


@pytest.mark.parametrize("kw,match", [
    (dict(leakage="ioannou"), r"SMCConfig.leakage: unknown option 'ioannou'"),
    (dict(dead_zone=1), r"SMCConfig.dead_zone: must be a bool"),
    (dict(projection="yes"), r"SMCConfig.projection: must be a bool"),
    (dict(freeze_on_saturation=None), r"SMCConfig.freeze_on_saturation: must be a bool"),
])
def test_bad_options_are_named(kw, match):
    with pytest.raises(ValueError, match=match):
        scvjax.SMCConfig(**kw)


@pytest.mark.parametrize("field,value,match", [
    ("leak", -0.1, r"controller.leak: must be finite and >= 0"),
    ("leak", np.inf, r"controller.leak: must be finite and >= 0"),
    ("dead_zone_width", -1e-3, r"controller.dead_zone_width: must be finite and >= 0"),
    ("w_max", 0.0, r"controller.w_max: must be > 0"),
    ("m_radius", -1.0, r"controller.m_radius: must be > 0"),
    ("m_radius", np.nan, r"controller.m_radius: must be > 0, got NaN"),
    ("adapt_limit", jnp.asarray([0.35, 0.0]), r"controller.adapt_limit: must be > 0"),
    ("adapt_limit", jnp.asarray(0.35), r"controller.adapt_limit: expected shape \(2,\)"),
    ("leak", jnp.zeros(2), r"controller.leak: expected shape \(\)"),
])
def test_bad_values_are_named(field, value, match):
    p = _params(**{field: value})
    with pytest.raises(ValueError, match=match):
        ctl.validate_controller_params(p, _config("sigma"))
    with pytest.raises(ValueError, match=match):  # also when the option is off: a file must not carry nonsense
        ctl.validate_controller_params(p, BASE_CONFIG)


def test_inf_limits_are_valid():
    ctl.validate_controller_params(_params(w_max=jnp.asarray(np.inf), m_radius=np.inf), _config("projection"))


@pytest.mark.parametrize("law", list(ADAPTIVE_LAWS))
def test_registered_presets_and_gains_file_round_trip(law, tmp_path):
    pre = scvjax.get_preset(f"recommended_{law}")
    rec = scvjax.get_preset("recommended")
    assert pre.config.robust and pre.config == dataclasses.replace(rec.config, **ADAPTIVE_LAWS[law][0])
    for f, val in ADAPTIVE_LAWS[law][1].items():
        np.testing.assert_array_equal(_np(getattr(pre.params, f)), np.broadcast_to(val, np.shape(getattr(pre.params, f))))
    save_gains(tmp_path / "g.json", pre)
    d = json.loads((tmp_path / "g.json").read_text())
    for f in ADAPTIVE_LAWS[law][1]:
        assert f in d["params"]
    back = load_gains(tmp_path / "g.json")
    assert back.config == pre.config
    for a, b in zip(jax.tree_util.tree_leaves(pre.params), jax.tree_util.tree_leaves(back.params)):
        np.testing.assert_array_equal(_np(a), _np(b))


def test_gains_files_without_the_new_fields_still_load():
    old = gains_to_dict(scvjax.get_preset("recommended"))
    # a preset with every law off is written exactly as before the laws existed
    assert not any(k in old["config"] for k in ctl.ROBUST_OPTIONS)
    assert not any(k in old["params"] for k in ctl.ROBUST_FIELDS)
    back = gains_from_dict(old)
    assert not back.config.robust and float(back.params.leak) == 0.0 and np.all(np.isinf(_np(back.params.adapt_limit)))
    committed = load_gains("tests/data/gains_version1.json")  # a version 1 file
    assert not committed.config.robust
    # every law at once (the written file has the fields; combined laws compose)
    pre = scvjax.get_preset("recommended")
    for law in ADAPTIVE_LAWS:
        pre = with_adaptive_law(pre, law)
    d = gains_to_dict(pre)
    back = gains_from_dict(json.loads(json.dumps(d)))
    assert back.config == pre.config and back.config.leakage == "e"
    for f in ctl.ROBUST_FIELDS:
        np.testing.assert_array_equal(_np(getattr(back.params, f)), _np(getattr(pre.params, f)))


def test_with_adaptive_law_checks_its_arguments():
    pre = scvjax.get_preset("recommended")
    with pytest.raises(ValueError, match=r"law: unknown adaptive law 'leaky'"):
        with_adaptive_law(pre, "leaky")
    with pytest.raises(ValueError, match=r"w_max: not a parameter of the adaptive law 'sigma'"):
        with_adaptive_law(pre, "sigma", w_max=1.0)
    with pytest.raises(ValueError, match=r"params.leak: must be finite and >= 0"):
        with_adaptive_law(pre, "sigma", leak=-1.0)
    with pytest.raises(ValueError, match=r"not a sliding-mode preset"):
        with_adaptive_law(scvjax.get_preset("lqr"), "sigma")
    p = with_adaptive_law(pre, "sigma", leak=0.2)
    assert p.name == "recommended_sigma" and float(p.params.leak) == 0.2
    assert scvjax.get_preset("recommended").config == pre.config  # the base preset is untouched


def test_parameterisation_of_the_robust_fields():
    from tuning.parameterization import DEFAULT_MASK, ROBUST_TUNABLE, from_raw, to_raw, tunable_fields
    assert set(ROBUST_TUNABLE) <= set(tunable_fields(ctl.SMCParams))
    assert not any(DEFAULT_MASK.get(f, False) for f in ROBUST_TUNABLE)
    p = _params(leak=jnp.asarray(0.01), dead_zone_width=jnp.asarray(0.05), w_max=jnp.asarray(10.0),
                m_radius=jnp.asarray(1.0), adapt_limit=jnp.asarray([0.35, 0.3]))
    mask = {f: True for f in ROBUST_TUNABLE}
    q = from_raw(to_raw(p, mask), p)
    for f in ROBUST_TUNABLE:
        np.testing.assert_allclose(_np(getattr(q, f)), _np(getattr(p, f)), rtol=1e-14)
    with pytest.raises(ValueError, match=r"leak: must be finite and > 0 to be tuned"):
        to_raw(p._replace(leak=jnp.asarray(0.0)), {"leak": True})
    with pytest.raises(ValueError, match=r"w_max: must be finite and > 0 to be tuned"):
        to_raw(p._replace(w_max=jnp.asarray(np.inf)), {"w_max": True})

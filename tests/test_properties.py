"""Property tests (hypothesis): bounded inputs give finite dynamics, controller steps and rollouts."""
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import assume, given, settings, strategies as st

import scvjax
from scvjax.sim import closed_loop
from scvjax.control import smc as ctl
from scvjax.model.plant import planing_force

fl = lambda lo, hi: st.floats(lo, hi, allow_nan=False, allow_infinity=False)
state = st.tuples(fl(-1e3, 1e3), fl(-1.57, 1.57), fl(-1e3, 1e3), fl(-1e3, 1e3))
inputs = st.tuples(fl(-10, 10), fl(-10, 10))
plants = st.builds(lambda c, V, s, n: scvjax.PlantParams(cx0=c, V=V, sigma=s, n=n),
                   fl(0.5, 1.2), fl(50.0, 100.0), fl(0.02, 0.05), fl(0.2, 1.0))

DYN = jax.jit(scvjax.dynamics)


@settings(max_examples=60, deadline=None)
@given(state, inputs, plants)
def test_dynamics_finite(x, u, p):
    try:
        scvjax.model.plant.validate_plant_params(p)
    except ValueError:
        assume(False)  # only valid plants (e.g. the cavity must be wider than the body)
    dx = DYN(0.0, jnp.asarray(x), jnp.asarray(u), p)
    assert np.all(np.isfinite(np.asarray(dx)))
    assert np.isfinite(float(planing_force(x[2], p)))


PRE = scvjax.get_preset("recommended")
REF = scvjax.paper_reference()


@jax.jit
def _ctl_step(x, t, G_scale, xi, width):
    p = PRE.params._replace(G=PRE.params.G * G_scale, xi=xi, widths=PRE.params.widths * width)
    k = ctl.constants(p, PRE.config, REF.A_d, REF.B_d)
    s0 = ctl.init(p, PRE.config, REF.A_d, REF.B_d)
    rp = scvjax.reference_at(t, REF)
    return ctl.step(s0, t, x, rp.x_d, rp.u_d, p, PRE.config, k, 1e-3)


@settings(max_examples=60, deadline=None)
@given(state, fl(0.0, 10.0), fl(0.5, 2.0), fl(1e-3, 10.0), fl(0.1, 10.0))
def test_controller_step_finite(x, t, G_scale, xi, width):
    new, out = _ctl_step(jnp.asarray(x), t, G_scale, xi, width)
    for leaf in jax.tree_util.tree_leaves((new, out)):
        assert np.all(np.isfinite(np.asarray(leaf)))


SIM = scvjax.SimConfig(horizon=0.05, record=False)


@settings(max_examples=25, deadline=None)
@given(fl(0.2, 5.0), fl(1e-8, 1e-1), fl(1e-3, 10.0), fl(0.1, 20.0), fl(0.5, 1.2), fl(0.0, 0.3))
def test_random_valid_gains_give_finite_or_flagged_rollouts(G_scale, gamma, xi, fixed, cx0, frac):
    p = PRE.params._replace(G=PRE.params.G * G_scale, Gamma=gamma * jnp.eye(2), xi=jnp.asarray(xi),
                            w0=jnp.full(9, fixed / 9))
    out = closed_loop._rollout_jit(scvjax.PlantParams(cx0=cx0), p, jnp.asarray(scvjax.PAPER_X0), REF,
                                   scvjax.planing_disturbance(frac), config=PRE.config, sim=SIM)
    for name, leaf in out.metrics._asdict().items():
        if name in ("rms_z_settled", "rate_rms_settled"):  # undefined (NaN) when diverged or the window is empty
            undefined = bool(out.diverged) or SIM.horizon <= SIM.metric_config.settle_time
            assert np.all(np.isnan(np.asarray(leaf, float)) == undefined), name
            continue
        assert np.all(np.isfinite(np.asarray(leaf, float))), name
    assert bool(out.diverged) == (int(out.diverged_step) >= 0)

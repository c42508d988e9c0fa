"""Bad input raises ValueError naming the parameter and the constraint, before compilation."""
import jax.numpy as jnp
import pytest

import scvjax
from scvjax.sim import closed_loop
from helpers import SMOOTH_CONFIG, smooth_params


def run(plant=None, params=None, x0=None, config=SMOOTH_CONFIG, sim=None, **kw):
    return scvjax.rollout(plant or scvjax.PlantParams(), params if params is not None else smooth_params(), x0,
                          config=config, sim=sim or scvjax.SimConfig(horizon=0.01), **kw)


@pytest.fixture(autouse=True)
def no_compilation():
    n = closed_loop._rollout_jit._cache_size()
    yield
    assert closed_loop._rollout_jit._cache_size() == n, "validation must fail before compiling"


@pytest.mark.parametrize("kw,match", [
    (dict(dt=0.0), r"SimConfig.dt: must be a finite number > 0"),
    (dict(dt=-1e-3), r"SimConfig.dt"),
    (dict(dt=float("nan")), r"SimConfig.dt"),
    (dict(horizon=0.0), r"SimConfig.horizon: must be a finite number > 0"),
    (dict(horizon=-2.0), r"SimConfig.horizon"),
    (dict(integrator="rk45"), r"SimConfig.integrator: unknown option 'rk45'"),
    (dict(substeps=0), r"SimConfig.substeps: must be an int >= 1"),
    (dict(record_every=3, horizon=0.01), r"SimConfig.record_every: must divide"),
    (dict(state_bound=(1.0, 2.0)), r"SimConfig.state_bound"),
    (dict(metric_config=dict(reach_tol=0.0)), r"MetricConfig.reach_tol: must be a finite number > 0"),
    (dict(metric_config=dict(settle_time=float("nan"))), r"MetricConfig.settle_time"),
    (dict(metric_config=dict(u_soft_limit=(0.3,))), r"MetricConfig.u_soft_limit"),
    (dict(metric_config=dict(colour=1)), r"SimConfig.metric_config: .*colour"),
    (dict(metric_config=0.1), r"SimConfig.metric_config: must be a MetricConfig"),
])
def test_bad_sim_config(kw, match):
    with pytest.raises(ValueError, match=match):
        scvjax.SimConfig(**kw)


@pytest.mark.parametrize("kw,match", [
    (dict(switching="signum"), r"SMCConfig.switching: unknown option 'signum'"),
    (dict(rbf_input="x"), r"SMCConfig.rbf_input: unknown option"),
    (dict(gain_norm="max"), r"SMCConfig.gain_norm"),
    (dict(adaptation="other"), r"SMCConfig.adaptation"),
    (dict(integral="yes"), r"SMCConfig.integral: must be a bool"),
])
def test_bad_controller_config(kw, match):
    with pytest.raises(ValueError, match=match):
        scvjax.SMCConfig(**kw)


def test_unknown_preset():
    with pytest.raises(ValueError, match=r"preset: unknown preset 'papr'"):
        scvjax.get_preset("papr")


@pytest.mark.parametrize("field,value,match", [
    ("G", jnp.ones((2, 3)), r"controller.G: expected shape \(2, 4\), got \(2, 3\)"),
    ("G", jnp.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0]]), r"controller.G: G B must be invertible"),
    ("G", jnp.array([[jnp.nan, 0, 1, 0], [0, 4, 0, 1.0]]), r"controller.G: must be finite"),
    ("Gamma", jnp.array([[1.0, 2.0], [2.0, 1.0]]), r"controller.Gamma: must be symmetric positive definite"),
    ("Gamma", jnp.array([[1.0, 0.5], [0.0, 1.0]]), r"controller.Gamma: .*not symmetric"),
    ("Gamma", jnp.eye(3), r"controller.Gamma: expected shape \(2, 2\)"),
    ("widths", jnp.full(9, -1.0), r"controller.widths: must be > 0"),
    ("widths", jnp.zeros(9), r"controller.widths: must be > 0"),
    ("widths", jnp.ones(8), r"controller.widths: expected shape \(9,\)"),
    ("centres", jnp.ones((3, 9)), r"controller.centres: expected shape \(4, N\)"),
    ("w0", jnp.ones(7), r"controller.w0: expected shape \(9,\)"),
    ("xi", jnp.asarray(0.0), r"controller.xi: must be > 0"),
    ("xi", jnp.asarray(jnp.nan), r"controller.xi: must be finite"),
    ("alpha", jnp.asarray(1.0), r"controller.alpha: must lie in \[0.0, 1.0\)"),
    ("eta", jnp.asarray(-0.1), r"controller.eta: must be finite and >= 0"),
    ("boundary_layer", jnp.asarray(0.0), r"controller.boundary_layer: must be > 0"),
    ("u_max", jnp.array([0.1, -0.1]), r"controller.u_max: must be > 0"),
    ("input_scale", jnp.ones(3), r"controller.input_scale: expected shape \(4,\)"),
])
def test_bad_controller_params(field, value, match):
    with pytest.raises(ValueError, match=match):
        run(params=smooth_params()._replace(**{field: value}))


@pytest.mark.parametrize("kw,match", [
    (dict(cx0=float("nan")), r"plant.cx0: must be finite"),
    (dict(V=-75.0), r"plant.V: must be > 0"),
    (dict(R=0.0), r"plant.R: must be > 0"),
    (dict(fin_arm=1.5), r"plant.fin_arm: must lie in \(0.0, 1.0\]"),
    (dict(R=0.2), r"plant: cavity radius R_c=.* must exceed body radius"),
    (dict(sigma=1.0), r"plant.sigma: 1.92/sigma - 3 must be > 0"),
])
def test_bad_plant_params(kw, match):
    with pytest.raises(ValueError, match=match):
        run(plant=scvjax.PlantParams(**kw))


def test_bad_controller_model_is_named():
    p = smooth_params()
    with pytest.raises(ValueError, match=r"controller.model.cx0: must be finite"):
        run(params=p._replace(model=p.model._replace(cx0=float("nan"))))


@pytest.mark.parametrize("x0,match", [
    ([0.0, 0.0, 2.0], r"x0: expected shape \(4,\), got \(3,\)"),
    ([0.0, 0.0, float("nan"), 0.0], r"x0: must be finite"),
    ([0.0, 3.0, 2.0, 0.0], r"x0: must lie within SimConfig.state_bound"),
])
def test_bad_x0(x0, match):
    with pytest.raises(ValueError, match=match):
        run(x0=x0)


def test_bad_reference_and_disturbance():
    ref = scvjax.paper_reference()
    with pytest.raises(ValueError, match=r"reference.A_d: expected shape \(4, 4\)"):
        run(reference=ref._replace(A_d=jnp.eye(3)))
    with pytest.raises(ValueError, match=r"reference.offset: must be finite"):
        run(reference=ref._replace(offset=float("inf")))
    d = scvjax.planing_disturbance(0.1)
    with pytest.raises(ValueError, match=r"disturbance.sine_amplitude: expected shape \(4,\)"):
        run(disturbance=d._replace(sine_amplitude=jnp.ones(2)))
    with pytest.raises(ValueError, match=r"disturbance.planing_fraction: must be finite"):
        run(disturbance=d._replace(planing_fraction=float("nan")))
    with pytest.raises(ValueError, match=r"amplitude: expected shape \(4,\)"):
        scvjax.sinusoidal_disturbance([1.0, 2.0], 1.0)
    with pytest.raises(ValueError, match=r"f_max: must be > 0"):
        import jax
        scvjax.band_limited_noise(jax.random.PRNGKey(0), [0, 0, 1, 0], f_max=0.0)


def test_wrong_types_are_named():
    with pytest.raises(ValueError, match=r"sim: expected SimConfig"):
        run(sim={"dt": 1e-3})
    with pytest.raises(ValueError, match=r"plant: expected PlantParams"):
        scvjax.rollout({"cx0": 0.82}, smooth_params(), config=SMOOTH_CONFIG)

"""Tuning layer: parameterisation, objective gradient, recovery, resume, bad files."""
import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import jax.flatten_util
import pytest
from hypothesis import given, settings, strategies as st

import scvjax
from scvjax.control.smc import validate_controller_params
from scvjax.study.uncertainty import UncertaintySpec, sample_scenarios
from tuning.objective import ObjectiveConfig, batch_rollout, robust_loss
from tuning.parameterization import FULL_MASK, KAPPA_MAX, TUNABLE, from_raw, to_raw
from tuning.train import DEFAULT_TUNE_SPEC, TuneConfig, tune

BASE = scvjax.get_preset("recommended")


def _raw_like(draw_floats):
    raw = to_raw(BASE.params, FULL_MASK)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(draw_floats(np.shape(a))), raw)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.1, 30.0))
def test_raw_to_gains_is_always_valid(seed, scale):
    rng = np.random.default_rng(seed)
    raw = _raw_like(lambda shp: rng.standard_normal(shp) * scale)
    p = from_raw(raw, BASE.params)
    if not all(np.all(np.isfinite(np.asarray(getattr(p, f)))) for f in TUNABLE):
        # exp overflow at extreme raw values is the only way out of the valid set; it must be
        # reported as non-finite (validation rejects it), never silently produce bad gains
        with pytest.raises(ValueError):
            validate_controller_params(p, BASE.config)
        return
    validate_controller_params(p, BASE.config)  # SPD Gamma, invertible GB, positive widths, alpha in [0,1)
    GB = np.asarray(p.G) @ np.asarray(scvjax.plant_matrices(p.model).B[:, :])
    assert np.linalg.cond(GB) <= KAPPA_MAX * (1 + 1e-6)
    np.linalg.cholesky(np.asarray(p.Gamma))  # SPD
    assert 0 < float(p.eta) < 1 and 0 < float(p.alpha) < 1 and np.all(np.asarray(p.widths) > 0)


def test_to_raw_inverts_from_raw():
    for name in ("paper", "recommended"):
        p = scvjax.get_preset(name).params
        q = from_raw(to_raw(p, FULL_MASK), p)
        for f in TUNABLE:
            np.testing.assert_allclose(np.asarray(getattr(q, f)), np.asarray(getattr(p, f)), rtol=1e-12, atol=1e-15)


SIM = scvjax.SimConfig(horizon=0.1, record=False, checkpoint=True, record_every=10)
SMOOTH = dataclasses.replace(BASE.config, switching="tanh")
OBJ = ObjectiveConfig(aggregation="smooth_max", smooth_max_tau=50.0, w_effort=1e-2, w_state=1.0,
                      x_soft_limit=(float("inf"), 0.01, 5.0, 1.0))


@pytest.mark.slow  # 40 s; the default suite checks gradients against central differences through the rollout (test_gradients.py) and the families' design (test_families.py)
def test_objective_gradient_matches_finite_differences():
    scen = sample_scenarios(jax.random.PRNGKey(0), 3, UncertaintySpec(x0_halfwidth=(0.5, 0.0, 0.2, 0.0)))
    raw = to_raw(BASE.params._replace(w0=jnp.full(9, 0.2)), FULL_MASK)
    f = jax.jit(lambda r: robust_loss(from_raw(r, BASE.params), scen, config=SMOOTH, sim=SIM, obj=OBJ)[0])
    g = jax.grad(f)(raw)
    flat, unravel = jax.flatten_util.ravel_pytree(raw)
    gflat, _ = jax.flatten_util.ravel_pytree(g)
    rng = np.random.default_rng(1)
    for _ in range(4):
        d = rng.standard_normal(flat.shape)
        d /= np.linalg.norm(d)
        eps = 1e-5
        fd = (f(unravel(flat + eps * d)) - f(unravel(flat - eps * d))) / (2 * eps)
        ad = float(gflat @ d)
        assert abs(ad) > 1e-8
        assert abs(ad - float(fd)) <= 1e-5 * abs(float(fd)), (ad, float(fd))


@pytest.mark.slow  # 60 s
def test_gradient_through_checkpointed_scan_equals_plain():
    scen = sample_scenarios(jax.random.PRNGKey(3), 2)
    raw = to_raw(BASE.params, FULL_MASK)
    plain = dataclasses.replace(SIM, checkpoint=False)
    ga = jax.grad(lambda r: robust_loss(from_raw(r, BASE.params), scen, config=SMOOTH, sim=SIM, obj=OBJ)[0])(raw)
    gb = jax.grad(lambda r: robust_loss(from_raw(r, BASE.params), scen, config=SMOOTH, sim=plain, obj=OBJ)[0])(raw)
    for a, b in zip(jax.tree_util.tree_leaves(ga), jax.tree_util.tree_leaves(gb)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-14)


def test_block_size_is_sqrt_t_up_to_the_threshold_and_short_above():
    from tuning.train import SHORT_BLOCK, SHORT_BLOCKS_ABOVE, block_size
    assert block_size(6000) == block_size(6000, SHORT_BLOCKS_ABOVE) == block_size(6000, 8) == 75  # the default size
    for per_device in (SHORT_BLOCKS_ABOVE + 1, 64, 10_000):
        assert block_size(6000, per_device) == SHORT_BLOCK == 30
    assert block_size(3000, 64) == 30 and block_size(3000) == 50
    assert block_size(400, 64) == 20  # sqrt(T) below SHORT_BLOCK: kept
    assert block_size(7, 64) == block_size(7) == 1  # a prime horizon: blocks of one step
    assert block_size(1) == 1
    for bad in ((0, None), (6000, 0)):
        with pytest.raises(ValueError, match="block_size: n_steps and samples_per_device must be >= 1"):
            block_size(*bad)


@pytest.mark.slow  # 30 s
def test_parameter_recovery():
    """Gains that generated a target trajectory are recovered from a perturbed start."""
    sim = scvjax.SimConfig(horizon=0.3, record=True)
    cfg = SMOOTH
    x0 = jnp.asarray(scvjax.PAPER_X0)
    true = BASE.params._replace(xi=jnp.asarray(0.3), boundary_layer=jnp.asarray(1.5))
    run = lambda p: scvjax.sim.closed_loop._rollout_jit(scvjax.PlantParams(), p, x0, scvjax.paper_reference(),
                                                   scvjax.planing_disturbance(0.1), config=cfg, sim=sim)
    target = run(true)
    mask = {"xi": True, "boundary_layer": True}

    def loss(raw):
        out = run(from_raw(raw, true))
        return jnp.mean((out.x - target.x) ** 2 / jnp.asarray([1.0, 1e-4, 1.0, 1e-2])) + \
            jnp.mean((out.u - target.u) ** 2)
    raw_true = to_raw(true, mask)
    raw = to_raw(true._replace(xi=jnp.asarray(0.45), boundary_layer=jnp.asarray(1.1)), mask)
    g_true = np.abs(jax.flatten_util.ravel_pytree(jax.grad(loss)(raw_true))[0])
    g_start = np.abs(jax.flatten_util.ravel_pytree(jax.grad(loss)(raw))[0])
    assert np.all(g_true < 1e-6 * g_start.max())  # stationary at the truth (to the rounding of to_raw)
    opt = optax.adam(0.05)
    st_ = opt.init(raw)
    vg = jax.jit(jax.value_and_grad(loss))
    for _ in range(150):
        _, g = vg(raw)
        upd, st_ = opt.update(g, st_, raw)
        raw = optax.apply_updates(raw, upd)
    rec = from_raw(raw, true)
    assert float(rec.xi) == pytest.approx(0.3, rel=2e-2)
    assert float(rec.boundary_layer) == pytest.approx(1.5, rel=2e-2)


# remat off: it halves the compile time of these runs; the checkpointed gradient is checked against
# the plain one in test_gradient_through_checkpointed_scan_equals_plain.
# the paper scenario with the former default uncertainty set, and keep-best off: these tests are about the
# optimiser itself (keep-best, continuation and the admissible scenario have tests of their own below)
TINY = dict(scenario="paper", spec=dict(DEFAULT_TUNE_SPEC), keep_best=False, steps=4, batch=2, horizon=0.2,
            checkpoint_every=2, holdout=4, resample_every=2, optimizer=dict(learning_rate=0.02, warmup=1), remat=False)


@pytest.mark.slow  # 30 s; the CLI end-to-end run and the admissible report test tune in the default suite
def test_short_tuning_run_lowers_the_loss(tmp_path):
    cfg = TuneConfig(**dict(TINY, steps=6, resample_every=100, anneal=(1.0, 1.0),
                            optimizer=dict(TINY["optimizer"], schedule="constant"),
                            objective=dict(aggregation="mean")))
    res = tune(cfg, tmp_path, progress=False)
    losses = [h["loss"] for h in res.history]
    assert len(losses) == 6 and all(np.isfinite(losses))
    # one fixed batch, a fixed surrogate width: the training loss goes down
    assert losses[1] < losses[0] and losses[-1] < losses[0]
    # and the tuned gains do better than the start on that batch under the exact law
    from tuning.train import make_problem, training_sim
    sc = make_problem(cfg).sampler(0)
    before = robust_loss(res.start, sc, config=res.config, sim=training_sim(cfg), obj=cfg.objective_config)[0]
    after = robust_loss(res.params, sc, config=res.config, sim=training_sim(cfg), obj=cfg.objective_config)[0]
    assert float(after) < float(before)


@pytest.mark.slow  # 40 s; the default suite checks resume bitwise through a real SIGKILL (test_sigkill.py)
def test_resume_after_interrupt_equals_uninterrupted(tmp_path):
    cfg = TuneConfig(**TINY)
    full = tune(cfg, tmp_path / "a", progress=False)

    class Stop(Exception):
        pass

    def interrupt(step):
        if step == 3:  # after the checkpoint at step 2, before the one at 4
            raise Stop
    with pytest.raises(Stop):
        tune(cfg, tmp_path / "b", progress=False, on_step=interrupt)
    res = tune(cfg, tmp_path / "b", resume=True, progress=False)
    for a, b in zip(jax.tree_util.tree_leaves(full.params), jax.tree_util.tree_leaves(res.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert [h["loss"] for h in res.history] == [h["loss"] for h in full.history]


def test_bad_checkpoints_are_refused_and_kept(tmp_path):
    cfg = TuneConfig(**dict(TINY, steps=2))
    tune(cfg, tmp_path, progress=False)
    ck = tmp_path / "checkpoint.npz"
    good = ck.read_bytes()
    with pytest.raises(ValueError, match="pass --resume"):
        tune(cfg, tmp_path, progress=False)
    with pytest.raises(ValueError, match="different settings"):
        tune(dataclasses.replace(cfg, optimizer=dataclasses.replace(cfg.optimizer, learning_rate=0.5)), tmp_path, resume=True, progress=False)
    ck.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="unreadable or truncated"):
        tune(cfg, tmp_path, resume=True, progress=False)
    assert ck.read_bytes() == good[: len(good) // 2]  # not overwritten
    # flip one byte inside an array: the checksum catches it
    import io
    import zipfile
    zin = zipfile.ZipFile(io.BytesIO(good))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "leaf_0.npy":
                data = data[:-1] + bytes([data[-1] ^ 0xFF])
            zout.writestr(item, data)
    ck.write_bytes(buf.getvalue())
    with pytest.raises(ValueError, match="checksum mismatch"):
        tune(cfg, tmp_path, resume=True, progress=False)
    with pytest.raises(ValueError, match="no checkpoint"):
        tune(cfg, tmp_path / "empty", resume=True, progress=False)


@pytest.mark.slow  # 11 s: float32 training is an option, not the default
def test_float32_training_runs_the_rollout_in_float32_and_returns_float64_gradients():
    from tuning.train import make_problem
    probs = {p: make_problem(TuneConfig(**dict(TINY, precision=p))) for p in ("float64", "float32")}
    assert probs["float64"].precision is None and probs["float32"].precision == "float32"
    samples = probs["float64"].sampler(0)
    out = {p: pr.loss_fn.value_and_grad(pr.raw0, samples, 1.0, 1.0, 0.01) for p, pr in probs.items()}
    (l32, terms32), g32 = out["float32"]
    (l64, _), g64 = out["float64"]
    assert l32.dtype == jnp.float32 and terms32.tracking.dtype == jnp.float32 and l64.dtype == jnp.float64
    f32, _ = jax.flatten_util.ravel_pytree(g32)
    f64, _ = jax.flatten_util.ravel_pytree(g64)
    assert f32.dtype == jnp.float64  # the optimiser and the master parameters stay float64
    assert abs(float(l32) - float(l64)) <= 1e-4 * abs(float(l64))
    assert float(jnp.linalg.norm(f32 - f64)) <= 1e-3 * float(jnp.linalg.norm(f64))


@pytest.mark.parametrize("kw,match", [
    (dict(steps=0), r"TuneConfig.steps: must be an int >= 1"),
    (dict(preset="nope"), r"TuneConfig.preset: unknown preset"),
    (dict(fields=("G", "bogus")), r"mask.bogus: unknown field"),
    (dict(spec=dict(cx0_rel=(0.1, -0.1))), r"UncertaintySpec.cx0_rel"),
    (dict(objective=dict(aggregation="max")), r"ObjectiveConfig.aggregation"),
    (dict(objective=dict(colour=1)), r"TuneConfig.objective"),
    (dict(surrogate="sign"), r"TuneConfig.surrogate"),
    (dict(precision="float16"), r"TuneConfig.precision"),
    (dict(optimizer=dict(schedule="linear")), r"OptimizerConfig.schedule"),
    (dict(optimizer=dict(learning_rate=-1.0)), r"OptimizerConfig.learning_rate"),
    (dict(optimizer=dict(momentum=0.9)), r"TuneConfig.optimizer"),
])
def test_bad_tune_config(kw, match):
    with pytest.raises(ValueError, match=match):
        TuneConfig(**kw)


def test_tune_config_nests_typed_configs_and_reads_old_flat_json():
    from tuning.optimizer import OptimizerConfig
    cfg = TuneConfig(optimizer=dict(learning_rate=0.1), objective=dict(w_tv=0.5), spec=dict(DEFAULT_TUNE_SPEC))
    assert cfg.optimizer == OptimizerConfig(learning_rate=0.1)
    assert isinstance(cfg.objective, ObjectiveConfig) and isinstance(cfg.spec, UncertaintySpec)
    back = TuneConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))  # a JSON round trip
    assert back.to_dict() == cfg.to_dict() and back.fingerprint() == cfg.fingerprint()
    assert back.optimizer == cfg.optimizer and back.resolved_scenario == cfg.resolved_scenario
    # version <= 0.2 JSON: a flat optimiser and ``tune`` for ``fields``
    old = TuneConfig.from_dict(dict(learning_rate=0.1, warmup=2, tune=["G", "Gamma"]))
    assert old.optimizer == OptimizerConfig(learning_rate=0.1, warmup=2) and old.fields == ("G", "Gamma")
    with pytest.raises(ValueError, match="config.colour: unknown key"):
        TuneConfig.from_dict(dict(colour=1))


def test_cli_end_to_end_and_gains_file_loads(tmp_path, capsys):
    from tuning.__main__ import main
    cfgfile = tmp_path / "c.json"
    cfgfile.write_text(json.dumps(dict(TINY, steps=2)))
    out = tmp_path / "run"
    import tuning.train
    n_programs = tuning.train._loss_vg._cache_size()
    assert main(["--out", str(out), "--config", str(cfgfile), "--no-progress", "--limit-schedule", "2", "1",
                 "--population", "1"]) == 0  # a single member: it checkpoints
    # the second step reuses the first step's compiled value-and-grad (no recompilation)
    assert tuning.train._loss_vg._cache_size() <= n_programs + 1
    for f in ("gains.json", "history.json", "timing.json", "loss_curve.png", "report.json", "report.md",
              "checkpoint.npz"):
        assert (out / f).exists(), f
    rep = json.loads((out / "report.json").read_text())
    assert set(rep) >= {"before", "after", "improvement", "holdout_samples"}
    assert rep["holdout_samples"] == 4 and rep["switching"] == "sat"
    # the objective the costs were measured with, in the JSON and as a line of the Markdown
    assert rep["objective"] == json.loads(json.dumps(TuneConfig.from_dict(dict(TINY, steps=2)).objective_config.to_dict()),
                                          parse_constant=lambda c: None)
    assert "Per-sample cost: " in (out / "report.md").read_text()
    hist_file = json.loads((out / "history.json").read_text())
    hist = hist_file["history"]
    assert set(hist[0]) >= {"loss", "tracking", "effort", "grad_norm"}
    # wall-clock times only in timing.json (and report.json): history.json is reproducible byte for byte
    assert "step_time_s" not in hist[0] and "tune_wall_s" not in hist_file
    timing = json.loads((out / "timing.json").read_text())
    assert len(timing["step_time_s"]) == 2 and timing["tune_wall_s"] > 0 and rep["tune_wall_s"] > 0
    assert hist_file["converged"] is False and hist_file["converged_step"] is None and rep["converged"] is False
    assert [h["limit_factor"] for h in hist] == [2.0, 1.0]  # --limit-schedule overrides the config file
    from scvjax.control.gains_io import load_gains
    pre = load_gains(out / "gains.json")
    assert pre.config == BASE.config
    # a second run into the same folder without --resume refuses and overwrites nothing
    before = (out / "gains.json").read_bytes()
    assert main(["--out", str(out), "--config", str(cfgfile), "--no-progress"]) == 2
    assert "pass --resume" in capsys.readouterr().err
    assert (out / "gains.json").read_bytes() == before
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "x"), "--restarts", "-1"])
    assert "--restarts: must be an int >= 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # --val-batch reaches TuneConfig.val_batch, checked before any work
        main(["--out", str(tmp_path / "x"), "--val-batch", "0"])
    assert "TuneConfig.val_batch" in capsys.readouterr().err
    cfgfile.write_text("{not json")
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "x"), "--config", str(cfgfile)])


def test_cmaes_baseline_minimises_a_quadratic():
    pytest.importorskip("cma")
    from tuning.cmaes import run_cmaes
    target = jnp.arange(5.0)
    res = run_cmaes(lambda x: jnp.sum((x - target) ** 2), np.zeros(5), sigma0=1.0, budget_s=5.0, max_generations=200)
    assert res.best_loss < 1e-6
    assert [e["rollouts"] for e in res.trace] == sorted(e["rollouts"] for e in res.trace)


@pytest.mark.slow
def test_tuning_race_runs(tmp_path):
    pytest.importorskip("cma")
    pytest.importorskip("evosax")  # the race's second CMA-ES (the bench extra)
    from experiments.tuning_race import main
    assert main(["--out", str(tmp_path), "--budget", "2", "--horizon", "0.1", "--batch", "2"]) == 0
    d = json.loads((tmp_path / "race.json").read_text())
    assert set(d) >= {"cma_best_loss", "grad_best_loss", "speedup_wall", "gradient", "cmaes", "evosax", "to_target"}
    assert d["total_wall_s"] >= max(e["wall_s"] for e in d["gradient"])  # the whole race, for regenerate's listing
    assert (tmp_path / "race.png").exists()


@pytest.mark.slow
@pytest.mark.parametrize("linesearch", ["zoom", "backtracking"])
def test_tuning_race_lbfgs_counts_every_line_search_trial(tmp_path, linesearch):
    pytest.importorskip("cma")
    pytest.importorskip("evosax")
    from experiments.tuning_race import main
    assert main(["--out", str(tmp_path), "--budget", "2", "--horizon", "0.1", "--batch", "2",
                 "--optimizer", "lbfgs", "--linesearch", linesearch]) == 0
    d = json.loads((tmp_path / "race.json").read_text())
    assert d["optimizer"] == "lbfgs" and d["linesearch"] == linesearch
    g = d["gradient"]
    if linesearch == "zoom":  # the first point, trials, the new point, restarts
        evals = 1 + np.cumsum([e["linesearch_trials"] + 1 + (0 if e["accepted"] else 1 + e["fallback_trials"])
                               for e in g])
    else:  # the first point's forward; one value and gradient per iteration, its trials, the fallback's
        evals = 1 + np.cumsum([1 + e["linesearch_trials"] + (0 if e["accepted"] else e["fallback_trials"])
                               for e in g])
    assert [e["rollouts"] for e in g] == [int(2 * n) for n in evals]
    losses = [e["loss"] for e in g]
    # a step without a decrease is rejected: the losses never rise; zoom's to the rounding between the
    # loss compiled alone and inside the value-and-gradient (a restart's), which on a chattering
    # rollout is up to about 1e-7 relative under the suite's compiler flags; backtracking's not at all
    rtol = 1e-6 if linesearch == "zoom" else 0.0
    assert all(b <= a * (1 + rtol) for a, b in zip([d["start_loss"]] + losses, losses))
    best = np.minimum.accumulate([e["loss"] for e in g])
    np.testing.assert_array_equal([e["best_loss"] for e in g], best)
    assert g[-1]["best_loss"] <= d["start_loss"]


@pytest.mark.slow
def test_tuning_race_lbfgs_population_counts_what_the_batched_program_evaluates(tmp_path):
    pytest.importorskip("cma")
    pytest.importorskip("evosax")
    from experiments.tuning_race import main
    assert main(["--out", str(tmp_path), "--budget", "2", "--horizon", "0.1", "--batch", "2", "--optimizer", "lbfgs",
                 "--linesearch", "backtracking", "--population", "2"]) == 0
    d = json.loads((tmp_path / "race.json").read_text())
    assert d["population"] == 2 and d["linesearch"] == "backtracking"
    g = d["gradient"]
    assert all(len(e["member_losses"]) == 2 and e["loss"] == min(e["member_losses"]) for e in g)
    # each iteration evaluates both members at least as often as the member that searched longest
    per_iteration = np.diff([2 * 2] + [e["rollouts"] for e in g]) // (2 * 2)
    assert all(n >= 1 + max(t) for n, t in zip(per_iteration, [e["linesearch_trials"] for e in g]))
    assert all(b <= a for a, b in zip([d["start_loss"]] + [e["loss"] for e in g], [e["loss"] for e in g]))


@pytest.mark.parametrize("linesearch", ["zoom", "backtracking"])
def test_tuning_race_lbfgs_never_steps_over_a_cliff(linesearch):
    # a cliff the minimum sits on: optax's zoom search fails there and takes its last trial, over the
    # cliff (loss > 1000); the race's safeguard rejects that step for a backtracking steepest descent.
    # The Armijo backtracking search halves its way back inside the ball instead.
    import types
    from experiments.tuning_race import _lbfgs_member
    cliff = lambda x: jnp.where(jnp.sum(x ** 2) < 0.5, jnp.sum((x - 2.0) ** 2), 1e3 + jnp.sum(x ** 2))
    trace, _ = _lbfgs_member(cliff, jnp.zeros(3, jnp.float64),
                             types.SimpleNamespace(budget=0.3, batch=1, linesearch=linesearch))
    losses = [e["loss"] for e in trace]
    if linesearch == "zoom":
        assert any(not e["accepted"] for e in trace)
    assert all(b <= a for a, b in zip(losses, losses[1:])) and max(losses) < 12.0  # 12: the start's loss
    assert losses[-1] == pytest.approx(3 * (2 - 0.5 ** 0.5 / 3 ** 0.5) ** 2, rel=1e-3)  # the ball's nearest point


def test_tuning_race_lbfgs_backtracking_refines_a_step_without_curvature():
    # f = x^2 - 1.2 x from 0: the first direction is the unit step, which passes the Armijo test
    # (f(1) = -0.2) beyond the minimum at 0.6; with an empty memory the search halves on while the loss
    # falls, to t = 1/2 (f = -0.35), and stops at 1/4 (f = -0.2375, higher)
    from experiments.tuning_race import _backtrack
    f = lambda x: jnp.sum(x ** 2 - 1.2 * x)
    x0, g = jnp.zeros(1, jnp.float64), jnp.asarray([-1.2], jnp.float64)
    d = -g / jnp.linalg.norm(g)
    for refine, (x_exp, f_exp, n_exp) in ((False, (1.0, -0.2, 1)), (True, (0.5, -0.35, 3))):
        x, v, moved, n = _backtrack(f, x0, f(x0), d, jnp.vdot(g, d), 20, refine=jnp.asarray(refine))
        assert bool(moved) and int(n) == n_exp
        np.testing.assert_allclose([float(x[0]), float(v)], [x_exp, f_exp], rtol=1e-12)


def test_tuning_race_lbfgs_backtracking_restarts_on_negative_curvature():
    # concave along the path (the loss steepens, as towards the stability cliff): the Armijo search
    # accepts a step whose pair has s . y < 0, which would make the inverse-Hessian estimate
    # indefinite; the member restarts its memory instead, and still descends
    import types
    from experiments.tuning_race import _lbfgs_member
    concave = lambda x: -jnp.sum(x ** 2) - jnp.sum(x) + 1e-3 * jnp.sum(x ** 4)
    trace, _ = _lbfgs_member(concave, jnp.zeros(2, jnp.float64),
                             types.SimpleNamespace(budget=0.2, batch=1, linesearch="backtracking"))
    assert any(e["curvature_restart"] for e in trace)
    losses = [e["loss"] for e in trace]
    assert all(b <= a for a, b in zip(losses, losses[1:])) and losses[-1] < losses[0]


@pytest.mark.parametrize("name", ["cliff", "concave"])
def test_tuning_race_lbfgs_population_members_take_their_own_iterations(name):
    # the vmapped population of backtracking L-BFGS members (one batched gradient, one batched search
    # whose loops run while any member's runs, the fallback only where a member needs it) against each
    # member run alone from its start: the same losses, trials, acceptances, fallbacks and restarts
    import types
    from experiments.tuning_race import _lbfgs_member, _lbfgs_population, _member_starts
    fns = {"cliff": lambda x: jnp.where(jnp.sum(x ** 2) < 0.5, jnp.sum((x - 2.0) ** 2), 1e3 + jnp.sum(x ** 2)),
           "concave": lambda x: -jnp.sum(x ** 2) - jnp.sum(x) + 1e-3 * jnp.sum(x ** 4)}
    f = fns[name]
    args = types.SimpleNamespace(budget=0.3, batch=1, linesearch="backtracking", seed=0, jitter=0.3)
    x0 = jnp.zeros(3, jnp.float64)
    pop, _ = _lbfgs_population(f, x0, 3, args)
    starts = _member_starts(x0, 3, args)
    assert np.asarray(starts[0]).tolist() == [0.0] * 3 and not np.allclose(starts[1], starts[2])
    n = min(len(pop), 25)
    for k in range(3):
        alone, _ = _lbfgs_member(f, starts[k], args)
        m = min(n, len(alone))
        assert m >= 5
        for e_pop, e in zip(pop[:m], alone[:m]):
            assert e_pop["member_losses"][k] == pytest.approx(e["loss"], rel=1e-12, abs=1e-12)
            assert e_pop["linesearch_trials"][k] == e["linesearch_trials"]
            assert e_pop["accepted"][k] == e["accepted"]
            assert e_pop["curvature_restart"][k] == e["curvature_restart"]
            assert e_pop["fallback_trials"][k] == (0 if e["accepted"] else e["fallback_trials"])
    window = pop[:n]
    if name == "cliff":  # the fallback where some members need it and others not, within the compared window
        assert any(any(e["accepted"]) and not all(e["accepted"]) for e in window)
    else:  # the concave path restarts the curvature memory
        assert any(any(e["curvature_restart"]) for e in window)
    assert all(e["loss"] == min(e["member_losses"]) for e in pop)
    np.testing.assert_array_equal([e["best_loss"] for e in pop], np.minimum.accumulate([e["loss"] for e in pop]))
    # rollouts: every member at every batched evaluation, so at least the members' own counts summed
    assert all(b["rollouts"] > a["rollouts"] for a, b in zip(pop, pop[1:]))


def test_tuning_race_refuses_an_lbfgs_population_with_zoom(capsys):
    from experiments.tuning_race import main
    with pytest.raises(SystemExit):
        main(["--optimizer", "lbfgs", "--population", "4"])
    assert "--population: must be 1 with --optimizer lbfgs --linesearch zoom" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--linesearch", "backtracking"])
    assert "--linesearch: only with --optimizer lbfgs" in capsys.readouterr().err


@pytest.mark.slow  # 35 s; the keep-best test poisons a step with a non-finite gradient too
def test_non_finite_gradients_are_skipped_counted_and_stop_the_run(tmp_path, monkeypatch):
    import tuning.train as tr
    real = tr.make_problem

    def poisoned(cfg):
        prob = real(cfg)

        def bad_loss(raw, scen, *args):
            val, terms = prob.loss_fn(raw, scen, *args)
            return val * jnp.nan, terms  # every gradient is NaN
        return prob._replace(loss_fn=bad_loss)
    monkeypatch.setattr(tr, "make_problem", poisoned)
    cfg = TuneConfig(**dict(TINY, steps=10, optimizer=dict(TINY["optimizer"], max_nonfinite=3)))
    res = tr.tune(cfg, tmp_path, progress=False)
    assert res.stopped is not None and "3 consecutive non-finite gradients" in res.stopped
    assert len(res.history) == 3 and all(h["skipped"] for h in res.history)
    assert res.history[-1]["total_skipped"] == 3
    for a, b in zip(jax.tree_util.tree_leaves(res.params), jax.tree_util.tree_leaves(res.start)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)  # last good gains kept
    assert (tmp_path / "checkpoint.npz").exists()


@pytest.mark.slow  # 60 s; the default suite checks the forward isolation (test_sweep.py::test_diverging_sample_does_not_disturb_the_others)
def test_gradients_of_the_others_unaffected_by_a_diverging_sample():
    from scvjax.study.uncertainty import grid_scenarios, take
    from tuning.objective import sample_costs, sim_for
    sc = grid_scenarios([0.0, 0.05], [0.1])
    x0 = np.asarray(sc.x0).copy()
    x0[1, 3] = 900.0  # the second sample diverges at once
    bad = sc._replace(x0=jnp.asarray(x0))
    sim = sim_for(OBJ, SIM)

    obj = dataclasses.replace(OBJ, w_ise_z_settled=1.0e4)  # the settled term too (ISE from t = 0.05 s)
    sim = dataclasses.replace(sim, metric_config=dataclasses.replace(sim.metric_config, settle_time=0.05))

    def costs(G, scen):
        out = batch_rollout(BASE.params._replace(G=G), scen, config=SMOOTH, sim=sim)
        return sample_costs(out, obj, sim.n_steps).cost
    J = jax.jacrev(costs)(BASE.params.G, bad)           # (2, 2, 4): per-sample gradients
    J_alone = jax.jacrev(costs)(BASE.params.G, take(sc, np.array([0])))
    assert bool(batch_rollout(BASE.params, bad, config=SMOOTH, sim=sim).diverged[1])
    assert np.all(np.isfinite(np.asarray(J)))
    np.testing.assert_allclose(np.asarray(J[0]), np.asarray(J_alone[0]), rtol=1e-10, atol=1e-12)


def test_continuation_and_surrogate_width_follow_their_schedules():
    from tuning.train import limit_factor, smooth_width
    cfg = TuneConfig(**dict(TINY, steps=9, limit_schedule=(4.0, 2.0, 1.0), smooth_width=(0.1, 0.001)))
    assert [limit_factor(cfg, k) for k in range(9)] == [4.0] * 3 + [2.0] * 3 + [1.0] * 3
    w = [smooth_width(cfg, k) for k in range(9)]
    assert w[0] == pytest.approx(0.1) and w[-1] == pytest.approx(0.001)
    assert all(b < a for a, b in zip(w, w[1:]))  # geometric, decreasing
    for bad in ((2.0,), (0.5, 1.0), ()):
        with pytest.raises(ValueError, match="TuneConfig.limit_schedule"):
            TuneConfig(**dict(TINY, limit_schedule=bad))


# a 0.2 s dive through the admissible servos, so that the admissible path is exercised in seconds
SHORT_ADMISSIBLE = dict(name="short_admissible", duration=0.2, horizon=0.3)


def _short_admissible_cfg(**kw):
    from scvjax.study.scenario import ADMISSIBLE
    sc = dict(ADMISSIBLE.to_dict(), **SHORT_ADMISSIBLE)
    base = dict(scenario=sc, steps=4, batch=2, holdout=4, resample_every=100, optimizer=dict(learning_rate=0.05, warmup=1),
                remat=False, val_batch=2, val_every=1, checkpoint_every=100, limit_schedule=(3.0, 1.0))
    base.update(kw)
    return TuneConfig(**base)


@pytest.mark.slow  # 35 s; the keep-best bookkeeping also runs in test_admissible_tuning_reports_its_scenario and test_cli_end_to_end_and_gains_file_loads
def test_keep_best_returns_the_best_validation_gains_despite_a_poisoned_step(tmp_path, monkeypatch):
    """A step that wrecks the gains (G scaled far off) must not be what the run returns."""
    import tuning.train as tr
    cfg = _short_admissible_cfg(backtrack=False)
    orig_jit = jax.jit

    res_clean = tr.tune(cfg, tmp_path / "clean", progress=False)
    # one validation per step and the start's (and the homotopy's moved start, where the start is dead)
    assert res_clean.best_step is not None and len([v for v in res_clean.validation if not v.get("homotopy")]) \
        == cfg.steps + 1

    calls = {"n": 0}

    def poisoning_jit(fn, *a, **k):
        f = orig_jit(fn, *a, **k)
        if getattr(fn, "__name__", "") != "update":
            return f

        def g(grad, opt_state, raw, lr_scale):
            new_raw, st, gn = f(grad, opt_state, raw, lr_scale)
            calls["n"] += 1
            if calls["n"] == cfg.steps:  # the last step: wreck the gains
                new_raw = dict(new_raw, G=dict(new_raw["G"], left=new_raw["G"]["left"] * 1e3))
            return new_raw, st, gn
        return g
    monkeypatch.setattr(tr.jax, "jit", poisoning_jit)
    res = tr.tune(cfg, tmp_path / "poisoned", progress=False)
    monkeypatch.setattr(tr.jax, "jit", orig_jit)
    costs = [v["cost"] for v in res.validation]
    assert costs[-1] > min(costs)                  # the poisoned step is worse on validation
    best = int(np.argmin(costs))
    assert res.best_step == res.validation[best]["step"] != cfg.steps
    assert res.history[-1]["val_cost"] == costs[-1]
    # the returned gains are those validated at best_step (the clean run's, up to that step)
    if res.best_step == res_clean.best_step:
        for a, b in zip(jax.tree_util.tree_leaves(res.params), jax.tree_util.tree_leaves(res_clean.params)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.max(np.abs(np.asarray(res.params.G[:, :2]))) < 1e3  # not the wrecked G (|G_left| ~ 5e3-7.5e4)


@pytest.mark.slow  # 21 s; test_cli_end_to_end_and_gains_file_loads covers the report in the default suite
def test_admissible_tuning_reports_its_scenario(tmp_path):
    from tuning.report import compare
    cfg = _short_admissible_cfg(steps=2)
    res = tune(cfg, tmp_path, progress=False)
    assert [h["limit_factor"] for h in res.history] == [3.0, 1.0]
    rep = compare(res.start, res.params, res.config, cfg, cfg.objective_config)
    assert rep["scenario"]["name"] == "short_admissible" and rep["horizon_s"] == 0.3
    assert rep["rms_window_start_s"] == 0.2 and rep["saturation"] == "exact"
    for k in ("validity_rate", "success_rate", "stable_rate", "u_max_abs_per_input", "rate_max_abs_per_input"):
        assert k in rep["after"]
    if rep["after"]["u_max_abs_per_input"][0] is not None:
        assert max(rep["after"]["u_max_abs_per_input"]) <= 0.35 + 1e-12  # the exact clip in evaluation


def test_a_run_that_never_leaves_the_diverged_region_is_restarted_with_the_next_seed(tmp_path, monkeypatch):
    import tuning.train as train
    from tuning.train import TuneResult, never_escaped, tune_with_restarts
    cfg = TuneConfig(**dict(TINY, keep_best=True, val_batch=4, seed=5))
    calls = []

    def fake_tune(c, out, *, resume=False, **kw):  # seeds 5 and 6 never escape, 7 does
        calls.append((c.seed, out, resume))
        div = 4 if c.seed < 7 else 1
        return TuneResult(params=None, start=None, config=None, history=[], stopped=None,
                          validation=[dict(step=0, cost=1.0, diverged=4, accepted=True),
                                      dict(step=2, cost=1.0, diverged=div, accepted=True)])

    monkeypatch.setattr(train, "tune", fake_tune)
    seen = []
    res, last = tune_with_restarts(cfg, tmp_path, restarts=3, on_restart=lambda k, s: seen.append((k, s)))
    assert [c[0] for c in calls] == [5, 6, 7] and last.seed == 7 and not never_escaped(res, last)
    assert [c[1] for c in calls] == [tmp_path, tmp_path / "restart_1", tmp_path / "restart_2"]
    assert seen == [(1, 6), (2, 7)]
    calls.clear()
    res, last = tune_with_restarts(cfg, tmp_path, restarts=1)  # out of restarts: the last run is returned
    assert [c[0] for c in calls] == [5, 6] and never_escaped(res, last)
    calls.clear()
    (tmp_path / "restart_1").mkdir(exist_ok=True)
    (tmp_path / "restart_1" / "checkpoint.npz").write_bytes(b"")
    tune_with_restarts(cfg, tmp_path, restarts=2, resume=True)  # each run resumes where it has a checkpoint
    assert [(c[0], c[2]) for c in calls] == [(5, True), (6, True), (7, False)]
    calls.clear()
    tune_with_restarts(cfg, tmp_path, restarts=0)
    assert [c[0] for c in calls] == [5]
    with pytest.raises(ValueError, match="restarts: must be an int >= 0"):
        tune_with_restarts(cfg, tmp_path, restarts=-1)
    # no validations (keep_best off): never judged as not escaped, never restarted
    assert not never_escaped(TuneResult(None, None, None, [], None, validation=[]), cfg)


def test_scaled_term_moves_the_pareto_factor_from_the_effort_to_the_servo_term():
    import types
    from tuning.objective import sample_costs
    m = types.SimpleNamespace(ise_z=jnp.array([1.0, 2.0]), ise_theta=jnp.zeros(2), iae_z=jnp.zeros(2),
                              u_sq_int=jnp.array([[0.5, 0.5], [1.0, 0.0]]), u_dev_sq_int=jnp.zeros((2, 2)),
                              u_tv=jnp.zeros((2, 2)), u_excess_sq=jnp.zeros((2, 2)), x_excess_sq=jnp.zeros(2),
                              u_rate_sq_int=jnp.array([[3.0, 1.0], [2.0, 0.0]]))
    out = types.SimpleNamespace(metrics=m, diverged=jnp.zeros(2, bool), diverged_step=jnp.zeros(2, jnp.int32))
    effort = ObjectiveConfig(w_rate=0.1)
    servo = ObjectiveConfig(w_rate=0.1, scaled_term="servo")
    a, b = sample_costs(out, effort, 10, 4.0), sample_costs(out, servo, 10, 4.0)
    np.testing.assert_allclose(a.effort, [4.0, 4.0]) and np.testing.assert_allclose(a.servo, [0.4, 0.2])
    np.testing.assert_allclose(b.effort, [1.0, 1.0]) and np.testing.assert_allclose(b.servo, [1.6, 0.8])
    np.testing.assert_allclose(b.cost, [1.0 + 1.0 + 1.6, 2.0 + 1.0 + 0.8])
    with pytest.raises(ValueError, match="ObjectiveConfig.scaled_term"):
        ObjectiveConfig(scaled_term="servo")  # w_rate = 0: no servo term to scale
    with pytest.raises(ValueError, match="ObjectiveConfig.scaled_term"):
        ObjectiveConfig(w_rate=0.1, scaled_term="tracking")


def test_objective_soft_limits_take_inf_as_text_like_scenario_files():
    o = ObjectiveConfig(u_soft_limit=["inf", "inf"], x_soft_limit=["inf", 0.3, 10.0, 2.0])
    assert o.u_soft_limit == (math.inf, math.inf) and o.x_soft_limit == (math.inf, 0.3, 10.0, 2.0)
    with pytest.raises(ValueError, match="ObjectiveConfig.u_soft_limit"):
        ObjectiveConfig(u_soft_limit=["infinite", 1.0])


def test_settled_ise_term_weighs_the_rms_window_and_is_absent_at_zero():
    from scvjax.sim.metrics import MetricConfig
    from scvjax.study.uncertainty import grid_scenarios
    from tuning.objective import sample_costs, sim_for
    sc = grid_scenarios([0.0, 0.05], [0.1])
    x0 = np.asarray(sc.x0).copy()
    x0[1, 3] = 900.0  # the second sample diverges at once, before the window
    bad = sc._replace(x0=jnp.asarray(x0))
    sim = dataclasses.replace(sim_for(OBJ, SIM), metric_config=dataclasses.replace(
        sim_for(OBJ, SIM).metric_config, settle_time=0.05))
    on = dataclasses.replace(OBJ, w_ise_z_settled=1.0e4)

    def settled(G):
        out = batch_rollout(BASE.params._replace(G=G), bad, config=SMOOTH, sim=sim)
        return out, sample_costs(out, OBJ, sim.n_steps), sample_costs(out, on, sim.n_steps)
    out, off_c, on_c = jax.jit(settled)(BASE.params.G)
    m = out.metrics
    n_window = sum(1 for k in range(sim.n_steps) if k * sim.dt >= 0.05 - 1e-9 * sim.dt)
    assert bool(out.diverged[1]) and not bool(out.diverged[0]) and 0 < n_window < sim.n_steps
    np.testing.assert_allclose(m.ise_z_settled[0], m.rms_z_settled[0] ** 2 * n_window * sim.dt, rtol=1e-12)
    assert float(m.ise_z_settled[1]) == 0.0 and np.isnan(m.rms_z_settled[1])  # defined where the RMS is not
    np.testing.assert_allclose(on_c.tracking - off_c.tracking, 1.0e4 * m.ise_z_settled, rtol=1e-12, atol=0)
    # (its gradient through a sample diverging before the window: the slow test of diverging samples)
    # the weight at 0 leaves the dict, the config and the run's fingerprint as they were before the term
    assert "w_ise_z_settled" not in OBJ.to_dict() and on.to_dict()["w_ise_z_settled"] == 1.0e4
    assert ObjectiveConfig(**OBJ.to_dict()) == OBJ and ObjectiveConfig(**on.to_dict()) == on
    assert "w_ise_z_settled" not in TuneConfig(objective=OBJ, holdout=1).settings()["objective"]
    with pytest.raises(ValueError, match="ObjectiveConfig.w_ise_z_settled"):
        ObjectiveConfig(w_ise_z_settled=-1.0)

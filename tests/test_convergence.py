"""A tuner to trust: stop on convergence, never worse than the start, no dead starts, reproducible.

Most tests replace the run's loss and validation by synthetic ones (``_scripted``): the bookkeeping
of ``tuning.train.tune`` is under test, not the closed loop, and a run then takes well under a second.
"""
import dataclasses
import json

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from tuning.objective import CostTerms
from tuning.train import DEFAULT_TUNE_SPEC, Plateau, TuneConfig

# the paper scenario at 0.2 s (as tests/test_tuning.py's TINY), with keep-best validation every step
TINY = dict(scenario="paper", spec=dict(DEFAULT_TUNE_SPEC), steps=20, batch=2, horizon=0.2, checkpoint_every=100,
            holdout=4, resample_every=100, optimizer=dict(learning_rate=0.02, warmup=1), remat=False,
            val_batch=2, val_every=1)


def test_plateau_criterion_on_a_synthetic_sequence():
    pl = Plateau(patience=2, rtol=1e-3, max_reductions=1)
    costs = [10.0, 5.0, 4.999, 4.998, 3.0, 3.0, 3.0, 3.0, 3.0, 1.0]
    states = []
    st = pl.init()
    for c in costs:
        st = pl.update(st, c)
        states.append(st)
    # 4.999 and 4.998 are within 0.1 % of 5: no improvement; the second is a plateau -> a reduction
    assert [s.reduce for s in states] == [False, False, False, True, False, False, True, False, False, False]
    assert [s.converged for s in states].index(True) == 8  # patience 2 after the one reduction allowed
    assert states[-1].converged and states[3].best == 5.0 and states[4].best == 3.0
    assert pl.replay(costs) == states[-1]
    # an infinite cost (every sample diverged) never counts as an improvement, a finite one after it does
    st = pl.update(pl.update(pl.init(), float("inf")), 7.0)
    assert st.best == 7.0 and st.count == 0
    # no reduction allowed: converged at the first plateau
    st = Plateau(3, 0.0, 0).init()._replace(best=1.0, count=2)
    assert Plateau(3, 0.0, 0).update(st, 1.0).converged


def _scripted(monkeypatch, val_costs, val_div=None):
    """make_problem with a quadratic training loss and the validation costs ``val_costs`` (one per call;
    None: the real validation)."""
    import tuning.train as tr
    real = tr.make_problem
    calls = {"n": 0}

    def problem(cfg):
        prob = real(cfg)

        @jax.jit
        def vg(raw, samples, scale, lf, width):
            def f(r):
                loss = 1e-3 * sum(jnp.sum(x ** 2) for x in jax.tree_util.tree_leaves(r))
                z = jnp.zeros(cfg.batch)
                return loss, CostTerms(z, z, z, z, z, z, z > 0)
            return jax.value_and_grad(f, has_aux=True)(raw)

        def loss_fn(*a):
            return vg(*a)[0]
        loss_fn.value_and_grad = vg

        def val_fn(raw):
            i = calls["n"]
            calls["n"] += 1
            c = val_costs[min(i, len(val_costs) - 1)]
            d = 0 if val_div is None else val_div[min(i, len(val_div) - 1)]
            return jnp.asarray(c), jnp.asarray(d)
        return prob._replace(loss_fn=loss_fn, val_fn=prob.val_fn if val_costs is None else val_fn)
    monkeypatch.setattr(tr, "make_problem", problem)
    return calls


def test_a_run_stops_on_a_plateau_at_the_expected_step(tmp_path, monkeypatch):
    import tuning.train as tr
    # validations at steps 0..: 5 4 3 3 3 | 3 3 -> a reduction at step 4 (patience 2), converged at step 6
    _scripted(monkeypatch, [5.0, 4.0, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0])
    cfg = TuneConfig(**dict(TINY, plateau_patience=2, plateau_reductions=1))
    res = tr.tune(cfg, tmp_path, progress=False)
    assert res.converged and res.converged_step == 6 and len(res.history) == 6 and res.stopped is None
    assert [v.get("plateau") for v in res.validation] == [None] * 4 + ["reduce", None, "converged"]
    assert res.best_step == 2 and res.returned_start is False
    assert (tmp_path / "checkpoint.npz").exists()


def test_a_plateau_halves_the_step_size(tmp_path, monkeypatch):
    """The step-size multiplier passed to the optimiser's update: 1 until the reduction at step 4, 0.5 after."""
    import tuning.train as tr
    _scripted(monkeypatch, [5.0, 4.0, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0])
    seen = []
    orig_jit = jax.jit

    def recording_jit(fn, *a, **k):
        f = orig_jit(fn, *a, **k)
        if getattr(fn, "__name__", "") != "update":
            return f

        def g(grad, opt_state, raw, lr_scale):
            seen.append(float(lr_scale))
            return f(grad, opt_state, raw, lr_scale)
        return g
    monkeypatch.setattr(tr.jax, "jit", recording_jit)
    tr.tune(TuneConfig(**dict(TINY, plateau_patience=2, plateau_reductions=1, plateau_factor=0.5)), tmp_path,
            progress=False)
    assert seen == [1.0] * 4 + [0.5] * 2  # steps 0-3, then 4-5 after the reduction at the validation of step 4


def test_a_resumed_run_rebuilds_the_plateau_state(tmp_path, monkeypatch):
    import tuning.train as tr
    costs = [5.0, 4.0, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0]
    cfg = TuneConfig(**dict(TINY, plateau_patience=2, plateau_reductions=1, checkpoint_every=1))
    _scripted(monkeypatch, costs)
    full = tr.tune(cfg, tmp_path / "a", progress=False)

    class Stop(Exception):
        pass

    def interrupt(step):
        if step == 5:  # after the reduction at step 4, and the checkpoint of step 5
            raise Stop
    calls = _scripted(monkeypatch, costs)
    with pytest.raises(Stop):
        tr.tune(cfg, tmp_path / "b", progress=False, on_step=interrupt)
    calls["n"] = 6  # the validations of steps 0-5 are in the checkpoint: the next one is step 6's
    res = tr.tune(cfg, tmp_path / "b", resume=True, progress=False)
    assert res.converged_step == full.converged_step == 6
    assert res.validation == full.validation
    for a, b in zip(jax.tree_util.tree_leaves(res.params), jax.tree_util.tree_leaves(full.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a converged run resumed again takes no step
    again = tr.tune(cfg, tmp_path / "b", resume=True, progress=False)
    assert again.converged_step == 6 and again.history == res.history


def test_a_run_that_hits_its_budget_is_not_converged(tmp_path, monkeypatch):
    import tuning.train as tr
    _scripted(monkeypatch, list(np.geomspace(10.0, 1.0, 30)))  # improves by > 0.1 % at every validation
    cfg = TuneConfig(**dict(TINY, steps=8, plateau_patience=2))
    res = tr.tune(cfg, tmp_path, progress=False)
    assert not res.converged and res.converged_step is None and len(res.history) == 8
    assert res.best_step == 8 and res.returned_start is False
    from tuning.__main__ import convergence_line
    assert convergence_line(res, cfg) == "stopped on its budget of 8 steps, NOT converged"
    off = dataclasses.replace(cfg, plateau_patience=0)
    assert "NOT converged (the convergence test is off: --patience 0)" in convergence_line(res, off)


def test_the_start_is_returned_when_no_validation_beats_it(tmp_path, monkeypatch):
    import tuning.train as tr
    # every validation after the start is worse, some of them diverging more (the backtrack path)
    _scripted(monkeypatch, [1.0, 2.0, 3.0, 1.5, 4.0, 1.0], val_div=[0, 0, 1, 0, 2, 0])
    cfg = TuneConfig(**dict(TINY, steps=5))
    res = tr.tune(cfg, tmp_path, progress=False)
    assert res.returned_start is True and res.best_step == 0
    assert [v["accepted"] for v in res.validation] == [True, True, False, True, False, True]
    for a, b in zip(jax.tree_util.tree_leaves(res.params), jax.tree_util.tree_leaves(res.start)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_an_early_stop_returns_the_best_validated_gains_not_the_last(tmp_path, monkeypatch):
    import tuning.train as tr
    calls = _scripted(monkeypatch, [1.0, 2.0, 3.0])
    real = tr.make_problem

    def nan_after_two(cfg):
        prob = real(cfg)
        vg = prob.loss_fn.value_and_grad
        n = {"k": 0}

        def bad(*a):
            n["k"] += 1
            (loss, terms), g = vg(*a)
            if n["k"] > 2:
                g = jax.tree_util.tree_map(lambda x: x * jnp.nan, g)
            return (loss, terms), g
        loss_fn = prob.loss_fn
        loss_fn.value_and_grad = bad
        return prob._replace(loss_fn=loss_fn)
    monkeypatch.setattr(tr, "make_problem", nan_after_two)
    cfg = TuneConfig(**dict(TINY, steps=10, optimizer=dict(TINY["optimizer"], max_nonfinite=2)))
    res = tr.tune(cfg, tmp_path, progress=False)
    assert res.stopped is not None and "best validated gains are kept" in res.stopped
    assert res.returned_start is True and calls["n"] == 5  # start + 4 steps
    for a, b in zip(jax.tree_util.tree_leaves(res.params), jax.tree_util.tree_leaves(res.start)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("kw,match", [
    (dict(steps=10, val_every=5, plateau_patience=3), r"TuneConfig.plateau_patience \(--patience\): 3 validations "
                                                      r"every 5 steps \(15 steps\) is longer than the budget of "
                                                      r"steps=10 \(--steps\)"),
    (dict(plateau_patience=2, keep_best=False), r"TuneConfig.plateau_patience \(--patience\).*keep_best=True"),
    (dict(plateau_patience=-1), r"TuneConfig.plateau_patience: must be an int >= 0"),
    (dict(plateau_factor=1.0), r"TuneConfig.plateau_factor: must be in \(0, 1\)"),
    (dict(plateau_rtol=-0.1), r"TuneConfig.plateau_rtol"),
    (dict(plateau_reductions=1.5), r"TuneConfig.plateau_reductions"),
    (dict(homotopy="ramp"), r"TuneConfig.homotopy"),
])
def test_bad_convergence_settings_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        TuneConfig(**kw)


def test_cli_refuses_a_patience_longer_than_the_budget(tmp_path, capsys):
    from tuning.__main__ import main
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "x"), "--steps", "10", "--patience", "3"])
    assert "--patience" in capsys.readouterr().err
    assert not (tmp_path / "x" / "checkpoint.npz").exists()
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "y"), "--homotopy", "ramp"])
    assert "--homotopy" in capsys.readouterr().err


def test_the_cli_default_patience_and_old_checkpoints():
    """The convergence test is on by default when it fits the budget; its fields stay out of the
    fingerprint when off, so a checkpoint written before they existed resumes."""
    import argparse
    from tuning.__main__ import DEFAULT_PATIENCE, default_patience
    args = argparse.Namespace(resume=False, out=None)
    assert default_patience(TuneConfig(), args) == DEFAULT_PATIENCE
    assert default_patience(TuneConfig(steps=10), args) == 0
    assert default_patience(TuneConfig(keep_best=False), args) == 0
    s = TuneConfig().settings()
    assert not any(k.startswith("plateau") for k in s) and "homotopy" not in s
    on = TuneConfig(plateau_patience=3).settings()
    assert on["plateau_patience"] == 3 and on["plateau_reductions"] == 2
    assert TuneConfig(homotopy="none").settings()["homotopy"] == "none"


def test_the_validation_batch_defaults_to_the_scenarios():
    from tuning.train import DEFAULT_VAL_BATCH, SCENARIO_VAL_BATCH
    assert TuneConfig().val_batch == SCENARIO_VAL_BATCH["admissible"] == 128
    assert TuneConfig(scenario="sensed").val_batch == TuneConfig(scenario="paper").val_batch == DEFAULT_VAL_BATCH
    assert TuneConfig(val_batch=8).val_batch == 8  # an explicit value wins
    cfg = TuneConfig()  # resolved on construction: the dict (and a resumed run) carries the number
    assert cfg.to_dict()["val_batch"] == 128 and TuneConfig.from_dict(cfg.to_dict()).settings() == cfg.settings()
    with pytest.raises(ValueError, match="TuneConfig.val_batch"):
        TuneConfig(val_batch=0)


def test_a_start_that_diverges_on_every_sample_is_moved_out_by_the_homotopy(tmp_path, monkeypatch):
    """``recommended`` on ``admissible`` cut at 3 s: its adapted switching gain stays far below the
    fixed-gain twin's and all 4 validation samples diverge (at 1.6-2.6 s); started as its twin it does
    not. The training loss is synthetic (the homotopy acts before the first step); the validation is real."""
    import tuning.train as tr
    from tuning.train import fixed_gain_twin_start
    _scripted(monkeypatch, None)
    base = dict(horizon=3.0, val_batch=4, batch=2, steps=1, val_every=1, remat=False, data_parallel=False,
                holdout=4, checkpoint_every=100)
    res = tr.tune(TuneConfig(**base), tmp_path / "twin", progress=False)
    h = res.homotopy
    assert h["applied"] and h["method"] == "fixed_gain_twin" and h["start_diverged"] == 4 == h["val_batch"]
    assert h["moved_diverged"] < 4 and h["moved_cost"] < h["start_cost"] and h["kept"] == "moved"
    assert [v["diverged"] for v in res.validation[:2]] == [4, h["moved_diverged"]]
    assert res.validation[1]["homotopy"] == "fixed_gain_twin" and not tr.never_escaped(res, TuneConfig(**base))
    assert res.returned_start is False  # the moved start beat the dead one
    # the switching gain at the start input is the twin's fixed gamma
    prob = tr.make_problem(TuneConfig(**base))
    moved = fixed_gain_twin_start(prob.raw0, prob.base, np.zeros(4), prob.reference)
    from scvjax.control import rbf
    p = prob.base.params
    gamma0 = float(jnp.sum(moved["w0"] * rbf.features(jnp.zeros(4) * p.input_scale, p.centres, p.widths)))
    assert gamma0 == pytest.approx(float(p.fixed_gamma), rel=1e-12)
    # homotopy 'none': the dead start is kept and the record says so
    res = tr.tune(TuneConfig(**base, homotopy="none"), tmp_path / "none", progress=False)
    assert res.homotopy["applied"] is False and [v["diverged"] for v in res.validation] [:1] == [4]
    assert not any(v.get("homotopy") for v in res.validation)
    # a start that does not diverge everywhere is left alone
    res = tr.tune(TuneConfig(**dict(base, horizon=1.0)), tmp_path / "alive", progress=False)
    assert res.homotopy is None and not any(v.get("homotopy") for v in res.validation)


def _cli_config(tmp_path, **kw):
    f = tmp_path / f"c{len(list(tmp_path.glob('c*.json')))}.json"
    f.write_text(json.dumps(dict(TINY, steps=3, checkpoint_every=1, **kw)))
    return f


@pytest.mark.slow  # 22 s: two CLI runs (the default suite stays within 5 min on 2 cores)
def test_cli_exits_3_when_no_step_beats_the_start(tmp_path, capsys):
    """A learning rate so large that every step wrecks the gains: the start is returned, said, exit 3."""
    from tuning.__main__ import main
    cfg = _cli_config(tmp_path, optimizer=dict(learning_rate=20.0, schedule="constant", clip_norm=1.0))
    out = tmp_path / "worse"
    assert main(["--out", str(out), "--config", str(cfg), "--no-progress", "--patience", "0", "--population", "1"]) == 3
    err = capsys.readouterr().err
    assert "no validation beat the start" in err and "exit status 3 (pass --allow-worse to accept)" in err
    hist = json.loads((out / "history.json").read_text())
    assert hist["returned_start"] is True and hist["best_step"] == 0
    assert all(v["cost"] > hist["validation"][0]["cost"] for v in hist["validation"][1:])
    rep = json.loads((out / "report.json").read_text())
    assert rep["returned_start"] is True and rep["improvement"] == 1.0
    assert "the returned gains are the start" in (out / "report.md").read_text()
    from scvjax.control.gains_io import load_gains
    import scvjax
    start = scvjax.get_preset("recommended").params
    for a, b in zip(jax.tree_util.tree_leaves(load_gains(out / "gains.json").params), jax.tree_util.tree_leaves(start)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # asked to accept it: exit 0, the same warning without the exit
    assert main(["--out", str(tmp_path / "ok"), "--config", str(cfg), "--no-progress", "--patience", "0",
                 "--population", "1", "--allow-worse"]) == 0
    err = capsys.readouterr().err
    assert "no validation beat the start" in err and "exit status 3" not in err


def test_the_same_command_twice_gives_identical_gains_and_history(tmp_path):
    from tuning.__main__ import main
    cfg = _cli_config(tmp_path)
    outs = [tmp_path / "one", tmp_path / "two"]
    for out in outs:
        assert main(["--out", str(out), "--config", str(cfg), "--no-progress", "--patience", "1",
                     "--allow-worse"]) in (0, 3)
    for f in ("gains.json", "history.json"):
        assert (outs[0] / f).read_bytes() == (outs[1] / f).read_bytes(), f
    hist = json.loads((outs[0] / "history.json").read_text())
    assert "tune_wall_s" not in hist and not any("step_time_s" in h for h in hist["history"])
    assert {"converged", "converged_step", "returned_start", "homotopy", "budget_steps"} <= set(hist)
    assert (outs[0] / "timing.json").read_bytes() != (outs[1] / "timing.json").read_bytes()


def test_a_population_of_k_equals_k_separate_runs(tmp_path, monkeypatch):
    """K members in one vmapped program against K runs of tune, same seeds, same starts: 1e-12.
    The flat batch's block is capped (block_size, thresholds lowered here) and the single runs' is not:
    the block changes the rounding only."""
    import tuning.train as tr
    from tuning.train import member_configs, tune, tune_population
    monkeypatch.setattr(tr, "SHORT_BLOCKS_ABOVE", 2)
    monkeypatch.setattr(tr, "SHORT_BLOCK", 4)
    blocks, training_sim = [], tr.training_sim

    def spy(*a):
        sim = training_sim(*a)
        blocks.append(sim.record_every)
        return sim
    monkeypatch.setattr(tr, "training_sim", spy)
    cfg = TuneConfig(**dict(TINY, steps=4, val_every=2, data_parallel=False, plateau_patience=1,
                            plateau_reductions=0, optimizer=dict(learning_rate=0.05, warmup=1)))
    pop = tune_population(cfg, 3, start_jitter=0.05)  # members 1 and 2 from jittered starts
    devices = max(d for d in range(1, len(jax.local_devices()) + 1) if 3 * cfg.batch % d == 0)  # as it splits
    n_steps, per_device = training_sim(cfg).n_steps, 3 * cfg.batch // devices
    assert blocks[-1] == tr.block_size(n_steps, per_device) < tr.block_size(n_steps, cfg.batch) == blocks[0]
    assert len(pop.members) == 3 and [c.seed for c in pop.configs] == [0, 1, 2]
    assert [c.start_jitter for c in pop.configs] == [0.0, 0.05, 0.05]
    assert any(m.homotopy is not None and m.homotopy["applied"] for m in pop.members)  # member 1 starts dead
    for k, c in enumerate(member_configs(cfg, 3, 0.05)):
        one = tune(c, tmp_path / f"m{k}", progress=False)
        mem = pop.members[k]
        assert mem.best_step == one.best_step and mem.converged_step == one.converged_step
        assert len(mem.history) == len(one.history)
        for a, b in zip(jax.tree_util.tree_leaves(mem.params), jax.tree_util.tree_leaves(one.params)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)
        for va, vb in zip(mem.validation, one.validation):
            assert va["cost"] == pytest.approx(vb["cost"], rel=1e-12) and va["diverged"] == vb["diverged"]
            assert {k_: v for k_, v in va.items() if k_ != "cost"} == {k_: v for k_, v in vb.items() if k_ != "cost"}
        for ha, hb in zip(mem.history, one.history):
            assert ha["loss"] == pytest.approx(hb["loss"], rel=1e-12)
    # the members are compared (and the start with them) on one batch, the first member's: there member 0's
    # selection cost is its own best validation cost
    costs = pop.selection_costs
    assert costs[0] == pytest.approx(min(v["cost"] for v in pop.members[0].validation if v["best"]), rel=1e-12)
    assert pop.best == int(np.argmin(costs)) and pop.spread["best"] == min(costs)
    assert pop.spread["worst"] == max(costs) and pop.spread["median"] == float(np.median(costs))
    assert pop.start_cost == pop.members[0].validation[0]["cost"]
    with pytest.raises(ValueError, match=r"population \(--population\): must be an int >= 1"):
        tune_population(cfg, 0)
    with pytest.raises(ValueError, match=r"start_jitter \(--start-jitter\)"):
        tune_population(cfg, 2, start_jitter=-1.0)


@pytest.mark.slow  # 15 s: a CLI population run (the default suite stays within 5 min on 2 cores)
def test_cli_population(tmp_path, capsys):
    from tuning.__main__ import main
    cfg = _cli_config(tmp_path)
    out = tmp_path / "pop"
    assert main(["--out", str(out), "--config", str(cfg), "--no-progress", "--population", "2", "--patience", "0",
                 "--allow-worse"]) in (0,)
    hist = json.loads((out / "history.json").read_text())
    pop = hist["population"]
    assert pop["size"] == 2 and [m["seed"] for m in pop["members"]] == [0, 1]
    assert hist["config"]["seed"] == pop["best_seed"] == pop["best_member"] and hist["restart"] == 0
    assert pop["spread"]["best"] == min(m["selection_cost"] for m in pop["members"])
    assert pop["members"][0]["selection_cost"] == pytest.approx(pop["members"][0]["best_cost"], rel=1e-12)
    assert json.loads((out / "report.json").read_text())["population"] == pop
    assert "population of 2: best member" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "x"), "--population", "0"])
    assert "--population: must be an int >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "x"), "--population", "2", "--restarts", "1"])
    assert "--restarts with --population" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "x"), "--start-jitter", "0.1"])
    assert "--start-jitter: jitters the members 1..K-1 of a population" in capsys.readouterr().err


@pytest.mark.slow  # 13 s; test_a_population_of_k_equals_k_separate_runs covers populations in the default suite
def test_a_population_never_returns_worse_than_the_start(tmp_path, monkeypatch):
    """Steps so large that every member ends worse than the start on the common batch: the best
    member's result is the start, bit for bit."""
    import tuning.train as tr
    cfg = TuneConfig(**dict(TINY, steps=2, data_parallel=False, optimizer=dict(learning_rate=20.0, schedule="constant")))
    pop = tr.tune_population(cfg, 2)
    assert all(v["cost"] > pop.start_cost for m in pop.members for v in m.validation[1:])
    assert min(pop.selection_costs) >= pop.start_cost
    best = pop.members[pop.best]
    assert best.returned_start is True and best.best_step == 0 and best.params is best.start


def test_a_jittered_start_is_drawn_from_the_seed_and_returned_as_the_start(tmp_path, monkeypatch):
    import tuning.train as tr
    from tuning.train import make_problem
    prob = make_problem(TuneConfig(**TINY))
    base = prob.raw0
    # the sampler: redraw 0 is the block's batch (as before), redraw r a fresh one (after r skipped steps)
    x0, x00, x1 = (np.asarray(prob.sampler(0, r).x0) for r in (0, 0, 1))
    assert np.array_equal(x0, x00) and np.array_equal(x0, np.asarray(prob.sampler(1).x0))
    assert not np.array_equal(x0, x1)
    a, b = (make_problem(TuneConfig(**dict(TINY, start_jitter=0.1, seed=s))).raw0 for s in (3, 3))
    c = make_problem(TuneConfig(**dict(TINY, start_jitter=0.1, seed=4))).raw0
    la, lb, lc, l0 = (jax.flatten_util.ravel_pytree(r)[0] for r in (a, b, c, base))
    assert np.array_equal(la, lb) and not np.array_equal(la, lc)  # from the seed, deterministic
    d = np.asarray(la - l0)
    assert 0.05 < d.std() < 0.2 and abs(d.mean()) < 0.05
    assert TuneConfig(**dict(TINY, start_jitter=0.1)).settings()["start_jitter"] == 0.1
    assert "start_jitter" not in TuneConfig(**TINY).settings()
    with pytest.raises(ValueError, match="TuneConfig.start_jitter"):
        TuneConfig(**dict(TINY, start_jitter=-0.1))
    # no validation beats the jittered start: the returned gains are that start (not the unjittered one)
    _scripted(monkeypatch, [1.0, 2.0, 3.0])
    cfg = TuneConfig(**dict(TINY, steps=2, start_jitter=0.1, seed=3))
    res = tr.tune(cfg, tmp_path, progress=False)
    assert res.returned_start is True
    want = tr.from_raw(a, res.start)
    for x, y in zip(jax.tree_util.tree_leaves(res.params), jax.tree_util.tree_leaves(want)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_population_loss_refuses_bad_blocks_before_any_rollout():
    from tuning.objective import ObjectiveConfig, population_loss
    from tuning.train import population_validation_cost
    kw = dict(config=None, sim=None, obj=ObjectiveConfig())
    with pytest.raises(ValueError, match=r"population_loss.members"):
        population_loss({}, {"x0": np.zeros((4, 4))}, members=0, **kw)
    with pytest.raises(ValueError, match=r"the 3 samples must be 2 \(members\) blocks"):
        population_loss({}, {"x0": np.zeros((3, 4))}, members=2, **kw)
    with pytest.raises(ValueError, match=r"population_loss.effort_scales: one factor per member, shape \(2,\)"):
        population_loss({}, {"x0": np.zeros((4, 4))}, members=2, effort_scales=np.ones(3), **kw)
    with pytest.raises(ValueError, match=r"population_validation_cost: a tuned estimator"):
        population_validation_cost({"estimator": {}}, None, None, None, members=1, **kw)


def test_population_loss_with_effort_factors_equals_each_members_own_loss_and_gradient():
    """tuning.pareto's flat batch: K members with their own effort factors, split over the devices, against
    K calls of training_loss / validation_cost with that member's factor (values 1e-12, gradients 1e-10)."""
    from tuning import train as tr
    cfg = TuneConfig(**dict(TINY, data_parallel=False))
    prob = tr.make_problem(cfg)
    K, lam = 2, jnp.asarray([0.5, 4.0])
    raws = [prob.raw0, tr.jittered(prob.raw0, 0.05, 1)]
    samples = prob.sampler(0)
    mesh = tr.mesh_dividing(K * cfg.batch)
    sim = tr.training_sim(cfg, K * cfg.batch // (1 if mesh is None else len(mesh.devices)))
    statics = dict(config=prob.train_config, obj=prob.objective)
    args = (prob.base.params, tr.flat_batch([samples] * K, mesh), prob.reference, 1.0, 1.0, 0.01, lam)

    def total(r):
        losses, terms = tr.population_training_loss(r, *args, members=K, sim=sim, mesh=mesh, **statics)
        return jnp.sum(losses), losses
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *raws)
    (_, losses), g = jax.value_and_grad(total, has_aux=True)(stacked)
    vcost, vdiv = tr.population_validation_cost(stacked, prob.base.params, tr.flat_batch([prob.val_samples] * K),
                                                prob.reference, lam, members=K, config=prob.base.config,
                                                sim=prob.eval_sim, obj=prob.objective, mesh=None)
    for k in range(K):
        (one, _), gk = jax.value_and_grad(tr.training_loss, has_aux=True)(
            raws[k], prob.base.params, samples, prob.reference, 1.0, 1.0, 0.01, lam[k], sim=prob.train_sim, **statics)
        assert float(losses[k]) == pytest.approx(float(one), rel=1e-12)
        for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(gk)):
            np.testing.assert_allclose(np.asarray(a)[k], np.asarray(b), rtol=1e-10, atol=1e-14)
        c, d = tr.validation_cost(raws[k], prob.base.params, prob.val_samples, prob.reference, lam[k],
                                  config=prob.base.config, sim=prob.eval_sim, obj=prob.objective)
        assert float(vcost[k]) == pytest.approx(float(c), rel=1e-12) and int(vdiv[k]) == int(d)
    assert float(losses[0]) != pytest.approx(float(losses[1]), rel=1e-6)  # the factors (and starts) matter

"""The comparison studies (compare_controllers, pareto, frontier) tune to convergence by default, with a step
budget as a guard; the equal-budget mode stays a flag; a run cut by its guard is reported as not converged.

The fast tests replace the tuner's run (``tuning.train.tune``, ``tuning.pareto.pareto_front``) and the held-out
evaluation by stand-ins that return what a run would (real gains, a history of steps, converged or not), so that
the studies' bookkeeping is checked in seconds; the plateau loop of ``tuning.pareto`` is checked on a toy
problem; one slow test runs the real tuner end to end.
"""
import json
import math
import time
import types
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import pytest

import scvjax
from tuning.train import TuneResult

TINY_GRID = ["--grid", "-0.1", "0.1", "2", "0", "0", "1"]


def _by_folder(cfg):
    return Path(cfg.gains).parent.name  # compare_controllers: DIR/<family>/start.json


def _fake_tune(converge_at, calls, sleep=0.0, family=_by_folder):
    """A stand-in for tuning.train.tune: ``converge_at[family(cfg)]`` is the step at which the plateau
    criterion would declare convergence (None: never, the run uses its whole budget)."""
    def tune(cfg, out_dir, progress=False, on_progress=None, **kw):
        from scvjax.control.gains_io import load_gains
        start = load_gains(cfg.gains) if cfg.gains is not None else scvjax.get_preset(cfg.preset)
        fam = family(cfg)
        calls.append(dict(family=fam, steps=cfg.steps, patience=cfg.plateau_patience, val_every=cfg.val_every))
        at = converge_at.get(fam)
        converged = bool(cfg.plateau_patience) and at is not None and at <= cfg.steps
        n = at if converged else cfg.steps
        history = []
        for i in range(n):
            if sleep:
                time.sleep(sleep)
            history.append(dict(step=i, loss=1.0, step_time_s=0.01))
            if on_progress is not None:
                on_progress(history[-1])
        return TuneResult(params=start.params, start=start.params, config=start.config, history=history, stopped=None,
                          best_step=n, validation=[dict(step=0, cost=1.0, diverged=0, accepted=True, best=True)],
                          converged=converged, converged_step=n if converged else None, returned_start=False)
    return tune


SUMMARY = dict(success_rate=1.0, stable_rate=1.0, validity_rate=1.0, robust_cost=1.0, ise_z_median=1e-6,
               rms_z_settled_median=1e-4, rms_z_settled_p95=2e-4, effort_mean=0.15, effort_above_start_mean=0.05,
               tv_median=0.8, u_max_abs_per_input=[0.3, 0.3], rate_max_abs_per_input=[1.0, 1.0],
               planing_fraction_median=0.0, planing_fraction_p95=0.0, stable_cx0_rel_range=[-0.1, 0.1],
               grid_diverged=[[False], [False]])


@pytest.fixture
def fake_compare(monkeypatch):
    """compare_controllers with a stand-in tuner and evaluation (no compilation): returns the tuner's calls."""
    import tuning.train
    from experiments import compare_controllers as cc
    calls = []

    def install(converge_at, sleep=0.0):
        monkeypatch.setattr(tuning.train, "tune", _fake_tune(converge_at, calls, sleep))
        monkeypatch.setattr(cc, "evaluate_family", lambda pre, *a: dict(
            summary=dict(SUMMARY), per_sample=dict(rms_z_settled=np.full(2, 1e-4), effort=np.full(2, 0.05))))
        monkeypatch.setattr(cc, "figures", lambda *a, **k: None)
        monkeypatch.setattr(scvjax, "rollout_batch", lambda *a, **k: dict(t=np.zeros((1, 2))))
        return calls
    return install


def test_compare_default_tunes_to_convergence_and_names_the_family_cut_by_its_guard(tmp_path, fake_compare):
    from experiments import compare_controllers as cc
    from experiments.families import CONVERGED_MAX_STEPS
    calls = fake_compare({"lqr": 40, "pid": None})  # the LQR converges at step 40; the PID never does
    out = tmp_path / "c"
    assert cc.main(["--out", str(out), "--families", "lqr,pid", "--holdout", "2", "--horizon", "0.05"] + TINY_GRID) == 0
    # the default: one run per family (no probe), the guard as the budget, the convergence test on
    assert [(c["family"], c["steps"], c["patience"]) for c in calls] == [("lqr", CONVERGED_MAX_STEPS, 3),
                                                                         ("pid", CONVERGED_MAX_STEPS, 3)]
    res = json.loads((out / "compare.json").read_text())
    assert res["budget_mode"] == "converged" and res["max_steps"] == CONVERGED_MAX_STEPS and "budget_s" not in res
    lqr, pid = res["families"]["lqr"], res["families"]["pid"]
    assert (lqr["converged"], lqr["converged_step"], lqr["steps"], lqr["steps_used"]) == (True, 40, 40, 40)
    assert (pid["converged"], pid["converged_step"], pid["steps"]) == (False, None, CONVERGED_MAX_STEPS)
    assert lqr["status"] == "converged at step 40" and pid["status"] == "budget, not converged"
    assert lqr["tune_wall_s"] >= 0 and lqr["per_step_s"] == pytest.approx(0.01)
    assert res["unconverged"] == ["pid"]
    md = (out / "compare.md").read_text()
    assert "| budget | converged | steps |" in md and "each tuned to convergence" in md
    rows = {ln.split("|")[1].strip(): ln for ln in md.splitlines() if "| tuned |" in ln}
    assert "| converged at step 40 | 40 |" in rows["LQR + integral"]
    assert "| **budget, not converged** | 300 |" in rows["cascade PID"]
    assert f"**Not converged: cascade PID reached the guard of {CONVERGED_MAX_STEPS} steps" in md
    hist = json.loads((out / "pid" / "history.json").read_text())
    assert hist["converged"] is False and hist["steps_used"] == CONVERGED_MAX_STEPS


def test_compare_says_when_every_family_converged(tmp_path, fake_compare):
    from experiments import compare_controllers as cc
    fake_compare({"lqr": 40, "pid": 75})
    out = tmp_path / "c"
    assert cc.main(["--out", str(out), "--families", "lqr,pid", "--holdout", "2", "--horizon", "0.05",
                    "--max-steps", "100", "--patience", "2"] + TINY_GRID) == 0
    res = json.loads((out / "compare.json").read_text())
    assert res["unconverged"] == [] and [r["steps"] for r in res["families"].values()] == [40, 75]
    assert (res["max_steps"], res["patience"]) == (100, 2)
    assert "Every family converged before the guard of 100 steps." in (out / "compare.md").read_text()


def test_compare_equal_budget_flag_keeps_the_former_mode(tmp_path, fake_compare):
    from experiments import compare_controllers as cc
    calls = fake_compare({"lqr": 8}, sleep=0.002)  # would converge, but the equal mode has the test off
    out = tmp_path / "c"
    assert cc.main(["--out", str(out), "--families", "lqr", "--holdout", "2", "--horizon", "0.05",
                    "--budget-mode", "equal", "--budget-s", "0.05"] + TINY_GRID) == 0
    probe, run = calls
    assert (probe["steps"], probe["patience"], run["patience"]) == (cc.PROBE_STEPS, 0, 0)
    res = json.loads((out / "compare.json").read_text())
    assert res["budget_mode"] == "equal" and res["budget_s"] == 0.05 and "unconverged" not in res
    r = res["families"]["lqr"]
    assert r["steps"] == run["steps"] == r["budget_steps"] >= 5 and r["converged"] is False
    assert r["status"] == "not tested (equal budget)" and r["probe_wall_s"] > 0
    md = (out / "compare.md").read_text()
    assert "each tuned with the same budget" in md and "| equal 0.05 s | not tested (equal budget) |" in md
    assert "equal-budget results, not converged ones" in md
    # --steps-from repeats it exactly, in the equal mode only (a converged run is refused)
    again = tmp_path / "again"
    calls.clear()
    assert cc.main(["--out", str(again), "--families", "lqr", "--holdout", "2", "--horizon", "0.05",
                    "--budget-mode", "equal", "--steps-from", str(out / "compare.json")] + TINY_GRID) == 0
    assert calls[1]["steps"] == r["steps"]


def test_compare_refuses_the_other_modes_flags_and_an_old_converged_file(tmp_path, capsys, fake_compare):
    from experiments import compare_controllers as cc
    fake_compare({"lqr": 20})
    for argv, msg in ((["--budget-s", "60"], "--budget-s: a setting of the equal-budget mode"),
                      (["--steps-from", "x.json"], "--steps-from: a setting of the equal-budget mode"),
                      (["--budget-mode", "equal", "--max-steps", "50"], "--max-steps: a setting of the converged"),
                      (["--budget-mode", "equal", "--patience", "2"], "--patience: a setting of the converged"),
                      (["--max-steps", "10"], "longer than the guard"), (["--patience", "0"], "--budget-mode equal")):
        with pytest.raises(SystemExit):
            cc.main(["--out", str(tmp_path / "o")] + argv)
        assert msg in capsys.readouterr().err, argv
    assert not (tmp_path / "o").exists()
    out = tmp_path / "c"
    assert cc.main(["--out", str(out), "--families", "lqr", "--holdout", "2", "--horizon", "0.05"] + TINY_GRID) == 0
    with pytest.raises(SystemExit):
        cc.main(["--out", str(tmp_path / "o"), "--budget-mode", "equal", "--steps-from", str(out / "compare.json")])
    assert "converged-mode run" in capsys.readouterr().err


def test_an_equal_budget_compare_json_of_before_the_modes_still_renders():
    from experiments import compare_controllers as cc
    src = Path(__file__).resolve().parent.parent / "docs" / "figures" / "controllers" / "sensed" / "compare.json"
    md = cc.markdown(json.loads(src.read_text()), "cmd")
    assert "| equal 60 s | not tested (equal budget) | 49 |" in md and "equal-budget results" in md


# ---- tuning.pareto: the plateau criterion per weighting ---------------------------------------------------

def test_pareto_front_converges_each_weighting_on_its_own_and_freezes_it(monkeypatch):
    """A toy problem: the validation cost max((a - 1)^2, floor) reaches its floor 0.5 quickly for the first
    weighting (a plateau: converged), never for the second (floor 0: still improving at the guard)."""
    from tuning import pareto, train

    class Terms(NamedTuple):  # the aux output of the loss: a pytree
        tracking: object
        effort: object
        servo: object
        diverged: object

    def loss(raws, base, samples, ref, scale, lf, width, lam, **kw):  # K members: losses (K,), terms (K B,), B = 1
        c = (raws["a"] - 1.0) ** 2
        return c, Terms(tracking=c, effort=0.0 * c, servo=0.0 * c, diverged=jnp.zeros(c.shape, bool))

    def val(raws, base, samples, ref, lam, **kw):
        return jnp.maximum((raws["a"] - 1.0) ** 2, jnp.where(lam < 1.0, 0.5, 0.0)), jnp.zeros(lam.shape, int)

    cfg = train.TuneConfig(steps=60, plateau_patience=1, holdout=1)
    prob = types.SimpleNamespace(base=types.SimpleNamespace(params=None, config=None), raw0={"a": jnp.asarray(0.0)},
                                 opt=train.OptimizerConfig(learning_rate=0.02).build(cfg.steps), sampler=lambda s: None,
                                 reference=None, train_config=None, train_sim=None, objective=None, precision=None,
                                 val_samples=None, eval_sim=None)
    monkeypatch.setattr(train, "make_problem", lambda c: prob)
    monkeypatch.setattr(train, "population_training_loss", loss)
    monkeypatch.setattr(train, "population_validation_cost", val)
    monkeypatch.setattr(pareto, "from_raw", lambda raw, base: raw)
    res = pareto.pareto_front(cfg, [0.5, 2.0])
    assert res.converged == [True, False] and res.converged_step[1] is None and res.steps_used == 60
    k = res.converged_step[0]
    assert k % cfg.val_every == 0 and k < 60
    # after its convergence the first weighting is frozen: inactive, its step size halved twice before
    after = [h for h in res.history if h["step"] >= k]
    assert after and all(h["active"] == [False, True] for h in after)
    assert after[-1]["lr_scale"] == [0.25, 1.0]
    assert float(res.params[1]["a"]) > float(res.params[0]["a"])  # the second went on towards a = 1
    # both converged: the run stops before the guard
    monkeypatch.setattr(train, "population_validation_cost", lambda raws, base, s, r, lam, **kw: (
        jnp.maximum((raws["a"] - 1.0) ** 2, 0.5), jnp.zeros(lam.shape, int)))
    res = pareto.pareto_front(cfg, [0.5, 2.0])
    assert res.converged == [True, True] and res.steps_used == max(res.converged_step) < 60
    # the convergence test off (the equal mode): every weighting runs the whole budget, as before
    res = pareto.pareto_front(train.TuneConfig(steps=12, holdout=1), [0.5, 2.0])
    assert res.converged == [False, False] and res.steps_used == 12


def _fake_pareto_front(converge):
    """tuning.pareto.pareto_front's stand-in: weighting k converges at converge[k] (None: never)."""
    def front(cfg, factors, **kw):
        from scvjax.control.gains_io import load_gains
        from tuning.pareto import ParetoResult
        start = load_gains(cfg.gains)
        conv = [bool(cfg.plateau_patience) and c is not None for c in converge[:len(factors)]]
        used = cfg.steps if not all(conv) else max(converge[:len(factors)])
        return ParetoResult(factors=np.asarray(factors), params=[start.params] * len(factors),
                            best_step=[1] * len(factors), history=[], config=start.config, wall_s=0.5,
                            converged=conv, converged_step=[c if ok else None for c, ok in zip(converge, conv)],
                            steps_used=used)
    return front


def _fake_points(params, config, factors, best_steps, sc, scen, obj, trade="effort"):
    return [dict(factor=f, best_step=s, stable_rate=1.0, rms_z_settled_median=1e-4 * (i + 1), effort_mean=0.1 / (i + 1),
                 servo_rate_rms_median=1.0 / (i + 1), success_rate=1.0,
                 u_max_abs_per_input=None, rate_max_abs_per_input=None, validity_rate=1.0, planing_fraction_max=0.0,
                 dominated=False) for i, (f, s) in enumerate(zip(factors, best_steps))]


def test_pareto_cli_records_convergence_per_point_and_names_the_cut_weightings(tmp_path, monkeypatch):
    import tuning.pareto
    from experiments import pareto
    monkeypatch.setattr(tuning.pareto, "pareto_front", _fake_pareto_front([20, None, 35]))
    monkeypatch.setattr(pareto, "evaluate_points", _fake_points)
    monkeypatch.setattr(pareto, "_figures", lambda *a: None)
    out = tmp_path / "p"
    released = []  # each family's programs are dropped once its record is written (release_compiled)
    monkeypatch.setattr(pareto, "release_compiled",
                        lambda: released.append(sorted(json.loads((out / "pareto.json").read_text())["families"])))
    assert pareto.main(["--out", str(out), "--families", "lqr", "--factors", "0.1", "10", "3", "--holdout", "2"]) == 0
    assert released == [["lqr"]]
    res = json.loads((out / "pareto.json").read_text())
    assert res["budget_mode"] == "converged" and res["max_steps"] == 300 and res["unconverged"] == ["lqr"]
    fam = res["families"]["lqr"]
    assert [q["converged"] for q in fam["points"]] == [True, False, True]
    assert [q["steps_used"] for q in fam["points"]] == [20, 300, 35] and fam["steps_used"] == 300
    assert fam["unconverged_factors"] == [1.0] and fam["converged"] is False
    md = (out / "pareto.md").read_text()
    assert "| converged | steps |" in md and "| converged at step 20 | 20 |" in md
    assert "| **budget, not converged** | 300 |" in md
    assert "**Not converged (budget, not converged): LQR + integral at effort factors x1 reached the guard" in md
    # the equal-budget mode: the same steps for every weighting, the convergence test off
    eq = tmp_path / "e"
    assert pareto.main(["--out", str(eq), "--families", "lqr", "--factors", "0.1", "10", "3", "--holdout", "2",
                        "--budget-mode", "equal", "--steps", "7"]) == 0
    res = json.loads((eq / "pareto.json").read_text())
    assert res["budget_mode"] == "equal" and res["steps"] == 7 and "unconverged" not in res
    assert [q["status"] for q in res["families"]["lqr"]["points"]] == ["not tested (equal budget)"] * 3
    assert "Equal budget (7 steps for every weighting)" in (eq / "pareto.md").read_text()


def test_pareto_servo_trade_scales_the_servo_term_and_is_refused_without_one(tmp_path, monkeypatch, capsys):
    import tuning.pareto
    from experiments import pareto
    seen = []

    def front(cfg, factors, **kw):
        seen.append(cfg.objective_config)
        return _fake_pareto_front([5, 5])(cfg, factors, **kw)
    monkeypatch.setattr(tuning.pareto, "pareto_front", front)
    monkeypatch.setattr(pareto, "evaluate_points", _fake_points)
    monkeypatch.setattr(pareto, "_figures", lambda *a: None)
    out = tmp_path / "s"
    assert pareto.main(["--out", str(out), "--scenario", "sensed", "--families", "lqr", "--factors", "1", "10", "2",
                        "--holdout", "2", "--trade", "servo", "--within-authority", "--max-steps", "20"]) == 0
    assert seen[0].scaled_term == "servo" and seen[0].w_rate > 0
    res = json.loads((out / "pareto.json").read_text())
    assert res["trade"] == "servo" and res["within_authority"] is True
    md = (out / "pareto.md").read_text()
    assert md.startswith("# Tracking-servo-activity fronts on `sensed`") and "| servo factor |" in md
    with pytest.raises(SystemExit):  # admissible's objective has no servo term (w_rate = 0)
        pareto.main(["--out", str(tmp_path / "a"), "--families", "lqr", "--trade", "servo"])
    assert "--trade servo" in capsys.readouterr().err


# ---- frontier ---------------------------------------------------------------------------------------------

def test_frontier_cells_record_convergence_and_the_cut_cells_are_named(tmp_path, monkeypatch, capsys):
    import tuning.report
    import tuning.train
    from experiments import frontier
    calls = []
    # the RBF cells converge at step 2 of the quick guard of 3; the fixed-gain cells never do
    monkeypatch.setattr(tuning.train, "tune", _fake_tune({"recommended": 2, "recommended_no_rbf": None}, calls,
                                                         family=lambda cfg: cfg.preset))

    def evaluate(params, config, hold, sim, obj, reference=None):
        n = 4
        m = types.SimpleNamespace(rms_z_settled=np.full(n, 1e-3), in_validity=np.ones(n, bool),
                                  planing_time=np.zeros(n))
        return types.SimpleNamespace(diverged=np.zeros(n, bool), metrics=m), None, None
    monkeypatch.setattr(tuning.report, "evaluate", evaluate)
    monkeypatch.setattr(tuning.report, "summarize", lambda *a, **k: dict(
        validity_rate=1.0, success_rate=1.0, rms_z_settled=dict(median=1e-3, p95=2e-3)))
    monkeypatch.setattr(frontier, "_plots", lambda *a: None)
    out = tmp_path / "f"
    assert frontier.main(["--quick", "--out", str(out), "--no-progress"]) == 0
    assert {(c["steps"], c["patience"], c["val_every"]) for c in calls} == {(frontier.QUICK_MAX_STEPS, 1, 1)}
    s = json.loads((out / "frontier.json").read_text())
    assert s["settings"]["budget_mode"] == "converged" and s["settings"]["max_steps"] == frontier.QUICK_MAX_STEPS
    for c in s["cells"]:
        assert {"converged", "converged_step", "steps_used", "tune_wall_s", "status", "budget"} <= set(c)
        assert c["converged"] is (c["family"] == "rbf")
        assert c["steps_used"] == (2 if c["family"] == "rbf" else frontier.QUICK_MAX_STEPS)
    conv = s["convergence"]
    assert conv["converged_cells"] == 2 and sorted(conv["unconverged_cells"]) == [
        "U0.35_R10_T3_fixed", "U1_R10_T3_fixed"]
    md = (out / "frontier.md").read_text()
    assert "| converged | steps |" in md and md.count("**budget, not converged**") == 2
    assert "2 of 4 cells reached the guard of 3 steps without converging" in md
    assert "Not converged (budget, not converged): 2 of 4 cells" in capsys.readouterr().out
    # a resume with another budget would mix modes: refused before any cell
    with pytest.raises(SystemExit):
        frontier.main(["--quick", "--out", str(out), "--no-progress", "--resume", "--budget-mode", "equal"])
    assert "--resume" in capsys.readouterr().err
    # the equal-budget mode: the former fixed steps, the convergence test off
    calls.clear()
    eq = tmp_path / "e"
    assert frontier.main(["--quick", "--out", str(eq), "--no-progress", "--budget-mode", "equal"]) == 0
    assert {(c["steps"], c["patience"]) for c in calls} == {(frontier.QUICK_EQUAL_STEPS, 0)}
    s = json.loads((eq / "frontier.json").read_text())
    assert s["convergence"]["unconverged_cells"] == [] and s["settings"]["steps"] == frontier.QUICK_EQUAL_STEPS
    assert "not tested (equal budget)" in (eq / "frontier.md").read_text()


def test_frontier_objective_file_reaches_every_cell_and_bad_files_are_refused(tmp_path, monkeypatch, capsys):
    import tuning.report
    import tuning.train
    from experiments import frontier
    from tuning.objective import ObjectiveConfig
    seen = []
    fake = _fake_tune({"recommended": 2, "recommended_no_rbf": 2}, [], family=lambda cfg: cfg.preset)

    def tune(cfg, out_dir, **kw):
        seen.append(cfg.objective_config)
        return fake(cfg, out_dir, **kw)
    monkeypatch.setattr(tuning.train, "tune", tune)

    def evaluate(params, config, hold, sim, obj, reference=None):
        m = types.SimpleNamespace(rms_z_settled=np.full(4, 1e-3), in_validity=np.ones(4, bool), planing_time=np.zeros(4))
        return types.SimpleNamespace(diverged=np.zeros(4, bool), metrics=m), None, None
    monkeypatch.setattr(tuning.report, "evaluate", evaluate)
    monkeypatch.setattr(tuning.report, "summarize", lambda *a, **k: dict(
        validity_rate=1.0, success_rate=1.0, rms_z_settled=dict(median=1e-3, p95=2e-3)))
    monkeypatch.setattr(frontier, "_plots", lambda *a: None)
    f = tmp_path / "obj.json"  # the python -m tuning --config form, "inf" for infinity
    f.write_text(json.dumps({"objective": {"w_ise_z": 1000.0, "w_ise_z_settled": 1e5,
                                           "x_soft_limit": ["inf", 0.3, 10.0, 2.0]}}))
    out = tmp_path / "f"
    assert frontier.main(["--quick", "--out", str(out), "--no-progress", "--objective", str(f)]) == 0
    want = ObjectiveConfig(w_ise_z=1000.0, w_ise_z_settled=1e5, x_soft_limit=(math.inf, 0.3, 10.0, 2.0))
    assert len(seen) == 4 and all(o == want for o in seen)
    s = json.loads((out / "frontier.json").read_text())
    assert s["settings"]["objective"]["w_ise_z"] == 1000.0 and s["settings"]["objective"]["x_soft_limit"][0] == "inf"
    assert all(c["budget"]["objective"] == s["settings"]["objective"] for c in s["cells"])
    # a resume without the file would mix two objectives: refused before any cell
    with pytest.raises(SystemExit):
        frontier.main(["--quick", "--out", str(out), "--no-progress", "--resume"])
    assert "--resume" in capsys.readouterr().err
    # without the flag: ObjectiveConfig's defaults, and no objective entry (the records of earlier runs)
    seen.clear()
    assert frontier.main(["--quick", "--out", str(tmp_path / "d"), "--no-progress"]) == 0
    assert seen and all(o == ObjectiveConfig() for o in seen)
    assert "objective" not in json.loads((tmp_path / "d" / "frontier.json").read_text())["settings"]
    # bad files: refused naming the flag, before any cell
    seen.clear()
    for body, msg in ((json.dumps({"w_ise_z": -1.0}), "ObjectiveConfig.w_ise_z"), (json.dumps({"w_bogus": 1.0}), "w_bogus"),
                      ("[1, 2]", "must hold a JSON object"), ("{", "not valid JSON")):
        f.write_text(body)
        with pytest.raises(SystemExit):
            frontier.main(["--quick", "--out", str(tmp_path / "bad"), "--no-progress", "--objective", str(f)])
        err = capsys.readouterr().err
        assert "--objective" in err and msg in err, err
    with pytest.raises(SystemExit):
        frontier.main(["--quick", "--out", str(tmp_path / "bad"), "--no-progress", "--objective", str(tmp_path / "no")])
    assert "--objective: cannot read" in capsys.readouterr().err
    assert seen == []


# ---- end to end, the real tuner ---------------------------------------------------------------------------

@pytest.mark.slow  # 35-50 s on 2 cores (compilation of the LQR's closed-loop gradient)
def test_compare_with_the_real_tuner_reports_a_run_cut_by_its_guard(tmp_path):
    from experiments import compare_controllers as cc
    out = tmp_path / "c"
    # patience 1 needs 3 validations (15 steps) without an improvement: a guard of 5 steps always cuts the run
    assert cc.main(["--out", str(out), "--families", "lqr", "--horizon", "0.05", "--holdout", "2", "--batch", "2",
                    "--max-steps", "5", "--patience", "1"] + TINY_GRID) == 0
    res = json.loads((out / "compare.json").read_text())
    r = res["families"]["lqr"]
    assert (r["converged"], r["steps_used"], r["status"]) == (False, 5, "budget, not converged")
    assert res["unconverged"] == ["lqr"]
    assert "**budget, not converged**" in (out / "compare.md").read_text()


def test_release_compiled_drops_the_executables_and_the_comparison_calls_it_after_every_family(tmp_path,
                                                                                              fake_compare,
                                                                                              monkeypatch):
    # each family's compiled programs are dropped before the next compiles its own: a comparison of
    # nine families on `sensed` otherwise exhausts the process's map limit (vm.max_map_count) and dies
    import jax
    import jax.numpy as jnp
    from experiments import compare_controllers as cc
    from experiments._common import release_compiled
    f = jax.jit(lambda x: x + 1.0)
    f(jnp.ones(3))
    assert f._cache_size() == 1
    release_compiled()
    assert f._cache_size() == 0
    fake_compare({"lqr": 40, "pid": 40})
    released = []
    record = tmp_path / "c" / "compare.json"
    monkeypatch.setattr(cc, "release_compiled", lambda: released.append(sorted(json.loads(record.read_text())["families"])))
    assert cc.main(["--out", str(tmp_path / "c"), "--families", "lqr,pid", "--holdout", "2", "--horizon", "0.05"]
                   + TINY_GRID) == 0
    assert released == [["lqr"], ["lqr", "pid"]]  # after each family's record is written

"""python -m experiments.pareto --out DIR [--scenario admissible] [--families rbf,fixed,lqr,pid]
                               [--factors 0.1 100 5] [--trade effort|servo] [--within-authority]
                               [--max-steps 300] [--patience 3] [--holdout 256] [--quick]
                               [--budget-mode equal [--steps 30]]

The trade-off between tracking and control effort of every controller family, each traced in
one run (``tuning.pareto``): K weightings of the effort term (multipliers of the scenario's
w_effort, geometric from FACTOR_LO to FACTOR_HI) tuned at once, one tuner state per weighting
advanced in a single jitted step. Every family starts from its documented start
(``experiments.families.start_preset``), or with ``--start-from DIR`` from DIR/<family>/gains.json
(the gains ``experiments.compare_controllers`` tuned the same way for every family: a
family that does not fly yet, such as the RBF controller from ``recommended`` under the
admissible limits, diverges on every training sample, and all its weightings then follow the
same gradient, that of the divergence barrier), and gets the same budget, batch, samples and
weightings. The budget (``--budget-mode``): by default (converged) every weighting is tuned until
the tuner's plateau criterion declares it converged (``--patience P``: P validations, every 5
steps, without a 0.1 % improvement of its validation cost halve its step size; after 2 halvings
without one it is converged and frozen while the others go on), with ``--max-steps`` (default
300) as the guard of the run; a weighting that reaches the guard unconverged is reported as
"budget, not converged". ``--budget-mode equal`` is the former mode: every family and weighting
gets the same ``--steps`` (default 30), the convergence test off. Each weighting's best validated
gains are then evaluated under the exact laws on the same held-out samples: RMS depth error
after settling (median over stable samples) against
control effort above trim (mean int (u - u(0))^2 dt over stable samples). With ``--trade servo``
the factors multiply the servo-activity term instead (the objective's w_rate int rate^2 dt; a
scenario with sensors in the loop, such as ``sensed``, weighs it), and the front is RMS against
the median fin servo-rate RMS after settling: what noise and servo wear cost. The objective is the
scenario's with ``effort_about_start`` on: under gravity int u^2 dt is dominated by the trim
deflection every controller must hold, so its weight would trade tracking against a constant.

Writes DIR/pareto.json (per point: converged, converged_step; per family: steps_used, tune wall
time; ``unconverged``: the families with a weighting that reached the guard unconverged),
DIR/pareto.md (one row per point, with the columns converged and steps), DIR/pareto.png (the
fronts overlaid), DIR/pareto_by_family.png (one panel per family, points labelled by their
factor; dominated points hollow) and DIR/manifest.json (the command and the files; --replot and
--reevaluate redraw and re-evaluate a finished run in place and leave its manifest).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import jax
import numpy as np

from experiments._cli import command_line, finish, out_flag, quick_flag, scenario_flag, seed_flag, setup
from experiments._common import read_json, release_compiled
from experiments.families import (COLORS, FAMILY_STARTS, LABELS, add_budget_arguments, check_budget_arguments,
                                  parse_families, start_preset, status_text)
from scvjax.outputs import check_out_dir, save_figure, write_json


TRADES = ("effort", "servo")
X_KEY = {"effort": "effort_mean", "servo": "servo_rate_rms_median"}
X_LABEL = {"effort": "control effort above trim: mean int (u - u(0))^2 dt (rad^2 s)",
           "servo": "fin servo-rate RMS after settling, median (rad/s)"}


def build_parser():
    ap = argparse.ArgumentParser(prog="python -m experiments.pareto",
                                 description="Tracking-effort Pareto fronts of the controller families, each traced "
                                             "by tuning K weightings at once (by default each to convergence, with a "
                                             "step budget as a guard; --budget-mode equal: the same steps for all).",
                                 parents=[out_flag("results/pareto", help="output folder (default results/pareto)"),
                                          scenario_flag("admissible", help="scenario name or JSON file (default "
                                                                           "admissible)"),
                                          seed_flag(0, help="seed of the training samples (default 0)"),
                                          quick_flag(help="a smoke run: a guard of 5 steps and patience 1 (equal mode: "
                                                          "3 steps), 3 weightings, 16 held-out samples, a horizon 0.5 s "
                                                          "past the RMS window's start")])
    ap.add_argument("--families", default="rbf,fixed,lqr,pid",
                    help=f"comma-separated families among {','.join(FAMILY_STARTS)} (default rbf,fixed,lqr,pid)")
    ap.add_argument("--factors", type=float, nargs=3, default=(0.1, 100.0, 5), metavar=("LO", "HI", "K"),
                    help="K multipliers of the weight --trade names, geometric from LO to HI (default 0.1 100 5)")
    ap.add_argument("--trade", choices=TRADES, default="effort",
                    help="the term the factors multiply, traded against tracking: effort (control effort above "
                         "trim, the default) or servo (servo activity, the objective's w_rate int rate^2 dt: needs a "
                         "scenario whose objective has w_rate > 0, such as sensed); the front's x axis follows: "
                         "effort above trim, or the median fin servo-rate RMS after settling")
    ap.add_argument("--within-authority", action="store_true",
                    help="train on samples whose true plant can fly the path within the servo limits (python -m "
                         "tuning --within-authority); the held-out points cover every sample")
    add_budget_arguments(ap, equal_budget="the same --steps steps for every family and weighting")
    ap.add_argument("--steps", type=int, default=None,
                    help="with --budget-mode equal: tuning steps of every weighting (default 30)")
    ap.add_argument("--start-from", type=Path, default=None,
                    help="start each family from DIR/<family>/gains.json (e.g. the tuned gains of "
                         "experiments.compare_controllers) instead of its documented start")
    ap.add_argument("--batch", type=int, default=16, help="training samples per step (default 16)")
    ap.add_argument("--holdout", type=int, default=256, help="held-out evaluation samples (default 256)")
    ap.add_argument("--holdout-seed", type=int, default=7_000_003, help="seed of the held-out samples")
    ap.add_argument("--replot", action="store_true", help="only redraw the figures from OUT/pareto.json")
    ap.add_argument("--reevaluate", action="store_true",
                    help="only evaluate the saved gains of every point again (OUT/<family>/gains_factor_<k>.json) on "
                         "the held-out samples of OUT/pareto.json, and redraw (no tuning)")
    return ap


def main(argv=None):
    ap = build_parser()
    args = ap.parse_args(argv)
    setup(precision="float64")
    if args.reevaluate:
        return _reevaluate(args, ap)
    if args.replot:
        result = read_json(args.out / "pareto.json", ap, "--replot")
        _figures(args.out, result)
        print(f"wrote {args.out / 'pareto.png'} and {args.out / 'pareto_by_family.png'}")
        return 0
    fams = parse_families(args.families, ap)
    if args.quick:
        args.holdout, args.factors = 16, (0.1, 10.0, 3)
        if args.budget_mode == "equal":
            args.steps = 3
        else:
            args.max_steps = 5 if args.max_steps is None else args.max_steps
            args.patience = 1 if args.patience is None else args.patience
    check_budget_arguments(args, ap, {"steps": "--steps"})
    if args.budget_mode == "equal" and args.steps is None:
        args.steps = 30
    lo, hi, k = args.factors
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi and float(k).is_integer() and k >= 1):
        ap.error(f"--factors: need 0 < LO <= HI and an integer K >= 1, got {args.factors}")
    for f in (("steps",) if args.budget_mode == "equal" else ()) + ("batch", "holdout"):
        if getattr(args, f) < 1:
            ap.error(f"--{f}: must be >= 1, got {getattr(args, f)}")
    check_out_dir(args.out, ap)
    from scvjax.control.gains_io import save_gains
    from scvjax.study.scenario import get_scenario
    from tuning.pareto import geometric_factors, pareto_front
    from tuning.progress import ProgressBar
    from tuning.train import TuneConfig
    try:
        sc = get_scenario(args.scenario)
        if args.quick:
            sc = dataclasses.replace(sc, horizon=sc.window_start + 0.5)
    except ValueError as e:
        ap.error(str(e))
    factors = geometric_factors(lo, hi, int(k))
    # the scenario's objective with the effort measured above the starting (trim) input: under
    # gravity int u^2 is dominated by the trim every controller must hold, so weighting it would
    # trade tracking against a constant
    obj = dataclasses.replace(TuneConfig(scenario=sc.to_dict(), holdout=1).objective_config, effort_about_start=True)
    if args.trade == "servo":
        if not obj.w_rate > 0:
            ap.error(f"--trade servo: scenario {sc.name!r} has no servo-activity term in its objective (w_rate = "
                     f"{obj.w_rate}); use a scenario whose objective weighs it, e.g. sensed")
        obj = dataclasses.replace(obj, scaled_term="servo")
    obj_dict = {k_: (list(v) if isinstance(v, tuple) else v) for k_, v in obj.to_dict().items()}
    scen = sc.samples(jax.random.PRNGKey(args.holdout_seed), args.holdout, sc.uncertainty)
    command = command_line("experiments.pareto", argv)
    converged_mode = args.budget_mode == "converged"
    budget = (dict(budget_mode="converged", max_steps=args.max_steps, patience=args.patience, unconverged=[])
              if converged_mode else dict(budget_mode="equal", steps=args.steps))
    steps = args.max_steps if converged_mode else args.steps
    result = dict(command=command, scenario=sc.to_dict(), factors=factors, trade=args.trade,
                  within_authority=bool(args.within_authority), **budget, batch=args.batch,
                  start_from=None if args.start_from is None else str(args.start_from),
                  seed=args.seed, holdout=args.holdout, holdout_seed=args.holdout_seed,
                  objective=obj.to_dict(), families={})
    t_all = time.perf_counter()
    for fam in fams:
        fam_dir = args.out / fam
        fam_dir.mkdir(parents=True, exist_ok=True)
        if args.start_from is None:
            start = start_preset(fam, sc)
        else:
            from scvjax.control.gains_io import load_gains
            try:
                start = load_gains(args.start_from / fam / "gains.json")
            except ValueError as e:
                ap.error(f"--start-from: {e}")
        save_gains(fam_dir / "start.json", start, base_preset=FAMILY_STARTS[fam])
        cfg = TuneConfig(scenario=sc.to_dict(), gains=str(fam_dir / "start.json"), steps=steps,
                         batch=args.batch, seed=args.seed, holdout=1, objective=obj_dict,
                         within_authority=bool(args.within_authority),
                         plateau_patience=args.patience if converged_mode else 0)
        print(f"== {fam}: {len(factors)} weightings x " + (f"up to {steps} steps (to convergence)" if converged_mode
                                                            else f"{steps} steps") + " in one jitted step", flush=True)
        bar = ProgressBar(total=steps, desc=f"{fam} ({len(factors)} weightings)")
        try:
            res = pareto_front(cfg, factors, on_progress=bar)
        finally:
            bar.close()
        for j, p in enumerate(res.params):
            save_gains(fam_dir / f"gains_factor_{j}.json", start._replace(name=f"{fam}_pareto_{j}", params=p),
                       base_preset=FAMILY_STARTS[fam])
        points = evaluate_points(res.params, res.config, factors, res.best_step, sc, scen, obj, args.trade)
        for q, c, cs in zip(points, res.converged, res.converged_step):
            q.update(converged=bool(c), converged_step=cs, plateau_patience=cfg.plateau_patience,
                     steps_used=cs if c else res.steps_used)  # a converged weighting is frozen from its step on
            q["status"] = status_text(q)
        bad = [q["factor"] for q in points if cfg.plateau_patience and not q["converged"]]
        result["families"][fam] = dict(points=points, wall_s=res.wall_s, tune_wall_s=res.wall_s,
                                       steps_used=res.steps_used, max_steps=steps, budget_mode=args.budget_mode,
                                       converged=bool(cfg.plateau_patience) and not bad, unconverged_factors=bad,
                                       history=res.history)
        if converged_mode:
            result["unconverged"] = [f for f, r in result["families"].items() if r["unconverged_factors"]]
        print("   " + "; ".join(f"x{q['factor']:.3g}: RMS {q['rms_z_settled_median']} m, effort {q['effort_mean']}, "
                                f"fin rate RMS {q['servo_rate_rms_median']} rad/s, "
                                f"{q['status']}" for q in points) + f" ({res.steps_used} steps, {res.wall_s:.0f} s)",
              flush=True)
        write_json(args.out / "pareto.json", result)
        release_compiled()  # each family compiles its own programs: keep the process under the map limit
    result["total_wall_s"] = time.perf_counter() - t_all
    write_json(args.out / "pareto.json", result)
    _figures(args.out, result)
    (args.out / "pareto.md").write_text(markdown(result))
    finish(args.out, argv, ["pareto.json", "pareto.md", "pareto.png", "pareto_by_family.png",
                            *(f"{fam}/{f}" for fam in fams
                              for f in ["start.json", *(f"gains_factor_{j}.json" for j in range(len(factors)))])])
    print(convergence_note(result).replace("**", "").replace("`", ""))
    print(f"wrote {args.out} in {result['total_wall_s']:.0f} s")
    return 0


def convergence_note(result) -> str:
    """Under the table: which families had a weighting that reached the guard unconverged (converged mode),
    or that the points are equal-budget ones."""
    if result.get("budget_mode", "equal") != "converged":
        return (f"Equal budget ({result['steps']} steps for every weighting), the convergence test off: equal-budget "
                f"points, not converged ones (`--budget-mode converged`, the default, tunes to convergence).")
    bad = {f: r["unconverged_factors"] for f, r in result["families"].items() if r.get("unconverged_factors")}
    if not bad:
        return f"Every weighting of every family converged before the guard of {result['max_steps']} steps."
    return ("**Not converged (budget, not converged): " + "; ".join(
        f"{LABELS.get(f, f)} at {result.get('trade', 'effort')} factors {', '.join(f'x{x:.3g}' for x in xs)}" for f, xs in bad.items())
        + f" reached the guard of {result['max_steps']} steps without converging: those points are budget-limited.**")


def markdown(result) -> str:
    """DIR/pareto.md: one row per point, with the convergence of its weighting."""
    sc = result["scenario"]
    if result.get("budget_mode", "equal") == "converged":
        budget = (f"each weighting tuned until the tuner's plateau criterion declares convergence (patience "
                  f"{result['patience']} validations every 5 steps; 2 halvings of the step size), guard "
                  f"{result['max_steps']} steps")
    else:
        budget = f"equal budget: {result['steps']} steps for every weighting, the convergence test off"
    trade = result.get("trade", "effort")
    title = "Tracking-effort" if trade == "effort" else "Tracking-servo-activity"
    lines = [f"# {title} fronts on `{sc['name']}`\n", f"Command: `{result['command']}`\n",
             f"Budget: {budget}; batch {result['batch']}, seed {result['seed']}; held-out {result['holdout']} samples "
             f"(seed {result['holdout_seed']}), exact laws. RMS: median RMS e_z after settling over stable samples; "
             f"effort: mean int (u - u(0))^2 dt over stable samples; fin rate RMS: median over stable samples of the "
             f"fin servo rate's RMS after settling. The factor multiplies the weight of the "
             f"{'effort' if trade == 'effort' else 'servo-activity term (w_rate int rate^2 dt)'}; dominated: in "
             f"RMS and {'effort' if trade == 'effort' else 'fin rate RMS'}"
             + ("; trained on samples within the servos' authority" if result.get("within_authority") else "")
             + ".\n",
             f"| family | {trade} factor | RMS e_z median (mm) | effort above trim (rad^2 s) | fin rate RMS (rad/s) "
             "| stable | success | dominated | converged | steps | tuning time (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for fam, r in result["families"].items():
        for q in r["points"]:
            rms = q["rms_z_settled_median"]
            status = q.get("status", "not tested (equal budget)")
            rms = "n/a" if rms is None else f"{1e3 * rms:.3g}"
            lines.append(f"| {LABELS.get(fam, fam)} | x{q['factor']:.3g} | {rms} "
                         f"| {'n/a' if q['effort_mean'] is None else format(q['effort_mean'], '.3g')} "
                         f"| {'n/a' if q.get('servo_rate_rms_median') is None else format(q['servo_rate_rms_median'], '.3g')} "
                         f"| {q['stable_rate']:.1%} "
                         f"| {'n/a' if q.get('success_rate') is None else format(q['success_rate'], '.1%')} "
                         f"| {'yes' if q['dominated'] else 'no'} "
                         f"| {f'**{status}**' if status == 'budget, not converged' else status} "
                         f"| {q.get('steps_used', result.get('steps'))} | {r['wall_s']:.1f} |")
    return "\n".join(lines) + "\n\n" + convergence_note(result) + "\n"


def evaluate_points(params, config, factors, best_steps, sc, scen, obj, trade="effort") -> list:
    """One point per weighting on the held-out samples (exact laws): tracking, effort above trim,
    fin servo-rate RMS after settling, success (stable and RMS e_z after settling within the
    scenario's tolerance), and what the gains command against the actuator limits and the model's
    validity range. Dominance is in (RMS, the ``trade`` axis: effort or fin rate RMS)."""
    from tuning.pareto import dominated
    from tuning.report import evaluate, summarize
    points = []
    for fac, step, p in zip(factors, best_steps, params):
        out, terms, robust = evaluate(p, config, scen, sc.sim(record=False), obj, reference=sc.reference())
        summary = summarize(out, terms, robust, tol=sc.tol)
        m = out.metrics
        ok = ~np.asarray(out.diverged, bool)
        rms = np.asarray(m.rms_z_settled, float)[ok]
        rms = rms[np.isfinite(rms)]
        eff = np.asarray(m.u_dev_sq_int, float).sum(axis=-1)[ok]
        peak = lambda a: np.asarray(a, float)[ok].max(axis=0).tolist() if ok.any() else None
        points.append(dict(factor=fac, best_step=step, stable_rate=float(ok.mean()),
                           rms_z_settled_median=float(np.median(rms)) if rms.size else None,
                           effort_mean=float(eff.mean()) if eff.size else None,
                           # the fin's (tuning.report.INPUTS[0]); None where no stable sample has a window
                           servo_rate_rms_median=summary["per_input"]["rate_rms_settled"][0]["median"],
                           success_rate=summary.get("success_rate"),
                           u_max_abs_per_input=peak(m.u_max_abs), rate_max_abs_per_input=peak(m.rate_max_abs),
                           validity_rate=float((np.asarray(m.in_validity, bool) & ok).mean()),
                           planing_fraction_max=float(np.asarray(m.planing_time, float)[ok].max()) if ok.any()
                           else None))
    xy = [(np.nan if q["rms_z_settled_median"] is None else q["rms_z_settled_median"],
           np.nan if q[X_KEY[trade]] is None else q[X_KEY[trade]]) for q in points]
    for q, d in zip(points, dominated(xy)):
        q["dominated"] = bool(d)
    return points


def _reevaluate(args, ap):
    """--reevaluate: the points of OUT/pareto.json again, from OUT/<family>/gains_factor_<k>.json."""
    from scvjax.control.gains_io import load_gains
    from scvjax.study.scenario import Scenario
    result = read_json(args.out / "pareto.json", ap, "--reevaluate")
    sc = Scenario.from_dict(result["scenario"], source="pareto.json.scenario")
    from tuning.objective import ObjectiveConfig
    inf = lambda v: float("inf") if v is None else v  # JSON writes inf as null
    obj = ObjectiveConfig(**{k: tuple(inf(x) for x in v) if isinstance(v, list) else v
                             for k, v in result["objective"].items()})
    scen = sc.samples(jax.random.PRNGKey(result["holdout_seed"]), result["holdout"], sc.uncertainty)
    for fam, r in result["families"].items():
        try:
            pres = [load_gains(args.out / fam / f"gains_factor_{j}.json") for j in range(len(result["factors"]))]
        except ValueError as e:
            ap.error(f"--reevaluate: {e}")
        new = evaluate_points([q.params for q in pres], pres[0].config, result["factors"],
                              [q["best_step"] for q in r["points"]], sc, scen, obj, result.get("trade", "effort"))
        for old, q in zip(r["points"], new):  # the tuning's record (convergence) stays
            q.update({k: old[k] for k in ("converged", "converged_step", "plateau_patience", "status", "steps_used")
                      if k in old})
        r["points"] = new
        print(f"{fam}: re-evaluated {len(pres)} points", flush=True)
    write_json(args.out / "pareto.json", result)
    _figures(args.out, result)
    (args.out / "pareto.md").write_text(markdown(result))
    print(f"wrote {args.out / 'pareto.json'}, pareto.md and the figures")
    return 0


def _figures(out_dir, result):
    import matplotlib.pyplot as plt
    fams = list(result["families"])
    name = result["scenario"]["name"]
    trade = result.get("trade", "effort")

    def draw(ax, fam, annotate):
        pts = result["families"][fam]["points"]
        xs = [p.get(X_KEY[trade]) for p in pts]
        ys = [p["rms_z_settled_median"] for p in pts]
        good = [(x, y, p) for x, y, p in zip(xs, ys, pts) if x is not None and y is not None]
        if not good:
            return
        front = sorted([(x, y) for x, y, p in good if not p["dominated"]])
        if front:
            ax.plot(*zip(*front), color=COLORS[fam], lw=1.5, label=LABELS[fam])
        for x, y, p in good:
            ax.scatter(x, y, s=36, color=COLORS[fam] if not p["dominated"] else "none", edgecolor=COLORS[fam])
            if annotate:
                ax.annotate(f"x{p['factor']:.3g}", (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")

    fig, ax = plt.subplots(figsize=(7, 4.6), layout="constrained")
    for fam in fams:
        draw(ax, fam, False)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-2, 2), useOffset=False)
    ax.set(yscale="log", xlabel=X_LABEL[trade], ylabel="RMS depth error after settling, median (m)",
           title=f"{name}: tracking-{'effort' if trade == 'effort' else 'servo activity'} fronts (each tuned in one "
                 f"run; hollow = dominated)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    save_figure(fig, out_dir / "pareto.png")
    plt.close(fig)
    fig, axs = plt.subplots(1, len(fams), figsize=(3.4 * len(fams), 3.2), layout="constrained", squeeze=False)
    for a, fam in zip(axs[0], fams):
        draw(a, fam, True)
        a.ticklabel_format(axis="x", style="sci", scilimits=(-2, 2), useOffset=False)
        a.set(yscale="log", title=LABELS[fam],
              xlabel="effort above trim (rad^2 s)" if trade == "effort" else "fin rate RMS (rad/s)")
        a.grid(alpha=0.3, which="both")
    axs[0][0].set_ylabel("RMS e_z median (m)")
    save_figure(fig, out_dir / "pareto_by_family.png")
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())

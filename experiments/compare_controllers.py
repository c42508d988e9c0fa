"""python -m experiments.compare_controllers --out DIR [--scenario admissible] [--families rbf,fixed,lqr,pid]
                                          [--max-steps 300] [--patience 3] [--holdout 1000] [--quick]
                                          [--budget-mode equal [--budget-s 60 | --steps-from FILE]]

Does the RBF network earn its place? Every controller family is tuned the same way and
evaluated on the same samples:

  rbf    the RBF adaptive sliding-mode controller (eqs. 17-37), from the ``recommended`` preset
  fixed  the same sliding-mode controller with a fixed gamma (Fig. 11), from ``recommended_no_rbf``
  lqr    LQR with integral action on depth (``scvjax.control.lqr``; Q and R tuned), from Bryson's rule
  pid    cascade PID depth -> pitch -> fins with anti-windup (``scvjax.control.pid``), from loop separation

Fairness (the same for every family):
  * the tuner (``tuning.train.tune``): the same objective (the scenario's), training samples
    (seed), batch, optimiser, learning-rate schedule, validation batch and keep-best rule;
  * the budget (``--budget-mode``):
      converged (the default): every family is tuned until the tuner's plateau criterion declares
        convergence (``--patience P``: P validations, every 5 steps, without a 0.1 % improvement of
        the validation cost halve the step size; after 2 halvings without one the run is
        converged), with ``--max-steps`` (default 300) as a guard. Each family's converged flag,
        step, steps used and wall time are reported; a family that reaches the guard unconverged
        is marked "budget, not converged" in the table and named under it. The run is
        deterministic (the steps follow from the validation costs, not from a timer);
      equal: the same wall-clock budget of tuning steps, the convergence test off: each family
        first runs a short probe (11 steps, one validation), and gets ``floor(--budget-s / its time
        per step)`` steps. Compilation is not counted (it is shared by the probe and the run); the
        steps each family got, its time per step and the measured wall time of its run are
        reported. Fixing the steps (not a timer) keeps the run deterministic: rerun with
        ``--budget-mode equal --steps-from DIR/compare.json`` to repeat it exactly;
  * under actuator limits the anti-windup thresholds of the LQR and the PID are the scenario's
    amplitude limits (written into their start gains files, DIR/<family>/start.json);
  * evaluation under the exact laws on the same ``--holdout`` held-out samples (a seed training and
    validation never use) and on the same c_x0 x planing-disturbance grid (``--grid``).

Writes DIR/compare.json (everything; per family: budget_mode, converged, converged_step,
steps_used, tune_wall_s; ``unconverged``: the families that reached the guard unconverged),
DIR/compare.md (the table, with the columns budget, converged and steps), DIR/<family>/{start,gains}.json
and history.json, and the figures DIR/tradeoff.png (RMS depth error against control effort,
every held-out sample), DIR/stability.png (the grid, one panel per family) and DIR/nominal.png
(the nominal manoeuvre flown by each tuned family).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from experiments._cli import command_line, finish, out_flag, scenario_flag, seed_flag, setup
from experiments._common import check_grid, read_json, release_compiled, write_atomic
from experiments.families import (COLORS, FAMILY_STARTS, LABELS, add_budget_arguments, check_budget_arguments,
                                  convergence_record, parse_families, start_preset, unconverged)
from experiments._common import check_scenario_trim
from scvjax.outputs import check_out_dir, save_figure, write_json

PROBE_STEPS = 11


def build_parser():
    ap = argparse.ArgumentParser(prog="python -m experiments.compare_controllers",
                                 description="Tune every controller family the same way (by default to convergence, "
                                             "with a step budget as a guard; --budget-mode equal: the same wall-clock "
                                             "budget) and compare them on the same held-out samples and robustness "
                                             "grid.",
                                 parents=[out_flag("results/compare", help="output folder (default results/compare)"),
                                          scenario_flag("admissible", help="scenario name (admissible, paper, sensed, "
                                                                           "sensed_faults) or JSON file (default "
                                                                           "admissible)"),
                                          seed_flag(0, help="seed of the training samples (default 0)")])
    ap.add_argument("--families", default="rbf,fixed,lqr,pid",
                    help=f"comma-separated families among {','.join(FAMILY_STARTS)} (default rbf,fixed,lqr,pid)")
    add_budget_arguments(ap, equal_budget="the same --budget-s seconds of tuning steps for every family (after "
                                          "compilation)")
    ap.add_argument("--budget-s", type=float, default=None,
                    help="with --budget-mode equal: the tuning budget per family, s of tuning steps after compilation "
                         "(default 60)")
    ap.add_argument("--steps-from", type=Path, default=None,
                    help="with --budget-mode equal: take each family's number of steps from an earlier compare.json "
                         "of the equal mode (exact rerun)")
    ap.add_argument("--batch", type=int, default=16, help="training samples per step (default 16)")
    ap.add_argument("--val-batch", type=int, default=32,
                    help="validation samples of every family's run (keep-best and the plateau criterion read their "
                         "cost; a larger set sees a rarer failure; default 32, as python -m tuning)")
    ap.add_argument("--holdout", type=int, default=1000, help="held-out evaluation samples (default 1000)")
    ap.add_argument("--holdout-seed", type=int, default=7_000_003, help="seed of the held-out samples")
    ap.add_argument("--grid", type=float, nargs=6, default=(-0.3, 0.5, 33, 0.0, 0.2, 3),
                    metavar=("CX0_LO", "CX0_HI", "N_CX0", "D_LO", "D_HI", "N_D"),
                    help="c_x0 relative change x planing-disturbance grid (default -0.3 0.5 33 0 0.2 3)")
    ap.add_argument("--within-authority", action="store_true",
                    help="tune every family on samples whose true plant can fly the path within the servo limits "
                         "(python -m tuning --within-authority); the held-out table covers every sample and gives "
                         "the rates within authority beside them")
    ap.add_argument("--horizon", type=float, default=None, help="simulated time, s (default: the scenario's)")
    ap.add_argument("--replot", action="store_true",
                    help="only redraw OUT/stability.png and rewrite OUT/compare.md from OUT/compare.json (no tuning)")
    ap.add_argument("--quick", action="store_true",
                    help="a smoke run: a guard of 10 steps and patience 1 (equal mode: a 3 s budget), a horizon 0.5 s "
                         "past the start of the RMS window, 32 held-out samples, a 5 x 2 grid")
    return ap


def _scenario(args):
    from scvjax.study.scenario import get_scenario
    sc = get_scenario(args.scenario)
    if args.horizon is not None:
        sc = dataclasses.replace(sc, horizon=args.horizon)
    return sc


def _tune_cfg(args, sc, gains_path, steps, patience=0):
    from tuning.train import TuneConfig
    return TuneConfig(scenario=sc.to_dict(), gains=str(gains_path), steps=steps, batch=args.batch, seed=args.seed,
                      holdout=1, plateau_patience=patience, within_authority=args.within_authority,
                      val_batch=args.val_batch)


def tune_family(family, args, sc, fam_dir: Path, steps_given=None) -> dict:
    """Tune one family from its documented start: to convergence (``--budget-mode converged``: the plateau
    criterion, ``--max-steps`` as the guard), or with the equal budget's number of steps (a probe measures the
    time per step first; the convergence test off)."""
    from scvjax.control.gains_io import save_gains
    from tuning.train import tune
    fam_dir.mkdir(parents=True, exist_ok=True)
    start = start_preset(family, sc)
    save_gains(fam_dir / "start.json", start, base_preset=FAMILY_STARTS[family])
    probe_wall, per_step = None, None
    if args.budget_mode == "converged":
        steps = args.max_steps
        cfg = _tune_cfg(args, sc, fam_dir / "start.json", steps, args.patience)
    else:
        stamps = []
        t_c = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            probe_cfg = _tune_cfg(args, sc, fam_dir / "start.json", PROBE_STEPS)
            tune(probe_cfg, Path(tmp), progress=False, on_progress=lambda e: stamps.append(time.perf_counter()))
        probe_wall = time.perf_counter() - t_c
        v = probe_cfg.val_every  # steps (v - 1, 2v - 1]: v steps and one validation, all compiled
        per_step = (stamps[2 * v - 1] - stamps[v - 1]) / v
        steps = steps_given if steps_given is not None else max(v, int(args.budget_s // per_step))
        cfg = _tune_cfg(args, sc, fam_dir / "start.json", steps)
    ck = fam_dir / "checkpoint.npz"
    if ck.exists():
        ck.unlink()
    t0 = time.perf_counter()
    res = tune(cfg, fam_dir, progress=True)
    wall = time.perf_counter() - t0
    conv = convergence_record(res, cfg, wall)
    if per_step is None:  # converged mode (no probe): the median step of the run (the first one compiles)
        times = [h["step_time_s"] for h in res.history[1:]] or [h["step_time_s"] for h in res.history]
        per_step = float(np.median(times)) if times else None
    tuned = start._replace(name=f"{family}_tuned", params=res.params, description=f"tuned on {sc.name}")
    save_gains(fam_dir / "gains.json", tuned, base_preset=FAMILY_STARTS[family])
    write_json(fam_dir / "history.json", dict(history=res.history, validation=res.validation, **conv))
    print(f"{family}: {conv['steps_used']} of {steps} steps ({_fmt(per_step, '.3f')} s/step) in {wall:.1f} s; "
          f"best step {res.best_step}; {conv['status']}", flush=True)
    return dict(start=start, tuned=tuned, steps=conv["steps_used"], budget_steps=steps, per_step_s=per_step,
                probe_wall_s=probe_wall, best_step=res.best_step, config=cfg, **conv)


def evaluate_family(pre, sc, obj, scen, grid, tol, within=None) -> dict:
    """Held-out summary and grid stability of one controller (exact laws)."""
    from scvjax.study.sweep import stable_range, sweep
    from tuning.report import evaluate, summarize
    sim = sc.sim(record=False)
    ref = sc.reference()
    out, terms, robust = evaluate(pre.params, pre.config, scen, sim, obj, reference=ref)
    s = summarize(out, terms, robust, tol=tol, within=within)
    m = out.metrics
    ok = ~np.asarray(out.diverged, bool)
    per_sample = dict(rms_z_settled=np.where(ok, np.asarray(m.rms_z_settled, float), np.nan),
                      effort=np.where(ok, np.asarray(m.u_dev_sq_int, float).sum(axis=-1), np.nan))
    planing = np.asarray(m.planing_time, float)[ok] / sc.horizon
    cx, fr, gs = grid
    gr = sweep(pre.params, gs, config=pre.config, sim=sim, reference=ref, chunk_size=256)
    gdiv = gr.diverged.reshape(len(cx), len(fr))
    row = dict(
        success_rate=s.get("success_rate"), stable_rate=1.0 - s["diverged"] / s["samples"],
        validity_rate=s["validity_rate"], robust_cost=s["robust_cost"],
        ise_z_median=s["ise_z"]["median"], rms_z_settled_median=s["rms_z_settled"]["median"],
        rms_z_settled_p95=s["rms_z_settled"]["p95"], effort_mean=s["control_effort_mean"],
        effort_above_start_mean=s["u_dev_sq_int"]["mean"], tv_median=s["u_tv"]["median"],
        # the fin's servo rate after settling (RMS over the window; median and p95 over stable samples)
        fin_rate_rms_settled_median=s["per_input"]["rate_rms_settled"][0]["median"],
        fin_rate_rms_settled_p95=s["per_input"]["rate_rms_settled"][0]["p95"],
        u_max_abs_per_input=s.get("u_max_abs_per_input"), rate_max_abs_per_input=s.get("rate_max_abs_per_input"),
        planing_fraction_median=float(np.median(planing)) if planing.size else None,
        planing_fraction_p95=float(np.percentile(planing, 95)) if planing.size else None,
        stable_cx0_rel_range=stable_range(cx, fr, gdiv), grid_diverged=gdiv.tolist(),
        **{k: s[k] for k in ("authority_rate", "stable_rate_within_authority", "success_rate_within_authority",
                             "validity_rate_within_authority") if k in s})
    return dict(summary=row, per_sample=per_sample)


def _fmt(x, spec=".3g"):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return format(x, spec)


def _peak(per_input):
    vals = [v for v in (per_input or []) if v is not None]
    return max(vals) if vals else None


def _rate(x):
    return "undefined" if x is None else f"{x:.1%}"


def budget_text(result) -> str:
    """The budget of a run, one phrase (compare.json files before the converged mode are equal-budget)."""
    if result.get("budget_mode", "equal") == "converged":
        return (f"Each family tuned until the tuner's plateau criterion declares convergence (patience "
                f"{result['patience']} validations every 5 steps without a 0.1 % improvement of the validation cost "
                f"halve the step size; converged after 2 halvings without one), guard {result['max_steps']} steps")
    return (f"Equal budget: {result['budget_s']} s of tuning steps per family (after compilation), the convergence "
            f"test off")


def _budget_cell(result) -> str:
    if result.get("budget_mode", "equal") == "converged":
        return f"to convergence (guard {result['max_steps']})"
    return f"equal {result['budget_s']:g} s"


def _converged_cell(r) -> str:
    status = r.get("status", "not tested (equal budget)")
    return f"**{status}**" if status == "budget, not converged" else status


def convergence_note(result) -> str:
    """The sentence under the table: which families reached the guard unconverged (converged mode), or that
    the results are equal-budget ones."""
    if result.get("budget_mode", "equal") != "converged":
        return ("Equal budget, the convergence test off: these are equal-budget results, not converged ones "
                "(`--budget-mode converged`, the default, tunes to convergence).")
    bad = result.get("unconverged", [])
    if not bad:
        return f"Every family converged before the guard of {result['max_steps']} steps."
    return (f"**Not converged: {', '.join(LABELS.get(f, f) for f in bad)} reached the guard of {result['max_steps']} "
            f"steps (or stopped early) without converging (budget, not converged): their numbers are budget-limited.**")


def markdown(result, command) -> str:
    sc = result["scenario"]
    mode = "tuned to convergence" if result.get("budget_mode", "equal") == "converged" else "tuned with the same budget"
    lines = [f"# Controller families on `{sc['name']}`, each {mode}\n",
             f"Command: `{command}`\n",
             f"{budget_text(result)}; batch "
             f"{result['batch']}, seed {result['seed']}; held-out {result['holdout']} samples (seed "
             f"{result['holdout_seed']}), exact laws; success = stable and RMS e_z after "
             f"{result['rms_window_start_s']} s <= {sc['tol']} m; grid c_x0 {result['grid']['cx0_rel'][0]:+.0%} .. "
             f"{result['grid']['cx0_rel'][-1]:+.0%} x planing disturbance {result['grid']['planing_fraction']}.\n",
             "Effort: the mean over stable samples of int u^2 dt (summed over the two inputs), and of int (u - u(0))^2 dt, "
             "the part above the trim deflection the servos start at (every controller must hold the trim). "
             "TV: total variation of the applied deflections (rad), median. Fin rate RMS: the RMS of the fin's servo "
             "rate after settling, median / p95 over the stable samples (servo wear and the price of noise).\n",
             "| family | start/tuned | success | stable | RMS e_z median (mm) | RMS p95 (mm) | ISE_z median (m^2 s) "
             "| effort (rad^2 s) | effort above trim (rad^2 s) | TV (rad) | fin rate RMS (rad/s) | peak abs u (rad) "
             "| peak rate (rad/s) "
             "| stable c_x0 range | planing fraction median / p95 | in validity | budget | converged | steps "
             "| tuning time (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for fam, r in result["families"].items():
        for which in ("start", "tuned"):
            s = r[which]
            peak_u, peak_r = _peak(s["u_max_abs_per_input"]), _peak(s["rate_max_abs_per_input"])
            rng = s["stable_cx0_rel_range"]
            rng = "none" if rng is None else f"[{rng[0]:+.1%}, {rng[1]:+.1%}]"
            pl = f"{_fmt(s['planing_fraction_median'])} / {_fmt(s['planing_fraction_p95'])}"
            steps = r["steps"] if which == "tuned" else ""
            wall = _fmt(r["tune_wall_s"], ".1f") if which == "tuned" else ""
            budget = _budget_cell(result) if which == "tuned" else ""
            conv = _converged_cell(r) if which == "tuned" else ""
            rms = None if s["rms_z_settled_median"] is None else 1e3 * s["rms_z_settled_median"]
            rms95 = None if s["rms_z_settled_p95"] is None else 1e3 * s["rms_z_settled_p95"]
            lines.append(f"| {LABELS[fam]} | {which} | {_rate(s['success_rate'])} | {s['stable_rate']:.1%} | "
                         f"{_fmt(rms)} | {_fmt(rms95)} | {_fmt(s['ise_z_median'])} | {_fmt(s['effort_mean'])} | "
                         f"{_fmt(s['effort_above_start_mean'])} | {_fmt(s['tv_median'])} | "
                         f"{_fmt(s.get('fin_rate_rms_settled_median'))} / {_fmt(s.get('fin_rate_rms_settled_p95'))} | "
                         f"{_fmt(peak_u)} | {_fmt(peak_r)} | {rng} | {pl} | {s['validity_rate']:.1%} | {budget} | "
                         f"{conv} | {steps} | {wall} |")
    return "\n".join(lines) + "\n\n" + authority_note(result) + convergence_note(result) + "\n"


def authority_note(result) -> str:
    """The rates over the held-out samples within the servos' authority, when some lie beyond it."""
    fams = {f: r["tuned"] for f, r in result["families"].items() if "authority_rate" in r["tuned"]}
    if not fams:
        return ""
    rate = next(iter(fams.values()))["authority_rate"]
    trained = ("tuned on samples within authority (`--within-authority`)" if result.get("within_authority")
               else "tuned on every sample")
    lines = [f"**{1 - rate:.1%} of the held-out samples lie beyond the servos' authority** (their true plant needs "
             f"more than the servo limits to fly the path exactly: `Scenario.authority`); every family {trained}. "
             f"Over the {rate:.1%} within it:\n",
             "| family | success within authority | stable within authority | in validity within authority |",
             "|---|---|---|---|"]
    for f, s in fams.items():
        lines.append(f"| {LABELS[f]} | {_rate(s.get('success_rate_within_authority'))} | "
                     f"{_rate(s.get('stable_rate_within_authority'))} | {_rate(s.get('validity_rate_within_authority'))} |")
    return "\n".join(lines) + "\n\n"


def stability_figure(out_dir, result):
    """DIR/stability.png from compare.json alone (``--replot``)."""
    import matplotlib.pyplot as plt
    fams = list(result["families"])
    name = result["scenario"]["name"]
    cx, fr = np.asarray(result["grid"]["cx0_rel"]), np.asarray(result["grid"]["planing_fraction"])
    fig, axs = plt.subplots(1, len(fams), figsize=(3.2 * len(fams), 2.8), layout="constrained", squeeze=False)
    for a, fam in zip(axs[0], fams):
        g = np.asarray(result["families"][fam]["tuned"]["grid_diverged"], float)
        a.pcolormesh(cx * 100, fr * 100, g.T, shading="nearest", cmap="RdYlGn_r", vmin=0, vmax=1)
        rng = result["families"][fam]["tuned"]["stable_cx0_rel_range"]
        a.set(title=f"{LABELS[fam]}\nstable c_x0 " + ("none" if rng is None else f"[{100 * rng[0]:+.1f}, {100 * rng[1]:+.1f}] %"),
              xlabel="c_x0 change (%)")
        a.title.set_fontsize(9)
    axs[0][0].set_ylabel("planing disturbance (% of F_p)")
    fig.suptitle(f"{name}: red = diverged, green = stable (tuned gains)", fontsize=10)
    save_figure(fig, out_dir / "stability.png")
    plt.close(fig)



def figures(out_dir, result, per_sample, grid, nominal):
    import matplotlib.pyplot as plt
    fams = list(result["families"])
    name = result["scenario"]["name"]
    fig, ax = plt.subplots(figsize=(7.5, 4.8), layout="constrained")
    for fam in fams:
        ps = per_sample[fam]
        rms, eff = ps["rms_z_settled"], ps["effort"]
        ax.scatter(eff, np.maximum(rms, 1e-7), s=6, alpha=0.35, color=COLORS[fam])
        ok = np.isfinite(rms)
        if ok.any():
            ax.scatter(np.median(eff[ok]), np.median(rms[ok]), s=90, marker="*", color=COLORS[fam], edgecolor="k",
                       label=f"{LABELS[fam]} (median; {int((~ok).sum())} diverged)")
    finite = any(np.isfinite(per_sample[f]["rms_z_settled"]).any() for f in fams)
    ax.set(xscale="log", yscale="log" if finite else "linear",
           xlabel="control effort above trim: int (u - u(0))^2 dt, summed over inputs (rad^2 s)",
           ylabel="RMS depth error after settling (m)",
           title=f"{name}: tuned families on {result['holdout']} held-out samples")
    ax.axhline(result["scenario"]["tol"], color="0.4", ls="--", lw=1, label="success tolerance")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    save_figure(fig, out_dir / "tradeoff.png")
    plt.close(fig)

    stability_figure(out_dir, result)

    fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True, layout="constrained")
    for fam, ro in nominal.items():
        t = np.asarray(ro.t)
        ax[0].plot(t, np.asarray(ro.x[:, 0] - ro.x_d[:, 0]), color=COLORS[fam], label=LABELS[fam])
        ax[1].plot(t[:-1], np.asarray(ro.u[:, 0]), color=COLORS[fam])
        ax[2].plot(t[:-1], np.asarray(ro.u[:, 1]), color=COLORS[fam])
    ax[0].set(ylabel="e_z = z - z_d (m)", title=f"{name}: the nominal manoeuvre, tuned gains")
    ax[0].set_yscale("symlog", linthresh=1e-3)
    ax[1].set(ylabel="delta_f applied (rad)")
    ax[2].set(ylabel="delta_c applied (rad)", xlabel="t (s)")
    ax[0].legend(fontsize=8)
    for a in ax:
        a.grid(alpha=0.3)
    save_figure(fig, out_dir / "nominal.png")
    plt.close(fig)


def main(argv=None):
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.replot:
        result = read_json(args.out / "compare.json", ap, "--replot")
        setup(precision=None)
        stability_figure(args.out, result)
        write_atomic(args.out / "compare.md", markdown(result, result["command"]))
        print(f"wrote {args.out / 'stability.png'} and {args.out / 'compare.md'}")
        return 0
    fams = parse_families(args.families, ap)
    if args.quick:
        args.holdout, args.grid = 32, (-0.2, 0.2, 5, 0.0, 0.1, 2)
        if args.budget_mode == "equal":
            args.budget_s = 3.0
        else:
            args.max_steps = 10 if args.max_steps is None else args.max_steps
            args.patience = 1 if args.patience is None else args.patience
    check_budget_arguments(args, ap, {"budget_s": "--budget-s", "steps_from": "--steps-from"})
    if args.budget_mode == "equal":
        args.budget_s = 60.0 if args.budget_s is None else args.budget_s
        if not (math.isfinite(args.budget_s) and args.budget_s > 0):
            ap.error(f"--budget-s: must be > 0, got {args.budget_s}")
    for f in ("batch", "val_batch", "holdout"):
        if getattr(args, f) < 1:
            ap.error(f"--{f.replace('_', '-')}: must be >= 1, got {getattr(args, f)}")
    g = args.grid
    check_grid(g, ap)
    steps_given = {}
    if args.steps_from is not None:
        try:
            prev = json.loads(args.steps_from.read_text())
            steps_given = {f: int(r.get("budget_steps", r["steps"])) for f, r in prev["families"].items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            ap.error(f"--steps-from: cannot read the steps of {args.steps_from} ({e})")
        if prev.get("budget_mode", "equal") != "equal":
            ap.error(f"--steps-from: {args.steps_from} is a converged-mode run (its steps followed from the "
                     f"convergence test); rerun that with its own command instead")
    check_out_dir(args.out, ap)
    setup(precision="float64")
    import scvjax
    try:
        sc = _scenario(args)
        if args.quick and args.horizon is None:
            sc = dataclasses.replace(sc, horizon=sc.window_start + 0.5)
    except ValueError as e:
        ap.error(str(e))
    check_scenario_trim(sc, ap)  # a scenario whose trim lies beyond the servo limits: one line, before any work
    from tuning.train import TuneConfig
    obj = TuneConfig(scenario=sc.to_dict(), holdout=1).objective_config
    tol = sc.tol
    scen = sc.samples(jax.random.PRNGKey(args.holdout_seed), args.holdout, sc.uncertainty)
    within = sc.authority(scen).within  # whether each held-out sample's plant can fly the path in the servo limits
    cx = np.linspace(g[0], g[1], int(g[2]))
    fr = np.linspace(g[3], g[4], int(g[5]))
    grid = (cx, fr, sc.grid(cx, fr))
    command = command_line("experiments.compare_controllers", argv)
    budget = (dict(budget_mode="converged", max_steps=args.max_steps, patience=args.patience, unconverged=[])
              if args.budget_mode == "converged" else dict(budget_mode="equal", budget_s=args.budget_s))
    result = dict(command=command, scenario=sc.to_dict(), **budget, within_authority=args.within_authority,
                  authority_rate=float(within.mean()), batch=args.batch, seed=args.seed,
                  holdout=args.holdout, holdout_seed=args.holdout_seed, rms_window_start_s=sc.window_start,
                  objective=obj.to_dict(), grid=dict(cx0_rel=cx.tolist(), planing_fraction=fr.tolist()),
                  families={})
    per_sample, nominal = {}, {}
    t_all = time.perf_counter()
    for fam in fams:
        print(f"== {fam} ({LABELS[fam]}): " + ("tune to convergence, evaluate" if args.budget_mode == "converged"
                                                else "probe, tune, evaluate"), flush=True)
        tr = tune_family(fam, args, sc, args.out / fam, steps_given.get(fam))
        ev_start = evaluate_family(tr["start"], sc, obj, scen, grid, tol, within)
        ev = evaluate_family(tr["tuned"], sc, obj, scen, grid, tol, within)
        per_sample[fam] = ev["per_sample"]
        result["families"][fam] = dict(start_preset=FAMILY_STARTS[fam], budget_mode=args.budget_mode,
                                       steps=tr["steps"], budget_steps=tr["budget_steps"],
                                       steps_used=tr["steps_used"], converged=tr["converged"],
                                       converged_step=tr["converged_step"], max_steps=tr["max_steps"],
                                       plateau_patience=tr["plateau_patience"], status=tr["status"],
                                       per_step_s=tr["per_step_s"], tune_wall_s=tr["tune_wall_s"],
                                       probe_wall_s=tr["probe_wall_s"], best_step=tr["best_step"],
                                       stopped=tr["stopped"], start=ev_start["summary"], tuned=ev["summary"])
        if args.budget_mode == "converged":
            result["unconverged"] = unconverged(result["families"])
        s = ev["summary"]
        print(f"   tuned: success {_rate(s['success_rate'])}, stable {s['stable_rate']:.1%}, RMS median "
              f"{_fmt(s['rms_z_settled_median'])} m, effort {_fmt(s['effort_mean'])}, stable c_x0 "
              f"{s['stable_cx0_rel_range']}", flush=True)
        nom = sc.nominal()
        pre = tr["tuned"]
        nominal[fam] = jax.tree_util.tree_map(lambda a: a[0], scvjax.rollout_batch(
            nom.plant, pre.params, nom.x0, reference=sc.reference(), disturbance=nom.disturbance,
            actuator=nom.actuator, config=pre.config, sim=sc.sim()))
        write_json(args.out / "compare.json", result)  # after every family: an interrupted run keeps what it did
        release_compiled()  # each family compiles its own programs: keep the process under the map limit
    result["total_wall_s"] = time.perf_counter() - t_all
    write_json(args.out / "compare.json", result)
    (args.out / "compare.md").write_text(markdown(result, command))
    figures(args.out, result, per_sample, grid, nominal)
    finish(args.out, argv, ["compare.json", "compare.md", "tradeoff.png", "stability.png", "nominal.png"] +
           [f"{f}/{n}" for f in fams for n in ("start.json", "gains.json", "history.json", "checkpoint.npz")])
    print(convergence_note(result).replace("**", "").replace("`", ""))
    print(f"wrote {args.out} in {result['total_wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Admissible-flight frontier: which actuator limits and manoeuvres can a tuned controller fly?

    python -m experiments.frontier [--out results/frontier] [--quick] [--u-max ...] [--rate-max ...]
        [--durations ...] [--max-steps 300] [--patience 3] [--batch 8] [--holdout 64] [--seed 0]
        [--no-baseline] [--resume] [--budget-mode equal [--steps 12]] [--objective FILE]

A grid over the amplitude limit U (rad, both inputs), the rate limit R (rad/s) and the
manoeuvre (a 20 m quintic dive over T s, flown at zero angle of attack from level trim, 20 ms
servo lag; the ``admissible`` scenario with U, R, T replaced). For each cell the RBF
controller is tuned (``tuning.train.tune``: smooth saturation annealed to the clip,
keep-best on a validation batch, cliff back-off), warm-started from the tuned gains of its
nearest finished neighbour (the previous cell along U, which runs from loose to tight; the
first cell of each (R, T) from ``recommended``). Then it is evaluated on ``--holdout``
samples from a seed the tuning never saw, under the exact laws; the same is done for its
fixed-gain baseline (``use_rbf=False``, tuned the same way from the same start) unless
``--no-baseline``.

Every cell is tuned against ``ObjectiveConfig``'s defaults (ISE_z + int u^2 + 10 x the state barrier,
CVaR 25 %), or against the fields of ``--objective FILE`` (docs/configs/admissible_objective.json: the
admissible scenario's weights, which weigh the depth error at the cells' centimetre tolerance).

The budget of a cell (``--budget-mode``): by default (converged) it is tuned until the tuner's
plateau criterion declares convergence (``--patience P``: P validations, every 5 steps, without a
0.1 % improvement of the validation cost halve the step size; after 2 halvings without one the
run is converged), with ``--max-steps`` (default 300) as a guard; a cell that reaches the guard
unconverged is reported as "budget, not converged". ``--budget-mode equal`` is the former mode:
the same ``--steps`` (default 12) for every cell, the convergence test off.

A cell *flies* when at least 95 % of the held-out samples succeed (stable, RMS e_z after the
dive <= the scenario's 1 cm, inside the small-angle validity range). The frontier is, per
T, the smallest U (at any R) and the smallest R (at any U) at which a cell flies.

Writes, in OUT: cells/<key>.json (one per finished cell: the resume unit; a rerun skips
finished cells; each records converged, converged_step, steps_used and tune_wall_s),
cells/<key>.gains.json, frontier.json (every cell, the frontier per T, the settings, and
``convergence``: the cells that reached the guard unconverged), frontier.md (one row per cell,
with the columns converged and steps; the cells cut by the guard named under it), heat maps
success.png, tracking.png, validity.png, planing.png (one panel per T,
U x R), frontier.png (the smallest flying U and R per T, RBF vs baseline), rbf_vs_fixed.png
(success of the RBF controller minus its baseline's, per cell) and manifest.json (the command and
the files).

It uses every core: ``--workers`` processes (one per core by default) each take whole
warm-start chains (family, T, rate) and write their own cells; the parent merges them. A
killed run loses at most the cells in progress (``--resume``).
"""
from __future__ import annotations

import os

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from experiments._cli import finish, out_flag, quick_flag, scenario_flag, seed_flag, setup  # noqa: E402
from experiments._common import check_out_dir, save_figure, trim_limit_message, write_json  # noqa: E402
from experiments.families import (add_budget_arguments, check_budget_arguments, convergence_record,  # noqa: E402
                                  status_text)

DEFAULT_U = (3.0, 1.0, 0.5, 0.35, 0.15)   # rad, loose -> tight (the warm-start order)
DEFAULT_R = (100.0, 30.0, 10.0, 3.0)            # rad/s
DEFAULT_T = (1.0, 2.0, 4.0, 8.0)                # s
# the quick cells include the admissible dive itself (U 0.35 rad, R 10 rad/s, T 3 s), so that the smoke run shows
# flight (a 0.3 s dive needs 18 rad of fin: every cell of a shorter quick run was infeasible and its figures empty)
QUICK = dict(u_max=[1.0, 0.35], rate_max=[10.0], durations=[3.0], batch=2, holdout=4, horizon_pad=1.0)
QUICK_EQUAL_STEPS = 2                          # --quick --budget-mode equal
QUICK_MAX_STEPS, QUICK_PATIENCE = 3, 1         # --quick, converged mode: a validation every step
FLY_RATE = 0.95


def cell_key(U, R, T, family):
    return f"U{U:g}_R{R:g}_T{T:g}_{family}"


def build_parser():
    doc = __doc__.replace("``", "").split("\n\n")
    ap = argparse.ArgumentParser(
        prog="python -m experiments.frontier", description=doc[0] + " " + doc[4],
        parents=[out_flag("results/frontier", help="output folder"),
                 scenario_flag("admissible", help="base scenario (name or JSON file) whose U, rate limit and dive "
                                                  "duration the grid replaces (default admissible)"),
                 quick_flag(help="a smoke run (U 1 and 0.35 rad x rate 10 rad/s x the admissible 3 s dive, 1 s after "
                                 "it, both families, tiny batches, a guard of 3 steps with a validation every step and "
                                 "patience 1, or 2 steps with --budget-mode equal; for the tests)"),
                 seed_flag(0, help="seed of the training samples (default 0)")])
    ap.add_argument("--u-max", type=float, nargs="+", default=list(DEFAULT_U),
                    help=f"amplitude limits U, rad, loose to tight (default {' '.join(map(str, DEFAULT_U))})")
    ap.add_argument("--rate-max", type=float, nargs="+", default=list(DEFAULT_R),
                    help=f"rate limits, rad/s (default {' '.join(map(str, DEFAULT_R))})")
    ap.add_argument("--durations", type=float, nargs="+", default=list(DEFAULT_T),
                    help=f"dive durations T, s (default {' '.join(map(str, DEFAULT_T))})")
    add_budget_arguments(ap, equal_budget="the same --steps steps for every cell")
    ap.add_argument("--steps", type=int, default=None,
                    help="with --budget-mode equal: tuning steps per cell (default 12)")
    ap.add_argument("--batch", type=int, default=8, help="training samples per step (default 8)")
    ap.add_argument("--holdout", type=int, default=64, help="held-out samples per cell (default 64)")
    ap.add_argument("--horizon-pad", type=float, default=3.0,
                    help="simulated time after the end of the dive, s (default 3)")
    ap.add_argument("--objective", type=Path, default=None, metavar="FILE",
                    help="JSON of the ObjectiveConfig fields every cell is tuned against, bare or as the "
                         "'objective' entry of a python -m tuning --config file (docs/configs/*_objective.json); "
                         "default: ObjectiveConfig's defaults")
    ap.add_argument("--no-baseline", action="store_true", help="skip the fixed-gain baseline")
    ap.add_argument("--resume", action="store_true", help="keep finished cells in OUT/cells (default: start afresh)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--workers", type=int, default=None,
                    help="worker processes, one per CPU core by default: each takes whole warm-start chains "
                         "(family, T, rate) and runs on one XLA device")
    ap.add_argument("--worker-index", type=int, default=None, help=argparse.SUPPRESS)
    return ap


def read_objective(path: Path | None, ap) -> dict:
    """--objective FILE as a JSON-ready dict of ObjectiveConfig fields, checked by constructing the config
    (refused in one line naming the flag); {} without the flag (ObjectiveConfig's defaults)."""
    if path is None:
        return {}
    from tuning.objective import ObjectiveConfig
    try:
        d = json.loads(Path(path).read_text())
    except OSError as e:
        ap.error(f"--objective: cannot read {path} ({e.strerror})")
    except ValueError as e:
        ap.error(f"--objective: {path} is not valid JSON ({e})")
    if isinstance(d, dict) and set(d) == {"objective"}:
        d = d["objective"]
    if not isinstance(d, dict):
        ap.error(f"--objective: {path} must hold a JSON object of ObjectiveConfig fields, got a {type(d).__name__}")
    try:
        cfg = ObjectiveConfig(**d)  # it reads the soft limits as JSON lists, "inf" for infinity
    except (TypeError, ValueError) as e:
        ap.error(f"--objective: {path}: {e}")
    return {k: [("inf" if x == math.inf else x) for x in v] if isinstance(v, tuple) else v
            for k, v in cfg.to_dict().items()}  # JSON has no infinity: "inf", as ObjectiveConfig reads it


def _cell_scenario(base, U, R, T, pad):
    return dataclasses.replace(base, name=f"admissible_U{U:g}_R{R:g}_T{T:g}", u_max=(U, U), rate_max=(R, R),
                               duration=T, horizon=T + base.t_start + pad)


def _check_trim(base, args, ap) -> None:
    """Before any cell: the servos start at the level trim, so the tightest U must hold the trim of the
    nominal plant and of the samples (a cell beyond it could not start: refused in one line)."""
    sc = _cell_scenario(base, min(args.u_max), max(args.rate_max), max(args.durations), args.horizon_pad)
    msg = trim_limit_message(sc, sc.initial_state()[1], "the nominal plant")
    if msg is None:
        s = sc.samples(jax.random.PRNGKey(args.seed), max(args.holdout, 256))
        msg = trim_limit_message(sc, s.actuator.u0, "samples of the uncertainty set")
    if msg is not None:
        ap.error(f"--u-max {min(args.u_max):g}: {msg}")


def run_cell(sc, start_gains: Path | None, start_preset: str, args, work: Path):
    """Tune one cell from ``start_gains`` (or the preset) and evaluate it on held-out samples."""
    import scvjax
    from scvjax.control.gains_io import save_gains
    from tuning.report import evaluate, summarize
    from tuning.optimizer import OptimizerConfig
    from tuning.train import TuneConfig, tune
    # objective: --objective's fields, else {}: ObjectiveConfig's defaults, stated explicitly (the cells are renamed
    # scenarios, so the per-name SCENARIO_OBJECTIVES of the admissible scenario do not apply to them)
    if getattr(args, "budget_mode", "equal") == "converged":
        # the tuner's defaults (a validation every 5 steps, samples redrawn every 10, 5 warm-up steps) but a smaller
        # validation batch; the quick run validates every step so that its 3 steps can see a plateau
        quick = bool(getattr(args, "quick", False))
        budget = dict(steps=args.max_steps, plateau_patience=args.patience, val_every=1 if quick else 5,
                      checkpoint_every=args.max_steps, resample_every=4 if quick else 10,
                      optimizer=OptimizerConfig(warmup=min(2, args.max_steps - 1)) if quick else OptimizerConfig())
    else:  # the former fixed budget (12 steps): 3 validations, samples redrawn every 4 steps, 2 warm-up steps
        budget = dict(steps=args.steps, val_every=max(1, args.steps // 3), checkpoint_every=max(args.steps, 1),
                      resample_every=4, optimizer=OptimizerConfig(warmup=min(2, args.steps - 1)))
    cfg = TuneConfig(scenario=sc.to_dict(), objective=dict(getattr(args, "objective_fields", None) or {}),
                     preset=start_preset, gains=None if start_gains is None else str(start_gains),
                     batch=args.batch, holdout=args.holdout, seed=args.seed,
                     val_batch=max(4, min(16, args.holdout)), **budget)
    t0 = time.perf_counter()
    if work.exists():
        for f in work.glob("*"):
            f.unlink()
    res = tune(cfg, work, progress=False)
    t_tune = time.perf_counter() - t0
    tuned = scvjax.Preset(f"tuned_{sc.name}", "experiments.frontier", res.config, res.params)
    save_gains(work / "gains.json", tuned, base_preset=start_preset)
    hold = sc.samples(jax.random.PRNGKey(cfg.holdout_seed + cfg.seed), args.holdout)
    out, terms, robust = evaluate(res.params, res.config, hold, sc.sim(record=False), cfg.objective_config,
                                  reference=sc.reference())
    s = summarize(out, terms, robust, tol=sc.tol)
    m = out.metrics
    div = np.asarray(out.diverged, bool)
    rms = np.asarray(m.rms_z_settled, float)
    flies = (~div) & np.isfinite(rms) & (rms <= sc.tol) & np.asarray(m.in_validity, bool)
    stable = ~div
    return dict(
        success_rate=float(flies.mean()), stable_rate=float(stable.mean()), validity_rate=s["validity_rate"],
        tracking_success_rate=s["success_rate"],
        rms_z_settled_median=s["rms_z_settled"]["median"], rms_z_settled_p95=s["rms_z_settled"]["p95"],
        planing_time_median=float(np.median(np.asarray(m.planing_time)[stable])) if stable.any() else None,
        max_abs_u=s.get("u_max_abs_per_input"), max_abs_rate=s.get("rate_max_abs_per_input"),
        best_step=res.best_step, feasibility=sc.feasibility()._asdict(), holdout=args.holdout,
        budget=_budget(args), **convergence_record(res, cfg, t_tune))


def _budget(args) -> dict:
    """The budget of the run's cells (recorded in each cell; a --resume keeps only cells of the same budget), with
    the --objective's fields when one is given (so that a resume never mixes cells of two objectives)."""
    objective = getattr(args, "objective_fields", None)
    extra = dict(objective=objective) if objective else {}
    if getattr(args, "budget_mode", "equal") == "converged":
        return dict(budget_mode="converged", max_steps=args.max_steps, patience=args.patience, **extra)
    return dict(budget_mode="equal", steps=args.steps, **extra)


def _check_resume(cells_dir: Path, args, ap) -> None:
    """--resume: refuse, before any cell, finished cells tuned with another budget (never mixed silently)."""
    want = _budget(args)
    for f in sorted(cells_dir.glob("*.json")):
        if f.name.endswith(".gains.json"):
            continue
        try:
            got = json.loads(f.read_text()).get("budget") or dict(budget_mode="equal")
        except (OSError, ValueError):
            continue  # an unreadable cell is rerun by the worker that owns it
        if got.get("budget_mode") != want["budget_mode"] or (len(got) > 1 and got != want):
            ap.error(f"--resume: {f} was tuned with another budget ({got}; this run: {want}); pass the same "
                     f"--budget-mode / --max-steps / --patience / --steps as that run, or drop --resume")


def main(argv=None):
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.quick:
        for k, v in QUICK.items():
            setattr(args, k, v)
        if args.budget_mode == "equal":
            args.steps = QUICK_EQUAL_STEPS
        else:
            args.max_steps = QUICK_MAX_STEPS if args.max_steps is None else args.max_steps
            args.patience = QUICK_PATIENCE if args.patience is None else args.patience
    check_budget_arguments(args, ap, {"steps": "--steps"}, val_every=1 if args.quick else 5)
    if args.budget_mode == "equal" and args.steps is None:
        args.steps = 12
    for name in ("u_max", "rate_max", "durations"):
        vals = getattr(args, name)
        if not vals or not all(math.isfinite(x) and x > 0 for x in vals):
            ap.error(f"--{name.replace('_', '-')}: must be numbers > 0, got {vals}")
    for name in (("steps",) if args.budget_mode == "equal" else ()) + ("batch", "holdout"):
        if getattr(args, name) < 1:
            ap.error(f"--{name}: must be >= 1, got {getattr(args, name)}")
    if not (math.isfinite(args.horizon_pad) and args.horizon_pad > 0):
        ap.error(f"--horizon-pad: must be > 0, got {args.horizon_pad}")
    args.objective_fields = read_objective(args.objective, ap)
    check_out_dir(args.out, ap)
    setup(precision="float64")
    from scvjax.study.scenario import get_scenario
    try:
        base = get_scenario(args.scenario)
    except ValueError as e:
        ap.error(str(e))
    if base.manoeuvre != "dive" or not base.actuators:
        ap.error(f"--scenario: the frontier varies the servo limits and the dive duration; {base.name} has "
                 f"manoeuvre {base.manoeuvre!r} and actuators={base.actuators}")
    if args.worker_index is None:
        _check_trim(base, args, ap)
    cells_dir = args.out / "cells"
    cells_dir.mkdir(parents=True, exist_ok=True)
    if not args.resume and args.worker_index is None:
        for f in cells_dir.glob("*.json"):
            f.unlink()
    elif args.worker_index is None:
        _check_resume(cells_dir, args, ap)
    families = ("rbf",) if args.no_baseline else ("rbf", "fixed")
    presets = dict(rbf="recommended", fixed="recommended_no_rbf")
    Us = sorted(args.u_max, reverse=True)
    chains = [(fam, T, R) for fam in families for T in args.durations for R in args.rate_max]
    workers = args.workers if args.workers is not None else (1 if args.quick else (os.cpu_count() or 1))
    workers = max(1, min(workers, len(chains)))
    t0 = time.perf_counter()
    if args.worker_index is None and workers > 1:
        _run_workers(argv, args, workers, len(chains) * len(Us))
        cells = [(U, R, T, fam) for (fam, T, R) in chains for U in Us]
        results = {cell_key(U, R, T, fam): json.loads((cells_dir / f"{cell_key(U, R, T, fam)}.json").read_text())
                   for (U, R, T, fam) in cells}
        rc = _finish(results, Us, args, families, t0, len(cells))
        finish(args.out, argv, _written(results, families))
        return rc
    if args.worker_index is not None:
        chains = [c for i, c in enumerate(chains) if i % workers == args.worker_index]
    cells = [(U, R, T, fam) for (fam, T, R) in chains for U in Us]
    bar = None
    if not args.no_progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=len(cells), desc="frontier cells (each new horizon compiles)", unit="cell")
    results = {}
    for (U, R, T, fam) in cells:
        key = cell_key(U, R, T, fam)
        path = cells_dir / f"{key}.json"
        if path.exists():
            results[key] = json.loads(path.read_text())
        else:
            i = Us.index(U)
            prev = cells_dir / f"{cell_key(Us[i - 1], R, T, fam)}.gains.json" if i > 0 else None
            start = prev if (prev is not None and prev.exists()) else None
            sc = _cell_scenario(base, U, R, T, args.horizon_pad)
            work = args.out / "work" / key
            r = run_cell(sc, start, presets[fam], args, work)
            r.update(U=U, rate_max=R, duration=T, family=fam, warm_start=None if start is None else start.name)
            (cells_dir / f"{key}.gains.json").write_bytes((work / "gains.json").read_bytes())
            write_json(path, r)
            results[key] = json.loads(path.read_text())
        if bar is not None:
            bar.update(1)
            bar.set_postfix(cell=key, success=f"{results[key]['success_rate']:.0%}")
    if bar is not None:
        bar.close()
    if args.worker_index is not None:
        return 0
    rc = _finish(results, Us, args, families, t0, len(cells))
    finish(args.out, argv, _written(results, families))
    return rc


def _written(results, families) -> list:
    """The files of OUT a finished run wrote (for its manifest): the summary, the figures, every cell."""
    figures = ["success.png", "tracking.png", "validity.png", "planing.png", "frontier.png"]
    figures += ["rbf_vs_fixed.png"] if len(families) == 2 else []
    cells = [f"cells/{key}{ext}" for key in results for ext in (".json", ".gains.json")]
    return ["frontier.json", "frontier.md", *figures, *cells]


def _run_workers(argv, args, workers, n_cells):
    """Start ``workers`` processes on the same OUT (each resumes its own cells), show their progress."""
    import subprocess
    cells_dir = args.out / "cells"
    base = list(sys.argv[1:] if argv is None else argv)
    base = [a for a in base if a not in ("--resume",)] + ["--resume", "--no-progress", "--workers", str(workers)]
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split()
                                if "xla_force_host_platform_device_count" not in f)
    procs = [subprocess.Popen([sys.executable, "-m", "experiments.frontier", *base, "--worker-index", str(i)], env=env)
             for i in range(workers)]
    bar = None
    if not args.no_progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=n_cells, desc=f"frontier cells ({workers} workers; each new horizon compiles)", unit="cell")
    try:
        while any(p.poll() is None for p in procs):
            time.sleep(2.0)
            if bar is not None:
                bar.n = len([f for f in cells_dir.glob("*.json") if not f.name.endswith(".gains.json")])
                bar.refresh()
    except KeyboardInterrupt:
        for p in procs:
            p.terminate()
        print(f"\ninterrupted: finished cells are in {cells_dir}; rerun with --resume to continue", file=sys.stderr)
        raise SystemExit(130)
    if bar is not None:
        bar.close()
    bad = [i for i, p in enumerate(procs) if p.returncode != 0]
    if bad:
        raise SystemExit(f"frontier: worker(s) {bad} failed; finished cells are kept, rerun with --resume")


def _finish(results, Us, args, families, t0, n_cells):
    summary = _summarise(results, Us, args, families)
    summary["wall_s"] = time.perf_counter() - t0
    summary["devices"] = jax.device_count()
    write_json(args.out / "frontier.json", summary)
    (args.out / "frontier.md").write_text(_markdown(summary))
    _plots(summary, args.out, Us, args, families)
    print(f"wrote {args.out}/frontier.json, frontier.md and figures ({n_cells} cells in {summary['wall_s']:.0f} s)")
    for T, fr in summary["frontier"].items():
        print(f"T = {T} s: " + "; ".join(_frontier_text(fam, fr[fam]) for fam in families))
    print(_convergence_note(summary).replace("**", ""))
    return 0


def _convergence_note(summary) -> str:
    c = summary["convergence"]
    if c["budget_mode"] != "converged":
        return (f"Equal budget ({summary['settings'].get('steps')} steps per cell), the convergence test off: "
                f"these cells are equal-budget results, not converged ones.")
    if not c["unconverged_cells"]:
        return f"Every cell converged before the guard of {c['max_steps']} steps."
    return (f"**Not converged (budget, not converged): {len(c['unconverged_cells'])} of {c['cells']} cells reached the "
            f"guard of {c['max_steps']} steps without converging: {', '.join(c['unconverged_cells'])}.**")


def _markdown(summary) -> str:
    """OUT/frontier.md: one row per cell (success, convergence, steps), the unconverged cells named under it."""
    s = summary["settings"]
    c = summary["convergence"]
    budget = (f"each cell tuned until the tuner's plateau criterion declares convergence (patience {c['patience']}), "
              f"guard {c['max_steps']} steps" if c["budget_mode"] == "converged"
              else f"equal budget: {s.get('steps')} steps per cell, the convergence test off")
    lines = ["# Admissible-flight frontier: every cell\n",
             f"Budget: {budget}; batch {s['batch']}, {s['holdout']} held-out samples per cell; a cell flies at "
             f"{summary['fly_threshold']:.0%} success.\n",
             "| family | T (s) | rate limit (rad/s) | U (rad) | success | stable | converged | steps "
             "| tuning time (s) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for cell in sorted(summary["cells"], key=lambda x: (x["family"], x["duration"], -x["rate_max"], -x["U"])):
        status = cell.get("status") or status_text(cell)
        wall = cell.get("tune_wall_s")
        lines.append(f"| {cell['family']} | {cell['duration']:g} | {cell['rate_max']:g} | {cell['U']:g} | "
                     f"{cell['success_rate']:.1%} | {cell['stable_rate']:.1%} | "
                     f"{f'**{status}**' if status == 'budget, not converged' else status} | "
                     f"{cell.get('steps_used', s.get('steps'))} | {'n/a' if wall is None else f'{wall:.1f}'} |")
    return "\n".join(lines) + "\n\n" + _convergence_note(summary) + "\n"


def _frontier_text(fam, f):
    if f["smallest_u_max"] is None:
        return f"{fam}: none flies (no cell reaches {FLY_RATE:.0%} success)"
    return f"{fam}: smallest U {f['smallest_u_max']:g} rad, smallest rate {f['smallest_rate_max']:g} rad/s"



def _summarise(results, Us, args, families):
    frontier = {}
    for T in args.durations:
        frontier[f"{T:g}"] = {}
        for fam in families:
            fly = [(c["U"], c["rate_max"]) for c in results.values()
                   if c["duration"] == T and c["family"] == fam and c["success_rate"] >= FLY_RATE]
            frontier[f"{T:g}"][fam] = dict(smallest_u_max=min((u for u, _ in fly), default=None),
                                           smallest_rate_max=min((r for _, r in fly), default=None),
                                           flying_cells=len(fly))
    budget = _budget(args)
    cells = list(results.values())
    bad = [cell_key(c["U"], c["rate_max"], c["duration"], c["family"]) for c in cells
           if c.get("plateau_patience") and not c.get("converged")]
    convergence = dict(budget, cells=len(cells), unconverged_cells=bad if budget["budget_mode"] == "converged" else [],
                       converged_cells=sum(bool(c.get("converged")) for c in cells))
    return dict(cells=cells, frontier=frontier, fly_threshold=FLY_RATE, convergence=convergence,
                settings=dict(u_max=Us, rate_max=list(args.rate_max), durations=list(args.durations),
                              **{k: v for k, v in budget.items()}, batch=args.batch, holdout=args.holdout,
                              seed=args.seed, horizon_pad_s=args.horizon_pad, height_m=20.0, tau_s=0.02,
                              families=list(families)))


def _grid(summary, key, fam, T, Us, Rs):
    g = np.full((len(Us), len(Rs)), np.nan)
    for c in summary["cells"]:
        if c["family"] == fam and c["duration"] == T:
            v = c.get(key)
            g[Us.index(c["U"]), Rs.index(c["rate_max"])] = np.nan if v is None else v
    return g


def _plots(summary, out, Us, args, families):
    import matplotlib.pyplot as plt
    Rs = list(args.rate_max)
    Ts = list(args.durations)
    specs = [("success.png", "success_rate", "success rate (stable, RMS <= 1 cm, in validity)", "viridis", (0, 1)),
             ("tracking.png", "rms_z_settled_median", "median RMS e_z after the dive (m)", "magma_r", None),
             ("validity.png", "validity_rate", "fraction inside the small-angle range", "viridis", (0, 1)),
             ("planing.png", "planing_time_median", "median fraction of time planing", "magma", (0, None))]
    for fname, key, label, cmap, lim in specs:
        fig, axs = plt.subplots(len(families), len(Ts), figsize=(3.2 * len(Ts) + 1, 2.8 * len(families) + 0.6),
                                squeeze=False, layout="constrained")
        im = None
        for i, fam in enumerate(families):
            for j, T in enumerate(Ts):
                a = axs[i, j]
                g = _grid(summary, key, fam, T, Us, Rs)
                kw = {}
                if lim is not None:
                    kw = dict(vmin=lim[0], vmax=lim[1] if lim[1] is not None else max(np.nanmax(g), 1e-3)
                              if np.isfinite(g).any() else 1)
                if not np.isfinite(g).any():  # no axes over empty data: say why the panel is empty
                    a.set_axis_off()
                    a.set_title(f"{'RBF' if fam == 'rbf' else 'fixed gain'}, T = {T:g} s", fontsize=9)
                    a.text(0.5, 0.5, "no data: no cell stable", ha="center", va="center", transform=a.transAxes)
                    continue
                im = a.imshow(g, cmap=cmap, aspect="auto", origin="upper", **kw)
                a.set_xticks(range(len(Rs)), [f"{r:g}" for r in Rs])
                a.set_yticks(range(len(Us)), [f"{u:g}" for u in Us])
                a.set(xlabel="rate limit (rad/s)", ylabel="amplitude limit U (rad)",
                      title=f"{'RBF' if fam == 'rbf' else 'fixed gain'}, T = {T:g} s", )
                for (ii, jj), v in np.ndenumerate(g):
                    a.text(jj, ii, "-" if not np.isfinite(v) else f"{v:.2g}", ha="center", va="center", fontsize=7,
                           color="w")
        if im is not None:
            fig.colorbar(im, ax=axs, label=label, shrink=0.8)
        fig.suptitle(f"{label}: 20 m dive over T s, tuned per cell, {args.holdout} held-out samples", fontsize=10)
        save_figure(fig, out / fname)
        plt.close(fig)
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.8), layout="constrained")
    drawn = [False, False]
    for fam, mk in zip(families, ("o-", "s--")):
        lab = "RBF adaptive SMC" if fam == "rbf" else "fixed-gain SMC"
        for k, key in enumerate(("smallest_u_max", "smallest_rate_max")):
            v = [summary["frontier"][f"{T:g}"][fam][key] for T in Ts]
            if any(x is not None for x in v):
                axs[k].plot(Ts, [np.nan if x is None else x for x in v], mk, label=lab)
                drawn[k] = True
    axs[0].set(xlabel="dive duration T (s)", ylabel="smallest U that flies (rad)",
               title=f"amplitude frontier (>= {FLY_RATE:.0%} success)")
    axs[1].set(xlabel="dive duration T (s)", ylabel="smallest rate limit that flies (rad/s)",
               title="rate frontier (any U)")
    for a, ok, lim in zip(axs, drawn, (0.35, 10.0)):
        if not ok:  # no axes over empty data
            a.set_axis_off()
            a.text(0.5, 0.5, f"none flies (no cell reaches {FLY_RATE:.0%} success)", ha="center", va="center",
                   transform=a.transAxes)
            continue
        a.set_yscale("log")
        a.axhline(lim, color="k", lw=0.8, ls=":", label="admissible limit")
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=8)
    save_figure(fig, out / "frontier.png")
    plt.close(fig)
    if len(families) == 2:
        fig, axs = plt.subplots(1, len(Ts), figsize=(3.2 * len(Ts) + 1, 3.0), squeeze=False, layout="constrained")
        im = None
        for j, T in enumerate(Ts):
            d = _grid(summary, "success_rate", "rbf", T, Us, Rs) - _grid(summary, "success_rate", "fixed", T, Us, Rs)
            a = axs[0, j]
            im = a.imshow(d, cmap="RdBu", vmin=-1, vmax=1, aspect="auto")
            a.set_xticks(range(len(Rs)), [f"{r:g}" for r in Rs])
            a.set_yticks(range(len(Us)), [f"{u:g}" for u in Us])
            a.set(xlabel="rate limit (rad/s)", ylabel="U (rad)", title=f"T = {T:g} s")
            for (ii, jj), v in np.ndenumerate(d):
                a.text(jj, ii, "-" if not np.isfinite(v) else f"{v:+.2f}", ha="center", va="center", fontsize=7)
        fig.colorbar(im, ax=axs, label="success rate: RBF minus fixed gain", shrink=0.8)
        save_figure(fig, out / "rbf_vs_fixed.png")
        plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())

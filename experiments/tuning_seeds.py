"""How reliable is a tuning run? The default ``python -m tuning`` over several training seeds.

    python -m experiments.tuning_seeds [--out DIR] [--seeds 0 1 2 3 4 5 6 7] [-- EXTRA TUNING FLAGS]
    # e.g. the continuation over the servo limits:
    python -m experiments.tuning_seeds --out results/seeds_continuation -- --limit-schedule 3 1.5 1

Runs ``python -m tuning --out DIR/seed_K --seed K --restarts 0 --allow-worse EXTRA --no-progress`` for
every seed, one after the other (each run uses every core; one run per seed: ``--restarts 0`` is left
out when EXTRA sets ``--restarts`` or a ``--population`` of more than one), and writes DIR/seeds.json and DIR/seeds.md: per seed
the held-out report of that run (256 samples, exact laws: diverged, success, share inside the
model's validity range, peak deflection of each servo against the scenario's limits, robust
cost, median settled RMS error), the best step, whether and where the run converged (or stopped on
its budget, or returned its start) and the tuning wall time, and the counts of runs with no held-out
divergence and of converged runs. A seed whose folder already holds a report.json is read, not rerun
(an interrupted study resumes), provided its history.json records the same settings.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from experiments._cli import command_line, finish, out_flag
from scvjax.outputs import check_out_dir, write_atomic, write_json


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(prog="python -m experiments.tuning_seeds", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                                 parents=[out_flag("results/tuning_seeds", help="output folder")])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(8)), help="training seeds (--seed of each run)")
    args = ap.parse_args(own)
    if any(s < 0 for s in args.seeds) or len(set(args.seeds)) != len(args.seeds):
        ap.error(f"--seeds: distinct integers >= 0, got {args.seeds}")
    for f in ("--out", "--seed", "--resume", "--no-progress"):
        if f in extra:
            ap.error(f"{f} after '--': this command sets it for every run")
    check_out_dir(args.out, ap)
    rows, reference = [], None
    for s in args.seeds:
        run = args.out / f"seed_{s}"
        if not (run / "report.json").exists():
            cmd_extra = ["--resume"] if (run / "checkpoint.npz").exists() else []  # an interrupted run: continue it
            # one run per seed: a single member (the default) is not restarted unless asked; a population
            # has no restarts
            pop = extra[extra.index("--population") + 1:][:1] if "--population" in extra else ["1"]
            once = ["--restarts", "0"] if pop == ["1"] and "--restarts" not in extra else []
            # a run no better than its start is a result of the study (a column), not a failure (exit 3)
            cmd = [sys.executable, "-m", "tuning", "--out", str(run), "--seed", str(s), "--no-progress", *once,
                   "--allow-worse", *extra, *cmd_extra]
            print(" ".join(cmd[1:]), flush=True)
            if subprocess.call(cmd) != 0:
                print(f"error: the run of seed {s} failed (its folder {run} is kept)", file=sys.stderr)
                return 1
        hist = json.loads((run / "history.json").read_text())
        cfg = dict(hist["config"])
        cfg.pop("seed")
        if reference is None:
            reference = cfg
        elif cfg != reference:
            print(f"error: {run} was tuned with other settings than the first seed's; use another --out",
                  file=sys.stderr)
            return 2
        rep = json.loads((run / "report.json").read_text())
        a = rep["after"]
        rows.append(dict(seed=s, diverged=a["diverged"], samples=a["samples"], success_rate=a["success_rate"],
                         validity_rate=a["validity_rate"], u_peak_rad=a["u_max_abs_per_input"],
                         robust_cost=a["robust_cost"], rms_z_settled_median_m=a["rms_z_settled"]["median"],
                         best_step=hist["best_step"],
                         # wall time: report.json (history.json held it before it became reproducible)
                         tune_wall_s=rep.get("tune_wall_s", hist.get("tune_wall_s")),
                         converged=hist.get("converged"), converged_step=hist.get("converged_step"),
                         returned_start=hist.get("returned_start")))
    clean = sum(r["diverged"] == 0 for r in rows)
    converged = sum(bool(r["converged"]) for r in rows)
    # the reliability targets: held-out success and validity >= 99.5 % in every run, and the spread of the
    # (member-selected) median settled RMS across runs (undefined when a run has no stable sample)
    ok995 = sum(r["success_rate"] is not None and r["success_rate"] >= 0.995 and r["validity_rate"] >= 0.995
                for r in rows)
    rms_all = [r["rms_z_settled_median_m"] for r in rows]
    spread = (max(rms_all) / min(rms_all)) if rms_all and all(x is not None and x > 0 for x in rms_all) else None
    walls = [r["tune_wall_s"] for r in rows if r["tune_wall_s"] is not None]
    res = dict(command=command_line("experiments.tuning_seeds", argv), tuning_flags=extra,
               runs=rows, runs_without_divergence=clean, runs_converged=converged, runs_success_995=ok995,
               rms_worst_over_best=spread, tune_wall_s_median=float(np.median(walls)) if walls else None,
               n_runs=len(rows))
    write_json(args.out / "seeds.json", res)
    lines = [f"# {res['command']}", "", f"runs with no held-out divergence: **{clean} / {len(rows)}**; "
             f"converged: **{converged} / {len(rows)}**; success and validity >= 99.5 %: **{ok995} / {len(rows)}**; "
             f"worst / best median settled RMS across runs: **"
             f"{'undefined (a run has no stable sample)' if spread is None else f'{spread:.2f}'}**; median tuning "
             f"time {'n/a' if not walls else f'{np.median(walls):.0f} s'}", "",
             "| seed | diverged (held out) | success | in validity | peak abs u fin / cav (rad) | robust cost | "
             "RMS e_z settled, median (mm) | best step | converged at | tuning (s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        rms = "n/a" if r["rms_z_settled_median_m"] is None else f"{1e3 * r['rms_z_settled_median_m']:.3g}"
        peak = " / ".join("n/a" if u is None else f"{u:.3f}" for u in r["u_peak_rad"])
        conv = ("no (budget)" if not r["converged"] else f"step {r['converged_step']}") \
            if r["converged"] is not None else "n/a"
        conv += " (the start returned)" if r["returned_start"] else ""
        wall = "n/a" if r["tune_wall_s"] is None else f"{r['tune_wall_s']:.0f}"
        lines.append(f"| {r['seed']} | {r['diverged']}/{r['samples']} | {r['success_rate']:.1%} | "
                     f"{r['validity_rate']:.1%} | {peak} | {r['robust_cost']:.3g} | {rms} | {r['best_step']} | "
                     f"{conv} | {wall} |")
    write_atomic(args.out / "seeds.md", "\n".join(lines) + "\n")
    finish(args.out, argv, ["seeds.json", "seeds.md"] + [f"seed_{r['seed']}/{f}" for r in rows
                                                          for f in ("gains.json", "history.json", "report.json")])
    print("\n".join(lines[2:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""python -m tuning [--out DIR] [--scenario NAME|FILE] [--preset NAME | --gains FILE] [--steps N]
                 [--patience P] [--homotopy H] [--allow-worse] [--population K [--start-jitter S]]
                 [--batch B] [--horizon S] [--seed K] [--holdout N] [--limit-schedule F ...]
                 [--restarts K] [--precision P] [--config FILE] [--resume]
                 [--compile-cache DIR|auto|none]

Tunes the gains of a preset (or of a gains file: warm start) by gradient descent through the
closed loop on a scenario (default ``admissible``: a 20 m dive over 3 s through 0.35 rad,
10 rad/s, 20 ms servos) and writes, in DIR: gains.json (loadable by ``--gains`` everywhere),
history.json, loss_curve.png, report.json and report.md (held-out comparison on the same
scenario, exact laws), checkpoint.npz. On a CPU it gives XLA one host device per core (the
largest count <= cores that divides the batches; not when XLA_FLAGS sets a count) and splits
every batch over them. A single member (the default) checkpoints, resumes, and restarts a run that
never leaves the diverged region (``--restarts``, default 1); ``--population K`` tunes K members
(training seeds seed, seed + 1, ...) in one program, their closed loops one batch split over the devices, and
keeps the best by validation.

The run stops on convergence (``--patience``: a plateau of the validation cost, after step-size
reductions) or on its budget of ``--steps`` steps, and says which. A start that diverges on every
validation sample is first moved out of the dead region (``--homotopy``). Wall-clock times go to
timing.json and report.json only, so that the same command gives the same gains.json and
history.json byte for byte. Exit status: 0 done; 2 bad input; 3 the tuned gains are not better
than the start (no validation beat it, so the start is returned, or the held-out robust cost or
divergences are worse than the start's), unless ``--allow-worse``; 130 interrupted.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax

from scvjax.outputs import write_atomic
from scvjax.outputs import check_out_dir, save_figure, write_json


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Defaults appended to a flag's help only where its text does not state one already (and never
    'None' or 'False')."""

    def _get_help_string(self, action):
        h = action.help or ""
        if "default" in h or action.default is None or action.default is False or action.default == argparse.SUPPRESS:
            return h
        return super()._get_help_string(action)


def build_config(args, ap):
    from tuning.train import TuneConfig
    if args.preset is not None and args.gains is not None:
        ap.error("--preset: conflicts with --gains (the gains file gives the start and its family); give one of them")
    d = {}
    if args.config is not None:
        try:
            d = json.loads(Path(args.config).read_text())
        except OSError as e:
            ap.error(f"--config: cannot read {args.config} ({e.strerror})")
        except json.JSONDecodeError as e:
            ap.error(f"--config: {args.config} is not valid JSON ({e.msg} at line {e.lineno})")
        if not isinstance(d, dict):
            ap.error(f"--config: {args.config} must hold a JSON object of TuneConfig fields, got a "
                     f"{type(d).__name__}")
    if args.tune_estimator:
        d["tune_estimator"] = True
    if args.adaptive_law is not None:
        d["adaptive_law"] = args.adaptive_law
    if args.within_authority:
        d["within_authority"] = True
    for k in ("scenario", "preset", "gains", "steps", "batch", "val_batch", "horizon", "seed", "holdout", "precision",
              "limit_schedule"):
        val = getattr(args, k)
        if val is not None:
            d[k] = str(val) if k == "gains" else tuple(val) if k == "limit_schedule" else val
    if args.steps is None and "steps" not in d:  # the budget of this command (TuneConfig's own default is 60)
        d["steps"] = DEFAULT_BUDGET
    if args.patience is not None:
        d["plateau_patience"] = args.patience
    if args.homotopy is not None:
        d["homotopy"] = args.homotopy
    try:
        cfg = TuneConfig.from_dict(d, source=str(args.config) if args.config else "config")
        if args.patience is None and "plateau_patience" not in d:
            cfg = dataclasses.replace(cfg, plateau_patience=default_patience(cfg, args))
        return cfg
    except ValueError as e:
        ap.error(str(e))


# members of the default run: one. Over training seeds 0-15 the single-member run converged with no
# held-out divergence every time (docs/figures/tuning_seeds/default); on this 2-core machine a population
# of 8 costs 3.1-3.7x one member per step (docs/BENCHMARKS.md) for no measured gain in reliability
DEFAULT_POPULATION = 1
DEFAULT_PATIENCE = 3  # validations (every val_every = 5 steps: 15 steps) without a 0.1 % improvement
# the budget (--steps) of this command: a guard, the run stops on convergence before it. Measured on
# admissible (seed 0, 2 cores): the default run converges at step 70 of 200; at the former budget of 60 it
# stopped unconverged
DEFAULT_BUDGET = 200


def default_patience(cfg, args) -> int:
    """--patience when neither the flag nor the config file sets it: DEFAULT_PATIENCE when keep-best
    validation runs and it fits the budget, else 0 (off); on --resume of a checkpoint written without
    the convergence test, 0, so that the run resumes."""
    if args.resume:
        from tuning.checkpoint import peek_settings
        old = peek_settings(args.out / "checkpoint.npz")
        if old is not None:
            return int(old.get("plateau_patience", 0))
    fits = cfg.keep_best and DEFAULT_PATIENCE * cfg.val_every <= cfg.steps
    return DEFAULT_PATIENCE if fits else 0


def plot_history(history, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    steps = [h["step"] + 1 for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6), layout="constrained")
    ax[0].semilogy(steps, [h["loss"] if h["loss"] is not None else float("nan") for h in history], label="robust loss")
    ax[0].semilogy(steps, [h["tracking"] for h in history], label="mean tracking term", alpha=0.7)
    ax[0].set(xlabel="step", ylabel="loss (training batch, surrogate law)")
    ax[0].legend(fontsize=8)
    ax[1].semilogy(steps, [h["grad_norm"] if h["grad_norm"] is not None else float("nan") for h in history])
    ax[1].set(xlabel="step", ylabel="gradient norm")
    for a in ax:
        a.grid(alpha=0.3, which="both")
    save_figure(fig, path)
    plt.close(fig)


def main(argv=None, host_devices=False):
    """The command; ``host_devices`` (True when run as ``python -m tuning``, never when imported):
    one XLA host device per core before JAX starts (``scvjax.study.sharding.use_host_cores``)."""
    ap = argparse.ArgumentParser(prog="python -m tuning", description=__doc__.split("\n\n")[1].replace("``", ""),
                                 epilog=__doc__.split("\n\n")[2].replace("``", ""),
                                 formatter_class=_HelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results/tuning"), help="output folder")
    ap.add_argument("--scenario", default=None,
                    help="scenario name (admissible, paper, sensed, sensed_faults) or JSON file of Scenario fields "
                         "(default admissible)")
    ap.add_argument("--preset", default=None, help="starting preset (default recommended)")
    ap.add_argument("--gains", type=Path, default=None, help="warm start from this gains file instead of a preset")
    ap.add_argument("--steps", type=int, default=None,
                    help=f"the budget: the most optimiser steps (default {DEFAULT_BUDGET}, also when a --config file sets "
                         f"none); the run stops earlier when it converges (--patience)")
    ap.add_argument("--patience", type=int, default=None, metavar="P",
                    help=f"stop on convergence: after P validations (every 5 steps) without a 0.1 %% improvement of the "
                         f"best validation cost the step size is halved, after 2 such halvings without one the run "
                         f"is converged and stops; 0: off, run the whole budget (default {DEFAULT_PATIENCE} when it fits "
                         f"the budget, else 0; at most --steps / 5)")
    from tuning.train import HOMOTOPIES
    ap.add_argument("--homotopy", choices=HOMOTOPIES, default=None,
                    help="a start that diverges on every validation sample is first moved out: fixed_gain_twin raises "
                         "the RBF's initial weights so that its switching gain starts at the fixed-gain twin's "
                         "(default fixed_gain_twin; none: tune from the dead start)")
    ap.add_argument("--population", type=int, default=None, metavar="K",
                    help=f"tune K members at once (training seeds seed, seed + 1, ...; one program per step, "
                         f"their closed loops one batch split over the devices, not checkpointed) and keep the best member by validation; history.json "
                         f"and report.json give the spread; replaces --restarts (default {DEFAULT_POPULATION}; 1 "
                         f"when --resume or --restarts is given: a single member checkpoints)")
    ap.add_argument("--start-jitter", type=float, default=0.0, metavar="S",
                    help="with --population: members 1..K-1 start from the start perturbed by S N(0, 1) on every tuned "
                         "raw parameter (log-gains, ...), drawn from their seed; member 0 from the start itself")
    ap.add_argument("--allow-worse", action="store_true",
                    help="exit 0 even when the tuned gains are not better than the start (otherwise exit status 3)")
    ap.add_argument("--batch", type=int, default=None, help="training samples per step (default 16)")
    ap.add_argument("--val-batch", type=int, default=None, metavar="N",
                    help="validation samples (exact laws, drawn once; keep-best and the plateau criterion read "
                         "their cost): a larger set sees a rarer failure (default: the scenario's, 128 for admissible, "
                         "else 32)")
    ap.add_argument("--horizon", type=float, default=None, help="simulated time, s (default: the scenario's)")
    ap.add_argument("--seed", type=int, default=None, help="seed of the training samples (default 0)")
    ap.add_argument("--holdout", type=int, default=None, help="held-out samples of the report (default 256)")
    ap.add_argument("--limit-schedule", type=float, nargs="+", default=None, metavar="F",
                    help="continuation: factors on the servo limits over equal segments of the run, ending in 1 "
                         "(e.g. 3 1.5 1; default 1: the scenario's limits from the start)")
    ap.add_argument("--restarts", type=int, default=None,
                    help="if a run never leaves the diverged region (every validation sample diverged at every "
                         "validation), restart it from the same start with seed + 1, ... up to this many times "
                         "(in DIR/restart_K); 0: never (default 1; not with --population)")
    from tuning.train import PRECISIONS
    ap.add_argument("--precision", choices=PRECISIONS, default=None,
                    help="dtype of the training rollouts and their gradient (default float64); the gains, the "
                         "optimiser, validation and the report stay float64")
    from scvjax.control.presets import ADAPTIVE_LAWS
    ap.add_argument("--adaptive-law", choices=tuple(ADAPTIVE_LAWS), default=None,
                    help="switch a robust adaptive law on in the start (RBF SMC only; its parameter, e.g. the leakage "
                         "rate or dead-zone width, is tuned with the gains)")
    ap.add_argument("--tune-estimator", action="store_true",
                    help="tune the Kalman filter's process noise with the gains (a scenario whose sensing uses the "
                         "'kalman' estimator, e.g. sensed); writes DIR/estimator.json")
    ap.add_argument("--within-authority", action="store_true",
                    help="train and validate only on samples whose true plant can fly the path within the servo "
                         "limits (Scenario.authority; drawn from 4x as many candidates); the held-out report still "
                         "covers every sample and gives the rates within authority beside them")
    ap.add_argument("--config", type=Path, default=None, help="JSON of TuneConfig fields (flags override it)")
    ap.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.npz (same settings; a larger "
                    "--steps extends a finished run)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    from scvjax import compile_cache
    from scvjax.study import distributed
    compile_cache.add_argument(ap)
    distributed.add_arguments(ap)
    args = ap.parse_args(argv)
    args.out_created = not args.out.exists()  # removed again if the run is refused before any work
    check_out_dir(args.out, ap)
    if args.population is None:  # a single member is what checkpoints, resumes and restarts
        args.population = 1 if (args.resume or args.restarts is not None) else DEFAULT_POPULATION
    if args.population > 1 and args.restarts is not None:
        ap.error("--restarts with --population: the population replaces the restarts (its members are the seeds)")
    args.restarts = 1 if args.restarts is None else args.restarts
    if args.restarts < 0:
        ap.error(f"--restarts: must be an int >= 0, got {args.restarts}")
    if args.population < 1:
        ap.error(f"--population: must be an int >= 1, got {args.population}")
    if args.start_jitter and args.population == 1:
        ap.error("--start-jitter: jitters the members 1..K-1 of a population; pass --population K with K >= 2")
    if not (args.start_jitter >= 0 and args.start_jitter < float("inf")):
        ap.error(f"--start-jitter: must be a finite number >= 0, got {args.start_jitter}")
    if args.population > 1 and args.resume:
        ap.error("--population with --resume: a population run writes no checkpoint to resume")
    cfg = build_config(args, ap)
    single = args.coordinator is None and args.num_processes is None and not args.distributed_auto
    if host_devices and single:  # the training and validation batches split over one device per core
        import math
        from scvjax.study.sharding import use_host_cores
        use_host_cores(divides=math.gcd(cfg.batch, cfg.val_batch))
    jax.config.update("jax_enable_x64", True)
    compile_cache.configure(args.compile_cache, ap)
    group = distributed.from_arguments(args, ap)  # before anything starts JAX's backend
    return distributed.run(group, _run, args, argv, cfg, group)


def _run(args, argv, cfg, group):
    from scvjax.control.gains_io import save_gains
    from tuning.report import compare, report_markdown, worse_than_start
    from tuning.train import never_escaped, tune_with_restarts
    t0 = time.perf_counter()
    sc = cfg.resolved_scenario
    # a start whose level trim lies beyond the servo limits cannot fly: refused before any tuning
    from scvjax.study.feasibility import trim_limit_message
    msg = trim_limit_message(sc, sc.initial_state()[1], "the nominal plant")
    if msg is None and sc.actuators:
        held = sc.samples(jax.random.PRNGKey(cfg.holdout_seed + cfg.seed), cfg.holdout, cfg.uncertainty)
        msg = trim_limit_message(sc, held.actuator.u0, "held-out samples")
    if msg is not None:
        print(f"error: {msg}", file=sys.stderr)
        if getattr(args, "out_created", False) and args.out.is_dir() and not any(args.out.iterdir()):
            args.out.rmdir()  # nothing left behind by a refusal
        return 2
    for w in sc.feasibility().warnings():
        print(f"scenario {sc.name}: {w}", file=sys.stderr)
    bars = [None]
    show = not args.no_progress and group.is_writer

    def new_bar(where, desc="tuning"):
        from tuning.progress import ProgressBar
        from tuning.checkpoint import peek_step
        start = peek_step(where / "checkpoint.npz") if args.resume and (where / "checkpoint.npz").exists() else 0
        bars[0] = ProgressBar(cfg.steps, initial=start, desc=desc)

    def on_restart(k, seed):
        if group.is_writer:
            print(f"\nthe run never left the diverged region (every validation sample diverged): restart {k} "
                  f"with --seed {seed} in {args.out / f'restart_{k}'}", file=sys.stderr, flush=True)
        if bars[0] is not None:
            bars[0].close()
            new_bar(args.out / f"restart_{k}", desc=f"tuning, restart {k}")

    if show:
        new_bar(args.out)
    population = None
    try:
        first_seed = cfg.seed
        if args.population > 1:
            from tuning.train import tune_population
            if bars[0] is not None:
                bars[0].close()
                from tuning.progress import ProgressBar
                bars[0] = ProgressBar(cfg.steps, desc=f"tuning {args.population} members")
            pop = tune_population(cfg, args.population, start_jitter=args.start_jitter,
                                  on_progress=lambda k, e: bars[0] and k == 0 and bars[0](e))
            res, cfg = pop.members[pop.best], pop.configs[pop.best]
            # spread and selection: each member's returned gains on one common validation batch (the first
            # member's); best_cost: on the member's own validation batch
            population = dict(size=args.population, best_member=pop.best, best_seed=cfg.seed, spread=pop.spread,
                              start_cost=pop.start_cost, start_jitter=args.start_jitter,
                              members=[dict(seed=c.seed, best_step=m.best_step, converged_step=m.converged_step,
                                            returned_start=m.returned_start,
                                            selection_cost=None if pop.selection_costs is None
                                            else pop.selection_costs[k],
                                            best_cost=min((v["cost"] for v in m.validation if v.get("best")),
                                                          default=None))
                                       for k, (c, m) in enumerate(zip(pop.configs, pop.members))])
        else:
            res, cfg = tune_with_restarts(cfg, args.out, restarts=args.restarts, resume=args.resume,
                                          on_restart=on_restart, on_progress=lambda e: bars[0] and bars[0](e),
                                          processes=group)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        ck = args.out / "checkpoint.npz"
        saved = f"the last checkpoint is {ck}" if ck.exists() else "no checkpoint was written yet"
        if args.population > 1:
            saved = "a population run writes no checkpoint (--population 1 does)"
            print(f"\ninterrupted: {saved}; rerun the same command to start again", file=sys.stderr)
            return 130
        print(f"\ninterrupted: {saved}; rerun the same command with --resume to continue", file=sys.stderr)
        return 130
    finally:
        if bars[0] is not None:
            bars[0].close()
    t_tune = time.perf_counter() - t0
    if not group.is_writer:  # process 0 writes the gains and the report
        return 0
    import scvjax
    start_name = cfg.preset if cfg.gains is None else Path(cfg.gains).stem
    tuned = scvjax.Preset(f"tuned_{start_name}", f"tuned from {start_name} by python -m tuning", res.config, res.params)
    save_gains(args.out / "gains.json", tuned, base_preset=cfg.preset)
    # history.json holds no wall-clock time (the same command writes the same file); timing.json does
    history = [{k: v for k, v in h.items() if k != "step_time_s"} for h in res.history]
    write_json(args.out / "history.json", dict(config=cfg.to_dict(), history=history, stopped=res.stopped,
                                               best_step=res.best_step, validation=res.validation,
                                               restart=0 if population else cfg.seed - first_seed, never_escaped=never_escaped(res, cfg),
                                               converged=res.converged, converged_step=res.converged_step,
                                               budget_steps=cfg.steps, returned_start=res.returned_start,
                                               homotopy=res.homotopy, population=population))
    write_json(args.out / "timing.json", dict(tune_wall_s=t_tune,
                                              step_time_s=[h.get("step_time_s") for h in res.history]))
    plot_history(res.history, args.out / "loss_curve.png")
    print("evaluating start and tuned gains on held-out samples (exact switching law)...", flush=True)
    if res.estimator is not None:
        write_json(args.out / "estimator.json", dict(res.estimator, scenario=cfg.resolved_scenario.name,
                                                     note="the Kalman filter's process noise kf_q tuned with the "
                                                          "gains (scvjax.model.sensing.Sensors.kf_q)"))
    try:
        rep = compare(res.start, res.params, res.config, cfg, cfg.objective_config, estimator=res.estimator)
    except KeyboardInterrupt:
        print(f"\ninterrupted during the held-out evaluation: the tuned gains are saved in {args.out / 'gains.json'} "
              f"(with history.json); the report was not written", file=sys.stderr)
        return 130
    rep["tune_wall_s"] = t_tune
    rep["total_wall_s"] = time.perf_counter() - t0
    rep["stopped"] = res.stopped
    rep.update(converged=res.converged, converged_step=res.converged_step, budget_steps=cfg.steps,
               returned_start=res.returned_start, homotopy=res.homotopy, population=population)
    worse_holdout = worse_than_start(rep)  # a higher held-out robust cost or more divergences than the start
    rep["worse_than_start"] = bool(worse_holdout)
    write_json(args.out / "report.json", rep)
    cmd = "python -m tuning " + " ".join(sys.argv[1:] if argv is None else argv)
    # report_markdown leads with the verdicts worse_than_start and returned_start; the convergence after the table
    write_atomic(args.out / "report.md", report_markdown(rep, cmd) + "\n" + convergence_line(res, cfg) + "\n")
    a = rep["after"]
    print(f"improvement {rep['improvement']:.3g}x, divergences {rep['before']['diverged']} -> {a['diverged']}"
          f" of {cfg.holdout}, success {a.get('success_rate') if a.get('success_rate') is None else format(a['success_rate'], '.1%')}, in validity {a['validity_rate']:.1%}, "
          f"best step {res.best_step}; wrote {args.out} in {rep['total_wall_s']:.0f} s")
    if res.stopped:
        print(res.stopped, file=sys.stderr)
    if population is not None and population["spread"] is not None:
        sp = population["spread"]
        print(f"population of {population['size']}: best member {population['best_member']} (seed "
              f"{population['best_seed']}); validation cost of the members' gains on one batch: best {sp['best']:.4g}, median "
              f"{sp['median']:.4g}, worst {sp['worst']:.4g}")
    print(convergence_line(res, cfg), file=sys.stderr if not res.converged else sys.stdout)
    if res.homotopy is not None and res.homotopy.get("applied"):
        h = res.homotopy
        print(f"the start diverged on all {h['val_batch']} validation samples: moved out by the homotopy "
              f"{h['method']} ({h['moved_diverged']} diverged, cost {h['start_cost']:.4g} -> {h['moved_cost']:.4g})")
    if never_escaped(res, cfg):
        print(f"warning: the run never left the diverged region after {args.restarts} restart(s); try another --seed, "
              f"more --restarts or --limit-schedule 3 1.5 1", file=sys.stderr)
    worse = []
    if res.returned_start:
        worse.append("no validation beat the start, so the returned gains are the start's")
    if worse_holdout:
        worse.append(f"the tuned gains are worse than the start on the {cfg.holdout} held-out samples (robust cost "
                     f"{rep['before']['robust_cost']:.4g} -> {rep['after']['robust_cost']:.4g}, divergences "
                     f"{rep['before']['diverged']} -> {rep['after']['diverged']})")
    if worse:
        print("warning: " + "; ".join(worse) + ("" if args.allow_worse else
              "; exit status 3 (pass --allow-worse to accept)"), file=sys.stderr)
        if not args.allow_worse:
            return 3
    return 0


def convergence_line(res, cfg) -> str:
    """One plain sentence: converged at which step, or stopped on the budget (or early) unconverged."""
    if res.converged:
        return (f"converged at step {res.converged_step} (no {cfg.plateau_rtol:g} relative improvement of the validation "
                f"cost in {cfg.plateau_patience} validations after {cfg.plateau_reductions} step-size reductions)")
    if res.stopped:
        return f"{res.stopped}; NOT converged"
    off = "" if cfg.plateau_patience else " (the convergence test is off: --patience 0)"
    return f"stopped on its budget of {cfg.steps} steps, NOT converged{off}"


if __name__ == "__main__":
    sys.exit(main(host_devices=True))

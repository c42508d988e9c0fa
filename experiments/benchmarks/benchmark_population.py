"""The cost of a population per step: K members in one program against one member.

    python -m experiments.benchmarks.benchmark_population [--populations 1 2 4 8] [--steps 8]
        [--rounds R] [--batch-reference] [--json results/population.json]

One member is the default ``python -m tuning`` step (``tuning.train.tune``: the batch of 16 split over
one XLA host device per core); a population of K is ``tuning.train.tune_population`` (K members of 16
samples each, one step, their closed loops one flat batch split over the same devices). Both run the default
``TuneConfig`` on the admissible scenario (6000 control steps, the block checkpoint of
``tuning.train.block_size``, recorded per row as ``block_steps``) without
validation (keep-best off), for ``--steps`` steps; the time of a step is the median of the steps
after the first (which compiles), as each run records it (``step_time_s``: the step waited for).
The runs alternate in one process, so that a change of the machine's load hits all of them.
Reported per K: the median step time, its ratio to one member's, and the cost per member. With
``--batch-reference``, also one member with a batch of K x 16 (its samples share one set of gains):
the same rollouts as the population without a member axis, what no population can undercut. With
``--pareto W [W ...]``, also ``tuning.pareto.pareto_front`` at W effort weightings (factors 0.1 to 100,
geometric; every weighting on the same 16 samples), its step time measured between its progress
callbacks, in the same rounds.
The target: a population of 8 costs <= 3x one member per step.
"""
from __future__ import annotations

from scvjax.study.sharding import use_host_cores  # imports JAX, whose backend starts later

if __name__ == "__main__":
    use_host_cores()

import argparse  # noqa: E402  (after the device count is fixed, before JAX starts)
import dataclasses  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402

from experiments._cli import command_line, json_flag, setup  # noqa: E402
from experiments.benchmarks._timer import Laps, median  # noqa: E402
from scvjax.outputs import write_json  # noqa: E402


def step_times(cfg, population: int, batch_reference: bool = False) -> list:
    """The step times (s) of one run: ``tune`` for one member, ``tune_population`` for several;
    ``batch_reference``: ``tune`` of one member with ``population`` times the batch."""
    from tuning.train import tune, tune_population
    if batch_reference:
        cfg = dataclasses.replace(cfg, batch=cfg.batch * population)
    if population == 1 or batch_reference:
        with tempfile.TemporaryDirectory() as tmp:
            res = tune(cfg, Path(tmp))
        return [h["step_time_s"] for h in res.history]
    pop = tune_population(cfg, population)
    return [h["step_time_s"] for h in pop.members[0].history]


def pareto_step_times(cfg, weightings: int) -> list:
    """The step times (s) of ``tuning.pareto.pareto_front`` at ``weightings`` effort factors (0.1 .. 100):
    the intervals between its progress callbacks, the first from the call (it compiles)."""
    from tuning.pareto import geometric_factors, pareto_front
    laps = Laps()
    pareto_front(cfg, geometric_factors(0.1, 100.0, weightings), on_progress=laps.mark)
    return laps.intervals()


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.benchmarks.benchmark_population",
                                 description=__doc__.split("\n\n")[0],
                                 parents=[json_flag("results/population.json",
                                                    help="output JSON (default results/population.json)")])
    ap.add_argument("--populations", type=int, nargs="+", default=[1, 8],
                    help="population sizes K to time (1: the default single-member run; default 1 8)")
    ap.add_argument("--steps", type=int, default=8, help="optimiser steps per run (the first compiles; default 8)")
    ap.add_argument("--rounds", type=int, default=1, help="times each size is run, alternating (default 1)")
    ap.add_argument("--batch-reference", action="store_true",
                    help="also time one member with K x the batch for every K > 1 (the same rollouts with one set "
                         "of gains: the floor of a population's cost on this machine)")
    ap.add_argument("--pareto", type=int, nargs="+", default=[], metavar="W",
                    help="also time tuning.pareto.pareto_front at W effort weightings (each >= 1; default: none)")
    args = ap.parse_args(argv)
    if any(w < 1 for w in args.pareto):
        ap.error(f"--pareto: weightings >= 1, got {args.pareto}")
    if any(k < 1 for k in args.populations) or 1 not in args.populations:
        ap.error(f"--populations: sizes >= 1, including 1 (the reference), got {args.populations}")
    if args.steps < 3:
        ap.error(f"--steps: at least 3 (the first step compiles), got {args.steps}")
    if args.rounds < 1:
        ap.error(f"--rounds: must be >= 1, got {args.rounds}")
    setup("float64")
    from tuning.train import TuneConfig, data_devices, training_sim
    cfg = dataclasses.replace(TuneConfig(), steps=args.steps, keep_best=False, checkpoint_every=10**6)
    times = {k: [] for k in args.populations}
    refs = {k: [] for k in args.populations if k > 1 and args.batch_reference}
    fronts = {}
    for r in range(args.rounds):
        for k in args.populations:
            t = step_times(cfg, k)
            times[k] += t[1:]
            print(f"round {r + 1}: K={k}: median step {median(t[1:]):.3f} s (first, compiling: {t[0]:.1f} s)",
                  flush=True)
            if k in refs:
                t = step_times(cfg, k, batch_reference=True)
                refs[k] += t[1:]
                print(f"round {r + 1}: one member, batch {k * cfg.batch}: median step {median(t[1:]):.3f} s",
                      flush=True)
        for w in args.pareto:
            t = pareto_step_times(cfg, w)
            fronts.setdefault(w, []).extend(t[1:])
            print(f"round {r + 1}: pareto_front, {w} weightings: median step {median(t[1:]):.3f} s "
                  f"(first, compiling: {t[0]:.1f} s)", flush=True)
    one = median(times[1])
    # the checkpoint block of each run's training scan (tuning.train.block_size of its rollouts per device)
    block = {k: training_sim(cfg, k * cfg.batch // data_devices(cfg, k * cfg.batch)).record_every
             for k in args.populations}
    rows = [dict(population=k, step_s_median=median(times[k]), ratio_to_one=median(times[k]) / one,
                 block_steps=block[k],
                 per_member_s=median(times[k]) / k, step_times_s=times[k],
                 **({} if k not in refs else dict(one_member_same_batch_s_median=median(refs[k]),
                                                  one_member_same_batch_ratio_to_one=median(refs[k]) / one,
                                                  one_member_same_batch_step_times_s=refs[k])))
            for k in args.populations]
    pareto = [dict(weightings=w, step_s_median=median(t), ratio_to_one=median(t) / one, step_times_s=t)
              for w, t in fronts.items()]
    out = dict(command=command_line("experiments.benchmarks.benchmark_population", argv), devices=len(jax.devices()),
               batch_per_member=cfg.batch, steps=args.steps, rounds=args.rounds, rows=rows,
               **({"pareto": pareto} if pareto else {}),
               target="population of 8 <= 3x one member per step")
    write_json(Path(args.json), out)
    for row in rows:
        print(f"K={row['population']}: {row['step_s_median']:.3f} s/step, {row['ratio_to_one']:.2f}x one member, "
              f"{row['per_member_s']:.3f} s per member" + (
                  "" if "one_member_same_batch_s_median" not in row else
                  f"; one member with the same {row['population'] * cfg.batch} rollouts: "
                  f"{row['one_member_same_batch_ratio_to_one']:.2f}x"))
    for row in pareto:
        print(f"pareto_front, {row['weightings']} weightings: {row['step_s_median']:.3f} s/step, "
              f"{row['ratio_to_one']:.2f}x one member")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Gradient tuning (optax) against two CMA-ES implementations on the same objective, start and budget.

    python -m experiments.tuning_race [--out results/tuning_race] [--budget 120] [--scenario paper]
                                      [--horizon 3] [--batch 32] [--preset recommended] [--seed 0]
                                      [--learning-rate 0.3] [--population 1] [--jitter 0.1]

All three optimise the full tunable set (``tuning.parameterization.FULL_MASK``) from the preset's
gains, on one fixed batch of training samples, with the training surrogate law. Each gets
``--budget`` seconds of wall time after compilation (remat off: the horizon is short).

  * gradient: a population of ``--population`` adam members (member 0 at the start, the others
    at the start plus N(0, ``--jitter``^2) in raw space) advanced by one jitted, vmapped step;
    its trace is the best member's best loss;
  * pycma (``tuning.cmaes.run_cmaes``) and evosax (``tuning.cmaes_jax.run_cmaes_jax``): CMA-ES with
    population 4 + floor(3 ln n) and sigma0 = 0.3 in raw space, each population one vmapped call.

The target is the better (lower) of the two CMA-ES best losses; writes ``race.json`` (the three
traces, each method's time and rollouts to the target, the gradient's wall-time speed-up over
each CMA-ES; a CMA-ES that never reaches the target counts its whole run, so its speed-up is a
lower bound, flagged; the fields against pycma's own best are kept), ``race.png`` (loss
against wall time and against rollouts, as the relative excess over the lowest loss any
method reached) and ``manifest.json`` (the command and the files). Needs
the ``bench`` extra (cma, evosax).
"""
from __future__ import annotations

import argparse
import math
import time

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from experiments._cli import finish, horizon_flag, out_flag, scenario_flag, seed_flag, setup
from experiments._common import check_out_dir, save_figure, write_json


GAP_FLOOR = 1e-7  # race.png's floor of the relative excess over the lowest loss when no excess is > 0


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python -m experiments.tuning_race", description=__doc__.split("\n\n")[0],
        parents=[out_flag("results/tuning_race", help="output folder"),
                 scenario_flag("paper", help="scenario name or JSON file (default paper, as in docs/results.md)"),
                 horizon_flag(3.0, help="simulated time, s (default 3)"),
                 seed_flag(0, help="seed of the training batch, both CMA-ES runs and the members' jitter (default 0)")])
    ap.add_argument("--budget", type=float, default=120.0, help="wall seconds per method (default 120)")
    ap.add_argument("--batch", type=int, default=32, help="training samples (default 32)")
    ap.add_argument("--preset", default="recommended", help="starting preset (default recommended)")
    ap.add_argument("--learning-rate", type=float, default=0.3, help="adam step size (default 0.3)")
    ap.add_argument("--population", type=int, default=1, metavar="K",
                    help="adam members advanced as one vmapped step (default 1: the start alone)")
    ap.add_argument("--start", choices=("homotopy", "preset"), default="homotopy",
                    help="where every method starts: homotopy, the tuner's own start (the preset, moved out by the "
                         "fixed_gain_twin homotopy of python -m tuning when it diverges on every sample of the "
                         "batch); preset: the preset as it is (default homotopy)")
    ap.add_argument("--jitter", type=float, default=0.1,
                    help="std of the members' start offsets in raw space, member 0 unjittered (default 0.1)")
    args = ap.parse_args(argv)
    if not (math.isfinite(args.budget) and args.budget > 0):
        ap.error("--budget: must be > 0")
    if args.batch < 1:
        ap.error("--batch: must be >= 1")
    if args.population < 1:
        ap.error("--population: must be >= 1")
    if not (math.isfinite(args.jitter) and args.jitter >= 0):
        ap.error("--jitter: must be >= 0")
    check_out_dir(args.out, ap)
    t_command = time.perf_counter()
    try:
        import cma  # noqa: F401  (checked before the gradient half runs)
    except ImportError:
        ap.error("the CMA-ES half needs the cma package: pip install -e '.[bench]'")
    try:
        import evosax  # noqa: F401
    except ImportError:
        ap.error("the evosax CMA-ES needs the evosax package: pip install -e '.[bench]'")
    setup(precision="float64")
    from tuning.cmaes import run_cmaes
    from tuning.cmaes_jax import run_cmaes_jax
    from tuning.parameterization import TUNABLE
    from tuning.optimizer import OptimizerConfig
    from tuning.train import DEFAULT_TUNE_SPEC, TuneConfig, make_problem
    try:
        spec = DEFAULT_TUNE_SPEC if args.scenario == "paper" else None
        cfg = TuneConfig(scenario=args.scenario, spec=spec, keep_best=False,
                         preset=args.preset, horizon=args.horizon, batch=args.batch, seed=args.seed,
                         fields=TUNABLE, steps=10_000, resample_every=10**9, anneal=(1.0, 1.0), remat=False,
                         optimizer=OptimizerConfig(learning_rate=args.learning_rate, schedule="constant"))
    except ValueError as e:
        ap.error(str(e))
    prob = make_problem(cfg)
    base, raw0, loss_fn, sampler = prob.base, prob.raw0, prob.loss_fn, prob.sampler
    scen = sampler(0)  # one fixed batch for both methods
    scale = jnp.asarray(1.0)
    start_moved = False
    if args.start == "homotopy":  # the tuner's start: a dead preset moved out as python -m tuning does
        from tuning.train import fixed_gain_twin_start
        if bool(np.all(np.asarray(loss_fn(raw0, scen, scale)[1].diverged))):
            moved = fixed_gain_twin_start(raw0, base, np.asarray(scen.x0).mean(axis=0), prob.reference)
            if moved is not None:
                raw0, start_moved = moved, True
        print(f"start: {args.preset}" + (", diverged on every sample: moved out by the fixed_gain_twin homotopy"
                                         if start_moved else ""), flush=True)
    flat0, unravel = jax.flatten_util.ravel_pytree(raw0)
    loss_flat = lambda x: loss_fn(unravel(x), scen, scale)[0]
    print(f"{flat0.size} raw parameters, batch {args.batch}, horizon {args.horizon} s, "
          f"gradient population {args.population}", flush=True)

    # --- gradient: K adam members (clipped), one jitted vmapped step ---
    K = args.population
    rng = np.random.default_rng(args.seed)
    X0 = np.tile(np.asarray(flat0), (K, 1))
    X0[1:] += args.jitter * rng.standard_normal((K - 1, flat0.size))
    X0 = jnp.asarray(X0, flat0.dtype)
    opt = optax.chain(optax.clip_by_global_norm(cfg.optimizer.clip_norm), optax.adam(args.learning_rate))

    def member_step(x, s):
        val, g = jax.value_and_grad(loss_flat)(x)
        u, s = opt.update(g, s, x)
        return val, optax.apply_updates(x, u), s

    step = jax.jit(jax.vmap(member_step))
    st0 = jax.vmap(opt.init)(X0)
    t0 = time.perf_counter()
    jax.block_until_ready(step(X0, st0))
    grad_compile = time.perf_counter() - t0
    X, st = X0, st0
    g_trace, best = [], np.inf
    start = time.perf_counter()
    it = 0
    while True:
        vals, X, st = step(X, st)
        vals = np.asarray(vals, float)  # the members' losses at the point before the step
        it += 1
        finite = vals[np.isfinite(vals)]
        cur = float(finite.min()) if finite.size else float("nan")
        if finite.size:
            best = min(best, cur)
        g_trace.append(dict(step=it, wall_s=time.perf_counter() - start, rollouts=it * K * args.batch, loss=cur,
                            best_loss=best))
        if it % 20 == 0:
            print(f"  gradient step {it}: best member {cur:.4g} ({g_trace[-1]['wall_s']:.0f} s)", flush=True)
        if g_trace[-1]["wall_s"] >= args.budget:
            break

    # --- CMA-ES, pycma and evosax ---
    def prog(name):
        def f(e):
            if e["generation"] % 10 == 0:
                print(f"  {name} generation {e['generation']}: best {e['best_loss']:.4g} ({e['wall_s']:.0f} s)",
                      flush=True)
        return f
    res = run_cmaes(loss_flat, np.asarray(flat0), budget_s=args.budget, samples_per_eval=args.batch, seed=args.seed,
                    progress=prog("pycma"), sigma0=0.3)
    res_jax = run_cmaes_jax(loss_flat, np.asarray(flat0), budget_s=args.budget, samples_per_eval=args.batch,
                            seed=args.seed, progress=prog("evosax"), sigma0=0.3)
    traces = {"gradient": g_trace, "pycma": res.trace, "evosax": res_jax.trace}

    def first_hit(trace, target):
        return next((e for e in trace if e["best_loss"] <= target), None)

    # against pycma's own best (the fields of the two-way race)
    cma_hit, g_hit = first_hit(res.trace, res.best_loss), first_hit(g_trace, res.best_loss)
    t_cma = cma_hit["wall_s"]
    t_grad = g_hit["wall_s"] if g_hit else None
    ratio = (t_cma / t_grad) if t_grad else None
    # against the better CMA-ES
    target = min(res.best_loss, res_jax.best_loss)
    target_from = "pycma" if res.best_loss <= res_jax.best_loss else "evosax"
    to_target = {}
    for name, tr in traces.items():
        hit = first_hit(tr, target)
        to_target[name] = dict(reached=hit is not None, time_s=hit["wall_s"] if hit else None,
                               rollouts=hit["rollouts"] if hit else None, run_s=tr[-1]["wall_s"],
                               run_rollouts=tr[-1]["rollouts"], best_loss=tr[-1]["best_loss"])
    g_t = to_target["gradient"]
    speedups = {}
    for name in ("pycma", "evosax"):
        c = to_target[name]
        # a CMA-ES that never reached the target counts its whole run: the speed-up is then a lower bound
        t_c, r_c = (c["time_s"], c["rollouts"]) if c["reached"] else (c["run_s"], c["run_rollouts"])
        speedups[name] = dict(wall=(t_c / g_t["time_s"]) if g_t["reached"] else None,
                              rollouts=(r_c / g_t["rollouts"]) if g_t["reached"] else None,
                              lower_bound=not c["reached"])
    summary = dict(parameters=int(flat0.size), start=args.start, start_moved_by_homotopy=start_moved, batch=args.batch, horizon_s=args.horizon, budget_s=args.budget,
                   scenario=args.scenario, population=K, jitter=args.jitter, learning_rate=args.learning_rate,
                   start_loss=float(loss_flat(flat0)), cma_best_loss=res.best_loss,
                   grad_best_loss=g_trace[-1]["best_loss"],
                   cma_time_to_best_s=t_cma, grad_time_to_cma_best_s=t_grad, speedup_wall=ratio,
                   cma_rollouts_to_best=cma_hit["rollouts"],
                   grad_rollouts_to_cma_best=g_hit["rollouts"] if g_hit else None,
                   grad_compile_s=grad_compile, cma_compile_s=res.trace[0]["compile_s"],
                   cma_popsize=res.trace[0]["rollouts"] // args.batch,
                   evosax_best_loss=res_jax.best_loss, evosax_compile_s=res_jax.trace[0]["compile_s"],
                   evosax_popsize=res_jax.trace[0]["rollouts"] // args.batch,
                   target_loss=target, target_from=target_from, to_target=to_target,
                   speedup_wall_vs_pycma=speedups["pycma"]["wall"], speedup_wall_vs_evosax=speedups["evosax"]["wall"],
                   speedup_rollouts_vs_pycma=speedups["pycma"]["rollouts"],
                   speedup_rollouts_vs_evosax=speedups["evosax"]["rollouts"],
                   speedup_vs_pycma_lower_bound=speedups["pycma"]["lower_bound"],
                   speedup_vs_evosax_lower_bound=speedups["evosax"]["lower_bound"],
                   gradient=g_trace, cmaes=res.trace, evosax=res_jax.trace,
                   total_wall_s=time.perf_counter() - t_command)  # the whole race, compilations included
    write_json(args.out / "race.json", summary)

    import matplotlib.pyplot as plt
    labels = {"gradient": f"gradient (adam, population {K})", "pycma": "CMA-ES (pycma)", "evosax": "CMA-ES (evosax)"}
    # The y axis is each method's best loss relative to the lowest loss any method reached, minus 1,
    # floored at a third of the smallest non-zero excess (GAP_FLOOR when there is none) so the winner's
    # last point stays on the log axis: a race decided in the last per cent of the loss (a start near
    # the optimum) is as legible as one that falls by decades.
    floor = min(min(e["best_loss"] for e in tr) for tr in traces.values())
    scale = abs(floor) if floor else 1.0
    excess = [(e["best_loss"] - floor) / scale for tr in traces.values() for e in tr]
    lowest = min([v for v in excess if v > 0], default=3 * GAP_FLOOR) / 3

    def gap(v):
        return max((v - floor) / scale, lowest)

    fig, ax = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
    for key, a, lab in (("wall_s", ax[0], "wall time (s, after compilation)"), ("rollouts", ax[1], "closed-loop rollouts")):
        for name, tr in traces.items():
            a.semilogy([e[key] for e in tr], [gap(e["best_loss"]) for e in tr], label=labels[name])
        a.axhline(gap(target), color="gray", ls=":", lw=1, label=f"target: best CMA-ES ({target_from})")
        a.set(xlabel=lab, ylabel=f"best loss / lowest of all ({floor:.6g}) - 1")
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=8)

    def fmt(name):
        sp = speedups[name]
        return f"{'>=' if sp['lower_bound'] else ''}{sp['wall']:.3g}x vs {name}" if sp["wall"] else f"- vs {name}"
    fig.suptitle(f"{flat0.size} parameters, batch {args.batch}, horizon {args.horizon} s: gradient reaches the better "
                 f"CMA-ES's best {fmt('pycma')}, {fmt('evosax')} sooner" if g_t["reached"]
                 else "gradient did not reach the better CMA-ES's best", fontsize=10)
    save_figure(fig, args.out / "race.png")
    finish(args.out, argv, ["race.json", "race.png"])
    print(f"target {target:.4g} (best of {target_from}); time / rollouts to it:")
    for name, t in to_target.items():
        tt = f"{t['time_s']:.1f} s / {t['rollouts']}" if t["reached"] else f"not reached in {t['run_s']:.1f} s"
        print(f"  {name:8s} best {t['best_loss']:.4g}: {tt}")
    for name in ("pycma", "evosax"):
        sp, ge = speedups[name], "at least " if speedups[name]["lower_bound"] else ""
        print(f"  gradient vs {name}: " + (f"{ge}{sp['wall']:.3g}x sooner in wall time, {ge}{sp['rollouts']:.3g}x fewer "
                                           "rollouts" if g_t["reached"] else "no ratio (the gradient missed the target)"))
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(main())

"""Gradient tuning (optax) against two CMA-ES implementations on the same objective, start and budget.

    python -m experiments.tuning_race [--out results/tuning_race] [--budget 120] [--scenario paper]
                                      [--horizon 3] [--batch 32] [--preset recommended] [--seed 0]
                                      [--learning-rate 0.3] [--population 1] [--jitter 0.1]
                                      [--optimizer adam] [--linesearch zoom]

All three optimise the full tunable set (``tuning.parameterization.FULL_MASK``) from the preset's
gains, on one fixed batch of training samples, with the training surrogate law. Each gets
``--budget`` seconds of wall time after compilation (remat off: the horizon is short).

  * gradient, ``--optimizer adam`` (the default): a population of ``--population`` adam members
    (member 0 at the start, the others at the start plus N(0, ``--jitter``^2) in raw space)
    advanced by one jitted, vmapped step; its trace is the best member's best loss;
  * gradient, ``--optimizer lbfgs``: one member (with ``--linesearch backtracking``, a population of
    ``--population`` members, started as adam's, advanced by one jitted, vmapped step), ``optax.lbfgs`` (memory 10) with the line search
    ``--linesearch``: zoom (optax's default, at most 20 trials, each a value and gradient on the
    batch) or backtracking (the Armijo condition alone, the unit step halved, and halved on while
    the loss falls where the curvature memory is empty, each trial one forward batch, one value and
    gradient per iteration); a step the search ends without a
    decrease on is rejected for a backtracking steepest-descent step and a fresh curvature
    memory; its trace is the loss at each iteration's point, its rollouts count every evaluation;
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
import functools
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
                    help="gradient members advanced as one vmapped step: adam's, or L-BFGS's with --linesearch "
                         "backtracking (default 1: the start alone)")
    ap.add_argument("--start", choices=("homotopy", "preset"), default="homotopy",
                    help="where every method starts: homotopy, the tuner's own start (the preset, moved out by the "
                         "fixed_gain_twin homotopy of python -m tuning when it diverges on every sample of the "
                         "batch); preset: the preset as it is (default homotopy)")
    ap.add_argument("--jitter", type=float, default=0.1,
                    help="std of the members' start offsets in raw space, member 0 unjittered (default 0.1)")
    ap.add_argument("--optimizer", choices=("adam", "lbfgs"), default="adam",
                    help="the gradient method: adam (members of --population, step --learning-rate, global-norm "
                         "clipping at 1) or lbfgs (optax's L-BFGS, memory 10, with the line search --linesearch; "
                         "one member, or --population members with --linesearch backtracking; --learning-rate "
                         "unused) (default adam)")
    ap.add_argument("--linesearch", choices=("zoom", "backtracking"), default="zoom",
                    help="with --optimizer lbfgs, its line search: zoom (optax's default, the strong Wolfe "
                         "conditions, at most 20 value-and-gradient trials) or backtracking (the Armijo "
                         "condition alone, the unit step halved at most 20 times, forward trials, and halved on "
                         "while the loss falls where the memory is empty; a pair of non-positive curvature "
                         "restarts the memory) (default zoom)")
    args = ap.parse_args(argv)
    if not (math.isfinite(args.budget) and args.budget > 0):
        ap.error("--budget: must be > 0")
    if args.batch < 1:
        ap.error("--batch: must be >= 1")
    if args.population < 1:
        ap.error("--population: must be >= 1")
    if not (math.isfinite(args.jitter) and args.jitter >= 0):
        ap.error("--jitter: must be >= 0")
    if args.optimizer != "lbfgs" and args.linesearch != "zoom":
        ap.error("--linesearch: only with --optimizer lbfgs (adam takes no line search)")
    if args.optimizer == "lbfgs" and args.linesearch == "zoom" and args.population != 1:
        ap.error("--population: must be 1 with --optimizer lbfgs --linesearch zoom (optax's zoom search is one "
                 "member's; a population takes --linesearch backtracking)")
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

    K = args.population
    if args.optimizer == "adam":
        g_trace, grad_compile = _adam_members(loss_flat, flat0, K, args, cfg.optimizer.clip_norm)
    elif K == 1:
        g_trace, grad_compile = _lbfgs_member(loss_flat, flat0, args)
    else:
        g_trace, grad_compile = _lbfgs_population(loss_flat, flat0, K, args)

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
    summary = dict(parameters=int(flat0.size), optimizer=args.optimizer,
                   linesearch=args.linesearch if args.optimizer == "lbfgs" else None, start=args.start, start_moved_by_homotopy=start_moved, batch=args.batch, horizon_s=args.horizon, budget_s=args.budget,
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
    labels = {"gradient": f"gradient (adam, population {K})" if args.optimizer == "adam" else
              f"gradient (L-BFGS, {args.linesearch}" + (f", population {K})" if K > 1 else ")"), "pycma": "CMA-ES (pycma)", "evosax": "CMA-ES (evosax)"}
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


def _member_starts(flat0, K, args):
    """(K, n) starts: member 0 at ``flat0``, the others at flat0 + N(0, ``args.jitter``^2) drawn from ``args.seed``."""
    rng = np.random.default_rng(args.seed)
    X0 = np.tile(np.asarray(flat0), (K, 1))
    X0[1:] += args.jitter * rng.standard_normal((K - 1, flat0.size))
    return jnp.asarray(X0, flat0.dtype)


def _adam_members(loss_flat, flat0, K, args, clip_norm):
    """K adam members (clipped) advanced by one jitted, vmapped step until ``args.budget`` wall seconds."""
    X0 = _member_starts(flat0, K, args)
    opt = optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(args.learning_rate))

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
            return g_trace, grad_compile


BACKTRACKING_HALVINGS = 20  # L-BFGS, --linesearch backtracking: the most halvings of the unit step (21 trials)
FALLBACK_HALVINGS = 30  # L-BFGS fallback: the most halvings of the steepest-descent step (from 1 in raw space)


def _lbfgs_member(loss_flat, flat0, args):
    """One ``optax.lbfgs`` member (memory 10) until ``args.budget`` wall seconds, with the line search
    ``args.linesearch`` (default "zoom"):

    * "zoom": optax's default, the zoom search for the strong Wolfe conditions, at most 20 trials,
      each a value and gradient of the batch. A safeguard optax does not have: when the search ends
      without a decrease (it failed within its 20 trials, and optax takes its last trial however
      bad), the step is rejected; the member instead backtracks along the steepest descent
      (``_steepest_descent``) and restarts the curvature memory there. The decrease is judged on
      the loss at the new point itself, one forward batch (the search's own value was at a point
      that rounds otherwise). Each iteration's trace entry is the loss at the point it ends on; its
      rollouts count one value-and-gradient per zoom trial, plus the first point's and one per
      restart, and one forward batch for each new point and each fallback trial.
    * "backtracking": the Armijo condition alone (slope 1e-4; ``_backtrack``), the unit step first
      at every iteration, halved at most ``BACKTRACKING_HALVINGS`` times, each trial one forward
      batch, along the direction of ``optax.scale_by_lbfgs`` (memory 10, as ``optax.lbfgs``); one
      value and gradient per iteration, at its start point, whose loss the test takes from the
      forward of the trial accepted there (the first point's: one forward batch), since the
      value-and-gradient's compiled loss rounds otherwise, on this chattering rollout up to 5e-6
      relative at horizon 0.1 s. Near the stability cliff the loss steepens towards it, so no point
      before the cliff meets the strong Wolfe curvature condition and the zoom spends its 20 trials
      at the cliff's edge; the Armijo condition alone is met there at once. A pair (s, y) of the new iteration with s . y <= 0 (possible without the curvature
      condition) would make the inverse-Hessian estimate indefinite: the curvature memory is
      restarted instead. A search that ends without the Armijo decrease is rejected for the
      steepest-descent fallback, as with zoom. With an empty memory (the first iteration, after a
      restart) the direction is the gradient scaled by its norm alone, and the unit step's length
      has no curvature behind it: on the paper scenario it passes the Armijo test (1639 -> 402) far
      beyond the line's minimum, where the rollout is chaotic (gradient norm 6e61) and no later
      search can descend; there the search keeps halving while the loss still falls. The search is
      the race's own, not ``optax.scale_by_backtracking_linesearch``: optax's searches return the step, and x + t d
      recomputed outside the search rounds to a point whose loss, on this chattering rollout, is up
      to 2e-5 relative from the one the search accepted; ``_backtrack`` returns the point it
      evaluated. Each iteration's trace entry is the loss at the point it ends on, exact, so the
      trace never rises; its rollouts count the first point's forward batch, one value-and-gradient
      per iteration, one forward batch per trial and per fallback trial.
    """
    backtracking = args.linesearch == "backtracking"
    opt = optax.scale_by_lbfgs() if backtracking else optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss_flat)

    fresh = functools.partial(_fresh_memory, opt)
    pick = _pick

    @jax.jit
    def step_zoom(x, s, f):  # f unused: the search starts from the state's value
        v, g = value_and_grad(x, state=s)
        u, s_new = opt.update(g, s, x, value=v, grad=g, value_fn=loss_flat)
        x_new = optax.apply_updates(x, u)
        # the loss at the new point itself: the search evaluated x + t d, which rounds otherwise, and on
        # a chattering rollout that moves the loss by up to 1e-8 relative
        v_new = loss_flat(x_new)
        ok = jnp.isfinite(v_new) & (v_new < v)
        x_out, v_out, n_fallback = jax.lax.cond(
            ok, lambda: (x_new, v_new, jnp.asarray(0)), lambda: _steepest_descent(loss_flat, x, v, g))
        kept = optax.tree.set(s_new, value=v_new)  # the next search starts from the point's own loss
        s_out = pick(ok, kept, fresh(x_out, s_new))
        return x_out, s_out, v_out, optax.tree.get(s_new, "num_linesearch_steps"), ok, n_fallback, jnp.asarray(False)

    @jax.jit
    def step_backtracking(x, s, v):  # v: the loss at x, forward (the value-and-gradient's rounds otherwise)
        g = jax.grad(loss_flat)(x)  # counted as a value-and-gradient: the reverse pass needs the forward
        x_new, v_new, ok, trials, _, s_new, curvature_restart = _lbfgs_search(loss_flat, opt, x, s, v, g)

        def fallback():
            x_f, v_f, _, n = _steepest_descent_exact(loss_flat, x, v, g)
            return x_f, v_f, n
        x_out, v_out, n_fallback = jax.lax.cond(ok, lambda: (x_new, v_new, jnp.asarray(0)), fallback)
        s_out = pick(ok, s_new, fresh(x_out, s_new))
        return x_out, s_out, v_out, trials, ok, n_fallback, curvature_restart

    step = step_backtracking if backtracking else step_zoom
    forward = jax.jit(loss_flat)
    s0 = opt.init(flat0)
    f0, grad_compile = _compile(step, forward, flat0, s0)
    start = time.perf_counter()
    # evals: zoom, its first point's value and gradient; backtracking, the first point's forward loss,
    # the Armijo test's reference (each iteration's accepted trial is the next one's; f0 for zoom: unused)
    x, s, f = flat0, s0, forward(flat0) if backtracking else f0
    g_trace, best, evals, restarts = [], np.inf, 1, 0
    it = 0
    while True:
        x, s, f, trials, ok, n_fallback, curvature_restart = step(x, s, f)
        val, trials, ok, n_fallback = float(f), int(trials), bool(ok), int(n_fallback)
        if backtracking:  # the gradient, the trials, the fallback's trials
            evals += 1 + trials + (0 if ok else n_fallback)
        else:  # the new point's loss; a restart evaluates again
            evals += trials + 1 + (0 if ok else 1 + n_fallback)
        restarts += (not ok) + bool(curvature_restart)
        it += 1
        if math.isfinite(val):
            best = min(best, val)
        g_trace.append(dict(step=it, wall_s=time.perf_counter() - start, rollouts=evals * args.batch, loss=val,
                            best_loss=best, linesearch_trials=trials, accepted=ok, fallback_trials=n_fallback,
                            curvature_restart=bool(curvature_restart)))
        if it % 10 == 0:
            print(f"  L-BFGS iteration {it}: loss {val:.6g} ({g_trace[-1]['wall_s']:.0f} s, {evals} evaluations, "
                  f"{restarts} restarts)", flush=True)
        if g_trace[-1]["wall_s"] >= args.budget:
            return g_trace, grad_compile


def _lbfgs_population(loss_flat, flat0, K, args):
    """K L-BFGS members with ``_lbfgs_member``'s backtracking search (``args.linesearch`` must be
    "backtracking"), started by ``_member_starts`` as adam's, advanced by one jitted step: the
    members' gradients one vmapped batch, their searches one vmapped ``_backtrack`` (its loops run
    while any member's runs, each trial one forward of every member), the fallback one vmapped
    search of the members that need it, run only when one does. Each member's iterations are the
    ones it takes alone (``tests/test_tuning.py`` checks it against ``_lbfgs_member``). Each
    iteration's trace entry is the best member's loss at the point it ends on, with every member's
    (``member_losses``, ``linesearch_trials``, ``accepted``, ``fallback_trials``,
    ``curvature_restart``); its rollouts count what the batched program evaluated: every member's
    gradient, and every member at each trial while any member searches."""
    opt = optax.scale_by_lbfgs()

    @jax.jit
    def step(X, S, V):
        G = jax.vmap(jax.grad(loss_flat))(X)
        Xn, Vn, ok, trials, first, S_new, restart = jax.vmap(functools.partial(_lbfgs_search, loss_flat, opt))(X, S, V, G)

        def no_fallback():
            zero = jnp.zeros_like(trials)
            return Xn, Vn, zero, zero

        def fallback():
            Xf, Vf, _, nf, ff = jax.vmap(lambda x, v, g, a: _steepest_descent_exact(
                loss_flat, x, v, g, active=a, first_loop=True))(X, V, G, ~ok)
            return (jnp.where(ok[:, None], Xn, Xf), jnp.where(ok, Vn, Vf), jnp.where(ok, 0, nf),
                    jnp.where(ok, 0, ff))
        X_out, V_out, n_fb, first_fb = jax.lax.cond(jnp.all(ok), no_fallback, fallback)
        S_out = jax.vmap(lambda o, sn, xo: _pick(o, sn, _fresh_memory(opt, xo, sn)))(ok, S_new, X_out)
        return X_out, S_out, V_out, trials, first, ok, n_fb, first_fb, restart

    forward = jax.jit(jax.vmap(loss_flat))
    X0 = _member_starts(flat0, K, args)
    S0 = jax.vmap(opt.init)(X0)
    _, grad_compile = _compile(step, forward, X0, S0)
    start = time.perf_counter()
    X, S, V = X0, S0, forward(X0)
    g_trace, best, evals, it = [], np.inf, K, 0  # evals: forward batches of one member's samples
    while True:
        X, S, V, trials, first, ok, n_fb, first_fb, restart = step(X, S, V)
        vals, trials, first, ok = np.asarray(V, float), np.asarray(trials), np.asarray(first), np.asarray(ok)
        n_fb, first_fb, restart = np.asarray(n_fb), np.asarray(first_fb), np.asarray(restart)
        # the gradients, the first trial, the halving loop's and the refining loop's iterations (each as
        # long as its longest member's), likewise the fallback's where a member needs it: all K each time
        per_member = 2 + int(np.max(first - 1)) + int(np.max(trials - first))
        if not ok.all():
            per_member += 1 + int(np.max((first_fb - 1)[~ok])) + int(np.max((n_fb - first_fb)[~ok]))
        evals += K * per_member
        it += 1
        finite = vals[np.isfinite(vals)]
        cur = float(finite.min()) if finite.size else float("nan")
        if finite.size:
            best = min(best, cur)
        g_trace.append(dict(step=it, wall_s=time.perf_counter() - start, rollouts=evals * args.batch, loss=cur,
                            best_loss=best, member_losses=vals.tolist(), linesearch_trials=trials.tolist(),
                            accepted=ok.tolist(), fallback_trials=n_fb.tolist(), curvature_restart=restart.tolist()))
        if it % 10 == 0:
            print(f"  L-BFGS iteration {it}: best member {cur:.6g} ({g_trace[-1]['wall_s']:.0f} s, "
                  f"{evals} evaluations)", flush=True)
        if g_trace[-1]["wall_s"] >= args.budget:
            return g_trace, grad_compile


def _compile(step, forward, x0, s0):
    """Compile an L-BFGS ``step`` (x, state, loss) -> (x, state, loss, ...) and ``forward`` from x0 with the
    fresh state s0: two steps, since the state's second iteration has its own signature. Returns the loss
    at x0 and the wall seconds it took."""
    t0 = time.perf_counter()
    f0 = forward(x0)
    x1, s1, f1, *_ = step(x0, s0, f0)
    jax.block_until_ready(step(x1, s1, f1))
    return f0, time.perf_counter() - t0


def _fresh_memory(opt, x, like):
    """A fresh curvature memory of ``opt`` at x, cast like ``like`` (zoom's: its value is inf, the next step
    evaluates x)."""
    return optax.tree.cast_like(opt.init(x), like)


def _pick(ok, a, b):
    """The pytree a where ``ok``, else b (leaf by leaf)."""
    return jax.tree.map(lambda u, v: jnp.where(ok, u, v), a, b)


def _lbfgs_search(loss_flat, opt, x, s, v, g):
    """One backtracking L-BFGS iteration of ``opt`` (``optax.scale_by_lbfgs``) from x (loss v, forward;
    gradient g; memory s), up to its fallback: the memory restarted when the pair this iteration adds
    has a curvature s . y <= 0, the direction, and ``_backtrack`` along it (refined where the memory is
    empty). Returns the point, its loss, whether it moved, the trials, the trials of the halving loop,
    the updated memory and whether the memory was restarted."""
    # the pair this iteration adds to the memory: restart instead when its curvature is not positive
    curvature_restart = (s.count > 0) & ~(jnp.vdot(x - s.params, g - s.updates) > 0)
    s = _pick(curvature_restart, _fresh_memory(opt, x, s), s)
    p, s_new = opt.update(g, s, x)
    d = -p  # the L-BFGS direction, a descent direction while every pair in the memory has s . y > 0
    # an empty memory (the first iteration, a restart) scales d by the gradient alone, so the unit step
    # has no meaning there: the search keeps halving while the loss falls
    x_new, v_new, ok, trials, first = _backtrack(loss_flat, x, v, d, jnp.vdot(g, d), BACKTRACKING_HALVINGS,
                                                 refine=s.count == 0, first_loop=True)
    return x_new, v_new, ok, trials, first, s_new, curvature_restart


def _unit_descent(g):
    """The unit steepest-descent direction -g / |g| in raw space, and |g|."""
    gnorm = jnp.sqrt(jnp.sum(g * g))
    return -g / jnp.maximum(gnorm, jnp.finfo(g.dtype).tiny), gnorm


def _steepest_descent(loss_flat, x, v, g):
    """The zoom member's fallback: from x (loss v, gradient g) a unit step in raw space along -g,
    halved until the loss falls by 1e-4 of the first-order decrease t |g| (forward rollouts only, at
    most ``FALLBACK_HALVINGS`` halvings). Returns the new point (x when none was found), its loss and
    the number of trials. The point is x + t d recomputed after the search (the committed zoom races
    ran so); the backtracking member's fallback is ``_backtrack``, which returns the point it evaluated."""
    d, gnorm = _unit_descent(g)

    def sufficient(t, f):  # Armijo: the loss falls by 1e-4 of the first-order decrease t |g|
        return jnp.isfinite(f) & (f <= v - 1e-4 * t * gnorm)

    def halve(c):
        t, _, n = c
        return t / 2, loss_flat(x + (t / 2) * d), n + 1

    t, f, n = jax.lax.while_loop(lambda c: ~sufficient(c[0], c[1]) & (c[2] <= FALLBACK_HALVINGS), halve,
                                 (jnp.asarray(1.0, x.dtype), loss_flat(x + d), jnp.asarray(1)))
    moved = sufficient(t, f)
    return jnp.where(moved, x + t * d, x), jnp.where(moved, f, v), n


def _steepest_descent_exact(loss_flat, x, v, g, **kw):
    """The backtracking member's fallback: ``_steepest_descent``'s search by ``_backtrack``, refined
    (halved on while the loss falls) as every step without curvature behind its length; ``kw``:
    ``_backtrack``'s ``active`` and ``first_loop``."""
    d, gnorm = _unit_descent(g)
    return _backtrack(loss_flat, x, v, d, -gnorm, FALLBACK_HALVINGS, refine=True, **kw)  # a unit step: no curvature


def _backtrack(loss_flat, x, v, d, slope, halvings, refine=False, active=True, first_loop=False):
    """Armijo backtracking from x (loss v) along d (``slope`` = g . d): the step t = 1, halved until
    loss(x + t d) <= v + 1e-4 t slope, at most ``halvings`` halvings; with ``refine`` (a traced bool)
    it then keeps halving while the loss still falls (each point passes the Armijo test too, since
    the test is weaker at a shorter step), within the same ``halvings``. The candidate point is
    carried through the loops and returned as evaluated, never recomputed (see ``_lbfgs_member``).
    Returns the point (x when no trial passed, or when d is not a descent direction: ``slope`` >= 0),
    its loss, whether it moved and the number of trials (forward batches); with ``first_loop`` also
    the number of trials when the halving loop ended (the refining loop ran the rest). ``active``
    (a traced bool; a population's members under ``jax.vmap``): False runs neither loop and does
    not move, so that a vmapped search, whose loops run while any member's runs, costs only the
    trials of the members that search."""
    live = (lambda b: b) if active is True else (lambda b: active & b)

    def sufficient(t, f):
        return jnp.isfinite(f) & (f <= v + 1e-4 * t * slope) & (slope < 0)

    def halve(c):
        t, _, _, n = c
        xt = x + (t / 2) * d
        return t / 2, xt, loss_flat(xt), n + 1

    x1 = x + d
    t, xt, f, n = jax.lax.while_loop(lambda c: live(~sufficient(c[0], c[2]) & (c[3] <= halvings)), halve,
                                     (jnp.asarray(1.0, x.dtype), x1, loss_flat(x1), jnp.asarray(1)))
    n_first = n
    moved = live(sufficient(t, f))

    def shorter(c):  # one more halving; kept while the loss falls
        t, xt, f, n, _ = c
        x2 = x + (t / 2) * d
        f2 = loss_flat(x2)
        better = jnp.isfinite(f2) & (f2 < f)
        return (jnp.where(better, t / 2, t), jnp.where(better, x2, xt), jnp.where(better, f2, f), n + 1, better)

    t, xt, f, n, _ = jax.lax.while_loop(lambda c: c[4] & (c[3] <= halvings), shorter, (t, xt, f, n, moved & refine))
    out = jnp.where(moved, xt, x), jnp.where(moved, f, v), moved, n
    return (*out, n_first) if first_loop else out


if __name__ == "__main__":
    import sys
    sys.exit(main())

"""Gradient tuning (optax) against CMA-ES on the same objective, start and budget.

    python -m experiments.tuning_race [--out results/tuning_race] [--budget 120] [--horizon 3]
                                      [--batch 32] [--preset recommended] [--learning-rate 0.3]

Both optimise the full tunable set (``tuning.parameterization.FULL_MASK``) from the preset's
gains, on one fixed batch of training samples, with the training surrogate law. Each gets
``--budget`` seconds of wall time after compilation (remat off: the horizon is short).
CMA-ES uses the ``cma`` defaults (population 4 + 3 ln n, sigma0 = 0.3 in raw space). Writes ``race.json`` (both traces, the
best loss CMA-ES reaches, the time each method needs to reach it and their ratio) and
``race.png`` (loss against wall time and against rollouts).
"""
from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from experiments._common import check_out_dir, save_figure, write_json


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.tuning_race", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("results/tuning_race"), help="output folder")
    ap.add_argument("--budget", type=float, default=120.0, help="wall seconds per method (default 120)")
    ap.add_argument("--scenario", default="paper", help="scenario name or JSON file (default paper, as in "
                    "docs/results.md)")
    ap.add_argument("--horizon", type=float, default=3.0, help="simulated time, s (default 3)")
    ap.add_argument("--batch", type=int, default=32, help="training samples (default 32)")
    ap.add_argument("--preset", default="recommended", help="starting preset (default recommended)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the training batch (default 0)")
    ap.add_argument("--learning-rate", type=float, default=0.3, help="adam step size (default 0.3)")
    args = ap.parse_args(argv)
    if not (math.isfinite(args.budget) and args.budget > 0):
        ap.error("--budget: must be > 0")
    if args.batch < 1:
        ap.error("--batch: must be >= 1")
    check_out_dir(args.out, ap)
    try:
        import cma  # noqa: F401  (checked before the gradient half runs)
    except ImportError:
        ap.error("the CMA-ES half needs the cma package: pip install -e '.[bench]'")
    jax.config.update("jax_enable_x64", True)
    from tuning.cmaes import run_cmaes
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
    flat0, unravel = jax.flatten_util.ravel_pytree(raw0)
    loss_flat = lambda x: loss_fn(unravel(x), scen, scale)[0]
    print(f"{flat0.size} raw parameters, batch {args.batch}, horizon {args.horizon} s", flush=True)

    # --- gradient (adam, clipped) ---
    opt = optax.chain(optax.clip_by_global_norm(cfg.optimizer.clip_norm), optax.adam(args.learning_rate))
    vg = jax.jit(jax.value_and_grad(loss_flat))
    t0 = time.perf_counter()
    jax.block_until_ready(vg(flat0))
    grad_compile = time.perf_counter() - t0
    x, st = flat0, opt.init(flat0)
    upd = jax.jit(lambda g, s, x: (lambda u_s: (optax.apply_updates(x, u_s[0]), u_s[1]))(opt.update(g, s, x)))
    g_trace, best = [], np.inf
    start = time.perf_counter()
    it = 0
    while True:
        val, g = vg(x)
        x, st = upd(g, st, x)
        jax.block_until_ready(x)
        it += 1
        best = min(best, float(val))
        g_trace.append(dict(step=it, wall_s=time.perf_counter() - start, rollouts=it * args.batch, loss=float(val),
                            best_loss=best))
        if it % 20 == 0:
            print(f"  gradient step {it}: loss {float(val):.4g} ({g_trace[-1]['wall_s']:.0f} s)", flush=True)
        if g_trace[-1]["wall_s"] >= args.budget:
            break
    # --- CMA-ES ---
    def prog(e):
        if e["generation"] % 10 == 0:
            print(f"  CMA-ES generation {e['generation']}: best {e['best_loss']:.4g} ({e['wall_s']:.0f} s)", flush=True)
    res = run_cmaes(loss_flat, np.asarray(flat0), budget_s=args.budget, samples_per_eval=args.batch, seed=args.seed,
                    progress=prog, sigma0=0.3)
    target = res.best_loss
    t_cma = next(e["wall_s"] for e in res.trace if e["best_loss"] <= target)
    g_hit = next((e for e in g_trace if e["best_loss"] <= target), None)
    t_grad = g_hit["wall_s"] if g_hit else None
    ratio = (t_cma / t_grad) if t_grad else None
    summary = dict(parameters=int(flat0.size), batch=args.batch, horizon_s=args.horizon, budget_s=args.budget,
                   start_loss=float(loss_flat(flat0)), cma_best_loss=target, grad_best_loss=g_trace[-1]["best_loss"],
                   cma_time_to_best_s=t_cma, grad_time_to_cma_best_s=t_grad, speedup_wall=ratio,
                   cma_rollouts_to_best=next(e["rollouts"] for e in res.trace if e["best_loss"] <= target),
                   grad_rollouts_to_cma_best=g_hit["rollouts"] if g_hit else None,
                   grad_compile_s=grad_compile, cma_compile_s=res.trace[0]["compile_s"], cma_popsize=None,
                   gradient=g_trace, cmaes=res.trace)
    write_json(args.out / "race.json", summary)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
    for key, a, lab in (("wall_s", ax[0], "wall time (s, after compilation)"), ("rollouts", ax[1], "closed-loop rollouts")):
        a.semilogy([e[key] for e in g_trace], [e["best_loss"] for e in g_trace], label="gradient (adam)")
        a.semilogy([e[key] for e in res.trace], [e["best_loss"] for e in res.trace], label="CMA-ES")
        a.axhline(target, color="gray", ls=":", lw=1, label="CMA-ES best")
        a.set(xlabel=lab, ylabel="best training loss")
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=8)
    fig.suptitle(f"{flat0.size} parameters, batch {args.batch}, horizon {args.horizon} s: "
                 f"gradient reaches CMA-ES's best {ratio:.3g}x faster" if ratio else "gradient did not reach CMA-ES's best",
                 fontsize=10)
    save_figure(fig, args.out / "race.png")
    print(f"CMA-ES best {target:.4g} at {t_cma:.1f} s; gradient reached it at "
          f"{t_grad if t_grad is None else round(t_grad, 1)} s -> speed-up {ratio}")
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(main())

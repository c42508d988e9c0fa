"""python -m tuning [--out DIR] [--preset NAME] [--steps N] [--batch B] [--horizon S] [--seed K]
                 [--config FILE] [--resume]

Tunes the gains of a preset by gradient descent through the closed loop and writes, in DIR:
gains.json (loadable by ``experiments.reproduce_paper --gains``), history.json, loss_curve.png,
report.json and report.md (held-out comparison, exact switching law), checkpoint.npz.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

from experiments._common import save_figure, write_atomic, write_json


def build_config(args, ap):
    from tuning.train import TuneConfig
    d = {}
    if args.config is not None:
        try:
            d = json.loads(Path(args.config).read_text())
        except OSError as e:
            ap.error(f"--config: cannot read {args.config} ({e.strerror})")
        except json.JSONDecodeError as e:
            ap.error(f"--config: {args.config} is not valid JSON ({e.msg} at line {e.lineno})")
    for k in ("preset", "steps", "batch", "horizon", "seed"):
        val = getattr(args, k)
        if val is not None:
            d[k] = val
    try:
        return TuneConfig.from_dict(d, source=str(args.config) if args.config else "config")
    except ValueError as e:
        ap.error(str(e))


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


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m tuning", description=__doc__.split("\n\n")[1])
    ap.add_argument("--out", type=Path, default=Path("results/tuning"))
    ap.add_argument("--preset", default=None, help="starting preset (default recommended)")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--horizon", type=float, default=None)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--config", type=Path, default=None, help="JSON of TuneConfig fields (flags override it)")
    ap.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.npz")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    cfg = build_config(args, ap)
    jax.config.update("jax_enable_x64", True)
    from scvjax.gains_io import save_gains
    from tuning.report import compare, report_markdown
    from tuning.train import tune
    t0 = time.perf_counter()
    try:
        res = tune(cfg, args.out, resume=args.resume, progress=not args.no_progress)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t_tune = time.perf_counter() - t0
    import scvjax
    tuned = scvjax.Preset(f"tuned_{cfg.preset}", f"tuned from {cfg.preset} by python -m tuning", res.config, res.params)
    save_gains(args.out / "gains.json", tuned, base_preset=cfg.preset)
    write_json(args.out / "history.json", dict(config=cfg.to_dict(), history=res.history, stopped=res.stopped,
                                               tune_wall_s=t_tune))
    plot_history(res.history, args.out / "loss_curve.png")
    print("evaluating start and tuned gains on held-out samples (exact switching law)...", flush=True)
    rep = compare(res.start, res.params, res.config, cfg, cfg.objective_config)
    rep["tune_wall_s"] = t_tune
    rep["total_wall_s"] = time.perf_counter() - t0
    rep["stopped"] = res.stopped
    write_json(args.out / "report.json", rep)
    cmd = "python -m tuning " + " ".join(sys.argv[1:] if argv is None else argv)
    write_atomic(args.out / "report.md", report_markdown(rep, cmd))
    print(f"improvement {rep['improvement']:.3g}x, divergences {rep['before']['diverged']} -> {rep['after']['diverged']}"
          f" of {cfg.holdout}, effort ratio {rep['effort_ratio']:.3g}; wrote {args.out} in {rep['total_wall_s']:.0f} s")
    if res.stopped:
        print(res.stopped, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

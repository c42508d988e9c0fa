"""Evidence for each deviation of the ``recommended`` preset: revert one at a time.

    python -m experiments.ablation [--out results/ablation] [--horizon 10] [--dt 0.001 0.0005]

Runs ``recommended`` and, for each of its deviations from ``paper``, ``recommended`` with
that one deviation reverted to the paper preset's value, on the paper's scenario (c_x0
nominal, +10 %, -10 %, 10 % planing disturbance, RBF controller), at each control period
given (default 1 ms and 0.5 ms: a deviation must not work only at one dt). Writes ``ablation.json``,
``ablation.md``, ``ablation.png`` and ``manifest.json`` (the command and the files).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import time

import jax.numpy as jnp
import numpy as np

import scvjax
from experiments._cli import finish, horizon_flag, out_flag, setup
from experiments._common import save_figure, write_atomic, write_json
from experiments.paper_study import CASES, DISTURBANCE_FRACTION, TRACK_TOL, run_preset


def variants():
    rec = scvjax.get_preset("recommended")
    pap = scvjax.get_preset("paper")
    cfg, p = rec.config, rec.params
    v = {"recommended": rec}
    mk = lambda name, config=cfg, params=p: rec._replace(name=name, config=config, params=params)
    v["integral on (paper)"] = mk("integral on (paper)", dataclasses.replace(cfg, integral=True))
    v["no feedforward (paper)"] = mk("no feedforward (paper)", dataclasses.replace(cfg, feedforward=False))
    v["sign switching (paper)"] = mk("sign switching (paper)", dataclasses.replace(cfg, switching="sign"))
    v["unscaled RBF input (paper)"] = mk("unscaled RBF input (paper)", params=p._replace(input_scale=pap.params.input_scale))
    v["Gamma = 0.01 I (paper preset)"] = mk("Gamma = 0.01 I (paper preset)", params=p._replace(Gamma=pap.params.Gamma))
    v["Gamma = 1e-4 I"] = mk("Gamma = 1e-4 I", params=p._replace(Gamma=1e-4 * jnp.eye(2)))
    v["xi = 1 (paper preset)"] = mk("xi = 1 (paper preset)", params=p._replace(xi=pap.params.xi))
    return v


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.ablation", description=__doc__.split("\n\n")[0],
                                 parents=[out_flag("results/ablation", help="output folder (default results/ablation)"),
                                          horizon_flag(10.0, help="simulated time, s (default 10)")])
    ap.add_argument("--dt", type=float, nargs="+", default=[1e-3, 5e-4], help="control periods to compare, s (default 1e-3 5e-4)")
    args = ap.parse_args(argv)
    if not (math.isfinite(args.horizon) and args.horizon > 0):
        ap.error("--horizon: must be > 0")
    for dt in args.dt:
        if not (math.isfinite(dt) and 0 < dt <= 0.01):
            ap.error(f"--dt: must lie in (0, 0.01], got {dt}")
    setup(precision="float64")
    dist = scvjax.planing_disturbance(DISTURBANCE_FRACTION)
    rows = []
    t_all = time.perf_counter()
    vs = variants()
    jobs = [(dt, name, pre) for dt in args.dt for name, pre in vs.items()]
    for i, (dt, name, pre) in enumerate(jobs):
        t0 = time.perf_counter()
        sim = scvjax.SimConfig(dt=dt, horizon=args.horizon, metric_config=scvjax.MetricConfig(reach_tol=TRACK_TOL), record=False)
        out, _ = run_preset(pre, sim, jnp.asarray(scvjax.PAPER_X0), dist)
        m = out.metrics
        for j, (case, _) in enumerate(CASES):
            k = int(out.diverged_step[j])
            rows.append(dict(variant=name, dt_s=dt, case=case, diverged=bool(out.diverged[j]),
                             diverged_at_s=round((k + 1) * dt, 6) if k >= 0 else None,
                             reached=bool(m.reached[j]), reach_time_s=float(m.reach_time[j]),
                             rms_z_settled_m=float(m.rms_z_settled[j]), u_max_abs_rad=np.asarray(m.u_max_abs[j]).tolist(),
                             u_tv_rad=np.asarray(m.u_tv[j]).tolist()))
        print(f"[{i + 1}/{len(jobs)}] dt={dt * 1e3:g} ms {name}: diverged {[bool(d) for d in out.diverged]} "
              f"({time.perf_counter() - t0:.1f} s)", flush=True)
    write_json(args.out / "ablation.json", dict(horizon_s=args.horizon, dt_s=list(args.dt), rows=rows,
                                                 wall_s=time.perf_counter() - t_all))
    md = [f"Command: `python -m experiments.ablation --horizon {args.horizon:g} --dt {' '.join(f'{d:g}' for d in args.dt)}`\n",
          "| variant | dt (ms) | case | diverged at (s) | reach time (s) | RMS e_z after 2 s (m) | max abs delta_f (rad) | TV delta_f (rad) |",
          "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['variant']} | {r['dt_s'] * 1e3:g} | {r['case']} | {r['diverged_at_s'] if r['diverged'] else '-'} | "
                  f"{r['reach_time_s']:.2f}{'' if r['reached'] else ' (not reached)'} | "
                  f"{'-' if r['diverged'] else format(r['rms_z_settled_m'], '.4f')} | {r['u_max_abs_rad'][0]:.3g} | "
                  f"{r['u_tv_rad'][0]:.3g} |")
    write_atomic(args.out / "ablation.md", "\n".join(md) + "\n")

    import matplotlib.pyplot as plt
    names = list(vs)
    fig, ax = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
    for j, (case, _) in enumerate(CASES):
        rr = [r for r in rows if r["case"] == case and r["dt_s"] == args.dt[0]]
        y = np.arange(len(names)) + 0.25 * (j - 1)
        rms = [r["rms_z_settled_m"] if not r["diverged"] else np.nan for r in rr]
        tv = [r["u_tv_rad"][0] for r in rr]
        ax[0].barh(y, rms, height=0.25, label=case)
        ax[1].barh(y, tv, height=0.25, label=case)
        for yy, r in zip(y, rr):
            if r["diverged"]:
                ax[0].text(0.02, yy, f"{case}: diverged at {r['diverged_at_s']:.3f} s", va="center", fontsize=7,
                           transform=ax[0].get_yaxis_transform())
    for a in ax:
        a.set_yticks(np.arange(len(names)))
        a.set_xscale("log")
        a.grid(alpha=0.3)
    ax[0].set_yticklabels(names, fontsize=8)
    ax[1].set_yticklabels([])
    ax[0].set(xlabel="RMS e_z after 2 s (m)", title=f"tracking at dt = {args.dt[0] * 1e3:g} ms (no bar: diverged)")
    ax[1].set(xlabel="total variation of delta_f (rad)", title="chattering")
    ax[0].legend(fontsize=8)
    ax[0].invert_yaxis()
    ax[1].invert_yaxis()
    save_figure(fig, args.out / "ablation.png")
    finish(args.out, argv, ["ablation.json", "ablation.md", "ablation.png"])
    print(f"wrote {args.out}/ablation.json, ablation.md, ablation.png")


if __name__ == "__main__":
    main()

"""How the closed loop depends on the control period dt and the integrator.

    python -m experiments.dt_study [--out results/dt_study] [--horizon 5]

For each dt in {4, 2, 1, 0.5, 0.25} ms it runs (a) the faithful ``paper`` preset and
(b) a non-diverging study configuration (no integral term, feedforward, 'sat' switching,
fixed gamma = 1, frozen M estimates: the configuration used by the tests), on the nominal
plant with the paper's 10 % planing disturbance, and reports the divergence time of (a) and
the largest depth difference of (b) from the finest dt. Writes ``dt_study.json``,
``dt_study.png`` and ``manifest.json`` (the command and the files).
"""
from __future__ import annotations

import argparse
import time

import jax.numpy as jnp
import numpy as np

import scvjax
from experiments._cli import finish, horizon_flag, out_flag, setup
from experiments._common import save_figure, write_json

DTS = (4e-3, 2e-3, 1e-3, 5e-4, 2.5e-4)
STUDY_CONFIG = scvjax.SMCConfig(integral=False, feedforward=True, switching="sat", use_rbf=False,
                                       adapt_M=False)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.dt_study", description=__doc__.split("\n\n")[0],
                                 parents=[out_flag("results/dt_study", help="output folder (default results/dt_study)"),
                                          horizon_flag(5.0, help="simulated time, s (default 5)")])
    args = ap.parse_args(argv)
    if not args.horizon > 0:
        ap.error("--horizon: must be > 0")
    setup(precision="float64")
    pre = scvjax.get_preset("paper")
    study_params = pre.params._replace(fixed_gamma=jnp.asarray(1.0), boundary_layer=jnp.asarray(0.5))
    dist = scvjax.planing_disturbance(0.1)
    rows, curves = [], {}
    for method in ("rk4", "euler"):
        for dt in DTS:
            t0 = time.perf_counter()
            sim = scvjax.SimConfig(dt=dt, horizon=args.horizon, integrator=method)
            paper = scvjax.rollout(scvjax.PlantParams(), pre.params, config=pre.config, sim=sim, disturbance=dist)
            study = scvjax.rollout(scvjax.PlantParams(), study_params, config=STUDY_CONFIG, sim=sim, disturbance=dist)
            step = int(paper.diverged_step)
            rows.append(dict(method=method, dt=dt, paper_diverged=bool(paper.diverged),
                             paper_diverged_at_s=(step + 1) * dt if step >= 0 else None,
                             study_diverged=bool(study.diverged),
                             study_rms_z_settled=float(study.metrics.rms_z_settled),
                             study_iae_z=float(study.metrics.iae_z)))
            curves[(method, dt)] = (np.asarray(study.t), np.asarray(study.x[:, 0]))
            print(f"{method} dt={dt * 1e3:.2f} ms: paper diverged at {rows[-1]['paper_diverged_at_s']} s, "
                  f"study IAE_z={rows[-1]['study_iae_z']:.4f} ({time.perf_counter() - t0:.1f} s)", flush=True)
    t_ref, z_ref = curves[("rk4", DTS[-1])]
    for r in rows:
        t, z = curves[(r["method"], r["dt"])]
        r["study_max_dz_vs_finest_m"] = float(np.max(np.abs(np.interp(t_ref, t, z) - z_ref)))
    write_json(args.out / "dt_study.json", dict(horizon=args.horizon, rows=rows,
                                                 note="finest = rk4 at dt=0.25 ms; study config: "
                                                      "no integral, feedforward, sat, fixed gamma=1, frozen M"))
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, layout="constrained", figsize=(10, 3.6))
    for method, mk in (("rk4", "o-"), ("euler", "s--")):
        rr = [r for r in rows if r["method"] == method]
        ax[0].loglog([r["dt"] * 1e3 for r in rr[:-1] if True], [max(r["study_max_dz_vs_finest_m"], 1e-16) for r in rr[:-1]], mk, label=method)
        ax[1].semilogx([r["dt"] * 1e3 for r in rr], [r["paper_diverged_at_s"] or np.nan for r in rr], mk, label=method)
    ax[0].set(xlabel="dt (ms)", ylabel="max |z - z_finest| (m)", title="study configuration")
    ax[1].set(xlabel="dt (ms)", ylabel="divergence time (s)", title="'paper' preset")
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
        a.legend()
    save_figure(fig, args.out / "dt_study.png")
    finish(args.out, argv, ["dt_study.json", "dt_study.png"])
    print(f"wrote {args.out / 'dt_study.json'} and {args.out / 'dt_study.png'}")


if __name__ == "__main__":
    main()

"""Robustness sweep: for which uncertainties does a controller still work?

    python -m experiments.robustness [--out results/robustness] [--samples 10000] [--gains FILE]
        [--preset recommended] [--spec paper|wide] [--grid CX0_LO CX0_HI N_CX0 D_LO D_HI N_D]
        [--horizon 10] [--dt 0.001] [--chunk 2048] [--seed 0] [--tol 0.1] [--resume]

Monte Carlo over the uncertainty set (``--spec paper``: c_x0 +-10 %, planing disturbance
0-10 %; ``wide``: c_x0 +-30 %, disturbance 0-20 %, x0 perturbed by +-1 m in z and +-0.5 m/s
in w), then a grid over c_x0 x disturbance (default -50 %..+50 % in 41 steps x 0..20 % in 5).
A sample *succeeds* when it does not diverge and its RMS depth error after 2 s is at most
``--tol`` m; it *tracks poorly* when it does not diverge but misses that tolerance.

Writes sweep.json (samples, devices, success_rate, diverged, tracked_poorly, percentiles of
every metric, worst samples with their parameters, wall_s, the grid and the c_x0 range over
which the controller stays stable for every disturbance level of the grid, and for each level),
envelope.png, histograms.png and heatmap.png.

Run as a command, it gives XLA one host device per CPU core (``XLA_FLAGS=
--xla_force_host_platform_device_count=<cores>``, unless XLA_FLAGS already sets a device
count) and the sweep shards every chunk over them: one XLA CPU device runs the batched loop on
one core, and two devices give 1.96x the throughput of one on this 2-core machine
(``python -m experiments.benchmark_sweep``, docs/results.md). Imported, it changes nothing.
"""
from __future__ import annotations

import os

if __name__ == "__main__" and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + f" --xla_force_host_platform_device_count={os.cpu_count() or 1}").strip()

import argparse  # noqa: E402  (after the device count is fixed, before JAX starts)
import dataclasses  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from experiments._common import save_figure, write_json  # noqa: E402

SPECS = {
    "paper": dict(cx0_rel=(-0.1, 0.1), planing_fraction=(0.0, 0.1)),
    "wide": dict(cx0_rel=(-0.3, 0.3), planing_fraction=(0.0, 0.2), x0_halfwidth=(1.0, 0.0, 0.5, 0.0)),
}
PCTS = (1, 5, 25, 50, 75, 95, 99)


def classify(res, tol):
    div = res.diverged.astype(bool)
    poor = (~div) & (res.metrics["rms_z_settled"] > tol)
    return div, poor, (~div) & (~poor)


def stable_range(cx0_rel, fractions, diverged_grid):
    """Largest interval of c_x0 around 0 on which no disturbance level diverges."""
    ok = ~diverged_grid.any(axis=1)
    i0 = int(np.argmin(np.abs(cx0_rel)))
    if not ok[i0]:
        return None
    lo = hi = i0
    while lo - 1 >= 0 and ok[lo - 1]:
        lo -= 1
    while hi + 1 < len(ok) and ok[hi + 1]:
        hi += 1
    return [float(cx0_rel[lo]), float(cx0_rel[hi])]


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.robustness", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("results/robustness"))
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--gains", type=Path, default=None, help="gains file (e.g. from python -m tuning)")
    ap.add_argument("--preset", default="recommended")
    ap.add_argument("--spec", choices=tuple(SPECS), default="paper")
    ap.add_argument("--grid", type=float, nargs=6, default=[-0.5, 0.5, 41, 0.0, 0.2, 5],
                    metavar=("CX0_LO", "CX0_HI", "N_CX0", "D_LO", "D_HI", "N_D"))
    ap.add_argument("--no-grid", action="store_true")
    ap.add_argument("--horizon", type=float, default=10.0)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--chunk", type=int, default=2048)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tol", type=float, default=0.1, help="success: RMS e_z after 2 s <= tol (m)")
    ap.add_argument("--resume", action="store_true", help="reuse finished chunks in OUT/chunks")
    ap.add_argument("--float32", action="store_true", help="run in float32 (faster; default float64)")
    args = ap.parse_args(argv)
    if args.samples < 1:
        ap.error(f"--samples: must be >= 1, got {args.samples}")
    if args.chunk < 1:
        ap.error(f"--chunk: must be >= 1, got {args.chunk}")
    if not (math.isfinite(args.tol) and args.tol > 0):
        ap.error(f"--tol: must be > 0, got {args.tol}")
    g = args.grid
    if not (g[0] < g[1] and g[0] > -1 and g[2] >= 2 and g[3] <= g[4] and g[5] >= 1 and float(g[2]).is_integer()
            and float(g[5]).is_integer()):
        ap.error(f"--grid: need CX0_LO < CX0_HI, CX0_LO > -1, integer N_CX0 >= 2, D_LO <= D_HI, integer N_D >= 1; got {g}")
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    import scvjax
    from scvjax.sweep import sweep
    from scvjax.uncertainty import UncertaintySpec, grid_scenarios, sample_scenarios
    try:
        sim = scvjax.SimConfig(dt=args.dt, horizon=args.horizon)
        if args.gains is not None:
            from scvjax.gains_io import load_gains
            pre = load_gains(args.gains)
        else:
            pre = scvjax.get_preset(args.preset)
    except ValueError as e:
        ap.error(str(e))
    decimate = 50 if sim.n_steps % 50 == 0 else 1
    from tqdm.auto import tqdm
    t0 = time.perf_counter()
    spec = UncertaintySpec(**SPECS[args.spec])
    scen = sample_scenarios(jax.random.PRNGKey(args.seed), args.samples, spec)
    if args.float32:
        scen = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32) if jnp.issubdtype(a.dtype, jnp.floating) else a, scen)
    bar = tqdm(total=1, desc=f"Monte Carlo ({args.samples} samples)", unit="chunk")

    def prog(done, total):
        bar.total = total
        bar.n = done
        bar.refresh()
    chunks_dir = args.out / "chunks"  # every finished chunk is saved; --resume reuses them
    if not args.resume and chunks_dir.exists():
        for f in chunks_dir.glob("chunk_*.npz"):
            f.unlink()
    try:
        res = sweep(pre.params, scen, config=pre.config, sim=sim, chunk_size=args.chunk, trajectories=True,
                    decimate=decimate, resume_dir=chunks_dir, progress=prog)
    except ValueError as e:
        ap.error(str(e))
    bar.close()
    mc_wall = time.perf_counter() - t0
    div, poor, ok = classify(res, args.tol)
    params_of = lambda i: dict(cx0=float(np.asarray(scen.plant.cx0)[i]),
                               planing_fraction=float(np.asarray(scen.disturbance.planing_fraction)[i]),
                               x0=np.asarray(scen.x0)[i].tolist())
    cost = np.where(div, np.inf, res.metrics["rms_z_settled"])
    worst = [dict(index=int(i), status="diverged" if div[i] else ("tracked poorly" if poor[i] else "success"),
                  diverged_at_s=(int(res.diverged_step[i]) + 1) * args.dt if div[i] else None,
                  rms_z_settled=None if div[i] else float(res.metrics["rms_z_settled"][i]), **params_of(i))
             for i in np.argsort(-np.where(np.isinf(cost), 1e300 - res.diverged_step, cost))[:10]]
    pct = {}
    for k, v in res.metrics.items():
        a = v.astype(float)
        a = a.sum(axis=-1) if a.ndim == 2 else a
        sel = a[~div] if (~div).any() else a
        pct[k] = {f"p{p}": float(np.percentile(sel, p)) for p in PCTS}
    summary = dict(controller=pre.name, spec=args.spec, spec_ranges=SPECS[args.spec], samples=args.samples,
                   devices=res.devices, chunk=args.chunk, precision="float32" if args.float32 else "float64",
                   success_rate=float(ok.mean()), diverged=int(div.sum()), tracked_poorly=int(poor.sum()),
                   tolerance_m=args.tol, percentiles=pct, percentiles_over="non-diverged samples", worst=worst,
                   wall_s=mc_wall, chunks_loaded=res.chunks_loaded, horizon_s=args.horizon, dt_s=args.dt)
    print(f"Monte Carlo: {args.samples} samples in {mc_wall:.1f} s on {res.devices} device(s): success "
          f"{ok.mean():.1%}, diverged {div.sum()}, tracked poorly {poor.sum()}", flush=True)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    z = res.depth
    fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
    if (~div).any():
        zs = z[~div]
        ax.fill_between(res.t, zs.min(0), zs.max(0), color="tab:blue", alpha=0.3, label=f"envelope, {int((~div).sum())} non-diverged")
        ax.plot(res.t, np.percentile(zs, 50, axis=0), color="tab:blue", lw=1, label="median")
    ax.plot(res.t, 20 + 2 * np.sin(res.t), "k:", lw=1, label="z_d")
    for i in np.nonzero(div)[0][:20]:
        k = int(res.diverged_step[i]) // decimate + 1
        ax.plot(res.t[:k], z[i, :k], color="tab:red", lw=0.6, alpha=0.6)
    if div.any():
        ax.plot([], [], color="tab:red", lw=0.6, label=f"diverged ({int(div.sum())}; first 20 shown up to divergence)")
    ax.invert_yaxis()
    ax.set(xlabel="t (s)", ylabel="depth z (m)", title=f"{pre.name}: depth over {args.samples} samples ({args.spec} set)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, args.out / "envelope.png")
    plt.close(fig)

    keys = ["ise_z", "iae_z", "reach_time", "rms_z_settled", "u_max_abs", "u_sq_int", "u_tv", "ise_theta"]
    fig, axs = plt.subplots(2, 4, figsize=(13, 5.5), layout="constrained")
    for a, k in zip(axs.ravel(), keys):
        v = res.metrics[k].astype(float)
        v = v.sum(axis=-1) if v.ndim == 2 else v
        a.hist(v[~div], bins=50, color="tab:blue")
        a.set(title=k + (" (sum of inputs)" if res.metrics[k].ndim == 2 else ""), yscale="log")
        a.grid(alpha=0.3)
    fig.suptitle(f"{pre.name}: metric histograms over non-diverged samples ({int(div.sum())} diverged)", fontsize=10)
    save_figure(fig, args.out / "histograms.png")
    plt.close(fig)

    if not args.no_grid:
        cx = np.linspace(g[0], g[1], int(g[2]))
        fr = np.linspace(g[3], g[4], int(g[5]))
        gs = grid_scenarios(cx, fr)
        if args.float32:
            gs = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32) if jnp.issubdtype(a.dtype, jnp.floating) else a, gs)
        t1 = time.perf_counter()
        gr = sweep(pre.params, gs, config=pre.config, sim=dataclasses.replace(sim, record=False), chunk_size=args.chunk)
        gdiv = gr.diverged.reshape(len(cx), len(fr))
        grms = gr.metrics["rms_z_settled"].reshape(len(cx), len(fr))
        rng = stable_range(cx, fr, gdiv)
        summary["grid"] = dict(cx0_rel=cx.tolist(), planing_fraction=fr.tolist(), diverged=gdiv.tolist(),
                               rms_z_settled=np.where(gdiv, np.nan, grms).tolist(), wall_s=time.perf_counter() - t1)
        summary["stable_cx0_rel_range"] = rng
        summary["stable_cx0_rel_range_by_disturbance"] = {
            f"{f:g}": stable_range(cx, fr[j:j + 1], gdiv[:, j:j + 1]) for j, f in enumerate(fr)}
        print(f"grid {len(cx)} x {len(fr)}: stable c_x0 range around nominal {rng}", flush=True)
        fig, ax = plt.subplots(figsize=(8, 4.2), layout="constrained")
        val = np.where(gdiv, np.nan, np.log10(np.maximum(grms, 1e-6)))
        im = ax.pcolormesh(cx * 100, fr * 100, val.T, shading="nearest", cmap="viridis")
        fig.colorbar(im, ax=ax, label="log10 RMS e_z after 2 s (m); blank: diverged")
        if gdiv.any() and (~gdiv).any() and len(fr) > 1:
            ax.contour(cx * 100, fr * 100, gdiv.T.astype(float), levels=[0.5], colors="red", linewidths=1.5)
        ax.plot([], [], color="red", label="divergence boundary")
        CX, FR = np.meshgrid(cx * 100, fr * 100, indexing="ij")
        ax.scatter(CX[gdiv], FR[gdiv], color="red", s=10, marker="x", label="diverged")
        ax.axvspan(-10, 10, color="white", alpha=0.15, label="paper's +-10 %")
        ax.set(xlabel="c_x0 change (%)", ylabel="planing disturbance (% of F_p)",
               title=f"{pre.name}: stable c_x0 range {None if rng is None else [round(100 * r) for r in rng]} %")
        ax.legend(fontsize=8, loc="upper right")
        save_figure(fig, args.out / "heatmap.png")
        plt.close(fig)
    summary["total_wall_s"] = time.perf_counter() - t0
    write_json(args.out / "sweep.json", summary)
    print(f"wrote {args.out}/sweep.json, envelope.png, histograms.png" + ("" if args.no_grid else ", heatmap.png"))
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(main())

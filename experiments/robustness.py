"""Robustness sweep: for which uncertainties does a controller still work?

    python -m experiments.robustness [--scenario admissible|paper|FILE] [--out results/robustness]
        [--samples 10000] [--gains FILE | --preset NAME] [--spec paper|wide] [--seed 0]
        [--grid CX0_LO CX0_HI N_CX0 D_LO D_HI N_D] [--no-grid] [--horizon S] [--dt S] [--chunk 2048]
        [--tol M] [--lqr-anchor] [--resume] [--overwrite] [--float32]

Monte Carlo over the scenario's uncertainty set (``--spec`` replaces it: ``paper``: c_x0
+-10 %, planing disturbance 0-10 %; ``wide``: c_x0 +-30 %, disturbance 0-20 %, x0 perturbed
by +-1 m in z and +-0.5 m/s in w), then a grid over c_x0 x disturbance (default -50 %..+50 %
in 41 steps x 0..20 % in 5). Every rollout uses the exact laws (switching law of the gains,
exact actuator clip), the scenario's manoeuvre, start, actuators, horizon and RMS window. A
sample is *stable* when it does not diverge, *succeeds* when it is stable and its RMS depth
error in the window is at most ``--tol`` m (default: the scenario's), *tracks poorly* when it
is stable but misses that tolerance, and is *in validity* when it stayed in the small-angle
range of the model (|theta| <= 0.35 rad, |w|/V <= 0.15) — counted separately.

Writes sweep.json (samples, devices, success_rate, stable_rate, diverged, tracked_poorly,
validity_rate, planing_fraction (median, p95), max_abs_u and max_abs_rate per input,
percentiles of every metric, worst samples with their parameters, wall_s, the grid and the c_x0
range over which the controller stays stable for every disturbance level of the grid, and for
each level; with ``--lqr-anchor``, the untuned LQR of ``experiments.lqr_anchor`` on the same
samples), envelope.png, histograms.png and heatmap.png, and manifest.json (the files this run
wrote; an old heatmap is removed under ``--no-grid``). sweep.json is written as soon as the Monte
Carlo part is done, and again with the grid.

Checked before any work: the flags, the output folder, the scenario, the gains, the level trim
of the nominal plant and of every Monte Carlo sample against the servo limit ``u_max`` (the
servos start at the trim, so a run beyond it cannot start: refused in one line naming the field,
the value needed and the value given), and an earlier sweep in ``--out``: one with other settings
(scenario, controller and gains, uncertainty set, samples, seed, precision, tolerance) is not
replaced unless ``--overwrite`` (or ``--resume``). A grid point whose trim lies beyond the limit is
not flown: it is marked infeasible (``grid.infeasible``; ``diverged`` and RMS null there; grey in
the heat map) and counts as not stable in the stable c_x0 range.

Run as a command, it gives XLA one host device per CPU core (``XLA_FLAGS=
--xla_force_host_platform_device_count=<cores>``, unless XLA_FLAGS already sets a device
count) and the sweep shards every chunk over them: one XLA CPU device runs the batched loop on
one core, and two devices give 1.96x the throughput of one on this 2-core machine
(``python -m experiments.benchmarks.benchmark_sweep``, docs/results.md). Imported, it changes nothing.
"""
from __future__ import annotations

from scvjax.study.sharding import use_host_cores  # imports JAX, whose backend starts later

if __name__ == "__main__":
    use_host_cores()

import argparse  # noqa: E402  (after the device count is fixed, before JAX starts)
import sys  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from experiments._cli import (finish, gains_flag, horizon_flag, out_flag, overwrite_flag, precision_flag,  # noqa: E402
                              precision_of, scenario_flag, seed_flag, setup)
from experiments._common import (check_grid, check_out_dir, check_scenario_trim, save_figure,  # noqa: E402
                                 to_jsonable, trim_limit_message, trim_within_limits, write_json)
from scvjax.study.sweep import stable_range  # noqa: E402

SPECS = {
    "paper": dict(cx0_rel=(-0.1, 0.1), planing_fraction=(0.0, 0.1)),
    "wide": dict(cx0_rel=(-0.3, 0.3), planing_fraction=(0.0, 0.2), x0_halfwidth=(1.0, 0.0, 0.5, 0.0)),
}
PCTS = (1, 5, 25, 50, 75, 95, 99)


def classify(res, tol):
    div = res.diverged.astype(bool)
    rms = res.metrics["rms_z_settled"]
    poor = (~div) & ~(rms <= tol)
    return div, poor, (~div) & (~poor)


def _pcts(a):
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    return {f"p{p}": (float(np.percentile(a, p)) if a.size else None) for p in PCTS}


def _per_input(a, ok):
    a = np.asarray(a, float)[ok]
    if a.size == 0:
        return None
    return dict(median=np.median(a, axis=0).tolist(), p95=np.percentile(a, 95, axis=0).tolist(),
                max=a.max(axis=0).tolist())


def build_parser():
    ap = argparse.ArgumentParser(
        prog="python -m experiments.robustness", description=__doc__.split("\n\n")[1],
        parents=[scenario_flag("admissible", help="scenario name (admissible, paper) or JSON file of Scenario fields "
                                                  "(default admissible)"),
                 out_flag("results/robustness", help="output folder"),
                 gains_flag(None, help="gains file (e.g. from python -m tuning)"),
                 horizon_flag(None, help="simulated time, s (default: the scenario's)"),
                 seed_flag(0, help="seed of the Monte Carlo samples (default 0)"),
                 overwrite_flag(help="replace an earlier sweep of other settings in OUT (refused otherwise)"),
                 precision_flag(help="run in float32 (faster; default float64)")])
    ap.add_argument("--samples", type=int, default=10_000, help="Monte Carlo samples (default 10000)")
    ap.add_argument("--preset", default=None, help="preset when no --gains (default recommended; not with --gains)")
    ap.add_argument("--spec", choices=tuple(SPECS), default=None,
                    help="uncertainty set replacing the scenario's (default: the scenario's)")
    ap.add_argument("--grid", type=float, nargs=6, default=[-0.5, 0.5, 41, 0.0, 0.2, 5],
                    metavar=("CX0_LO", "CX0_HI", "N_CX0", "D_LO", "D_HI", "N_D"),
                    help="c_x0 change x planing disturbance grid (default -0.5 0.5 41 0 0.2 5)")
    ap.add_argument("--no-grid", action="store_true", help="skip the grid (and remove an old heatmap.png)")
    ap.add_argument("--dt", type=float, default=None, help="control period, s (default: the scenario's)")
    ap.add_argument("--chunk", type=int, default=2048, help="samples per compiled chunk (default 2048)")
    ap.add_argument("--tol", type=float, default=None, help="success: RMS e_z in the window <= tol, m "
                    "(default: the scenario's, 0.01 for admissible, 0.1 for paper)")
    ap.add_argument("--lqr-anchor", action="store_true",
                    help="also run the untuned LQR anchor (experiments.lqr_anchor, needs scipy) on the same samples "
                         "(dive scenarios with actuators only)")
    ap.add_argument("--resume", action="store_true", help="reuse finished chunks in OUT/chunks")
    from scvjax.study import distributed
    distributed.add_arguments(ap)
    return ap


def main(argv=None):
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.samples < 1:
        ap.error(f"--samples: must be >= 1, got {args.samples}")
    if args.chunk < 1:
        ap.error(f"--chunk: must be >= 1, got {args.chunk}")
    if args.tol is not None and not (math.isfinite(args.tol) and args.tol > 0):
        ap.error(f"--tol: must be > 0, got {args.tol}")
    if args.gains is not None and args.preset is not None:
        ap.error(f"--preset: given with --gains, which names its own controller; pass one of them")
    g = args.grid
    check_grid(g, ap)
    check_out_dir(args.out, ap)
    if args.lqr_anchor:
        try:
            import scipy  # noqa: F401
        except ImportError:
            ap.error("--lqr-anchor: needs scipy (pip install -e '.[bench]')")
    setup(precision=precision_of(args))
    from scvjax.study import distributed
    group = distributed.from_arguments(args, ap)  # before anything starts JAX's backend
    try:
        return distributed.run(group, _run, args, ap, group, argv)
    except KeyboardInterrupt:  # one line; every finished chunk is saved in OUT/chunks
        print(f"\ninterrupted: finished chunks are in {args.out / 'chunks'}; rerun with --resume to continue",
              file=sys.stderr)
        raise SystemExit(130) from None


def _run(args, ap, group, argv):
    import scvjax
    from scvjax.study.scenario import get_scenario
    from scvjax.study.uncertainty import UncertaintySpec
    try:
        sc = get_scenario(args.scenario)
        kw = {k: getattr(args, k) for k in ("horizon", "dt") if getattr(args, k) is not None}
        if kw:
            sc = dataclasses.replace(sc, **kw)
        if args.gains is not None:
            from scvjax.control.gains_io import load_gains
            pre = load_gains(args.gains)
        else:
            pre = scvjax.get_preset(args.preset or "recommended")
    except ValueError as e:
        ap.error(str(e))
    if args.lqr_anchor and not (sc.manoeuvre == "dive" and sc.actuators):
        ap.error(f"--lqr-anchor: the anchor flies dives through actuators; scenario {sc.name} has neither")
    check_scenario_trim(sc, ap)
    tol = sc.tol if args.tol is None else args.tol
    spec = sc.uncertainty if args.spec is None else UncertaintySpec(**SPECS[args.spec])
    settings = _settings(args, sc, pre, spec, tol)
    if group.is_writer and not (args.overwrite or args.resume):
        _refuse_other_sweep(args, ap, settings)
    t0 = time.perf_counter()
    scen = sc.samples(jax.random.PRNGKey(args.seed), args.samples, spec)
    if scen.actuator is not None:
        msg = trim_limit_message(sc, scen.actuator.u0, "Monte Carlo samples")
        if msg is not None:
            ap.error(msg)
    for w in sc.feasibility().warnings():
        print(f"scenario {sc.name}: {w}", flush=True)
    written = []
    if args.float32:
        scen = scvjax.cast_floats(scen, jnp.float32)
    try:
        res, decimate, mc_wall = _monte_carlo(args, sc, pre, scen, group)
    except ValueError as e:
        ap.error(str(e).splitlines()[0][:300])  # one line, never a batch of limits
    if not group.is_writer:  # process 0 merges and writes; the others only share the grid's chunks
        if not args.no_grid:
            _grid(args, sc, pre, {}, tol, group)
        return 0
    summary = _summary(args, sc, pre, scen, res, tol, spec, mc_wall)
    summary["gains_sha256"] = settings["gains_sha256"]
    div, poor, ok = classify(res, tol)
    succ = "undefined (empty RMS window)" if summary["success_rate"] is None else f"{ok.mean():.1%}"
    print(f"Monte Carlo: {args.samples} samples in {mc_wall:.1f} s on {res.devices} device(s) in {res.processes} process(es): success "
          f"{succ}, stable {1 - div.mean():.1%}, diverged {div.sum()}, tracked poorly {poor.sum()}, "
          f"in validity {summary['validity_rate']:.1%}", flush=True)
    if args.lqr_anchor:
        summary["lqr_anchor"] = _lqr_anchor(sc, scen, tol)
        a = summary["lqr_anchor"]
        print(f"LQR anchor on the same samples: success {a['success_rate']:.1%}, stable {a['stable_rate']:.1%}, "
              f"RMS median {a['rms_z_settled_median_m']}", flush=True)
    summary["total_wall_s"] = time.perf_counter() - t0
    write_json(args.out / "sweep.json", summary)  # the Monte Carlo part is kept whatever follows
    written += ["sweep.json"] + _figures(args, sc, pre, res, div, decimate)
    rc = 0
    if not args.no_grid:
        try:
            written += _grid(args, sc, pre, summary, tol, group)
        except ValueError as e:  # one line; the Monte Carlo part is written
            msg = str(e).splitlines()[0][:300]
            summary["grid"] = dict(error=msg)
            print(f"grid: failed ({msg}); sweep.json holds the Monte Carlo part", file=sys.stderr, flush=True)
            rc = 1
    elif (args.out / "heatmap.png").exists():
        (args.out / "heatmap.png").unlink()
    summary["total_wall_s"] = time.perf_counter() - t0
    write_json(args.out / "sweep.json", summary)
    finish(args.out, argv, written)
    print(f"wrote {args.out}: " + ", ".join(written))
    return rc


# the settings that define a sweep's numbers: an earlier sweep.json that differs in one is not replaced silently
SETTINGS = ("scenario", "controller", "gains_sha256", "spec_ranges", "samples", "seed", "precision", "tolerance_m")


def _settings(args, sc, pre, spec, tol) -> dict:
    from scvjax.outputs import digest_arrays
    h = digest_arrays(jax.tree_util.tree_leaves(pre.params))
    h.update(repr(pre.config).encode())
    return json.loads(json.dumps(to_jsonable(dict(
        scenario=sc.to_dict(), controller=pre.name, gains_sha256=h.hexdigest(), spec_ranges=dataclasses.asdict(spec),
        samples=args.samples, seed=args.seed, precision="float32" if args.float32 else "float64", tolerance_m=tol))))


def _refuse_other_sweep(args, ap, mine: dict) -> None:
    """Refuse (one line) when OUT holds a sweep.json of other settings; the same settings give the same
    numbers, so rerunning them (e.g. with or without the grid) loses nothing."""
    path = args.out / "sweep.json"
    if not path.exists():
        return
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        old = {}
    differ = [k for k in SETTINGS if k in mine and old.get(k, mine[k] if k == "gains_sha256" else None) != mine[k]]
    if not differ:
        return
    show = ", ".join(f"{k} {old.get(k)} -> {mine[k]}" if k in ("samples", "seed", "precision", "tolerance_m",
                                                                   "controller") else k for k in differ)
    ap.error(f"--out: {args.out} holds an earlier sweep with other settings ({show}); pass --overwrite "
             f"(or --resume) to replace it, or choose another --out")


def _fresh_chunks(args, group, name):
    """OUT/<name>: emptied by process 0 unless --resume, then a barrier (no process starts early)."""
    from scvjax.study import distributed
    d = args.out / name
    if group.is_writer and not args.resume and d.exists():
        for f in d.glob("chunk_*.npz"):
            f.unlink()
    distributed.require_all_alive(group, "the start of the sweep")
    return d


def _monte_carlo(args, sc, pre, scen, group):
    from tqdm.auto import tqdm
    from scvjax.study.sweep import sweep
    sim = sc.sim()
    decimate = 50 if sim.n_steps % 50 == 0 else 1
    who = f"process {group.index}/{group.count}: " if group.distributed else ""
    bar = tqdm(total=1, desc=f"{who}Monte Carlo ({args.samples} samples; the first chunk compiles)", unit="chunk",
               disable=not group.is_writer)

    def prog(done, total):
        if done and bar.n == 0:  # compiled: the label says so no longer
            bar.set_description(f"{who}Monte Carlo ({args.samples} samples)", refresh=False)
        bar.total = total
        bar.n = done
        bar.refresh()
    chunks_dir = _fresh_chunks(args, group, "chunks")  # every finished chunk is saved; --resume reuses them
    t0 = time.perf_counter()
    res = sweep(pre.params, scen, config=pre.config, sim=sim, reference=sc.reference(), chunk_size=args.chunk,
                trajectories=True, decimate=decimate, resume_dir=chunks_dir, progress=prog, processes=group)
    bar.close()
    return res, decimate, time.perf_counter() - t0


def _summary(args, sc, pre, scen, res, tol, spec, mc_wall):
    div, poor, ok = classify(res, tol)
    stable = ~div
    m = res.metrics
    params_of = lambda i: dict(cx0=float(np.asarray(scen.plant.cx0)[i]),
                               planing_fraction=float(np.asarray(scen.disturbance.planing_fraction)[i]),
                               x0=np.asarray(scen.x0)[i].tolist())
    cost = np.where(div, np.inf, np.nan_to_num(m["rms_z_settled"], nan=np.inf))
    worst = [dict(index=int(i), status="diverged" if div[i] else ("tracked poorly" if poor[i] else "success"),
                  diverged_at_s=(int(res.diverged_step[i]) + 1) * sc.dt if div[i] else None,
                  rms_z_settled=None if div[i] else float(m["rms_z_settled"][i]), **params_of(i))
             for i in np.argsort(-np.where(np.isinf(cost), 1e300 - res.diverged_step, cost))[:10]]
    pct = {}
    for k, v in m.items():
        a = v.astype(float)
        a = a.sum(axis=-1) if a.ndim == 2 else a
        pct[k] = _pcts(a[stable])
    valid = np.asarray(m["in_validity"], bool) & stable
    plan = np.asarray(m["planing_time"], float)[stable]
    success = None if sc.window_empty else float(ok.mean())
    return dict(
        scenario=sc.to_dict(), controller=pre.name, spec="scenario" if args.spec is None else args.spec,
        spec_ranges=dataclasses.asdict(spec), samples=args.samples, seed=args.seed, devices=res.devices, processes=res.processes,
        chunk=args.chunk, precision="float32" if args.float32 else "float64", switching=getattr(pre.config, "switching", None), family=pre.config.family,
        saturation="exact", success_rate=success, stable_rate=float(stable.mean()),
        diverged=int(div.sum()), tracked_poorly=int(poor.sum()), tolerance_m=tol,
        validity_rate=float(valid.mean()), outside_validity=int((stable & ~valid).sum()),
        planing_fraction=dict(median=float(np.median(plan)) if plan.size else None,
                              p95=float(np.percentile(plan, 95)) if plan.size else None),
        max_abs_u=_per_input(m["u_max_abs"], stable), max_abs_rate=_per_input(m["rate_max_abs"], stable),
        percentiles=pct, percentiles_over="stable (non-diverged) samples", worst=worst, wall_s=mc_wall,
        chunks_loaded=res.chunks_loaded, horizon_s=sc.horizon, dt_s=sc.dt, rms_window_start_s=sc.window_start)


def _lqr_anchor(sc, scen, tol):
    from experiments.lqr_anchor import simulate_lqr
    t0 = time.perf_counter()
    out = {}
    for label, kw in (("integrated", dict(command="integrated")), ("increment", dict(command="increment"))):
        r = simulate_lqr(np.asarray(scen.plant.cx0, float), np.asarray(scen.disturbance.planing_fraction, float),
                         height=sc.height, duration=sc.duration, t_start=sc.t_start, U=float(sc.u_max[0]),
                         R=float(sc.rate_max[0]), tau=float(sc.tau[0]), dt=sc.dt, horizon=sc.horizon,
                         settle_time=sc.window_start, **kw)
        st = ~r.diverged
        rms = r.rms_z_settled
        out[label] = dict(
            stable_rate=float(st.mean()), success_rate=float((st & (rms <= tol)).mean()),
            rms_z_settled_median_m=float(np.nanmedian(rms)) if st.any() else None,
            rms_z_settled_p95_m=float(np.nanpercentile(rms, 95)) if st.any() else None,
            max_abs_u=_per_input(r.max_abs_u, st), max_abs_rate=_per_input(r.max_abs_rate, st),
            validity_rate=float((st & (r.theta_max_abs <= 0.35) & (r.w_over_V_max <= 0.15)).mean()),
            planing_fraction_median=float(np.median(r.planing_fraction_time[st])) if st.any() else None)
    res = dict(out["integrated"], command="integrated", wall_s=time.perf_counter() - t0,
               increment_command=out["increment"],
               note="untuned LQR, Q = diag(1, 100, 1, 1, 1, 1, 0.25), R = I, on the nominal linearisation at trim "
                    "(experiments.lqr_anchor); 'integrated': the controller integrates its rate command into the "
                    "position command; 'increment': c = delta + v dt on the measured position")
    return res


def _figures(args, sc, pre, res, div, decimate):
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator, NullFormatter
    from scvjax.model.reference import reference_at
    z = res.depth
    fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
    if (~div).any():
        zs = z[~div]
        ax.fill_between(res.t, zs.min(0), zs.max(0), color="tab:blue", alpha=0.3,
                        label=f"envelope, {int((~div).sum())} non-diverged")
        ax.plot(res.t, np.percentile(zs, 50, axis=0), color="tab:blue", lw=1, label="median")
    ref = sc.reference()
    zd = np.asarray(jax.vmap(lambda t: reference_at(t, ref).x_d[0])(jnp.asarray(res.t)))
    ax.plot(res.t, zd, "k:", lw=1, label="z_d")
    for i in np.nonzero(div)[0][:20]:
        k = int(res.diverged_step[i]) // decimate + 1
        ax.plot(res.t[:k], z[i, :k], color="tab:red", lw=0.6, alpha=0.6)
    if div.any():
        ax.plot([], [], color="tab:red", lw=0.6, label=f"diverged ({int(div.sum())}; first 20 shown up to divergence)")
    ax.invert_yaxis()
    ax.set(xlabel="t (s)", ylabel="depth z (m)", title=f"{pre.name} on {sc.name}: depth over {args.samples} samples")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, args.out / "envelope.png")
    plt.close(fig)

    keys = [("ise_z", "m^2 s"), ("rms_z_settled", "m"), ("u_max_abs", "rad"), ("rate_max_abs", "rad/s"),
            ("u_sq_int", "rad^2 s"), ("u_tv", "rad"), ("theta_max_abs", "rad"), ("planing_time", "fraction of the run")]
    fig, axs = plt.subplots(2, 4, figsize=(13, 5.5), layout="constrained")
    for a, (k, unit) in zip(axs.ravel(), keys):
        v = res.metrics[k].astype(float)[~div]
        cols = [(v[:, j], name) for j, name in enumerate(("fin", "cavitator"))] if v.ndim == 2 else [(v, None)]
        cols = [(c[np.isfinite(c)], name) for c, name in cols]
        if all(c.size == 0 for c, _ in cols):  # e.g. RMS with an empty window: say so, draw no empty axes
            a.set_axis_off()
            a.text(0.5, 0.5, f"{k}:\nno finite values", ha="center", va="center", transform=a.transAxes)
            continue
        bins = np.histogram_bin_edges(np.concatenate([c for c, _ in cols]), bins=50)
        for (c, name), color in zip(cols, ("tab:blue", "tab:orange")):  # per input, never summed
            a.hist(c, bins=bins, color=color, alpha=0.7 if name else 1.0, label=name)
        if v.ndim == 2:
            a.legend(fontsize=7)
        a.set(title=k, xlabel=unit, ylabel="samples", yscale="log")
        a.xaxis.set_major_locator(MaxNLocator(nbins=4))  # long tick labels of narrow ranges overlapped
        a.yaxis.set_minor_formatter(NullFormatter())
        a.tick_params(axis="both", which="both", labelsize=7)
        a.grid(alpha=0.3)
    fig.suptitle(f"{pre.name} on {sc.name}: metric histograms over stable samples ({int(div.sum())} diverged)",
                 fontsize=10)
    save_figure(fig, args.out / "histograms.png")
    plt.close(fig)
    return ["envelope.png", "histograms.png"]


def _grid(args, sc, pre, summary, tol, group):
    import scvjax
    import matplotlib.pyplot as plt
    from scvjax.study.sweep import sweep
    g = args.grid
    cx = np.linspace(g[0], g[1], int(g[2]))
    fr = np.linspace(g[3], g[4], int(g[5]))
    gs = sc.grid(cx, fr)
    n = len(cx) * len(fr)
    # a point whose level trim lies beyond the servo limit cannot start: not flown, marked infeasible
    feas = trim_within_limits(sc, gs.actuator.u0) if gs.actuator is not None else np.ones(n, bool)
    if not feas.all():
        print(f"grid: {int((~feas).sum())} of {n} points infeasible (level trim beyond Scenario.u_max = "
              f"{list(sc.u_max)} rad): marked infeasible, not flown", flush=True)
    if args.float32:
        gs = scvjax.cast_floats(gs, jnp.float32)
    t1 = time.perf_counter()
    div_all = np.zeros(n, bool)
    rms_all = np.full(n, np.nan)
    if feas.any():
        from scvjax.study.uncertainty import take
        gdir = _fresh_chunks(args, group, "grid_chunks") if group.distributed else None
        gr = sweep(pre.params, take(gs, np.nonzero(feas)[0]) if not feas.all() else gs, config=pre.config,
                   sim=sc.sim(record=False), reference=sc.reference(), chunk_size=args.chunk, resume_dir=gdir,
                   processes=group)
        if not group.is_writer:
            return []
        div_all[feas] = np.asarray(gr.diverged, bool)
        rms_all[feas] = np.asarray(gr.metrics["rms_z_settled"], float)
    elif not group.is_writer:
        return []
    gdiv = div_all.reshape(len(cx), len(fr))
    ginf = ~feas.reshape(len(cx), len(fr))
    grms = rms_all.reshape(len(cx), len(fr))
    rng = stable_range(cx, fr, gdiv | ginf)
    summary["grid"] = dict(cx0_rel=cx.tolist(), planing_fraction=fr.tolist(),
                           diverged=np.where(ginf, None, gdiv).tolist(), infeasible=ginf.tolist(),
                           rms_z_settled=np.where(gdiv | ginf, np.nan, grms).tolist(), wall_s=time.perf_counter() - t1,
                           note="infeasible: level trim beyond Scenario.u_max (not flown; diverged and RMS null; "
                                "counted as not stable in the stable ranges)")
    summary["stable_cx0_rel_range"] = rng
    summary["stable_cx0_rel_range_by_disturbance"] = {
        f"{f:g}": stable_range(cx, fr[j:j + 1], (gdiv | ginf)[:, j:j + 1]) for j, f in enumerate(fr)}
    print(f"grid {len(cx)} x {len(fr)}: stable c_x0 range around nominal "
          f"{'none (the nominal point is not stable)' if rng is None else rng}", flush=True)
    fig, ax = plt.subplots(figsize=(8, 4.2), layout="constrained")
    val = np.where(gdiv | ginf, np.nan, np.log10(np.maximum(grms, 1e-6)))
    if np.isfinite(val).any():
        im = ax.pcolormesh(cx * 100, fr * 100, val.T, shading="nearest", cmap="viridis")
        fig.colorbar(im, ax=ax, label=f"log10 RMS e_z after {sc.window_start:g} s (m); blank: diverged")
    if ginf.any():
        from matplotlib.colors import ListedColormap
        ax.pcolormesh(cx * 100, fr * 100, np.where(ginf, 1.0, np.nan).T, shading="nearest",
                      cmap=ListedColormap(["0.6"]), hatch="//", edgecolor="0.4", linewidth=0)
        ax.fill_between([], [], [], facecolor="0.6", hatch="//", edgecolor="0.4",
                        label="infeasible: trim beyond u_max (not flown)")
    if gdiv.any() and (~gdiv).any() and len(fr) > 1:
        ax.contour(cx * 100, fr * 100, gdiv.T.astype(float), levels=[0.5], colors="red", linewidths=1.5)
        ax.plot([], [], color="red", label="divergence boundary")
    CX, FR = np.meshgrid(cx * 100, fr * 100, indexing="ij")
    if gdiv.any():
        ax.scatter(CX[gdiv], FR[gdiv], color="red", s=10, marker="x", label="diverged")
    ax.axvline(-10, color="white", ls="--", lw=1)
    ax.axvline(10, color="white", ls="--", lw=1, label="paper's +-10 %")
    ax.set(xlabel="c_x0 change (%)", ylabel="planing disturbance (% of F_p)",
           title=f"{pre.name} on {sc.name}: stable c_x0 range "
                 f"{'none' if rng is None else [round(100 * r, 1) for r in rng]} %")
    ax.legend(fontsize=8, loc="upper right", facecolor="0.8")
    save_figure(fig, args.out / "heatmap.png")
    plt.close(fig)
    return ["heatmap.png"]


if __name__ == "__main__":
    sys.exit(main())

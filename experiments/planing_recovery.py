"""Planing: can a vehicle recover when its afterbody touches the cavity wall, and which servo limit decides?

    python -m experiments.planing_recovery [--scenario sensed] [--gains FILE ...] [--out DIR]
        [--w0 0 1 1.5 1.6 1.7 1.8 2 2.5 3] [--planing-fraction 0 0.3] [--samples 8] [--seed 8000003]

The planing force (eqs. 9-12) acts only when |w| exceeds the immersion threshold V (R_c - R)/L
(1.64 m/s on the nominal plant). Every path of the consistent scenarios is flown at zero angle of
attack, so a tuned controller never planes on them; a vertical disturbance is what pushes w past
the threshold. Here it is a start offset in w: a launch transient, or a sharp-edged vertical gust
(in this model's body-relative velocities a gust of w_g is a step of w by w_g; the gust's
advection of depth is left out). For each start offset ``--w0`` (m/s, added to the trim's w), each
extra planing force ``--planing-fraction`` (the uncertainty class of ``sensed``: a fraction of F_p
through D_p) and each servo configuration, the nominal plant flies the scenario's path with its
sensors in the loop (``--samples`` sensor realisations per cell, under the exact laws), for every
gains file. The loop configurations take the scenario's limits (servo amplitude, rate, lag) and
lift one of them at a time, then all; then, with no servo limits, the sensor latency, the slower
control rate and the sensor noise one at a time, and all of the sensors (the true state at every
plant step): which limit stands between the controller and a recovery.

Per cell: stable rate, success rate (stable and RMS e_z after settling within the scenario's
tolerance), the median planing time (fraction of the valid steps with |w| above the threshold) and
the largest real part of the open-loop linearisation's eigenvalues at the start (d(dx/dt)/dx at
the trim with w offset, 1/s: the planing region's instability). Per loop configuration and gains:
the *recovery limit*, the largest w0 of the grid up to which every sample of every cell is stable.

Writes planing.json, planing.md, planing.png (stable rate against w0, one panel per gains file,
one line per loop configuration) and manifest.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments._cli import command_line, finish, gains_flag, out_flag, scenario_flag, seed_flag, setup
from experiments._common import check_out_dir, save_figure, write_atomic, write_json

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_GAINS = [ROOT / "docs" / "figures" / "controllers" / "sensed_converged" / f / "gains.json"
                 for f in ("lqr", "rbf_dead_zone")]
DEFAULT_W0 = (0.0, 1.0, 1.5, 1.6, 1.7, 1.8, 2.0, 2.5, 3.0)
# loop configuration -> (which servo limits it keeps: amplitude, rate, lag; what it does to the sensors):
# 'kept', 'no latency' (0 samples), 'full rate' (control at every plant step), 'no noise' (noise, bias and
# drift zero, the estimator kept), 'true state' (the ideal sensors: the true state at every plant step)
LOOPS = {"scenario's servos": (True, True, True, "kept"), "no rate limit": (True, False, True, "kept"),
         "no servo lag": (True, True, False, "kept"), "no amplitude limit": (False, True, True, "kept"),
         "no servo limits": (False, False, False, "kept"),
         "no servo limits, no latency": (False, False, False, "no latency"),
         "no servo limits, full-rate control": (False, False, False, "full rate"),
         "no servo limits, no sensor noise": (False, False, False, "no noise"),
         "no servo limits, true state": (False, False, False, "true state")}
SENSING = ("kept", "no latency", "full rate", "no noise", "true state")


def loop_scenario(sc, keep):
    """``sc`` with the servo limits ``keep[:3]`` = (amplitude, rate, lag) kept, the others lifted (u_max and
    rate_max inf, no servo lag), and its sensors changed as ``keep[3]`` says (``SENSING``)."""
    from scvjax.model.sensing import IDEAL
    amp, rate, lag, sensing = keep
    if sensing not in SENSING:
        raise ValueError(f"loop sensing: unknown option {sensing!r}; expected one of {SENSING}")
    zero = (0.0, 0.0, 0.0, 0.0)
    spec = {"kept": sc.sensing, "true state": IDEAL,
            "no latency": dataclasses.replace(sc.sensing, latency=0),
            "full rate": dataclasses.replace(sc.sensing, control_every=1),
            "no noise": dataclasses.replace(sc.sensing, noise_rms=zero, bias_sd=zero, drift_rms=zero)}[sensing]
    return dataclasses.replace(sc, u_max=sc.u_max if amp else (math.inf, math.inf),
                               rate_max=sc.rate_max if rate else (math.inf, math.inf),
                               tau=sc.tau if lag else (0.0, 0.0), sensing=spec)


def grid_samples(sc, cells, n, key):
    """``n`` samples of ``sc``'s nominal plant per cell (w0 m/s, extra planing fraction), in cell order: each
    started at the trim with w offset by w0 and carrying that extra planing force, with the same ``n`` sensor
    realisations (drawn from ``key``) in every cell."""
    from scvjax.study.uncertainty import UncertaintySpec, take
    base = sc.samples(key, n, UncertaintySpec(cx0_rel=(0.0, 0.0), planing_fraction=(0.0, 0.0)))
    s = take(base, np.tile(np.arange(n), len(cells)))
    w = jnp.asarray(np.repeat([c[0] for c in cells], n), float)
    f = jnp.asarray(np.repeat([c[1] for c in cells], n), float)
    return s._replace(x0=s.x0.at[:, 2].add(w), disturbance=s.disturbance._replace(planing_fraction=f))


def growth_rate(sc, w0) -> float:
    """The largest real part of the eigenvalues of d(dx/dt)/dx (1/s) of the nominal plant at its trim with w
    offset by ``w0`` (the trim's input held): the open-loop instability the planing region adds."""
    import scvjax
    p = _nominal_plant(sc)
    x0, u0 = sc.initial_state(p)
    x = jnp.asarray(x0, float).reshape(4).at[2].add(w0)
    J = jax.jacfwd(lambda y: scvjax.dynamics(0.0, y, jnp.asarray(u0, float).reshape(2), p))(x)
    return float(np.max(np.linalg.eigvals(np.asarray(J)).real))


def recovery_limit(w0s, stable_by_w0):
    """The largest w0 of the (sorted) grid up to which every cell is fully stable (None: the smallest fails)."""
    best = None
    for w, ok in zip(w0s, stable_by_w0):
        if not ok:
            break
        best = float(w)
    return best


def build_parser():
    ap = argparse.ArgumentParser(prog="python -m experiments.planing_recovery", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                                 parents=[scenario_flag("sensed", help="scenario (name or JSON file): its path, "
                                                                       "servos and sensors"),
                                          gains_flag(help="gains file to fly (repeat for several; default the "
                                                          "converged sensed comparison's LQR and RBF SMC + dead zone)",
                                                     append=True),
                                          out_flag("results/planing_recovery", help="output folder"),
                                          seed_flag(8_000_003, help="seed of the sensor realisations")])
    ap.add_argument("--w0", type=float, nargs="+", default=list(DEFAULT_W0), metavar="W",
                    help="start offsets of w, m/s (>= 0, sorted; the immersion threshold is 1.64 m/s)")
    ap.add_argument("--planing-fraction", type=float, nargs="+", default=[0.0, 0.3], metavar="F",
                    help="extra planing force, fractions of F_p through D_p (>= 0)")
    ap.add_argument("--samples", type=int, default=8, help="sensor realisations per cell")
    return ap


def main(argv=None):
    ap = build_parser()
    args = ap.parse_args(argv)
    w0s = np.asarray(args.w0, float)
    if not (np.all(np.isfinite(w0s)) and np.all(w0s >= 0) and np.all(np.diff(w0s) > 0)):
        ap.error(f"--w0: must be finite numbers >= 0 in increasing order, got {args.w0}")
    if not all(math.isfinite(f) and f >= 0 for f in args.planing_fraction):
        ap.error(f"--planing-fraction: must be finite numbers >= 0, got {args.planing_fraction}")
    if args.samples < 1:
        ap.error(f"--samples: must be an int >= 1, got {args.samples}")
    gains = args.gains or DEFAULT_GAINS
    for g in gains:
        if not Path(g).is_file():
            ap.error(f"--gains: {g} is not a file")
    check_out_dir(args.out, ap)
    setup(precision="float64")
    from scvjax.control.gains_io import load_gains
    from scvjax.model.fault import NO_FAULTS
    from scvjax.study.scenario import get_scenario
    from tuning.objective import ObjectiveConfig
    from tuning.report import evaluate
    try:
        sc = dataclasses.replace(get_scenario(args.scenario), faults=NO_FAULTS)
        presets = [load_gains(g) for g in gains]
    except ValueError as e:
        ap.error(str(e))
    key = jax.random.PRNGKey(args.seed)
    fracs = [float(f) for f in args.planing_fraction]
    cells = [(float(w), f) for w in w0s for f in fracs]
    n = args.samples
    rows, limits = [], []
    t0 = time.perf_counter()
    rates = {float(w): growth_rate(sc, float(w)) for w in w0s}
    for sname, keep in LOOPS.items():
        sck = loop_scenario(sc, keep)
        batch = grid_samples(sck, cells, n, key)
        sim, ref = sck.sim(record=False), sck.reference()
        for path, pre in zip(gains, presets):
            out, _, _ = evaluate(pre.params, pre.config, batch, sim, ObjectiveConfig(), reference=ref)
            div = np.asarray(out.diverged, bool).reshape(len(cells), n)
            rms = np.asarray(out.metrics.rms_z_settled, float).reshape(len(cells), n)
            plan = np.asarray(out.metrics.planing_time, float).reshape(len(cells), n)
            label = _label(path)
            for c, (w, f) in enumerate(cells):
                ok = ~div[c]
                succ = ok & np.isfinite(rms[c]) & (np.where(np.isfinite(rms[c]), rms[c], np.inf) <= sc.tol)
                rows.append(dict(loop=sname, gains=label, w0=w, planing_fraction=f, stable_rate=float(ok.mean()),
                                 success_rate=float(succ.mean()), planing_time_median=float(np.median(plan[c])),
                                 planing_s_median=float(np.median(plan[c])) * sc.horizon,
                                 growth_rate_per_s=rates[w]))
            stable_w = [all(r["stable_rate"] == 1.0 for r in rows if r["loop"] == sname and r["gains"] == label
                            and r["w0"] == w) for w in w0s]
            limits.append(dict(loop=sname, gains=label, recovery_limit_m_s=recovery_limit(w0s, stable_w)))
            print(f"[{time.perf_counter() - t0:.0f} s] {sname}, {label}: recovers up to w0 = "
                  f"{limits[-1]['recovery_limit_m_s']} m/s", flush=True)
    thr = float(_threshold(sc))
    res = dict(command=command_line("experiments.planing_recovery", argv), scenario=sc.to_dict(),
               gains=[_label(g) for g in gains], samples=n, seed=args.seed, w0=w0s.tolist(), planing_fraction=fracs,
               w_threshold_m_s=thr, loops={k: dict(zip(("amplitude", "rate", "lag", "sensing"), v)) for k, v in LOOPS.items()},
               rows=rows, limits=limits, wall_s=time.perf_counter() - t0)
    write_json(args.out / "planing.json", res)
    write_atomic(args.out / "planing.md", markdown(res))
    plot(res, args.out / "planing.png")
    finish(args.out, argv, ["planing.json", "planing.md", "planing.png"])
    print(f"wrote {args.out} in {res['wall_s']:.0f} s")
    return 0


def _nominal_plant(sc):
    """``sc``'s nominal plant (``Scenario.nominal``), unbatched."""
    return jax.tree_util.tree_map(lambda a: a[0], sc.nominal().plant)


def _threshold(sc):
    import scvjax
    return scvjax.cavity_geometry(_nominal_plant(sc)).w_threshold


def _label(path) -> str:
    p = Path(path).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(path)


def markdown(res) -> str:
    sc = res["scenario"]
    fmt = lambda x: "none (the smallest fails)" if x is None else f"{x:g} m/s"
    lines = [f"# Planing recovery on `{sc['name']}`\n", f"Command: `{res['command']}`\n",
             f"Nominal plant, started at its trim with w offset by w0 (a launch transient or a sharp-edged vertical "
             f"gust); the planing force acts for |w| > {res['w_threshold_m_s']:.3f} m/s. {res['samples']} sensor "
             f"realisations per cell (seed {res['seed']}), exact laws; extra planing force "
             f"{', '.join(f'{f:g}' for f in res['planing_fraction'])} F_p. Recovery limit: the largest w0 up to which "
             f"every sample of every cell is stable.\n",
             "| loop | gains | recovery limit |", "|---|---|---|"]
    for q in res["limits"]:
        lines.append(f"| {q['loop']} | `{q['gains']}` | {fmt(q['recovery_limit_m_s'])} |")
    lines += ["", "| loop | gains | w0 (m/s) | extra planing | open-loop growth (1/s) | stable | success | "
              "planing time (median, s) |", "|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['loop']} | `{Path(r['gains']).parent.name}` | {r['w0']:g} | {r['planing_fraction']:g} "
                     f"| {r['growth_rate_per_s']:.3g} | {r['stable_rate']:.0%} | {r['success_rate']:.0%} "
                     f"| {r['planing_s_median']:.3g} |")
    return "\n".join(lines) + "\n"


def plot(res, path):
    import matplotlib.pyplot as plt
    gains = res["gains"]
    fig, axes = plt.subplots(1, len(gains), figsize=(4.6 * len(gains), 3.4), layout="constrained", squeeze=False)
    for ax, g in zip(axes[0], gains):
        for sname in res["loops"]:
            rs = [r for r in res["rows"] if r["gains"] == g and r["loop"] == sname]
            w0s = sorted({r["w0"] for r in rs})
            worst = [100 * min(r["stable_rate"] for r in rs if r["w0"] == w) for w in w0s]
            ax.plot(w0s, worst, "o-", label=sname)
        ax.axvline(res["w_threshold_m_s"], color="k", ls=":", lw=1)
        ax.set(title=Path(g).parent.name, xlabel="start offset of w, w0 (m/s)", ylim=(-3, 103))
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("stable samples, worst over planing levels (%)")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{res['scenario']['name']}: recovery from planing (dotted: immersion threshold)", fontsize=10)
    save_figure(fig, path)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())

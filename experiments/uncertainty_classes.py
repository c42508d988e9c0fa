"""Stable range per uncertainty class: how far can each parameter move before a controller fails?

    python -m experiments.uncertainty_classes [--scenario sensed] [--gains FILE] [--out DIR]
        [--samples 32] [--points 9] [--seed 8000003] [--overwrite]

For each class (c_x0, V, sigma, fin effectiveness n, mass and inertia k, extra planing force, the
initial w, and the three faults: fin loss, a V step, a sigma step at 2 s), one value at a time is
set on a grid around nominal while every other class stays nominal. The scenario's sensors (noise,
bias, latency, control rate, estimator) stay in the loop. Each grid value flies ``--samples``
held-out sensor realisations under the exact laws. Reported per class and grid value: stable rate
and success rate (stable and RMS e_z after the dive <= the scenario's tolerance). Also reported
per class: the *stable range*, the widest interval around nominal on which every sample of every
grid value is stable, and the *success range*, the same interval with every sample succeeding.

Writes classes.json, classes.md, classes.png (success rate against each class's value) and
manifest.json. An existing classes.json in ``--out`` is kept unless ``--overwrite``.
"""
from __future__ import annotations

from scvjax.study.sharding import use_host_cores  # imports JAX, whose backend starts later

if __name__ == "__main__":
    use_host_cores()

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from experiments._cli import (command_line, finish, gains_flag, out_flag, overwrite_flag, scenario_flag,  # noqa: E402
                              seed_flag, setup)
from experiments._common import check_out_dir, save_figure, write_atomic, write_json  # noqa: E402
from scvjax.study.sweep import interval_around_zero  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# the RBF SMC tuned on admissible without sensors that starts the sensed studies (docs/configs/README.md)
DEFAULT_GAINS = ROOT / "docs" / "configs" / "sensed_start_rbf.json"
# class -> (unit, half-width of the grid): relative changes unless the unit says otherwise
CLASSES = {
    "cx0_rel": ("relative", 0.4), "V_rel": ("relative", 0.2), "sigma_rel": ("relative", 0.4),
    "n_rel": ("relative", 0.4), "k_rel": ("relative", 0.4), "planing_fraction": ("fraction of F_p", 1.0),
    "w0": ("m/s", 2.0), "fin_loss": ("fraction lost at 2 s", 0.8), "V_step": ("relative step at 2 s", 0.2),
    "sigma_step": ("relative step at 2 s", 0.4),
}
ONE_SIDED = ("planing_fraction", "fin_loss")  # grids from 0 up
T_FAULT = 2.0  # s, onset of the fault classes (the middle of the dive)


def class_samples(sc, name, value, n, key):
    """``n`` samples of ``sc``'s start at nominal with class ``name`` set to ``value``; its sensors drawn."""
    from scvjax.model.fault import Fault
    from scvjax.study.uncertainty import UncertaintySpec
    plant_fields = dict(cx0_rel="cx0", V_rel="V", sigma_rel="sigma", n_rel="n", k_rel="k")
    spec = UncertaintySpec(cx0_rel=(0.0, 0.0), planing_fraction=(0.0, 0.0))
    s = sc.samples(key, n, spec)
    true_plant, dist, x0 = s.plant, s.disturbance, s.x0
    if name in plant_fields:
        f = plant_fields[name]
        true_plant = true_plant._replace(**{f: getattr(true_plant, f) * (1.0 + value)})
        # started again at the changed plant's own trim (x0 = 'trim'), the same sensors
        s = sc.start(s._replace(plant=true_plant, x0=jnp.broadcast_to(_paper_x0(), x0.shape)), key)
    elif name == "planing_fraction":
        s = s._replace(disturbance=dist._replace(planing_fraction=jnp.full_like(dist.planing_fraction, value)))
    elif name == "w0":
        s = s._replace(x0=x0.at[:, 2].add(value))
    else:
        z = jnp.zeros(n)
        fault = Fault(t_fault=z + T_FAULT, fin_loss=z, V_step=z, sigma_step=z)._replace(**{name: z + value})
        s = s._replace(fault=fault)
    return s


def _paper_x0():
    from scvjax.model.reference import PAPER_X0
    return jnp.asarray(PAPER_X0, float)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.uncertainty_classes",
                                 description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                                 parents=[scenario_flag("sensed", help="scenario (name or JSON file); its sensors "
                                                                       "stay in the loop"),
                                          gains_flag(DEFAULT_GAINS, help="gains file to fly; by default the RBF SMC "
                                                     "tuned on admissible without sensors that starts the sensed "
                                                     "studies"),
                                          out_flag("results/uncertainty_classes", help="output folder"),
                                          seed_flag(8_000_003, help="seed of the sensor realisations"),
                                          overwrite_flag(help="replace an earlier classes.json in --out")])
    ap.add_argument("--samples", type=int, default=32, help="sensor realisations per grid value")
    ap.add_argument("--points", type=int, default=9, help="grid values per class (odd: nominal included)")
    ap.add_argument("--classes", nargs="+", default=list(CLASSES), choices=list(CLASSES), metavar="CLASS",
                    help=f"classes to sweep (default all: {', '.join(CLASSES)})")
    args = ap.parse_args(argv)
    if args.samples < 1:
        ap.error(f"--samples: must be an int >= 1, got {args.samples}")
    if args.points < 3 or args.points % 2 == 0:
        ap.error(f"--points: must be an odd int >= 3 (the nominal value on the grid), got {args.points}")
    if not args.gains.is_file():
        ap.error(f"--gains: {args.gains} is not a file")
    setup(precision="float64")
    from scvjax.control.gains_io import load_gains
    from scvjax.study.scenario import get_scenario
    from scvjax.model.fault import NO_FAULTS
    try:
        sc = dataclasses.replace(get_scenario(args.scenario), faults=NO_FAULTS)  # faults are classes of their own
        pre = load_gains(args.gains)
    except ValueError as e:
        ap.error(str(e))
    if (args.out / "classes.json").exists() and not args.overwrite:
        ap.error(f"--out: {args.out / 'classes.json'} exists (an earlier run); pass --overwrite to replace it")
    check_out_dir(args.out, ap)
    from tuning.objective import ObjectiveConfig
    from tuning.report import evaluate, summarize

    obj = ObjectiveConfig()
    key = jax.random.PRNGKey(args.seed)
    sim, ref = sc.sim(record=False), sc.reference()
    rows, ranges = [], {}
    t0 = time.perf_counter()
    for name in args.classes:
        unit, half = CLASSES[name]
        grid = (np.linspace(0.0, half, args.points) if name in ONE_SIDED
                else np.linspace(-half, half, args.points))
        if name in ("fin_loss",):
            grid = np.minimum(grid, 0.95)
        stable, success = [], []
        for value in grid:
            s = class_samples(sc, name, float(value), args.samples, key)
            out, terms, robust = evaluate(pre.params, pre.config, s, sim, obj, reference=ref)
            d = summarize(out, terms, robust, tol=sc.tol)
            stable.append(d["stable_rate"])
            success.append(d.get("success_rate") or 0.0)
            rows.append(dict(cls=name, unit=unit, value=float(value), stable_rate=d["stable_rate"],
                             success_rate=d.get("success_rate"), rms_z_median_m=d["rms_z_settled"]["median"]))
            print(f"[{time.perf_counter() - t0:.0f} s] {name} = {value:+.3g}: stable {d['stable_rate']:.0%}, success "
                  f"{(d.get('success_rate') or 0):.0%}", flush=True)
        ranges[name] = dict(unit=unit, stable=interval_around_zero(grid, np.asarray(stable) >= 1.0),
                            success=interval_around_zero(grid, np.asarray(success) >= 1.0))
    g = args.gains.resolve()
    res = dict(command=command_line("experiments.uncertainty_classes", argv), scenario=sc.to_dict(),
               gains=str(g.relative_to(ROOT) if g.is_relative_to(ROOT) else args.gains), samples=args.samples,
               seed=args.seed, fault_onset_s=T_FAULT, rows=rows, ranges=ranges, wall_s=time.perf_counter() - t0,
               note="one class at a time, every other class nominal, the scenario's sensors in the loop; stable "
                    "range: every sample of every grid value in it is stable; success range: every sample succeeds")
    write_json(args.out / "classes.json", res)
    write_atomic(args.out / "classes.md", markdown(res))
    plot(res, args.out / "classes.png")
    finish(args.out, argv, ["classes.json", "classes.md", "classes.png"])
    print(f"wrote {args.out} in {res['wall_s']:.0f} s")
    return 0


def markdown(res):
    fmt = lambda r: "none (nominal fails)" if r is None else f"[{r[0]:+.3g}, {r[1]:+.3g}]"
    lines = [f"# Stable range per uncertainty class on `{res['scenario']['name']}`\n",
             f"Command: `{res['command']}`\n",
             f"Gains `{res['gains']}`; {res['samples']} sensor realisations per grid value (seed {res['seed']}); one "
             f"class at a time, the others nominal; faults at {res['fault_onset_s']} s.\n",
             "| class | unit | stable range | success range |", "|---|---|---|---|"]
    for name, r in res["ranges"].items():
        lines.append(f"| {name} | {r['unit']} | {fmt(r['stable'])} | {fmt(r['success'])} |")
    return "\n".join(lines) + "\n"


def plot(res, path):
    import matplotlib.pyplot as plt
    names = list(res["ranges"])
    cols = 5
    rows_ = (len(names) + cols - 1) // cols
    fig, axes = plt.subplots(rows_, cols, figsize=(3.0 * cols, 2.6 * rows_), layout="constrained", squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        rs = [r for r in res["rows"] if r["cls"] == name]
        ax.plot([r["value"] for r in rs], [100 * r["stable_rate"] for r in rs], "o-", label="stable")
        ax.plot([r["value"] for r in rs], [100 * (r["success_rate"] or 0) for r in rs], "s--", label="success")
        ax.set(title=name, xlabel=res["ranges"][name]["unit"], ylim=(-3, 103))
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    axes[0, 0].set_ylabel("% of samples")
    axes[0, 0].legend(fontsize=7)
    save_figure(fig, path)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())

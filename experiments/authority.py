"""The servos' authority: which share of a scenario's samples can be flown at all, and what puts the rest beyond it.

    python -m experiments.authority [--scenarios sensed sensed_faults] [--samples 1000]
        [--seed 7000003] [--out DIR]

For each scenario, ``--samples`` samples are drawn with the seed the held-out evaluations use
(``experiments.compare_controllers`` and ``python -m tuning`` draw theirs from their own seeds; the
default here is the comparison's, so the share is that of its held-out table), and
``Scenario.authority`` inverts eq. (13) along the path on each sample's true plant (and on its
faulted plant from the fault on): a sample whose exact-tracking feedforward needs more than the servo
amplitude or rate on some input lies beyond the servos' authority; no controller tracks the path on
it. Reported per scenario: the share within authority, beyond it by amplitude and by rate, the
peak feedforward's quantiles, and per uncertainty class the share beyond authority in the lower and
upper third of that class's range (which parameters put samples beyond it).

Writes authority.json, authority.md, authority.png (the distribution of the peak fin feedforward per
scenario against the amplitude limit) and manifest.json.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

from experiments._cli import command_line, finish, out_flag, seed_flag, setup
from experiments._common import check_out_dir, save_figure, write_atomic, write_json

FIN = 0  # the fin's input index (tuning.report.INPUTS)


def classes_of(sc, s) -> dict:
    """{class: (n,) the sample's value} for the classes that vary in ``sc`` and enter the check: the plant's
    relative changes (against the nominal plant), and the fault's instant and size where faults are drawn."""
    from scvjax.model.plant import PlantParams
    nominal = PlantParams()
    out = {}
    u = sc.uncertainty
    for name, field in (("cx0_rel", "cx0"), ("V_rel", "V"), ("sigma_rel", "sigma"), ("n_rel", "n"), ("k_rel", "k")):
        if getattr(u, name)[0] != getattr(u, name)[1]:
            out[name] = np.asarray(getattr(s.plant, field), float) / float(getattr(nominal, field)) - 1.0
    if s.fault is not None:  # the disturbance (planing force, noise) is not part of the check: left out
        for name in ("t_fault", "fin_loss", "V_step", "sigma_step"):
            a = np.asarray(getattr(s.fault, name), float)
            if np.ptp(a) > 0:
                out[name] = a
    return out


def by_class(values: dict, beyond) -> dict:
    """{class: {lower_third, upper_third}: the share beyond authority among the samples in the lower and
    upper third of the class's drawn range}."""
    res = {}
    for name, v in values.items():
        lo, hi = np.quantile(v, [1 / 3, 2 / 3])
        res[name] = dict(lower_third=float(beyond[v <= lo].mean()), upper_third=float(beyond[v >= hi].mean()))
    return res


def build_parser():
    ap = argparse.ArgumentParser(prog="python -m experiments.authority", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                                 parents=[out_flag("results/authority", help="output folder"),
                                          seed_flag(7_000_003, help="seed of the samples (the converged "
                                                                    "comparison's held-out seed)")])
    ap.add_argument("--scenarios", nargs="+", default=["sensed", "sensed_faults"], metavar="SCENARIO",
                    help="scenario names or JSON files")
    ap.add_argument("--samples", type=int, default=1000, help="samples per scenario")
    return ap


def main(argv=None):
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.samples < 1:
        ap.error(f"--samples: must be an int >= 1, got {args.samples}")
    from scvjax.study.scenario import get_scenario
    try:
        scs = [get_scenario(s) for s in args.scenarios]
    except ValueError as e:
        ap.error(f"--scenarios: {e}")
    check_out_dir(args.out, ap)
    setup(precision="float64")
    rows = []
    for sc in scs:
        s = sc.samples(jax.random.PRNGKey(args.seed), args.samples)
        a = sc.authority(s)
        amp = np.any(a.u_ff_peak > np.asarray(sc.u_max), axis=1)
        rate = np.any(a.u_ff_rate_peak > np.asarray(sc.rate_max), axis=1)
        beyond = ~np.asarray(a.within, bool)
        fin = np.asarray(a.u_ff_peak, float)[:, FIN]
        rows.append(dict(scenario=sc.name, samples=args.samples, within_rate=float(1 - beyond.mean()),
                         beyond_amplitude_rate=float(amp.mean()), beyond_rate_rate=float(rate.mean()),
                         u_max_rad=float(sc.u_max[FIN]),
                         fin_ff_peak_quantiles_rad={q: float(np.quantile(fin, float(q))) for q in
                                                    ("0.5", "0.9", "0.95", "0.99")},
                         fin_ff_peak_rad=fin.tolist(), by_class=by_class(classes_of(sc, s), beyond)))
        print(f"{sc.name}: {1 - beyond.mean():.1%} within authority ({amp.mean():.1%} beyond the amplitude, "
              f"{rate.mean():.1%} beyond the rate)", flush=True)
    res = dict(command=command_line("experiments.authority", argv), seed=args.seed, samples=args.samples,
               rows=rows)
    write_json(args.out / "authority.json", res)
    write_atomic(args.out / "authority.md", markdown(res))
    plot(res, args.out / "authority.png")
    finish(args.out, argv, ["authority.json", "authority.md", "authority.png"])
    print(f"wrote {args.out}")
    return 0


def markdown(res) -> str:
    lines = ["# The servos' authority\n", f"Command: `{res['command']}`\n",
             f"{res['samples']} samples per scenario (seed {res['seed']}); `Scenario.authority`: the exact-tracking "
             f"feedforward on each sample's true (and faulted) plant against the servo limits.\n",
             "| scenario | within authority | beyond the amplitude | beyond the rate | fin feedforward peak, median / "
             "p95 / p99 (rad) |", "|---|---|---|---|---|"]
    for r in res["rows"]:
        q = r["fin_ff_peak_quantiles_rad"]
        lines.append(f"| {r['scenario']} | {r['within_rate']:.1%} | {r['beyond_amplitude_rate']:.1%} "
                     f"| {r['beyond_rate_rate']:.1%} | {q['0.5']:.3f} / {q['0.95']:.3f} / {q['0.99']:.3f} |")
    lines += ["", "Share beyond authority among the samples in the lower / upper third of each class's drawn range:",
              "", "| scenario | class | lower third | upper third |", "|---|---|---|---|"]
    for r in res["rows"]:
        for name, c in r["by_class"].items():
            lines.append(f"| {r['scenario']} | {name} | {c['lower_third']:.1%} | {c['upper_third']:.1%} |")
    return "\n".join(lines) + "\n"


def plot(res, path):
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 3.6), layout="constrained")
    for r in res["rows"]:
        ax.hist(r["fin_ff_peak_rad"], bins=60, histtype="step", lw=1.5,
                label=f"{r['scenario']}: {1 - r['within_rate']:.1%} beyond")
    umax = res["rows"][0]["u_max_rad"]
    ax.axvline(umax, color="k", ls=":", lw=1)
    ax.set(xlabel="peak |fin feedforward| that tracks the path exactly (rad); dotted: the servo amplitude",
           ylabel="samples", title="The servos' authority per sample")
    ax.legend(fontsize=8)
    save_figure(fig, path)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())

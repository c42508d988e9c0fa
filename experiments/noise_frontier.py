"""Noise frontier: up to which sensor-noise level does each controller fly?

    python -m experiments.noise_frontier [--scenario sensed] [--out results/noise_frontier]
        [--samples 256] [--seed 7000003] [--scales 0 0.5 1 2 4 8] [--entry NAME=GAINS_FILE ...]
        [--no-default-entries] [--overwrite]

Every entry (a gains file, or a gains file with a robust adaptive law of
``scvjax.control.presets.with_adaptive_law`` switched on) flies the same held-out samples of the
scenario (seed ``--seed``, never a tuning, validation or report seed) with the scenario's
sensor suite scaled by each factor of ``--scales`` (noise, bias and drift together; latency,
control rate and estimator unchanged, so 0x is the sensed loop without noise). Everything runs
under the exact laws. Per entry and scale: stable rate, success rate (stable and RMS e_z after
the dive <= the scenario's tolerance), validity rate, median RMS e_z and the median servo-rate
RMS after the dive. An entry *flies* a scale when its success rate is >= ``--fly`` (default 0.99).
The same rates are given over the held-out samples within the servos' authority
(``Scenario.authority``: the others cannot be tracked by any controller), with their own *flies up
to*.

Default entries: the committed gains of the controller comparison on ``admissible``
(``docs/figures/controllers/admissible/{fixed,rbf,lqr,pid}/gains.json``: tuned without sensing),
and the RBF SMC gains with each robust adaptive law at its documented default values.

Writes frontier.json, frontier.md, frontier.png (success rate against noise scale, one line per
entry) and manifest.json. An existing frontier.json in ``--out`` is kept unless ``--overwrite``.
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
import numpy as np  # noqa: E402

from experiments._cli import (command_line, finish, out_flag, overwrite_flag, scenario_flag, seed_flag,  # noqa: E402
                              setup)
from experiments._common import check_out_dir, save_figure, write_atomic, write_json  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
COMPARISON = ROOT / "docs" / "figures" / "controllers" / "admissible"
FAMILIES = ("fixed", "rbf", "lqr", "pid")
LAWS = ("sigma", "e", "dead_zone", "projection", "freeze")
DEFAULT_SCALES = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0)


def default_entries():
    """[(name, gains file, robust law or None)]."""
    out = [(f, COMPARISON / f / "gains.json", None) for f in FAMILIES]
    out += [(f"rbf_{law}", COMPARISON / "rbf" / "gains.json", law) for law in LAWS]
    return out


def parse_entry(text, parser):
    if "=" not in text:
        parser.error(f"--entry: expected NAME=GAINS_FILE or NAME=GAINS_FILE:LAW, got {text!r}")
    name, rest = text.split("=", 1)
    path, _, law = rest.partition(":")
    if not name:
        parser.error(f"--entry: empty name in {text!r}")
    if not Path(path).is_file():
        parser.error(f"--entry: {path} is not a file")
    if law and law not in LAWS:
        parser.error(f"--entry: unknown robust law {law!r} in {text!r}; expected one of {LAWS}")
    return name, Path(path), law or None


def load_entry(path, law):
    from scvjax.control.gains_io import load_gains
    from scvjax.control.presets import with_adaptive_law
    pre = load_gains(path)
    return with_adaptive_law(pre, law) if law else pre


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.noise_frontier", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                                 parents=[scenario_flag("sensed", help="scenario with a sensor suite (name or JSON file)"),
                                          out_flag("results/noise_frontier", help="output folder"),
                                          seed_flag(7_000_003, help="seed of the held-out samples"),
                                          overwrite_flag(help="replace an earlier frontier.json in --out")])
    ap.add_argument("--samples", type=int, default=256, help="held-out samples per entry and scale")
    ap.add_argument("--scales", type=float, nargs="+", default=list(DEFAULT_SCALES), metavar="F",
                    help="factors on the suite's noise, bias and drift")
    ap.add_argument("--fly", type=float, default=0.99, help="success rate at which an entry counts as flying")
    ap.add_argument("--entry", action="append", default=[], metavar="NAME=FILE[:LAW]",
                    help="an entry: a gains file, optionally with a robust adaptive law (repeatable)")
    ap.add_argument("--no-default-entries", action="store_true", help="only the --entry entries")
    args = ap.parse_args(argv)
    if args.samples < 1:
        ap.error(f"--samples: must be an int >= 1, got {args.samples}")
    if any(s < 0 for s in args.scales) or not args.scales:
        ap.error(f"--scales: must be numbers >= 0, got {args.scales}")
    if not 0 < args.fly <= 1:
        ap.error(f"--fly: must lie in (0, 1], got {args.fly}")
    entries = [parse_entry(e, ap) for e in args.entry] + ([] if args.no_default_entries else default_entries())
    if not entries:
        ap.error("no entries: give --entry NAME=FILE or drop --no-default-entries")
    names = [e[0] for e in entries]
    if len(set(names)) != len(names):
        ap.error(f"--entry: names must be unique, got {names}")
    setup(precision="float64")
    from scvjax.study.scenario import get_scenario
    try:
        sc = get_scenario(args.scenario)
        if not sc.sensing.active:
            raise ValueError(f"scenario {sc.name!r} has no sensor suite to scale (Scenario.sensing is ideal)")
        presets = {n: load_entry(p, law) for n, p, law in entries}
    except ValueError as e:
        ap.error(str(e))
    if (args.out / "frontier.json").exists() and not args.overwrite:
        ap.error(f"--out: {args.out / 'frontier.json'} exists (an earlier frontier); pass --overwrite to replace it")
    check_out_dir(args.out, ap)
    from tuning.report import evaluate, summarize
    from tuning.train import SCENARIO_OBJECTIVES
    from tuning.objective import ObjectiveConfig

    obj = ObjectiveConfig(**{k: tuple(v) if isinstance(v, list) else v
                             for k, v in SCENARIO_OBJECTIVES.get(sc.name, {}).items()})
    rows = []
    t0 = time.perf_counter()
    total = len(entries) * len(args.scales)
    # which held-out samples the servos can fly at all (the sensors are not part of the check: one mask)
    within = np.asarray(sc.authority(sc.samples(jax.random.PRNGKey(args.seed), args.samples)).within, bool)
    for i, (name, path, law) in enumerate(entries):
        pre = presets[name]
        for j, scale in enumerate(args.scales):
            s = dataclasses.replace(sc, sensing=sc.sensing.scaled(scale))
            samples = s.samples(jax.random.PRNGKey(args.seed), args.samples)
            out, terms, robust = evaluate(pre.params, pre.config, samples, s.sim(record=False), obj,
                                          reference=s.reference())
            d = summarize(out, terms, robust, tol=s.tol, within=within)
            rate = np.asarray(out.metrics.rate_rms_settled, float)
            ok = ~np.asarray(out.diverged, bool) & np.all(np.isfinite(rate), axis=-1)
            row = dict(entry=name, gains=str(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path),
                       law=law, scale=scale, samples=args.samples, stable_rate=d["stable_rate"],
                       success_rate=d.get("success_rate"), validity_rate=d["validity_rate"],
                       authority_rate=float(within.mean()),
                       success_rate_within_authority=d.get("success_rate_within_authority", d.get("success_rate")),
                       rms_z_median_m=d["rms_z_settled"]["median"],
                       servo_rate_rms_median=[float(np.median(rate[ok, k])) if ok.any() else None for k in range(2)],
                       fin_peak_rad=d.get("u_max_abs_per_input", [None])[0])
            rows.append(row)
            done = i * len(args.scales) + j + 1
            print(f"[{done}/{total}, {time.perf_counter() - t0:.0f} s] {name} x{scale:g}: stable "
                  f"{row['stable_rate']:.1%}, success "
                  f"{'n/a' if row['success_rate'] is None else format(row['success_rate'], '.1%')}, RMS e_z "
                  f"{'n/a' if row['rms_z_median_m'] is None else format(row['rms_z_median_m'], '.3g')} m", flush=True)
    flies, flies_within = {}, {}
    for name in names:
        for key, into in (("success_rate", flies), ("success_rate_within_authority", flies_within)):
            ok = [r["scale"] for r in rows if r["entry"] == name and r[key] is not None and r[key] >= args.fly]
            into[name] = max(ok) if ok else None
    res = dict(command=command_line("experiments.noise_frontier", argv), scenario=sc.to_dict(), seed=args.seed, samples=args.samples, scales=args.scales,
               fly_threshold=args.fly, rows=rows, flies_up_to=flies, flies_up_to_within_authority=flies_within,
               authority_rate=float(within.mean()), wall_s=time.perf_counter() - t0,
               note="success = stable and RMS e_z after the dive <= the scenario's tolerance; the suite's noise, bias "
                    "and drift scaled together; exact laws")
    write_json(args.out / "frontier.json", res)
    write_atomic(args.out / "frontier.md", markdown(res))
    plot(res, args.out / "frontier.png")
    finish(args.out, argv, ["frontier.json", "frontier.md", "frontier.png"])
    print(f"wrote {args.out} in {res['wall_s']:.0f} s")
    return 0


def _pct(x):
    return "n/a" if x is None else f"{x:.1%}"


def markdown(res):
    scales = res["scales"]
    lines = [f"# Noise frontier on `{res['scenario']['name']}`\n", f"Command: `{res['command']}`\n",
             f"{res['samples']} held-out samples (seed {res['seed']}) per cell; success rate (stable and RMS e_z "
             f"after the dive <= {res['scenario']['tol']} m) at each scale of the sensor suite's noise, bias and "
             f"drift; *flies up to*: the largest scale with success >= {res['fly_threshold']:.0%}.\n",
             "| entry | " + " | ".join(f"{s:g}x" for s in scales) + " | flies up to |",
             "|---|" + "---|" * len(scales) + "---|"]
    for name, up in res["flies_up_to"].items():
        cells = [_pct(next(r["success_rate"] for r in res["rows"] if r["entry"] == name and r["scale"] == s))
                 for s in scales]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {'none' if up is None else f'{up:g}x'} |")
    if "flies_up_to_within_authority" in res and res.get("authority_rate", 1.0) < 1.0:
        lines += ["", f"Over the {res['authority_rate']:.1%} of the held-out samples within the servos' authority "
                      f"(`Scenario.authority`: the others cannot be tracked by any controller):", "",
                  "| entry | " + " | ".join(f"{s:g}x" for s in scales) + " | flies up to |",
                  "|---|" + "---|" * len(scales) + "---|"]
        for name, up in res["flies_up_to_within_authority"].items():
            cells = [_pct(next(r["success_rate_within_authority"] for r in res["rows"]
                               if r["entry"] == name and r["scale"] == s)) for s in scales]
            lines.append(f"| {name} | " + " | ".join(cells) + f" | {'none' if up is None else f'{up:g}x'} |")
    lines += ["", "Median RMS e_z (m) and median servo-rate RMS after the dive (fin, cavitator; rad/s) at 1x:", "",
              "| entry | stable | RMS e_z | servo rate RMS |", "|---|---|---|---|"]
    for r in res["rows"]:
        if r["scale"] == 1.0:
            sr = r["servo_rate_rms_median"]
            srs = "n/a" if sr[0] is None else f"{sr[0]:.3g}, {sr[1]:.3g}"
            rms = "n/a" if r["rms_z_median_m"] is None else f"{r['rms_z_median_m']:.3g}"
            lines.append(f"| {r['entry']} | {_pct(r['stable_rate'])} | {rms} | {srs} |")
    return "\n".join(lines) + "\n"


def plot(res, path):
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4), layout="constrained")
    scales = res["scales"]
    xs = np.arange(len(scales))
    for name in res["flies_up_to"]:
        ys = [next(r["success_rate"] for r in res["rows"] if r["entry"] == name and r["scale"] == s) for s in scales]
        ax.plot(xs, [np.nan if y is None else 100 * y for y in ys], marker="o", label=name,
                ls="-" if "_" not in name else "--")
    ax.set_xticks(xs, [f"{s:g}x" for s in scales])
    ax.set(xlabel="sensor noise, bias and drift (x the documented suite)", ylabel="held-out success, %",
           ylim=(-3, 103), title=f"noise frontier, scenario {res['scenario']['name']} ({res['samples']} samples)")
    ax.axhline(100 * res["fly_threshold"], color="k", lw=0.6, ls=":")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    save_figure(fig, path)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())

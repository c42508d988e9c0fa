"""Reproduce the paper's simulation study (Figs. 4-12) with a verdict on every claim.

    python -m experiments.reproduce_paper [--out results/paper] [--horizon 10] [--dt 0.001]
                                          [--gains FILE] [--preset NAME ...] [--docs-dir DIR]

Scenario (Section IV): z_d = 2 sin t + 20 from x(0) = [0, 0, 2, 0], G = [[5.5, -75, 1, 0],
[0, 4, 0, 1]], 4-9-1 RBF network with centres -4..4 and width 5; the plant with c_x0 nominal,
+10 % and -10 %, and an extra 10 % of the planing force acting through D_p. Every preset is
run with its RBF network and with the fixed-gain baseline (``use_rbf=False``).

Writes, in --out: one folder of PNG figures per preset (fig04 ... fig12), ``summary.json``
(``runs`` and ``claims``), ``summary.md`` and ``manifest.json`` (the command and the files it
wrote); with ``--docs-dir DIR``, small copies of the key figures, ``claims.md`` (and
``claims_admissible.md``) in DIR, with a manifest.json of those. Every claim is decided from the
trajectories by the criterion stated next to it (``CRITERIA``). ``main`` parses the command line,
runs the studies (``run_studies``) and writes the results (``write_results``); the Markdown of
summary.md and the claims tables, and the prose in them, are ``experiments.paper_report``'s.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

import scvjax
from scvjax.control.presets import PRESETS, without_rbf
from experiments._cli import command_line, finish, gains_flag, horizon_flag, out_flag, setup
from experiments._common import check_out_dir, save_figure, write_atomic, write_json
from experiments import paper_report as report
from experiments.paper_report import MECHANISM, claims_table, explain, fmt, runs_table  # noqa: F401 (their old home)
from experiments.paper_study import CASES, DISTURBANCE_FRACTION, TRACK_TOL, run_preset

ADMISSIBLE_GAINS = Path(__file__).resolve().parents[1] / "docs" / "figures" / "admissible" / "gains.json"
# installed without -e, the package lies in site-packages without docs/: the clone's copy, from the working folder
ADMISSIBLE_GAINS_IN_CLONE = Path("docs") / "figures" / "admissible" / "gains.json"
CRITERIA = {
    "dive": "first time z >= 19 m (95 % of the 20 m depth) is <= 0.75 s in every case",
    "track": f"|e_z| stays below {TRACK_TOL} m from some time <= 1.5 s on, in every case",
    "converge": "RMS of e_z over the last 2 s <= 0.02 m (1 % of the 2 m amplitude) in every case",
    "coincide": "max over t and over theta, w, q of |x(+-10 %) - x(nominal)| <= 10 % of that state's "
                "peak |x(nominal)|",
    "smaller_input": "with RBF, max |u_i| is smaller than without for both inputs, and |u_i| is smaller at "
                     ">= 95 % of the instants, in every case",
}
CLAIM_TEXT = {
    "dive": "dives to 20 m in about 0.5 s (Figs. 4-5)",
    "track": "tracks the reference within about 1 s for nominal and +-10 % (Fig. 4)",
    "converge": "the tracking error converges to zero (Fig. 5)",
    "coincide": "theta, w, q (and F_p) nearly coincide across +-10 % (Figs. 6-7)",
    "smaller_input": "the control input with the RBF network is smaller than without it, in amplitude and at "
                     "the same instants (Figs. 10-11)",
}


def _valid_len(out, i):
    """Number of valid samples of x in case i (up to the frozen part)."""
    k = int(out.diverged_step[i])
    return out.x.shape[1] if k < 0 else k + 1


def claims_for(name, rbf, fixed):
    res = {}
    div_any = bool(np.any(rbf.diverged))
    # dive
    t_dive = []
    for i in range(len(CASES)):
        n = _valid_len(rbf, i)
        hit = np.nonzero(rbf.x[i, :n, 0] >= 19.0)[0]
        t_dive.append(float(rbf.t[i, hit[0]]) if len(hit) else None)
    ok = all(t is not None and t <= 0.75 for t in t_dive)
    res["dive"] = (dict(t_reach_19m_s=dict(zip([c for c, _ in CASES], t_dive))), ok)
    # track
    reach = [float(r) for r in rbf.metrics.reach_time]
    reached = [bool(r) for r in rbf.metrics.reached]
    ok = all(reached) and max(reach) <= 1.5
    res["track"] = (dict(reach_time_s={c: (reach[i] if reached[i] else None) for i, (c, _) in enumerate(CASES)}), ok)
    # converge
    last = int(round(2.0 / (rbf.t[0, 1] - rbf.t[0, 0])))
    rms = []
    for i in range(len(CASES)):
        if rbf.diverged[i]:
            rms.append(None)
            continue
        e = rbf.x[i, -last:, 0] - rbf.x_d[i, -last:, 0]
        rms.append(float(np.sqrt(np.mean(e**2))))
    ok = all(r is not None and r <= 0.02 for r in rms)
    res["converge"] = (dict(rms_e_z_last_2s_m=dict(zip([c for c, _ in CASES], rms))), ok)
    # coincide
    if div_any:
        res["coincide"] = (dict(relative_deviation=None, note="a case diverged"), False)
    else:
        dev = {}
        for j, s in ((1, "theta"), (2, "w"), (3, "q")):
            peak = np.max(np.abs(rbf.x[0, :, j]))
            dev[s] = float(max(np.max(np.abs(rbf.x[i, :, j] - rbf.x[0, :, j])) for i in (1, 2)) / peak)
        res["coincide"] = (dict(relative_deviation=dev), max(dev.values()) <= 0.1)
    # smaller input
    if div_any or bool(np.any(fixed.diverged)):
        res["smaller_input"] = (dict(note="a case diverged (with RBF: %s, without: %s)" % (
            [bool(d) for d in rbf.diverged], [bool(d) for d in fixed.diverged])), False)
    else:
        ratio = (rbf.metrics.u_max_abs / fixed.metrics.u_max_abs)  # (cases, 2)
        frac = np.mean(np.abs(rbf.u) <= np.abs(fixed.u), axis=1)  # (cases, 2)
        ok = bool(np.all(ratio < 1.0) and np.all(frac >= 0.95))
        res["smaller_input"] = (dict(max_abs_u_ratio_rbf_over_fixed={c: ratio[i].tolist() for i, (c, _) in enumerate(CASES)},
                                     fraction_of_instants_smaller={c: frac[i].tolist() for i, (c, _) in enumerate(CASES)}), ok)
    return [dict(claim=CLAIM_TEXT[k], key=k, preset=name, criterion=CRITERIA[k], measured=m, holds=bool(h))
            for k, (m, h) in res.items()]


def run_entries(name, controller, out, cx0s, dt):
    rows = []
    for i, (case, _) in enumerate(CASES):
        k = int(out.diverged_step[i])
        metrics = {f: np.asarray(getattr(out.metrics, f))[i] for f in out.metrics._fields}
        rows.append(dict(preset=name, controller=controller, case=case, cx0=float(cx0s[i]),
                         diverged=bool(out.diverged[i]), diverged_step=k,
                         diverged_at_s=(k + 1) * dt if k >= 0 else None, metrics=metrics))
    return rows


# ----------------------------------------------------------------------------------------- plots
def _plt():
    import matplotlib.pyplot as plt
    return plt


STYLE = {"nominal": dict(color="k", lw=1.4), "+10%": dict(color="tab:red", lw=1.0, ls="--"),
         "-10%": dict(color="tab:blue", lw=1.0, ls="-.")}


def _series(ax, out, i, y, n_y, case, label=True, tcol=None):
    n = min(_valid_len(out, i), n_y)
    t = out.t[i, :n]
    ax.plot(t, y[:n], label=f"c_x0 {case}" if label else None, **STYLE[case])
    if out.diverged[i]:
        ax.plot(t[-1], y[n - 1], "x", color=STYLE[case]["color"], ms=9, mew=2)
        ax.axvline(t[-1], color=STYLE[case]["color"], lw=0.6, ls=":")


def _finish(fig, ax, title, out):
    div = [c for i, (c, _) in enumerate(CASES) if out.diverged[i]]
    if div:
        title += "  [x: diverged: " + ", ".join(div) + "]"
    fig.suptitle(title, fontsize=10)
    for a in np.atleast_1d(ax).ravel():
        a.grid(alpha=0.3)
    np.atleast_1d(ax).ravel()[0].legend(fontsize=8, loc="best")


def make_figures(folder: Path, name, rbf, fixed):
    plt = _plt()
    folder.mkdir(parents=True, exist_ok=True)
    files = []

    def save(fig, fname):
        save_figure(fig, folder / fname)
        plt.close(fig)
        files.append(str(folder / fname))

    fig, ax = plt.subplots(layout="constrained", figsize=(7, 3.6))
    for i, (c, _) in enumerate(CASES):
        _series(ax, rbf, i, rbf.x[i, :, 0], rbf.x.shape[1], c)
    ax.plot(rbf.t[0], rbf.x_d[0, :, 0], color="tab:green", lw=1, ls=":", label="z_d")
    ax.set(xlabel="t (s)", ylabel="depth z (m)")
    ax.invert_yaxis()
    _finish(fig, ax, f"Fig. 4 ({name}): depth vs reference", rbf)
    save(fig, "fig04_depth.png")

    fig, ax = plt.subplots(2, 1, layout="constrained", figsize=(7, 5.4), sharex=True)
    for i, (c, _) in enumerate(CASES):
        err = rbf.x[i, :, 0] - rbf.x_d[i, :, 0]
        _series(ax[0], rbf, i, err, rbf.x.shape[1], c)
        _series(ax[1], rbf, i, np.maximum(np.abs(np.asarray(err)), 1e-9), rbf.x.shape[1], c)
    ax[0].set(ylabel="e_z = z - z_d (m)")
    ax[1].set(xlabel="t (s)", ylabel="|e_z| (m), log scale", yscale="log")
    _finish(fig, ax, f"Fig. 5 ({name}): depth error (below: |e_z| on a log scale, the mm-level convergence)", rbf)
    save(fig, "fig05_error.png")

    fig, ax = plt.subplots(3, 1, layout="constrained", figsize=(7, 6.5), sharex=True)
    for j, (lab, unit) in enumerate((("theta", "rad"), ("w", "m/s"), ("q", "rad/s"))):
        for i, (c, _) in enumerate(CASES):
            _series(ax[j], rbf, i, rbf.x[i, :, j + 1], rbf.x.shape[1], c)
        ax[j].set(ylabel=f"{lab} ({unit})")
    ax[-1].set(xlabel="t (s)")
    _finish(fig, ax, f"Fig. 6 ({name}): pitch, vertical speed, pitch rate", rbf)
    save(fig, "fig06_states.png")

    fig, ax = plt.subplots(layout="constrained", figsize=(7, 3.2))
    for i, (c, _) in enumerate(CASES):
        _series(ax, rbf, i, rbf.F_p[i], rbf.F_p.shape[1], c)
    ax.set(xlabel="t (s)", ylabel="F_p (N)")
    _finish(fig, ax, f"Fig. 7 ({name}): planing force (without the 10 % extra)", rbf)
    save(fig, "fig07_planing.png")

    fig, ax = plt.subplots(2, 1, layout="constrained", figsize=(7, 4.8), sharex=True)
    for j in range(2):
        for i, (c, _) in enumerate(CASES):
            _series(ax[j], rbf, i, rbf.trajectory.controller.s[i, :, j], rbf.trajectory.controller.s.shape[1], c)
        ax[j].set(ylabel=f"s{j + 1} (units of G e)")
    ax[-1].set(xlabel="t (s)")
    _finish(fig, ax, f"Fig. 8 ({name}): switching functions", rbf)
    save(fig, "fig08_switching.png")

    fig, ax = plt.subplots(layout="constrained", figsize=(7, 3.2))
    for i, (c, _) in enumerate(CASES):
        _series(ax, rbf, i, rbf.trajectory.controller.gamma_hat[i], rbf.trajectory.controller.gamma_hat.shape[1], c)
    ax.axhline(float(fixed.trajectory.controller.gamma_hat[0, 0]), color="tab:gray", lw=1, ls="--", label="fixed gamma (no RBF)")
    ax.set(xlabel="t (s)", ylabel="gamma_hat (units of dx/dt)")
    _finish(fig, ax, f"Fig. 9 ({name}): RBF compensation gamma_hat", rbf)
    save(fig, "fig09_gamma.png")

    fig, ax = plt.subplots(2, 2, layout="constrained", figsize=(10, 5.5), sharex=True, sharey="row")
    for col, (out, lab) in enumerate(((rbf, "with RBF (Fig. 10)"), (fixed, "without RBF (Fig. 11)"))):
        for j, nm in enumerate(("delta_f", "delta_c")):
            for i, (c, _) in enumerate(CASES):
                _series(ax[j, col], out, i, out.u[i, :, j], out.u.shape[1], c)
            ax[j, col].set(ylabel=f"{nm} (rad)" if col == 0 else None)
        ax[0, col].set_title(lab + ("  [x: diverged]" if np.any(out.diverged) else ""), fontsize=9)
        ax[1, col].set(xlabel="t (s)")
    for a in ax.ravel():
        a.grid(alpha=0.3)
    ax[0, 0].legend(fontsize=8)
    fig.suptitle(f"Figs. 10-11 ({name}): control inputs, same axes", fontsize=10)
    save(fig, "fig10_11_control.png")

    fig, ax = plt.subplots(1, 2, layout="constrained", figsize=(11, 4))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (c, _) in enumerate(CASES):
        n = min(_valid_len(rbf, i), rbf.trajectory.controller.M1_hat.shape[1])
        for r in range(4):
            for q in range(2):
                ax[0].plot(rbf.t[i, :n], rbf.trajectory.controller.M1_hat[i, :n, r, q], color=colours[(2 * r + q) % len(colours)],
                           ls=STYLE[c].get("ls", "-"), lw=0.9, label=f"M1[{r},{q}]" if i == 0 else None)
        for r in range(2):
            for q in range(2):
                ax[1].plot(rbf.t[i, :n], rbf.trajectory.controller.M2_hat[i, :n, r, q], color=colours[(2 * r + q) % len(colours)],
                           ls=STYLE[c].get("ls", "-"), lw=0.9, label=f"M2[{r},{q}]" if i == 0 else None)
    ax[0].set(xlabel="t (s)", ylabel="M1_hat entries", title="M1_hat (solid nominal, -- +10 %, -. -10 %)")
    ax[1].set(xlabel="t (s)", ylabel="M2_hat entries", title="M2_hat")
    from matplotlib.lines import Line2D
    styles = [Line2D([], [], color="k", lw=0.9, ls=STYLE[c].get("ls", "-"), label=f"c_x0 {c}") for c, _ in CASES]
    for a in ax:
        a.grid(alpha=0.3)
        first = a.legend(fontsize=7, ncol=2, title="entry (colour)", title_fontsize=7, loc="upper left")
        a.add_artist(first)
        a.legend(handles=styles, fontsize=7, title="case (line style)", title_fontsize=7, loc="lower left")
    div = [c for i, (c, _) in enumerate(CASES) if rbf.diverged[i]]
    fig.suptitle(f"Fig. 12 ({name}): adaptive estimates" + (f"  [diverged: {', '.join(div)}]" if div else ""),
                 fontsize=10)
    save(fig, "fig12_estimates.png")

    if np.any(rbf.diverged):
        kmax = int(np.max(rbf.diverged_step)) + 2
        n = min(rbf.x.shape[1], int(kmax * 1.5) + 5)
        fig, ax = plt.subplots(2, 3, layout="constrained", figsize=(11, 5), sharex=True)
        panels = [(rbf.x[..., 0], "z (m)"), (rbf.x[..., 1], "theta (rad)"), (rbf.x[..., 2], "w (m/s)"),
                  (rbf.x[..., 3], "q (rad/s)"), (rbf.F_p, "F_p (N)"), (rbf.u[..., 0], "delta_f (rad)")]
        for a, (y, lab) in zip(ax.ravel(), panels):
            for i, (c, _) in enumerate(CASES):
                _series(a, rbf, i, y[i], min(n, y.shape[1]), c)
            a.set(ylabel=lab)
            a.set_xlim(0, rbf.t[0, n - 1])
        for a in ax[-1]:
            a.set(xlabel="t (s)")
        _finish(fig, ax, f"{name}: the first {rbf.t[0, n - 1]:.3f} s, up to the divergence", rbf)
        save(fig, "divergence_zoom.png")
    return files


def _check_admissible_gains(path: Path, ap) -> None:
    """--admissible-gains, before any work: it exists, loads, and holds RBF sliding-mode gains (the part
    under admissible actuators flies them against their fixed-gain baseline)."""
    from scvjax.control.smc import SMCConfig
    from scvjax.control.gains_io import load_gains
    if not path.exists():
        ap.error(f"--admissible-gains: {path} does not exist (run python -m tuning, or pass --no-admissible)")
    try:
        pre = load_gains(path)
    except ValueError as e:
        ap.error(f"--admissible-gains: {e}")
    if not isinstance(pre.config, SMCConfig) or not pre.config.use_rbf:
        what = (f"of the {pre.config.family!r} family" if not isinstance(pre.config, SMCConfig)
                else "of the fixed-gain sliding-mode controller (use_rbf false)")
        ap.error(f"--admissible-gains: {path} holds gains {what} ({pre.name!r}); the part under admissible "
                 "actuators compares the RBF sliding-mode controller with its fixed-gain baseline, so it needs RBF "
                 "sliding-mode gains (e.g. from python -m tuning), or pass --no-admissible")


def _parse(argv):
    """The command line, checked before any work (``ap.error`` on a bad value), and the presets to run."""
    ap = argparse.ArgumentParser(
        prog="python -m experiments.reproduce_paper", description=__doc__.split("\n\n")[0],
        parents=[out_flag("results/paper", help="output folder (default results/paper)"),
                 horizon_flag(10.0, help="simulated time in s (default 10, the paper's)"),
                 gains_flag(help="gains file(s) to run as extra presets", append=True)])
    ap.add_argument("--dt", type=float, default=scvjax.SimConfig().dt, help="control period in s (default 0.001)")
    ap.add_argument("--preset", nargs="+", default=None, help=f"presets to run (default: paper recommended); "
                                                              f"choices: {', '.join(PRESETS)}")
    ap.add_argument("--docs-dir", type=Path, default=None, help="also write small key figures and the claims "
                                                                 "table here (used for the README)")
    ap.add_argument("--admissible-gains", type=Path, default=None,
                    help=f"tuned gains for the part 'under admissible actuators' (default {ADMISSIBLE_GAINS}, or "
                         f"{ADMISSIBLE_GAINS_IN_CLONE} in the working folder when installed without -e; "
                         "produced by python -m tuning --out docs/figures/admissible)")
    ap.add_argument("--no-admissible", action="store_true", help="skip the part under admissible actuators")
    args = ap.parse_args(argv)
    if args.admissible_gains is None:
        args.admissible_gains = next((p for p in (ADMISSIBLE_GAINS, ADMISSIBLE_GAINS_IN_CLONE) if p.exists()),
                                     ADMISSIBLE_GAINS)
    if not args.no_admissible:
        _check_admissible_gains(args.admissible_gains, ap)
    check_out_dir(args.out, ap)
    if not (math.isfinite(args.horizon) and args.horizon >= 2.5):
        ap.error(f"--horizon: must be a finite number >= 2.5 s (the claims use the last 2 s), got {args.horizon}")
    if not (math.isfinite(args.dt) and 0 < args.dt <= 0.01):
        ap.error(f"--dt: must lie in (0, 0.01] s, got {args.dt}")
    names = args.preset if args.preset is not None else ["paper", "recommended"]
    for n in names:
        if n not in PRESETS:
            ap.error(f"--preset: unknown preset {n!r}; choices: {', '.join(PRESETS)}")
        if n.endswith("_no_rbf"):
            ap.error(f"--preset: {n!r} is a baseline; name its base preset, the baseline is run with it")
    presets = [scvjax.get_preset(n) for n in names]
    from scvjax.control.gains_io import load_gains
    for g in args.gains:
        try:
            presets.append(load_gains(g))
        except ValueError as e:
            ap.error(f"--gains: {e}")
    return args, presets


class Studies(NamedTuple):
    """What ``run_studies`` computed and wrote (``summary.json``'s entries; figure paths as str)."""

    runs: list          # run_entries' rows, every preset with and without its RBF network
    claims: list        # claims_for's entries, every preset
    paragraphs: dict    # {preset: paper_report.explain's paragraph}
    figures: dict       # {preset: [the PNG files in --out]}
    docs: list          # the small copies written in --docs-dir, relative to it
    adm_claims: list    # the part under admissible actuators (experiments/admissible_claims.py); [] if skipped
    adm_runs: list


def run_studies(args, presets, sim) -> Studies:
    """Every preset with its RBF network and its fixed-gain baseline (runs, claims, paragraph, figures and their
    small copies in --docs-dir), then the part under admissible actuators (unless --no-admissible)."""
    x0 = jnp.asarray(scvjax.PAPER_X0)
    dist = scvjax.planing_disturbance(DISTURBANCE_FRACTION)
    runs, claims, paragraphs, figures = [], [], {}, {}
    docs = []  # the files written in --docs-dir
    total = 2 * len(presets)
    done = 0
    for pre in presets:
        outs = {}
        for controller, p in (("rbf", pre), ("fixed", without_rbf(pre))):
            t0 = time.perf_counter()
            out, cx0s = run_preset(p, sim, x0, dist)
            outs[controller] = out
            done += 1
            print(f"[{done}/{total}] {pre.name} ({'RBF' if controller == 'rbf' else 'fixed gamma'}): 3 cases x "
                  f"{sim.n_steps} steps in {time.perf_counter() - t0:.1f} s; diverged: "
                  f"{[bool(d) for d in out.diverged]}", flush=True)
            runs += run_entries(pre.name, controller, out, cx0s, args.dt)
        claims += claims_for(pre.name, outs["rbf"], outs["fixed"])
        paragraphs[pre.name] = report.explain(pre.name, outs["rbf"], outs["fixed"], args.dt, sim)
        t0 = time.perf_counter()
        figures[pre.name] = make_figures(args.out / pre.name, pre.name, outs["rbf"], outs["fixed"])
        print(f"      figures for {pre.name} in {time.perf_counter() - t0:.1f} s -> {args.out / pre.name}", flush=True)
        if args.docs_dir is not None:
            args.docs_dir.mkdir(parents=True, exist_ok=True)
            for f in ("fig04_depth.png", "fig10_11_control.png", "divergence_zoom.png"):
                src = args.out / pre.name / f
                if src.exists():
                    _small_copy(src, args.docs_dir / f"{pre.name}_{f}")
                    docs.append(f"{pre.name}_{f}")

    adm_claims, adm_runs = [], []
    if not args.no_admissible:
        from experiments import admissible_claims as adm
        t0 = time.perf_counter()
        adm_claims, adm_runs, adm_sc = adm.run(args.admissible_gains, args.out / "admissible", dt=args.dt)
        print(f"      under admissible actuators ({args.admissible_gains}): 2 x 3 cases in "
              f"{time.perf_counter() - t0:.1f} s -> {args.out / 'admissible'}", flush=True)
        if args.docs_dir is not None:
            _small_copy(args.out / "admissible" / "admissible_fig.png", args.docs_dir / "admissible_fig.png")
            docs.append("admissible_fig.png")
    return Studies(runs, claims, paragraphs, figures, docs, adm_claims, adm_runs)


def write_results(args, argv, presets, st: Studies, wall):
    """summary.json and summary.md in --out, the claims tables in --docs-dir; returns (the files this run owns
    in --out, those in --docs-dir) for their manifests."""
    settings = dict(horizon_s=args.horizon, dt_s=args.dt, x0=list(scvjax.PAPER_X0), reference="z_d = 2 sin t + 20",
                    disturbance=f"{DISTURBANCE_FRACTION:g} F_p through D_p",
                    cases={c: m for c, m in CASES}, track_tol_m=TRACK_TOL, presets=[p.name for p in presets],
                    criteria=CRITERIA)
    write_json(args.out / "summary.json", dict(settings=settings, runs=st.runs, claims=st.claims, wall_s=wall,
                                              figures=st.figures, admissible=dict(claims=st.adm_claims,
                                                                                  runs=st.adm_runs,
                                                                                  gains=str(args.admissible_gains))
                                              if st.adm_claims else None))
    write_atomic(args.out / "summary.md", report.summary_markdown(
        command=command_line("experiments.reproduce_paper", argv), wall=wall, horizon=args.horizon, dt=args.dt,
        criteria={CLAIM_TEXT[k]: v for k, v in CRITERIA.items()}, claims=st.claims, runs=st.runs,
        presets=[p.name for p in presets], paragraphs=st.paragraphs, out=args.out, adm_claims=st.adm_claims,
        admissible_gains=args.admissible_gains))
    owned = ["summary.json", "summary.md"] + [str(Path(f).relative_to(args.out)) for fs in st.figures.values()
                                              for f in fs]
    if st.adm_claims:
        owned.append("admissible/admissible_fig.png")
    docs = list(st.docs)
    if args.docs_dir is not None:
        for name, text in report.docs_tables(st.claims, st.adm_claims).items():
            write_atomic(args.docs_dir / name, text)
            docs.append(name)
        if args.docs_dir.resolve() == args.out.resolve():  # one folder: one manifest of both
            owned, docs = owned + docs, []
    return owned, docs


def main(argv=None):
    args, presets = _parse(argv)
    # here, after the presets and gains are built (in float32, JAX's default: as every committed result of this
    # command), not before: float64 from the start would change the gains' values and so the numbers
    setup(precision="float64")
    t_start = time.perf_counter()
    sim = scvjax.SimConfig(dt=args.dt, horizon=args.horizon,
                           metric_config=scvjax.MetricConfig(reach_tol=TRACK_TOL, settle_time=2.0))
    st = run_studies(args, presets, sim)
    wall = time.perf_counter() - t_start
    owned, docs = write_results(args, argv, presets, st, wall)
    # what this run wrote: folders of presets not run this time (an earlier --preset) are not this run's
    finish(args.out, argv, owned)
    if docs:  # the small figures and the claims tables in --docs-dir: a record of their own (docs/figures)
        finish(args.docs_dir, argv, docs)
    print(f"wrote {args.out / 'summary.json'}, {args.out / 'summary.md'} and the figures in {wall:.1f} s")
    print(report.claims_table(st.claims))
    if st.adm_claims:
        print(report.claims_table(st.adm_claims))
    return 0


def _small_copy(src: Path, dst: Path):
    plt = _plt()
    img = plt.imread(src)
    h, w = img.shape[:2]
    fig = plt.figure(figsize=(w / 110 * 0.6, h / 110 * 0.6), dpi=110)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.imshow(img)
    ax.axis("off")
    save_figure(fig, dst, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())

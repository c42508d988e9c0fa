"""The paper's claims measured again under admissible actuators (part of the main job).

The `admissible` scenario (``scvjax.study.scenario``): a 20 m quintic dive over T = 3 s, flown at
zero angle of attack from level trim, through servos |delta| <= 0.35 rad, 10 rad/s, 20 ms
lag; c_x0 nominal / +10 % / -10 % with an extra 10 % of F_p through D_p, as in the paper's
study. The controller is the tuned admissible gains (``docs/figures/admissible/gains.json``,
from ``python -m tuning``), run with its RBF network and as its fixed-gain baseline (the same
gains, ``use_rbf=False``). Exact laws (switching law of the gains, exact clip).

The paper's claims are adapted to this manoeuvre; the criteria (``CRITERIA``) are fixed here,
before any run:
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np

import scvjax
from scvjax.control.presets import without_rbf
from scvjax.study.scenario import get_scenario

CASES = (("nominal", 1.0), ("+10%", 1.1), ("-10%", 0.9))
DISTURBANCE_FRACTION = 0.1
CRITERIA = {
    "dive": "first time z >= 19 m is <= T + 0.5 s (the dive lasts T = 3 s) in every case",
    "track": "|e_z| stays below 0.1 m from some time <= T + 0.5 s on, in every case",
    "converge": "RMS of e_z after the dive (t >= T) <= 0.01 m in every case",
    "coincide": "max over t and over theta, w, q of |x(+-10 %) - x(nominal)| <= 10 % of that state's "
                "peak |x(nominal)|",
    "smaller_input": "with RBF, max |u_i - u_trim,i| is smaller than without for both inputs, and "
                     "|u_i - u_trim,i| is smaller at >= 95 % of the instants, in every case",
    "admissible": "|delta| <= 0.35 rad, |d delta/dt| <= 10 rad/s (by construction of the servo), no planing, "
                  "inside the small-angle range, in every case",
}
CLAIM_TEXT = {
    "dive": "dives to 20 m in about the manoeuvre time (Figs. 4-5)",
    "track": "tracks the reference for nominal and +-10 % (Fig. 4)",
    "converge": "the tracking error converges to zero (Fig. 5)",
    "coincide": "theta, w, q nearly coincide across +-10 % (Figs. 6-7)",
    "smaller_input": "the control input with the RBF network is smaller than without it (Figs. 10-11)",
    "admissible": "(not a paper claim) the flight is admissible",
}
__doc__ += "\n".join(f"  {k}: {v}" for k, v in CRITERIA.items()) + "\n"


def run_cases(preset, sc):
    """The three cases in one batched rollout (recorded), on the scenario ``sc``."""
    cx0_rel = [m - 1.0 for _, m in CASES]
    s = sc.grid(cx0_rel, [DISTURBANCE_FRACTION])  # the three plants, each started at its own trim
    out = scvjax.rollout_batch(s.plant, preset.params, s.x0, reference=sc.reference(), disturbance=s.disturbance,
                               actuator=s.actuator, config=preset.config, sim=sc.sim().with_metrics(reach_tol=0.1))
    return jax.tree_util.tree_map(np.asarray, out), np.asarray(s.actuator.u0)


def claims(rbf, fixed, u0, sc):
    T_end = sc.t_start + sc.duration
    names = [c for c, _ in CASES]
    res = {}
    div_any = bool(np.any(rbf.diverged))
    t_dive = []
    for i in range(3):
        hit = np.nonzero(rbf.x[i, :, 0] >= 19.0)[0]
        t_dive.append(float(rbf.t[i, hit[0]]) if (len(hit) and not rbf.diverged[i]) else None)
    res["dive"] = (dict(t_reach_19m_s=dict(zip(names, t_dive))),
                   all(t is not None and t <= T_end + 0.5 for t in t_dive))
    reach = [float(r) if bool(ok) else None for r, ok in zip(rbf.metrics.reach_time, rbf.metrics.reached)]
    res["track"] = (dict(reach_time_s=dict(zip(names, reach))), all(r is not None and r <= T_end + 0.5 for r in reach))
    rms = [None if not np.isfinite(r) else float(r) for r in rbf.metrics.rms_z_settled]
    res["converge"] = (dict(rms_e_z_after_dive_m=dict(zip(names, rms))), all(r is not None and r <= 0.01 for r in rms))
    if div_any:
        res["coincide"] = (dict(note="a case diverged"), False)
    else:
        dev = {}
        for j, s in ((1, "theta"), (2, "w"), (3, "q")):
            peak = np.max(np.abs(rbf.x[0, :, j]))
            dev[s] = float(max(np.max(np.abs(rbf.x[i, :, j] - rbf.x[0, :, j])) for i in (1, 2)) / max(peak, 1e-300))
        res["coincide"] = (dict(relative_deviation=dev), max(dev.values()) <= 0.1)
    if div_any or bool(np.any(fixed.diverged)):
        res["smaller_input"] = (dict(note=f"a case diverged (RBF {rbf.diverged.tolist()}, fixed "
                                          f"{fixed.diverged.tolist()})"), False)
    else:
        dr = np.abs(rbf.u - u0[:, None, :])
        df = np.abs(fixed.u - u0[:, None, :])
        ratio = dr.max(axis=1) / np.maximum(df.max(axis=1), 1e-300)
        frac = np.mean(dr <= df, axis=1)
        res["smaller_input"] = (dict(max_abs_du_ratio_rbf_over_fixed=dict(zip(names, ratio.tolist())),
                                     fraction_of_instants_smaller=dict(zip(names, frac.tolist()))),
                                bool(np.all(ratio < 1.0) and np.all(frac >= 0.95)))
    m = rbf.metrics
    adm = dict(max_abs_u=np.max(m.u_max_abs, axis=0).tolist(), max_abs_rate=np.max(m.rate_max_abs, axis=0).tolist(),
               planing_time=m.planing_time.tolist(), theta_max_abs=m.theta_max_abs.tolist(),
               in_validity=m.in_validity.tolist())
    ok = (not div_any and max(adm["max_abs_u"]) <= sc.u_max[0] + 1e-12 and max(adm["max_abs_rate"]) <= sc.rate_max[0]
          + 1e-9 and max(adm["planing_time"]) == 0 and all(adm["in_validity"]))
    res["admissible"] = (adm, ok)
    return [dict(claim=CLAIM_TEXT[k], key=k, preset="admissible (tuned)", criterion=CRITERIA[k], measured=mm,
                 holds=bool(h)) for k, (mm, h) in res.items()]


def figure(rbf, fixed, sc, path):
    import matplotlib.pyplot as plt
    from experiments._common import save_figure
    fig, ax = plt.subplots(2, 2, figsize=(11, 6.5), layout="constrained", sharex=True)
    cols = ("tab:blue", "tab:orange", "tab:green")
    for i, (c, _) in enumerate(CASES):
        ax[0, 0].plot(rbf.t[i], rbf.x[i, :, 0], color=cols[i], label=f"{c}")
        ez = np.abs(rbf.x[i, :, 0] - rbf.x_d[i, :, 0])
        ax[0, 1].semilogy(rbf.t[i], np.maximum(ez, 1e-7), color=cols[i], label=f"RBF {c}")
        ax[0, 1].semilogy(fixed.t[i], np.maximum(np.abs(fixed.x[i, :, 0] - fixed.x_d[i, :, 0]), 1e-7), color=cols[i],
                          ls=":", label=f"fixed gain {c}")
        ax[1, 0].plot(rbf.t[i, :-1], rbf.u[i, :, 0], color=cols[i], label=f"RBF {c}")
        ax[1, 0].plot(fixed.t[i, :-1], fixed.u[i, :, 0], color=cols[i], ls=":", label=f"fixed {c}")
        ax[1, 1].plot(rbf.t[i, :-1], rbf.u[i, :, 1], color=cols[i], label=f"RBF {c}")
        ax[1, 1].plot(fixed.t[i, :-1], fixed.u[i, :, 1], color=cols[i], ls=":", label=f"fixed {c}")
    ax[0, 0].plot(rbf.t[0], rbf.x_d[0, :, 0], "k--", lw=1, label="z_d")
    ax[0, 0].invert_yaxis()
    ax[0, 0].set(ylabel="depth z (m)", title="depth (RBF controller)")
    ax[0, 1].axhline(sc.tol, color="k", lw=0.8, ls="--", label="1 cm")
    ax[0, 1].set(ylabel="|e_z| (m), log scale", title="depth error: solid RBF, dotted fixed gain")
    for a, j, name in ((ax[1, 0], 0, "fin delta_f"), (ax[1, 1], 1, "cavitator delta_c")):
        a.axhline(sc.u_max[j], color="r", lw=0.8, ls="--")
        a.axhline(-sc.u_max[j], color="r", lw=0.8, ls="--", label="limit")
        a.set(xlabel="t (s)", ylabel=f"{name} (rad)", title=f"{name}: solid RBF, dotted fixed gain")
    for a in ax.ravel():
        a.grid(alpha=0.3)
        a.legend(fontsize=6, ncol=2)
    fig.suptitle("admissible scenario: 20 m dive over 3 s, servos 0.35 rad / 10 rad/s / 20 ms, c_x0 +-10 %, "
                 "10 % extra F_p", fontsize=10)
    save_figure(fig, path)
    plt.close(fig)


def run(gains_path: Path, out_dir: Path, *, dt: float | None = None):
    """Claims under admissible actuators; writes out_dir/{admissible_fig.png}. Returns (claims, runs)."""
    from scvjax.control.gains_io import load_gains
    sc = get_scenario("admissible")
    if dt is not None:
        sc = dataclasses.replace(sc, dt=dt)
    pre = load_gains(gains_path)
    rbf, u0 = run_cases(pre, sc)
    fixed, _ = run_cases(without_rbf(pre), sc)
    cl = claims(rbf, fixed, u0, sc)
    out_dir.mkdir(parents=True, exist_ok=True)
    figure(rbf, fixed, sc, out_dir / "admissible_fig.png")
    runs = []
    for name, out in (("rbf", rbf), ("fixed", fixed)):
        for i, (c, _) in enumerate(CASES):
            runs.append(dict(controller=name, case=c, diverged=bool(out.diverged[i]),
                             rms_z_after_dive=None if not np.isfinite(out.metrics.rms_z_settled[i])
                             else float(out.metrics.rms_z_settled[i]),
                             max_abs_u=out.metrics.u_max_abs[i].tolist(), max_abs_rate=out.metrics.rate_max_abs[i].tolist()))
    return cl, runs, sc

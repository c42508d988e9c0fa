"""The Markdown of ``python -m experiments.reproduce_paper``: its summary.md and claims tables.

Functions of the computed results (the runs, the claims, the runs' paragraphs) that return
Markdown; the prose that explains them lives here too (``MECHANISM``, the fair-tuning pointer).
They compute nothing from the trajectories but ``explain``'s paragraph; ``reproduce_paper``
runs the studies and writes the files.
"""
from __future__ import annotations

import numpy as np

from experiments.paper_study import CASES, DISTURBANCE_FRACTION

# Why each preset behaves as it does (checked by the studies named), printed under its paragraph.
MECHANISM = {
    "paper": (
        "Mechanism (checked against points 4-6 of the notes and by `python -m experiments.ablation`): the "
        "reference model (15) as simulated omits C_g + D_p F_p (point 3), so the large planing force at "
        "the start (x(0) has w = 2 m/s, above the 1.64 m/s immersion threshold, F_p = -920 N) is left "
        "to gamma; the RBF input is the raw state, far from the centres -4..4 once z or w grow (point 6), "
        "so gamma_hat decays to ~0 within 30 ms; the integral term of eq. (19) cancels the damping of "
        "e_z (point 4); and eq. (35) with the chosen Gamma = 0.01 I moves M1_hat fast while |s1| ~ 110. "
        "The planing force in this model depends on the nose vertical speed w and feeds it back with "
        "a positive gain (d3 F_p has the sign of w, linearised eigenvalues ~ +100 1/s, point 9): w and q "
        "run away and the pitch leaves +-pi/2 within ~55 ms in every case. The divergence time does not "
        "depend on dt (docs/model.md, dt study)."),
    "recommended": (
        "What changed: the deviations listed in docs/model.md (no integral term, feedforward of the "
        "nominal gravity and planing terms, 'sat' boundary layer, RBF input scaled into the centres' "
        "range, Gamma = 1e-6 I, xi = 0.1). The ablation runs (`python -m experiments.ablation`) show "
        "each one is needed in this scenario."),
}

FAIR_TUNING = (
    "Whether the RBF network beats simpler controllers when every controller is tuned with the same budget, "
    "objective, actuators and samples (the fixed-gain sliding-mode controller, an LQR with integral action, "
    "a cascade PID) is answered in docs/results.md, section \"Does the RBF network earn its place?\" "
    "(`python -m experiments.compare_controllers`, `python -m experiments.pareto`).")


def explain(name, rbf, fixed, dt, sim):
    """A paragraph of what happened, computed from the runs (one bullet per controller, one clause per case)."""
    lines = []
    for lab, out in (("with the RBF network", rbf), ("with the fixed gamma", fixed)):
        parts = []
        for i, (c, _) in enumerate(CASES):
            if out.diverged[i]:
                k = int(out.diverged_step[i])
                x = out.x[i, k]
                parts.append(f"{c}: diverged at t = {(k + 1) * dt:.3f} s (last valid state z={x[0]:.2f} m, "
                             f"theta={x[1]:.2f} rad, w={x[2]:.1f} m/s, q={x[3]:.1f} rad/s; |F_p| up to "
                             f"{np.max(np.abs(out.F_p[i, :k + 1])):.0f} N; |delta_f| up to "
                             f"{np.max(np.abs(out.u[i, :k + 1, 0])):.1f} rad)")
            else:
                m = out.metrics
                parts.append(f"{c}: no divergence, reach time {float(m.reach_time[i]):.2f} s "
                             f"({'reached' if m.reached[i] else 'never within tolerance'}), RMS e_z after "
                             f"{sim.metric_config.settle_time:g} s = {float(m.rms_z_settled[i]):.4f} m, max |delta_f| = "
                             f"{float(m.u_max_abs[i, 0]):.2f} rad")
        lines.append(f"- {lab}: " + "; ".join(parts) + ".")
    return "\n".join(lines)


def fmt(v):
    """A measured value in a table cell: 4 significant digits, dicts as 'key: value, ...', None as '-'."""
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k}: {fmt(x)}" for k, x in v.items())
    if isinstance(v, list):
        return "[" + ", ".join(fmt(x) for x in v) + "]"
    return str(v)


def claims_table(claims):
    """The claims as a Markdown table (preset, claim, measured, holds); no trailing newline."""
    rows = ["| preset | claim | measured | holds |", "|---|---|---|---|"]
    for c in claims:
        rows.append(f"| {c['preset']} | {c['claim']} | {fmt(c['measured'])} | {'yes' if c['holds'] else '**no**'} |")
    return "\n".join(rows)


def runs_table(runs):
    """One row per run (preset, controller, case) with its divergence time and key metrics; no trailing newline."""
    rows = ["| preset | controller | case | diverged (s) | reach (s) | RMS e_z settled (m) | IAE z (m s) | "
            "max abs delta_f, delta_c (rad) | TV u (rad) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        m = r["metrics"]
        rows.append(f"| {r['preset']} | {r['controller']} | {r['case']} | {fmt(r['diverged_at_s'])} | "
                    f"{fmt(float(m['reach_time'])) if bool(m['reached']) else 'not reached'} | "
                    f"{fmt(float(m['rms_z_settled']))} | {fmt(float(m['iae_z']))} | "
                    f"{fmt([float(x) for x in m['u_max_abs']])} | {fmt([float(x) for x in m['u_tv']])} |")
    return "\n".join(rows)


def summary_markdown(*, command, wall, horizon, dt, criteria, claims, runs, presets, paragraphs, out,
                     adm_claims=(), admissible_gains=None):
    """summary.md: the command and settings, the claims with their criteria, the runs, the part under
    admissible actuators (when ``adm_claims``), the pointer to fair tuning, and one section per preset.

    Arguments:
      command: the command line as run; wall: its wall time, s; horizon, dt: s.
      criteria: {claim text: criterion} of the paper's claims, in their order.
      claims, runs: ``reproduce_paper``'s claim and run entries; presets: the presets' names, in order;
      paragraphs: {preset: ``explain``'s paragraph}; out: the output folder (the figures' paths).
      adm_claims: the admissible claims (experiments/admissible_claims.py); admissible_gains: their gains file.

    Returns:
      The file's text, ending in a newline.
    """
    md = ["# Reproduction of the paper's simulation study\n",
          f"Command: `{command}`"
          f" (wall time {wall:.0f} s). Horizon {horizon:g} s, dt {dt * 1e3:g} ms, x(0) = [0, 0, 2, 0], "
          f"z_d = 2 sin t + 20, c_x0 nominal / +10 % / -10 %, extra {DISTURBANCE_FRACTION:.0%} of F_p through D_p.\n",
          "## Claims\n", claims_table(claims), "", "Criteria:", ""]
    md += [f"- {claim}: {criterion}" for claim, criterion in criteria.items()]
    md += ["", "## Runs\n", runs_table(runs), ""]
    if adm_claims:
        md += ["## Under admissible actuators\n",
               f"The `admissible` scenario (20 m dive over 3 s at zero angle of attack from level trim, servos "
               f"0.35 rad / 10 rad/s / 20 ms lag, c_x0 nominal / +10 % / -10 %, extra 10 % of F_p) with the tuned "
               f"gains `{admissible_gains}` and their fixed-gain baseline (experiments/admissible_claims.py).\n",
               claims_table(adm_claims), "", "Criteria:", ""]
        md += [f"- {c['claim']}: {c['criterion']}" for c in adm_claims]
        md += ["", f"Figure: `{out / 'admissible' / 'admissible_fig.png'}`", ""]
    md += ["## The claims about the RBF network under fair tuning\n", FAIR_TUNING, ""]
    for name in presets:
        md += [f"## {name}\n", paragraphs[name], ""]
        if name in MECHANISM:
            md += [MECHANISM[name], ""]
        md += [f"Figures: `{out / name}/`", ""]
    return "\n".join(md) + "\n"


def docs_tables(claims, adm_claims=()):
    """The claims tables of --docs-dir: {file name: text}, claims.md and (with ``adm_claims``) claims_admissible.md."""
    files = {"claims.md": claims_table(claims) + "\n"}
    if adm_claims:
        files["claims_admissible.md"] = claims_table(adm_claims) + "\n"
    return files

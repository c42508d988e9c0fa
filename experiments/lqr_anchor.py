"""Untuned LQR "anchor" flying a dive under physical actuator limits: an independent NumPy +
SciPy re-simulation, vectorised over a batch of uncertainty samples.

    python -m experiments.lqr_anchor [--samples 64] [--seed 0] [--duration 3.0] [--out results/lqr_anchor]
        [--overwrite]

It is the reference point a tuned sliding-mode controller is reported against on the same
held-out samples (c_x0 and the planing-force disturbance of each sample). Only the public
functions of ``scvjax.model.plant`` are used (``PlantParams``, ``plant_matrices``, ``planing_force``,
``cavity_geometry``); their values are converted to NumPy float64 and the loop runs in NumPy.

The model of the anchor (manoeuvre, trim, servo, LQR design, the rate-to-position conversion and
why the increment command diverges with a 20 ms lag, the disturbance and divergence) is in
docs/model.md, "The LQR anchor".

Writes DIR/lqr_anchor.json (settings, gain K, samples, per-sample results, summary) and
DIR/manifest.json (the command and the files).
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from typing import NamedTuple

import jax
import numpy as np
import scipy.linalg

from experiments._cli import finish, horizon_flag, out_flag, overwrite_flag, seed_flag, setup
from experiments._common import check_out_dir, refuse_overwrite, write_json
from scvjax.model.plant import PlantParams, cavity_geometry, plant_matrices, planing_force

Q_DIAG = (1.0, 100.0, 1.0, 1.0, 1.0, 1.0, 0.25)  # [z, theta, w, q, delta_f, delta_c, int e_z]
R_DIAG = (1.0, 1.0)
BOUNDS = (1e3, np.pi / 2, 1e3, 1e3)  # |z| m, |theta| rad, |w| m/s, |q| rad/s
CX0_NOMINAL = 0.82


def _x64():
    """Context in which JAX computes in float64 (without touching the global setting)."""
    enable = getattr(jax, "enable_x64", None)
    if enable is None:  # older JAX
        from jax.experimental import enable_x64 as enable
    try:
        return enable(True)
    except TypeError:
        return enable()


# --------------------------------------------------------------------------- manoeuvre


@dataclasses.dataclass(frozen=True)
class Dive:
    """Quintic-smoothstep dive of ``height`` m (positive down) in ``duration`` s from ``t_start``."""

    height: float = 20.0
    duration: float = 3.0
    t_start: float = 0.0

    def z_derivatives(self, t):
        """(z_d, z_d', z_d'', z_d''', z_d'''') at times t (each shaped like t)."""
        t = np.asarray(t, float)
        T = float(self.duration)
        r_raw = (t - self.t_start) / T
        inside = (r_raw > 0.0) & (r_raw < 1.0)
        r = np.clip(r_raw, 0.0, 1.0)
        h = float(self.height)
        z = h * r**3 * (10.0 - 15.0 * r + 6.0 * r**2)
        z1 = h / T * 30.0 * r**2 * (1.0 - r) ** 2
        z2 = h / T**2 * 60.0 * r * (1.0 - r) * (1.0 - 2.0 * r)
        z3 = np.where(inside, h / T**3 * (60.0 - 360.0 * r + 360.0 * r**2), 0.0)
        z4 = np.where(inside, h / T**4 * (-360.0 + 720.0 * r), 0.0)
        return z, z1, z2, z3, z4


def dive(height: float = 20.0, duration: float = 3.0, t_start: float = 0.0) -> Dive:
    return Dive(float(height), float(duration), float(t_start))


def _nominal_matrices():
    with _x64():
        m = plant_matrices(PlantParams())
        return tuple(np.asarray(a, np.float64) for a in m)


def reference(t, man: Dive, V: float = PlantParams().V):
    """x_d (N, 4), dq_d/dt (N,), d2q_d/dt2 (N,) of the dive at zero angle of attack."""
    z, z1, z2, z3, z4 = man.z_derivatives(np.atleast_1d(np.asarray(t, float)))
    x_d = np.stack([z, -z1 / V, np.zeros_like(z), -z2 / V], axis=-1)
    return x_d, -z3 / V, -z4 / V


def feedforward(t, man: Dive):
    """Nominal feedforward u_ff (N, 2) and its rate v_ff = du_ff/dt (N, 2) (analytic)."""
    A, B, Cg, _ = _nominal_matrices()
    V = PlantParams().V
    x_d, dq, d2q = reference(t, man, V)
    Binv = np.linalg.inv(B[2:4])
    rhs = np.stack([np.zeros_like(dq), dq], axis=-1) - x_d @ A[2:4].T - Cg[2:4]
    u_ff = rhs @ Binv.T
    # d/dt of rhs: w_d = 0 for all t, so only the q_d column of A[2:4] contributes.
    drhs = np.stack([np.zeros_like(dq), d2q], axis=-1) - dq[:, None] * A[2:4, 3]
    v_ff = drhs @ Binv.T
    return u_ff, v_ff


# --------------------------------------------------------------------------- actuator


def actuator_position(delta0, c, h, R, tau):
    """Exact position after h s of d delta/dt = sat_R((c - delta)/tau) from delta0, c held.

    Broadcasts over all arguments; tau = 0 is the pure ramp at rate R up to c.
    """
    delta0, c, h, R, tau = (np.asarray(a, float) for a in (delta0, c, h, R, tau))
    d0 = c - delta0
    a = np.abs(d0)
    s = np.sign(d0)
    tau_s = np.where(tau > 0, tau, 1.0)  # tau = 0: every exp term below is multiplied by 0
    lag = c - d0 * np.where(tau > 0, np.exp(-h / tau_s), 0.0)
    t1 = (a - R * tau) / R
    ramp = delta0 + s * R * h
    tail = c - s * R * tau * np.exp(-np.maximum(h - t1, 0.0) / tau_s)
    return np.where(a <= R * tau, lag, np.where(h <= t1, ramp, tail))


def actuator_peak_rate(delta0, c, R, tau):
    """Largest |d delta/dt| within an interval (at its start): min(|c - delta0|/tau, R)."""
    a = np.abs(np.asarray(c, float) - delta0)
    tau = np.asarray(tau, float)
    return np.where(a > R * tau, R, a / np.where(tau > 0, tau, 1.0))


# --------------------------------------------------------------------------- LQR


def lqr_design():
    """(K (2, 7), Aa (7, 7), Ba (7, 2), P (7, 7)) of the augmented nominal plant."""
    A, B, _, _ = _nominal_matrices()
    Aa = np.zeros((7, 7))
    Aa[0:4, 0:4] = A
    Aa[0:4, 4:6] = B
    Aa[6, 0] = 1.0
    Ba = np.zeros((7, 2))
    Ba[4:6, :] = np.eye(2)
    Q = np.diag(Q_DIAG)
    Rm = np.diag(R_DIAG)
    P = scipy.linalg.solve_continuous_are(Aa, Ba, Q, Rm)
    K = np.linalg.solve(Rm, Ba.T @ P)
    return K, Aa, Ba, P


def lqr_gain() -> np.ndarray:
    """LQR gain K (2, 7) on xa = [z, theta, w, q, delta_f, delta_c, int e_z]."""
    return lqr_design()[0]


# --------------------------------------------------------------------------- simulation


class LQRResult(NamedTuple):
    diverged: np.ndarray              # (B,) bool
    diverged_step: np.ndarray         # (B,) int, index k of the first invalid state x(k dt); -1 none
    rms_z_settled: np.ndarray         # (B,) m, RMS of z - z_d over t_k >= settle_time; NaN if diverged
    ise_z: np.ndarray                 # (B,) m^2 s
    max_abs_z_err: np.ndarray         # (B,) m, over the whole run
    max_abs_u: np.ndarray             # (B, 2) rad, peak |delta| (actuator position)
    max_abs_rate: np.ndarray          # (B, 2) rad/s, peak instantaneous |d delta/dt|
    max_abs_step_rate: np.ndarray     # (B, 2) rad/s, peak |delta_{k+1} - delta_k|/dt
    theta_max_abs: np.ndarray         # (B,) rad
    w_over_V_max: np.ndarray          # (B,) -
    planing_fraction_time: np.ndarray  # (B,) fraction of control steps with |w| > w_threshold
    u_trim: np.ndarray                # (B, 2) rad, trim of the true plant (actuator start)
    u_ff_peak: np.ndarray             # (2,) rad, peak |u_ff| of the nominal feedforward
    u_ff_jump: np.ndarray             # (2,) rad, largest |u_ff(t_k+1) - u_ff(t_k)| (z''' jumps)


def simulate_lqr(cx0, planing_fraction, *, height=20.0, duration=3.0, t_start=0.0, U=0.35, R=10.0,
                 tau=0.02, dt=1e-3, horizon=6.0, settle_time=None, command="increment",
                 actuator="exact", K=None) -> LQRResult:
    """Closed loop of the untuned LQR on B samples (true c_x0 ``cx0``, extra planing fraction).

    ``cx0`` and ``planing_fraction`` are 1-D arrays (broadcast to a common length). See the
    module docstring for the model, ``command`` and ``actuator``. ``K`` overrides the gain
    (default ``lqr_gain()``).
    """
    if command not in ("increment", "integrated"):
        raise ValueError(f"command must be 'increment' or 'integrated', got {command!r}")
    if actuator not in ("exact", "clip"):
        raise ValueError(f"actuator must be 'exact' or 'clip', got {actuator!r}")
    cx0, pf = np.broadcast_arrays(np.atleast_1d(np.asarray(cx0, float)),
                                  np.atleast_1d(np.asarray(planing_fraction, float)))
    if cx0.ndim != 1:
        raise ValueError("cx0 and planing_fraction must be 1-D")
    cx0, pf = cx0.copy(), pf.copy()
    nb = cx0.size
    U, R, tau = (np.broadcast_to(np.asarray(a, float), (2,)) for a in (U, R, tau))
    if np.any(U <= 0) or np.any(R <= 0) or np.any(tau < 0) or dt <= 0 or horizon <= 0:
        raise ValueError("need U > 0, R > 0, tau >= 0, dt > 0, horizon > 0")
    man = dive(height, duration, t_start)
    settle = man.t_start + man.duration if settle_time is None else float(settle_time)
    n = int(round(horizon / dt))
    K = lqr_gain() if K is None else np.asarray(K, float)

    t = np.arange(n) * dt
    V_nom = PlantParams().V
    x_d, _, _ = reference(t, man, V_nom)
    u_ff, v_ff = feedforward(t, man)

    with _x64():
        p_true = PlantParams(cx0=cx0)
        m = plant_matrices(p_true)
        A = np.moveaxis(np.asarray(m.A, np.float64), -1, 0)    # (B, 4, 4)
        Bm = np.moveaxis(np.asarray(m.B, np.float64), -1, 0)   # (B, 4, 2)
        Cg = np.moveaxis(np.asarray(m.Cg, np.float64), -1, 0)  # (B, 4)
        Dp = np.moveaxis(np.asarray(m.Dp, np.float64), -1, 0)  # (B, 4)
        thr = np.asarray(cavity_geometry(p_true).w_threshold, np.float64) * np.ones(nb)
        fp_jit = jax.jit(lambda w: planing_force(w, p_true))
        V_true = float(p_true.V)

        def fp(w):
            # planing_force is exactly 0 for |w| <= threshold: skip the call then.
            if not np.any(np.abs(w) > thr):
                return np.zeros_like(w)
            return np.asarray(fp_jit(w), np.float64)

        Dp_eff = (1.0 + pf)[:, None] * Dp

        def f(x, d):
            return (np.einsum("bij,bj->bi", A, x) + np.einsum("bij,bj->bi", Bm, d) + Cg
                    + Dp_eff * fp(x[:, 2])[:, None])

        u_trim = np.linalg.solve(Bm[:, 2:4, :], -Cg[:, 2:4, None])[..., 0]  # (B, 2)

        x = np.zeros((nb, 4))
        delta = u_trim.copy()
        cint = u_trim.copy()  # controller integrator (command="integrated")
        ie = np.zeros(nb)
        active = np.ones(nb, bool)
        div_step = np.full(nb, -1, int)
        ise = np.zeros(nb)
        ss_set = np.zeros(nb)
        n_set = np.zeros(nb)
        max_ez = np.zeros(nb)
        max_u = np.abs(delta)
        max_rate = np.zeros((nb, 2))
        max_srate = np.zeros((nb, 2))
        th_max = np.zeros(nb)
        wv_max = np.zeros(nb)
        n_plan = np.zeros(nb)
        n_act = np.zeros(nb)
        lo, hi = -U, U
        bounds = np.asarray(BOUNDS)
        with np.errstate(over="ignore", invalid="ignore"):
            for k in range(n):
                tk = t[k]
                ez = x[:, 0] - x_d[k, 0]
                act = active.astype(float)
                ise += act * ez**2 * dt
                if tk >= settle - 1e-12:
                    ss_set += act * ez**2
                    n_set += act
                max_ez = np.where(active, np.maximum(max_ez, np.abs(ez)), max_ez)
                th_max = np.where(active, np.maximum(th_max, np.abs(x[:, 1])), th_max)
                wv_max = np.where(active, np.maximum(wv_max, np.abs(x[:, 2]) / V_true), wv_max)
                n_plan += act * (np.abs(x[:, 2]) > thr)
                n_act += act

                d_fb = cint if command == "integrated" else delta
                e = np.concatenate([x - x_d[k], d_fb - u_ff[k], ie[:, None]], axis=1)
                v = v_ff[k] - e @ K.T  # (B, 2) commanded rate
                if command == "integrated":
                    cint = np.clip(cint + v * dt, lo, hi)
                    c = cint
                else:
                    c = np.clip(delta + v * dt, lo, hi)

                if actuator == "exact":
                    d_half = actuator_position(delta, c, 0.5 * dt, R, tau)
                    d_end = actuator_position(delta, c, dt, R, tau)
                    d0, d1, d2 = delta, d_half, d_end
                    peak = actuator_peak_rate(delta, c, R, tau)
                else:
                    d_end = np.clip(delta + np.clip(v, -R, R) * dt, lo, hi)
                    d0 = d1 = d2 = d_end
                    peak = np.abs(d_end - delta) / dt

                k1 = f(x, d0)
                k2 = f(x + 0.5 * dt * k1, d1)
                k3 = f(x + 0.5 * dt * k2, d1)
                k4 = f(x + dt * k3, d2)
                x_new = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

                ok = np.all(np.isfinite(x_new), axis=1) & np.all(np.abs(x_new) <= bounds, axis=1)
                newly = active & ~ok
                div_step[newly] = k + 1
                upd = active & ok
                max_rate = np.where(active[:, None], np.maximum(max_rate, peak), max_rate)
                max_srate = np.where(active[:, None], np.maximum(max_srate, np.abs(d_end - delta) / dt),
                                     max_srate)
                x = np.where(upd[:, None], x_new, x)
                delta = np.where(upd[:, None], d_end, delta)
                ie = np.where(upd, ie + ez * dt, ie)
                max_u = np.where(upd[:, None], np.maximum(max_u, np.abs(delta)), max_u)
                active = upd
                if not active.any():
                    break

    diverged = div_step >= 0
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(ss_set / n_set)
    rms = np.where(diverged | (n_set == 0), np.nan, rms)
    jump = np.max(np.abs(np.diff(u_ff, axis=0)), axis=0) if n > 1 else np.zeros(2)
    return LQRResult(
        diverged=diverged, diverged_step=div_step, rms_z_settled=rms, ise_z=ise, max_abs_z_err=max_ez,
        max_abs_u=max_u, max_abs_rate=max_rate, max_abs_step_rate=max_srate, theta_max_abs=th_max,
        w_over_V_max=wv_max, planing_fraction_time=n_plan / np.maximum(n_act, 1), u_trim=u_trim,
        u_ff_peak=np.max(np.abs(u_ff), axis=0), u_ff_jump=jump,
    )


# --------------------------------------------------------------------------- CLI


def draw_samples(n: int, seed: int):
    """c_x0 = 0.82 (1 + U(-0.1, 0.1)), planing_fraction = U(0, 0.1), numpy default_rng(seed)."""
    rng = np.random.default_rng(seed)
    cx0 = CX0_NOMINAL * (1.0 + rng.uniform(-0.1, 0.1, n))
    pf = rng.uniform(0.0, 0.1, n)
    return cx0, pf


def summarise(res: LQRResult) -> dict:
    ok = ~res.diverged
    r = res.rms_z_settled[ok]

    def pct(a, q):
        return float(np.percentile(a, q)) if a.size else float("nan")

    return dict(
        samples=int(res.diverged.size), stable=int(ok.sum()), diverged=int(res.diverged.sum()),
        rms_z_settled_median_m=pct(r, 50), rms_z_settled_p95_m=pct(r, 95),
        rms_z_settled_max_m=float(r.max()) if r.size else float("nan"),
        peak_abs_u_rad=np.max(res.max_abs_u, axis=0).tolist(),
        peak_abs_rate_rad_s=np.max(res.max_abs_rate, axis=0).tolist(),
        peak_abs_step_rate_rad_s=np.max(res.max_abs_step_rate, axis=0).tolist(),
        planing_fraction_time_max=float(np.max(res.planing_fraction_time)),
        planing_fraction_time_mean=float(np.mean(res.planing_fraction_time)),
        samples_with_planing=int(np.sum(res.planing_fraction_time > 0)),
        theta_max_abs_rad=float(np.max(res.theta_max_abs)), w_over_V_max=float(np.max(res.w_over_V_max)),
        u_ff_peak_rad=res.u_ff_peak.tolist(),
    )


def format_summary(s: dict) -> str:
    return "\n".join([
        f"stable: {s['stable']}/{s['samples']}",
        f"RMS e_z after the dive (stable samples): median {s['rms_z_settled_median_m'] * 1e3:.4g} mm, "
        f"p95 {s['rms_z_settled_p95_m'] * 1e3:.4g} mm, max {s['rms_z_settled_max_m'] * 1e3:.4g} mm",
        "peak |u| [fin, cav]: [{:.4g}, {:.4g}] rad".format(*s["peak_abs_u_rad"]),
        "peak |d delta/dt| [fin, cav]: [{:.4g}, {:.4g}] rad/s (per-step mean [{:.4g}, {:.4g}])".format(
            *s["peak_abs_rate_rad_s"], *s["peak_abs_step_rate_rad_s"]),
        f"planing time fraction: max {s['planing_fraction_time_max']:.4g}, mean "
        f"{s['planing_fraction_time_mean']:.4g} ({s['samples_with_planing']} samples touch the cavity)",
        f"peak |theta| {s['theta_max_abs_rad']:.4g} rad, peak |w|/V {s['w_over_V_max']:.4g}",
        "nominal feedforward peak |u_ff| [fin, cav]: [{:.4g}, {:.4g}] rad".format(*s["u_ff_peak_rad"]),
    ])


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.lqr_anchor", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        parents=[out_flag("results/lqr_anchor", help="output directory for lqr_anchor.json (default: %(default)s)"),
                 seed_flag(0, help="seed of numpy default_rng (default: %(default)s)"),
                 horizon_flag(6.0, help="simulated time in s (default: %(default)s)"),
                 overwrite_flag(help="replace an earlier lqr_anchor.json in --out (refused otherwise) "
                                     "(default: %(default)s)")])
    ap.add_argument("--samples", type=int, default=64, help="number of uncertainty samples (default: %(default)s)")
    ap.add_argument("--duration", type=float, default=3.0, help="dive duration in s (default: %(default)s)")
    ap.add_argument("--height", type=float, default=20.0, help="dive depth change in m (default: %(default)s)")
    ap.add_argument("--tau", type=float, default=0.02, help="actuator lag time constant in s (default: %(default)s)")
    ap.add_argument("--rate", type=float, default=10.0, help="actuator rate limit in rad/s (default: %(default)s)")
    ap.add_argument("--umax", type=float, default=0.35, help="actuator amplitude limit in rad (default: %(default)s)")
    ap.add_argument("--dt", type=float, default=1e-3, help="control and RK4 step in s (default: %(default)s)")
    ap.add_argument("--command", choices=("increment", "integrated"), default="integrated",
                    help="rate-to-position conversion, see the module docstring: 'integrated' flies, 'increment' (the "
                         "variant as specified) diverges with the default dt and tau (default: %(default)s)")
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.samples < 1:
        ap.error("--samples must be >= 1")
    # the output is checked before the run: a file, an unwritable folder or an earlier result is refused at once
    if not args.overwrite:
        refuse_overwrite(args.out / "lqr_anchor.json", ap)
    check_out_dir(args.out, ap)
    setup(precision=None, backend=None)  # the loop runs in NumPy, JAX's values under its own float64 context
    cx0, pf = draw_samples(args.samples, args.seed)
    t0 = time.perf_counter()
    res = simulate_lqr(cx0, pf, height=args.height, duration=args.duration, U=args.umax, R=args.rate,
                       tau=args.tau, dt=args.dt, horizon=args.horizon, command=args.command)
    wall = time.perf_counter() - t0
    s = summarise(res)
    print(f"LQR anchor: {args.samples} samples (seed {args.seed}), dive {args.height:g} m in {args.duration:g} s, "
          f"horizon {args.horizon:g} s, U={args.umax:g} rad, R={args.rate:g} rad/s, tau={args.tau:g} s, "
          f"command={args.command}")
    print(format_summary(s))
    print(f"wall {wall:.1f} s")
    out = dict(
        settings=dict(samples=args.samples, seed=args.seed, height=args.height, duration=args.duration,
                      horizon=args.horizon, dt=args.dt, U=args.umax, R=args.rate, tau=args.tau,
                      command=args.command, settle_time=args.duration, Q_diag=list(Q_DIAG), R_diag=list(R_DIAG),
                      cx0_rel=[-0.1, 0.1], planing_fraction=[0.0, 0.1]),
        K=lqr_gain(), samples=dict(cx0=cx0, planing_fraction=pf),
        results=res._asdict(), summary=s, wall_s=wall,
    )
    write_json(args.out / "lqr_anchor.json", out)
    finish(args.out, argv, ["lqr_anchor.json"])
    print(f"wrote {args.out / 'lqr_anchor.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

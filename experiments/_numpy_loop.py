"""The closed loop of ``scvjax.rollout`` written as a user without JAX would: NumPy, all
samples stepped together in a Python loop (baseline of ``experiments.benchmarks.benchmark``), and a
per-sample SciPy ``solve_ivp`` per control interval. Supports the configuration of the
``recommended`` preset (no integral term, feedforward, 'sat' switching, state RBF input,
eq. 35 'paper' adaptation, eq. 30 shape updates), which is what the benchmark runs; the test
suite checks it against ``scvjax.rollout``.
"""
from __future__ import annotations

import functools

import numpy as np

import scvjax
from scvjax.model.plant import cavity_geometry, plant_matrices


def _consts(p):
    m = plant_matrices(p)
    c = cavity_geometry(p)
    return dict(A=np.asarray(m.A), B=np.asarray(m.B), Cg=np.asarray(m.Cg), Dp=np.asarray(m.Dp),
                q_ref=p.rho * np.pi * p.R**2 * p.V**2, V=p.V, LR=p.L / p.R, Rp=float(c.R_prime),
                Rcd=float(c.Rc_dot), thr=float(c.w_threshold))


@functools.lru_cache(maxsize=None)
def _plant_consts(cx0: float):
    """Constants of the true plant for one c_x0 (cached: set-up is not what is benchmarked)."""
    return _consts(scvjax.PlantParams(cx0=cx0))


def _fp(w, c):
    aw = np.abs(w)
    h = np.where(aw > c["thr"], c["LR"] * aw / c["V"] - c["Rp"], 0.0)
    alpha = np.where(w > 0, (w - c["Rcd"]) / c["V"], (w + c["Rcd"]) / c["V"])
    ratio = c["Rp"] / (c["Rp"] + h)
    return -c["q_ref"] * (1 - ratio**2) * ((1 + h) / (1 + 2 * h)) * alpha


def _check(cfg):
    ok = (not cfg.integral and cfg.feedforward and cfg.switching == "sat" and cfg.rbf_input == "state"
          and cfg.use_rbf and cfg.adapt_M and cfg.adapt_rbf_shape and cfg.adaptation == "paper")
    if not ok:
        raise ValueError("numpy baseline: implements the 'recommended' configuration only")


def numpy_rollout(params, cfg, cx0, frac, n_steps, dt=1e-3, x0=scvjax.PAPER_X0):
    """Final state (B, 4) for B plants (c_x0 values ``cx0``, disturbance fractions ``frac``)."""
    _check(cfg)
    cx0 = np.atleast_1d(np.asarray(cx0, float))
    frac = np.broadcast_to(np.asarray(frac, float), cx0.shape)
    Bn = cx0.size
    plants = [_plant_consts(float(c)) for c in cx0]
    A = np.stack([p["A"] for p in plants]); Bm = np.stack([p["B"] for p in plants])
    Cg = plants[0]["Cg"]; Dp = np.stack([p["Dp"] for p in plants])
    pc = {k: np.asarray([p[k] for p in plants]) for k in ("q_ref", "V", "LR", "Rp", "Rcd", "thr")}
    nom = _consts(params.model)
    G = np.asarray(params.G); Gam = np.asarray(params.Gamma)
    ref = scvjax.paper_reference()
    Ad, Bd = np.asarray(ref.A_d), np.asarray(ref.B_d)
    GBi = np.linalg.inv(G @ nom["B"])
    normG = np.linalg.norm(G, 2)
    M1T = np.broadcast_to(GBi @ G @ (Ad - nom["A"]), (Bn, 2, 4)).copy()
    M2 = np.broadcast_to(GBi @ G @ Bd, (Bn, 2, 2)).copy()
    w = np.broadcast_to(np.asarray(params.w0), (Bn, 9)).copy()
    c = np.broadcast_to(np.asarray(params.centres), (Bn, 4, 9)).copy(); cp = c.copy()
    sg = np.broadcast_to(np.asarray(params.widths), (Bn, 9)).copy(); sgp = sg.copy()
    xi, eta, alpha, Phi = float(params.xi), float(params.eta), float(params.alpha), float(params.boundary_layer)
    scale = np.asarray(params.input_scale)
    adT = Bd.T @ G.T
    ffg = -GBi @ G
    x = np.broadcast_to(np.asarray(x0, float), (Bn, 4)).copy()
    for k in range(n_steps):
        t = k * dt
        xd = np.array([20 + 2 * np.sin(t), 0.0, 2 * np.cos(t), 0.0])
        ud = np.array([20.0, 0.0])
        e = x - xd
        s = e @ G.T
        v = x * scale
        d2 = np.sum((v[:, :, None] - c) ** 2, axis=1)
        phi = np.exp(-d2 / (2 * sg**2))
        gam = np.sum(w * phi, axis=1)
        psi = np.clip(s / Phi, -1, 1)
        dirn = psi / np.sqrt(np.maximum(1.0, np.sum(psi**2, axis=1)))[:, None]
        u = np.einsum("bij,bj->bi", M1T, x) + np.einsum("bij,j->bi", M2, ud) \
            - (normG * gam)[:, None] * (dirn @ GBi.T)
        Fn = _fp(x[:, 2], nom)
        u = u + (Cg[None] + nom["Dp"][None] * Fn[:, None]) @ ffg.T
        g = (s @ adT.T) @ Gam.T
        M1T = M1T - dt * g[:, :, None] * x[:, None, :]
        M2 = M2 - dt * g[:, :, None] * ud[None, None, :]
        snorm = np.linalg.norm(s, axis=1)
        w_new = w + dt * xi * snorm[:, None] * phi
        diff = v[:, :, None] - c
        gg = snorm[:, None] * w * phi
        c_new = c + eta * dt * gg[:, None, :] * diff / sg[:, None, :] ** 2 + alpha * (c - cp)
        s_new = sg + eta * dt * gg * d2 / sg**3 + alpha * (sg - sgp)
        cp, sgp, c, sg, w = c, sg, c_new, s_new, w_new

        def f(xx):
            F = _fp(xx[:, 2], pc)
            return (np.einsum("bij,bj->bi", A, xx) + np.einsum("bij,bj->bi", Bm, u) + Cg
                    + Dp * (F * (1 + frac))[:, None])
        k1 = f(x); k2 = f(x + 0.5 * dt * k1); k3 = f(x + 0.5 * dt * k2); k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def scipy_rollout(params, cfg, cx0, frac, n_steps, dt=1e-3, x0=scvjax.PAPER_X0, rtol=1e-8, atol=1e-10):
    """One sample: the controller in NumPy, the plant by ``scipy.integrate.solve_ivp`` (RK45)
    over each control interval with u held. Returns the final state (4,)."""
    from scipy.integrate import solve_ivp
    _check(cfg)
    p = _plant_consts(float(cx0))
    nom = _consts(params.model)
    G = np.asarray(params.G); Gam = np.asarray(params.Gamma)
    ref = scvjax.paper_reference()
    Ad, Bd = np.asarray(ref.A_d), np.asarray(ref.B_d)
    GBi = np.linalg.inv(G @ nom["B"]); normG = np.linalg.norm(G, 2)
    M1T = GBi @ G @ (Ad - nom["A"]); M2 = GBi @ G @ Bd
    w = np.asarray(params.w0, float).copy(); c = np.asarray(params.centres, float).copy(); cp = c.copy()
    sg = np.asarray(params.widths, float).copy(); sgp = sg.copy()
    xi, eta, alpha, Phi = float(params.xi), float(params.eta), float(params.alpha), float(params.boundary_layer)
    scale = np.asarray(params.input_scale); adT = Bd.T @ G.T; ffg = -GBi @ G
    x = np.asarray(x0, float).copy()
    for k in range(n_steps):
        t = k * dt
        xd = np.array([20 + 2 * np.sin(t), 0.0, 2 * np.cos(t), 0.0]); ud = np.array([20.0, 0.0])
        e = x - xd; s = G @ e; v = x * scale
        d2 = np.sum((v[:, None] - c) ** 2, axis=0); phi = np.exp(-d2 / (2 * sg**2)); gam = w @ phi
        psi = np.clip(s / Phi, -1, 1); dirn = psi / np.sqrt(max(1.0, psi @ psi))
        u = M1T @ x + M2 @ ud - GBi @ (normG * gam * dirn) + ffg @ (nom["Cg"] + nom["Dp"] * _fp(x[2], nom))
        g = Gam @ (adT @ s)
        M1T = M1T - dt * np.outer(g, x); M2 = M2 - dt * np.outer(g, ud)
        sn = np.linalg.norm(s); diff = v[:, None] - c; gg = sn * w * phi
        w_new = w + dt * xi * sn * phi
        c_new = c + eta * dt * gg * diff / sg**2 + alpha * (c - cp)
        s_new = sg + eta * dt * gg * d2 / sg**3 + alpha * (sg - sgp)
        cp, sgp, c, sg, w = c, sg, c_new, s_new, w_new
        rhs = lambda tt, xx: p["A"] @ xx + p["B"] @ u + p["Cg"] + p["Dp"] * _fp(xx[2], p) * (1 + frac)
        x = solve_ivp(rhs, (t, t + dt), x, method="RK45", rtol=rtol, atol=atol).y[:, -1]
    return x

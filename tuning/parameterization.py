"""The one place where unconstrained raw parameters become valid controller gains.

raw (a dict of arrays, unconstrained)  ->  SMCParams (valid by construction)

  G              G = [G_left | H B_2^-1], with G_left = raw (2, 2) free and H = G B (2x2)
                 = R(phi1) diag(s1, s2) R(phi2), s1 = exp(l), s2 = s1 (1/kappa + (1 - 1/kappa)
                 sigmoid(r)): det(GB) > 0 and cond(GB) <= kappa (= 1e6) for every raw value,
                 so (GB)^-1 in eq. (21) always exists (the guard). B_2 = rows 2:4 of the
                 nominal B, invertible for every valid plant.
  Gamma          D C D, D = diag(exp(d1), exp(d2)), C = [[1, rho], [rho, 1]], rho = 0.99 tanh(r):
                 SPD with a correlation bounded away from +-1, so it stays SPD in floating point
                 at any scale (its Cholesky factor is computed without cancellation)
  xi, widths, boundary_layer, fixed_gamma, input_scale     exp(raw): > 0
  eta, alpha     sigmoid(raw): in (0, 1)
  centres, w0    free
  leak, dead_zone_width, w_max, m_radius, adapt_limit     exp(raw): > 0 (the robust adaptive laws'
                 parameters, ``ROBUST_TUNABLE``: tunable, never tuned by default; to be tuned a value
                 must be finite and > 0, so a law that is off (leak = 0, w_max = inf) is not)
Every raw argument of exp/sigmoid is clipped to +-RAW_CLIP (30) first, so that extreme raw
values saturate instead of overflowing to inf or rounding alpha to exactly 1.

The other controller families (``scvjax.control.control_law``) have positive tunables only, tuned
in log space with the same clip: the LQR's q (5,) and r (2,); the PID's six gains and
theta_max (``FAMILY_TUNABLE``).

``to_raw`` is the inverse on valid gains (used for initialisation); ``from_raw(to_raw(p))``
reproduces ``p`` to rounding. A ``mask`` (field -> bool) selects what is tuned; the rest stays
at its base value. ``TUNABLE`` (and ``FULL_MASK``, every one of them) are the paper's
quantities; ``tunable_fields(SMCParams)`` adds ``ROBUST_TUNABLE``.
"""
from __future__ import annotations

from typing import Dict, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from scvjax.control.smc import GB_COND_MAX, SMCParams
from scvjax.control.lqr import LQRParams
from scvjax.control.pid import GAINS as PID_GAINS, PIDParams
from scvjax.model.plant import plant_matrices

KAPPA_MAX = GB_COND_MAX  # the controller's bound on cond(G B)
RAW_CLIP = 30.0
RHO_MAX = 0.99
TUNABLE = ("G", "Gamma", "xi", "centres", "widths", "eta", "alpha", "w0", "boundary_layer", "fixed_gamma",
           "input_scale")
POSITIVE = ("xi", "widths", "boundary_layer", "fixed_gamma", "input_scale")
UNIT = ("eta", "alpha")
FREE = ("centres", "w0")
ROBUST_TUNABLE = ("leak", "dead_zone_width", "w_max", "m_radius", "adapt_limit")  # positive, log space
FULL_MASK = {f: True for f in TUNABLE}
DEFAULT_MASK = {f: f in ("G", "Gamma", "xi", "centres", "widths", "eta", "alpha", "w0", "boundary_layer")
                for f in TUNABLE}
# The families other than the sliding-mode one: params type -> tunable (all positive) fields.
FAMILY_TUNABLE = {LQRParams: ("q", "r"), PIDParams: PID_GAINS}


def tunable_fields(params_type=SMCParams) -> tuple:
    """The fields of a family's parameters that can be tuned.

    Arguments:
      params_type: ``SMCParams``, ``LQRParams`` or ``PIDParams``.

    Returns:
      tuple of field names: ``TUNABLE + ROBUST_TUNABLE`` for SMCParams, ('q', 'r') for the LQR, the
      six gains and theta_max for the PID.

    Raises:
      KeyError: another type.
    """
    return TUNABLE + ROBUST_TUNABLE if params_type is SMCParams else FAMILY_TUNABLE[params_type]


def _rot(phi):
    c, s = jnp.cos(phi), jnp.sin(phi)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def _logit(p):
    p = np.clip(np.asarray(p, float), 1e-12, 1 - 1e-12)
    return np.log(p) - np.log1p(-p)


def _B2(model):
    return plant_matrices(model).B[2:4, :]


def _c(x):
    return jnp.clip(x, -RAW_CLIP, RAW_CLIP)


def gb_from_raw(r):
    s1 = jnp.exp(_c(r["gb_log_s1"]))
    s2 = s1 * (1.0 / KAPPA_MAX + (1.0 - 1.0 / KAPPA_MAX) * jax.nn.sigmoid(_c(r["gb_ratio"])))
    return _rot(r["gb_phi1"]) @ jnp.diag(jnp.stack([s1, s2])) @ _rot(r["gb_phi2"])


def from_raw(raw: Mapping[str, jnp.ndarray], base: SMCParams) -> SMCParams:
    """Valid parameters from raw values; fields absent from ``raw`` keep ``base``.

    The maps of the module docstring (G through G B's SVD with cond(G B) <= 1e6, Gamma SPD, exp,
    sigmoid, free); LQR and PID fields are exp(raw). Pure and differentiable (the tuner's gradient
    flows through it).

    Arguments:
      raw: {field: raw value} (``to_raw``); G's raw value is a dict (left, gb_log_s1, gb_ratio,
        gb_phi1, gb_phi2).
      base: the parameters the other fields (and G's nominal model) come from.

    Returns:
      Parameters of ``base``'s type, valid by construction.
    """
    if not isinstance(base, SMCParams):  # LQR / PID: positive fields in log space
        return base._replace(**{f: jnp.exp(_c(r)) for f, r in raw.items()})
    upd = {}
    if "G" in raw:
        r = raw["G"]
        H = gb_from_raw(r)
        G_right = H @ jnp.linalg.inv(_B2(base.model))
        upd["G"] = jnp.concatenate([r["left"], G_right], axis=1)
    if "Gamma" in raw:
        r = raw["Gamma"]
        d = jnp.exp(_c(r[0:2]))
        rho = RHO_MAX * jnp.tanh(r[2])
        off = rho * d[0] * d[1]
        upd["Gamma"] = jnp.stack([jnp.stack([d[0] ** 2, off]), jnp.stack([off, d[1] ** 2])])
    for f in POSITIVE + ROBUST_TUNABLE:
        if f in raw:
            upd[f] = jnp.exp(_c(raw[f]))
    for f in UNIT:
        if f in raw:
            upd[f] = jax.nn.sigmoid(_c(raw[f]))
    for f in FREE:
        if f in raw:
            upd[f] = raw[f]
    return base._replace(**upd)


def to_raw(params: SMCParams, mask: Mapping[str, bool] = DEFAULT_MASK) -> Dict[str, object]:
    """Raw values that map back to ``params`` (for the fields selected by ``mask``).

    Arguments:
      params: ``SMCParams``, ``LQRParams`` or ``PIDParams``.
      mask: {field: bool} of the fields to tune (default ``DEFAULT_MASK``: the sliding-mode
        family's usual fields; for the LQR / PID pass their own, e.g. {'q': True, 'r': True}).

    Returns:
      dict {field: raw value} of the selected fields; ``from_raw(to_raw(p, mask), p)`` equals ``p``
      to rounding.

    Raises:
      ValueError: an unknown field in ``mask``, or a value the map cannot invert: det(G B) <= 0,
        |corr(Gamma)| >= 0.99, a positive field not finite and > 0, eta or alpha outside (0, 1).
    """
    allowed = tunable_fields(type(params))
    unknown = set(mask) - set(allowed)
    if unknown:
        raise ValueError(f"mask: unknown fields {sorted(unknown)}; tunable fields are {allowed}")
    if not isinstance(params, SMCParams):
        raw = {}
        for f, on in mask.items():
            if on:
                val = np.asarray(getattr(params, f), float)
                if np.any(val <= 0):
                    raise ValueError(f"{f}: must be > 0 to be tuned in log space, got {val.tolist()}")
                raw[f] = jnp.asarray(np.log(val))
        return raw
    raw = {}
    for f, on in mask.items():
        if not on:
            continue
        val = np.asarray(getattr(params, f), float)
        if f == "G":
            B2 = np.asarray(_B2(params.model))
            H = val[:, 2:4] @ B2
            if np.linalg.det(H) <= 0:
                raise ValueError("G: the parameterisation needs det(G B) > 0 (the paper's G has det(GB) = 5.6e4)")
            U, S, Vt = np.linalg.svd(H)
            if np.linalg.det(U) < 0:  # det(U) det(Vt) = +1 here; make both rotations
                U[:, 1] *= -1
                Vt[1, :] *= -1
            ratio = (S[1] / S[0] - 1.0 / KAPPA_MAX) / (1.0 - 1.0 / KAPPA_MAX)
            raw[f] = {"left": jnp.asarray(val[:, :2]), "gb_log_s1": jnp.asarray(np.log(S[0])),
                      "gb_ratio": jnp.asarray(_logit(ratio)), "gb_phi1": jnp.asarray(np.arctan2(U[1, 0], U[0, 0])),
                      "gb_phi2": jnp.asarray(np.arctan2(Vt[1, 0], Vt[0, 0]))}
        elif f == "Gamma":
            dd = np.sqrt(np.diag(val))
            rho = val[0, 1] / (dd[0] * dd[1])
            if abs(rho) >= RHO_MAX:
                raise ValueError(f"Gamma: correlation {rho:.4g} outside the tunable range |rho| < {RHO_MAX}")
            raw[f] = jnp.asarray([np.log(dd[0]), np.log(dd[1]), np.arctanh(rho / RHO_MAX)])
        elif f in POSITIVE or f in ROBUST_TUNABLE:
            if np.any(val <= 0) or not np.all(np.isfinite(val)):
                raise ValueError(f"{f}: must be finite and > 0 to be tuned in log space, got {val.tolist()}")
            raw[f] = jnp.asarray(np.log(val))
        elif f in UNIT:
            if np.any(val <= 0) or np.any(val >= 1):
                raise ValueError(f"{f}: must lie in (0, 1) to be tuned, got {val.tolist()}")
            raw[f] = jnp.asarray(_logit(val))
        else:
            raw[f] = jnp.asarray(val)
    return raw


def validate_mask(mask, params_type=SMCParams) -> Dict[str, bool]:
    if not isinstance(mask, Mapping):
        raise ValueError(f"mask: expected a mapping field -> bool, got {type(mask).__name__}")
    allowed = tunable_fields(params_type)
    out = {}
    for k, val in mask.items():
        if k not in allowed:
            raise ValueError(f"mask.{k}: unknown field; tunable fields are {allowed}")
        if not isinstance(val, bool):
            raise ValueError(f"mask.{k}: must be a bool, got {val!r}")
        out[k] = val
    if not any(out.values()):
        raise ValueError("mask: selects nothing to tune")
    return out

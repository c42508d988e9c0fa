"""Named controller presets: a configuration (structure and family, ``scvjax.control_law``)
plus its parameters.

``paper``: eqs. 17-37 as printed wherever they are well defined, with the readings of
``docs/paper_notes.md`` where they are not (see ``scvjax.controller``). Section IV gives
G, the 4-9-1 network, the centres (-4..4 in every input) and the width 5. The quantities
it does not give are chosen once here and kept for every case (``PAPER_UNSPECIFIED``):
they are not tuned to make any figure resemble the paper.

``paper_no_rbf``: the same with the RBF network replaced by a fixed gamma (Fig. 11).

``recommended``: the smallest set of documented deviations from ``paper`` found to make the
controller track the paper's scenario for c_x0 +-10 % with the 10 % planing disturbance
(``RECOMMENDED_DEVIATIONS``; each is justified by a run of ``python -m experiments.ablation``,
see docs/model.md). ``recommended_no_rbf`` is its fixed-gain baseline.

``lqr`` and ``pid``: the linear baselines of the controller comparison, at their documented
starts (``scvjax.lqr.default_params``: Bryson's rule; ``scvjax.pid.default_params``: loop
separation). Both are designed on the nominal model about trim, for the consistent manoeuvres
of ``scvjax.reference`` (their feedforward is the reference's u_d).
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Dict, NamedTuple

import jax.numpy as jnp
import numpy as np

from scvjax import lqr, pid
from scvjax.controller import ControllerConfig, ControllerParams
from scvjax.plant import PlantParams

PAPER_G = ((5.5, -75.0, 1.0, 0.0), (0.0, 4.0, 0.0, 1.0))
PAPER_CENTRES = np.tile(np.arange(-4.0, 5.0), (4, 1))  # (4, 9)
PAPER_WIDTH = 5.0

# Quantities the paper leaves unspecified, and the values this project uses for them.
PAPER_UNSPECIFIED = {
    "Gamma": "0.01 I (2x2): a small round value, chosen before any run",
    "xi": "1.0 (a neutral unit value)",
    "eta": "0.01 1/s",
    "alpha": "0.05",
    "w0": "zeros ('arbitrary' in the paper; zero is the neutral choice)",
    "fixed_gamma": "1.0 (the baseline's constant gamma)",
    "boundary_layer": "1.0 (only used by the 'sat'/'tanh' options)",
}


# Deviations of 'recommended' from 'paper' (structure and chosen values), with the reason.
RECOMMENDED_DEVIATIONS = {
    "integral": "off: with the simulated A_d the integral term of eq. (19) cancels the 5.5 1/s damping "
                "G gives e_z (notes point 4); with it the depth error does not converge",
    "feedforward": "on: cancels the nominal C_g + D_p F_p that the reference model (15) omits (point 3); "
                   "without it the unstable planing dynamics diverge within 0.13 s",
    "switching": "'sat' with boundary layer 2.0: the exact sign law chatters (total variation of u ~1e5 rad "
                 "in 10 s at dt = 1 ms)",
    "input_scale": "[0.2, 1, 0.2, 1]: maps z (to ~22 m) and w into the centres' range -4..4 (point 6); "
                   "unscaled, the network output stays ~0 at the start and the loop diverges",
    "Gamma": "1e-6 I (the paper gives none): larger gains (1e-2, 1e-4) make eq. (35) destabilise the loop",
    "xi": "0.1 (the paper gives none): xi = 1 diverges for c_x0 - 10 %",
    "fixed_gamma": "5.0 for the no-RBF baseline: a constant of the order of the bound the network learns "
                   "(gamma_hat peaks at 5.5-7 in these runs)",
}
RECOMMENDED_INPUT_SCALE = (0.2, 1.0, 0.2, 1.0)


class Preset(NamedTuple):
    name: str
    description: str
    config: object   # ControllerConfig, LQRConfig or PIDConfig (scvjax.control_law)
    params: object   # the matching ControllerParams, LQRParams or PIDParams


def paper_params(dtype=None) -> ControllerParams:
    f = lambda a: jnp.asarray(a, dtype=dtype)
    return ControllerParams(
        G=f(PAPER_G),
        Gamma=f(0.01 * np.eye(2)),
        xi=f(1.0),
        centres=f(PAPER_CENTRES),
        widths=f(np.full(9, PAPER_WIDTH)),
        eta=f(0.01),
        alpha=f(0.05),
        w0=f(np.zeros(9)),
        boundary_layer=f(1.0),
        fixed_gamma=f(1.0),
        input_scale=f(np.ones(4)),
        u_max=f(np.full(2, np.inf)),
        rate_max=f(np.full(2, np.inf)),
        model=PlantParams(),
    )


def _paper() -> Preset:
    return Preset("paper", "eqs. 17-37 as printed, with the notes' readings", ControllerConfig(), paper_params())


def _paper_no_rbf() -> Preset:
    return Preset("paper_no_rbf", "the paper preset with a fixed gamma instead of the RBF network (Fig. 11)",
                  ControllerConfig(use_rbf=False), paper_params())


RECOMMENDED_CONFIG = ControllerConfig(integral=False, feedforward=True, switching="sat")


def recommended_params(dtype=None) -> ControllerParams:
    f = lambda a: jnp.asarray(a, dtype=dtype)
    return paper_params(dtype)._replace(
        Gamma=f(1e-6 * np.eye(2)), xi=f(0.1), boundary_layer=f(2.0), fixed_gamma=f(5.0),
        input_scale=f(RECOMMENDED_INPUT_SCALE))


def _recommended() -> Preset:
    return Preset("recommended", "paper + the deviations in RECOMMENDED_DEVIATIONS", RECOMMENDED_CONFIG,
                  recommended_params())


def _recommended_no_rbf() -> Preset:
    return without_rbf(_recommended())


def _lqr() -> Preset:
    return Preset("lqr", "LQR with integral action on depth, Bryson's-rule weights (scvjax.lqr)", lqr.LQRConfig(),
                  lqr.default_params())


def _pid() -> Preset:
    return Preset("pid", "cascade PID depth -> pitch -> fins with anti-windup (scvjax.pid)", pid.PIDConfig(),
                  pid.default_params())


PRESETS: Dict[str, Callable[[], Preset]] = {
    "paper": _paper,
    "paper_no_rbf": _paper_no_rbf,
    "recommended": _recommended,
    "recommended_no_rbf": _recommended_no_rbf,
    "lqr": _lqr,
    "pid": _pid,
}


def get_preset(name: str) -> Preset:
    """The named preset (fresh arrays each call)."""
    if name not in PRESETS:
        raise ValueError(f"preset: unknown preset {name!r}; expected one of {tuple(PRESETS)}")
    return PRESETS[name]()


def without_rbf(preset: Preset) -> Preset:
    """The fixed-gain baseline of a sliding-mode preset (same gains, gamma = params.fixed_gamma)."""
    if not isinstance(preset.config, ControllerConfig):
        raise ValueError(f"preset: {preset.name!r} is not a sliding-mode preset (no RBF network to remove)")
    return preset._replace(name=preset.name + "_no_rbf", config=dataclasses.replace(preset.config, use_rbf=False))

"""Named controller presets: a configuration (structure and family, ``scvjax.control.control_law``)
plus its parameters.

``paper``: eqs. 17-37 as printed wherever they are well defined, with the readings of
``docs/paper_notes.md`` where they are not (see ``scvjax.control.smc``). Section IV gives
G, the 4-9-1 network, the centres (-4..4 in every input) and the width 5. The quantities
it does not give are chosen once here and kept for every case (``PAPER_UNSPECIFIED``):
they are not tuned to make any figure resemble the paper.

``paper_no_rbf``: the same with the RBF network replaced by a fixed gamma (Fig. 11).

``recommended``: the smallest set of documented deviations from ``paper`` found to make the
controller track the paper's scenario for c_x0 +-10 % with the 10 % planing disturbance
(``RECOMMENDED_DEVIATIONS``; each is justified by a run of ``python -m experiments.ablation``,
see docs/model.md). ``recommended_no_rbf`` is its fixed-gain baseline.

``recommended_sigma``, ``recommended_e``, ``recommended_dead_zone``, ``recommended_projection``,
``recommended_freeze``: ``recommended`` with one robust adaptive law on
(``with_adaptive_law``, ``ADAPTIVE_LAWS``; docs/model.md, "Robust adaptive laws"), at the
default values of ``ADAPTIVE_LAW_DEFAULTS``.

``lqr`` and ``pid``: the linear baselines of the controller comparison, at their documented
starts (``scvjax.control.lqr.default_params``: Bryson's rule; ``scvjax.control.pid.default_params``: loop
separation). Both are designed on the nominal model about trim, for the consistent manoeuvres
of ``scvjax.model.reference`` (their feedforward is the reference's u_d).
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Dict, NamedTuple

import jax.numpy as jnp
import numpy as np

from scvjax.control import lqr, pid
from scvjax.control.smc import SMCConfig, SMCParams
from scvjax.model.plant import PlantParams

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
"""Each deviation of the ``recommended`` preset from ``paper`` (an option of ``SMCConfig`` or a value of
``SMCParams``) and the run that justifies it (docs/model.md)."""
RECOMMENDED_INPUT_SCALE = (0.2, 1.0, 0.2, 1.0)


class Preset(NamedTuple):
    """A named controller: its structure (``config``, which selects the family) and parameters.

    ``get_preset(name)`` returns one (``PRESETS``); ``load_gains`` reads one from a gains file and
    ``save_gains`` writes one. ``rollout(plant, preset.params, config=preset.config, ...)`` flies it.
    """

    name: str         # e.g. 'recommended', 'paper_no_rbf', or a gains file's name
    description: str  # one line: what it is (its deviations from the paper, its robust law, ...)
    config: object   # SMCConfig, LQRConfig or PIDConfig (scvjax.control.control_law)
    params: object   # the matching SMCParams, LQRParams or PIDParams


def paper_params(dtype=None) -> SMCParams:
    f = lambda a: jnp.asarray(a, dtype=dtype)
    return SMCParams(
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
        # the robust adaptive laws' parameters at their neutral values (read only when their option is on)
        leak=f(0.0),
        dead_zone_width=f(0.0),
        w_max=f(np.inf),
        m_radius=f(np.inf),
        adapt_limit=f(np.full(2, np.inf)),
    )


def _paper() -> Preset:
    return Preset("paper", "eqs. 17-37 as printed, with the notes' readings", SMCConfig(), paper_params())


def _paper_no_rbf() -> Preset:
    return Preset("paper_no_rbf", "the paper preset with a fixed gamma instead of the RBF network (Fig. 11)",
                  SMCConfig(use_rbf=False), paper_params())


RECOMMENDED_CONFIG = SMCConfig(integral=False, feedforward=True, switching="sat")


def recommended_params(dtype=None) -> SMCParams:
    f = lambda a: jnp.asarray(a, dtype=dtype)
    return paper_params(dtype)._replace(
        Gamma=f(1e-6 * np.eye(2)), xi=f(0.1), boundary_layer=f(2.0), fixed_gamma=f(5.0),
        input_scale=f(RECOMMENDED_INPUT_SCALE))


def _recommended() -> Preset:
    return Preset("recommended", "paper + the deviations in RECOMMENDED_DEVIATIONS", RECOMMENDED_CONFIG,
                  recommended_params())


def _recommended_no_rbf() -> Preset:
    return without_rbf(_recommended())


# The robust adaptive laws (scvjax.control.smc.robust_adaptation): law -> (SMCConfig options,
# default values of its SMCParams fields).
ADAPTIVE_LAWS = {
    "sigma": (dict(leakage="sigma"), dict(leak=0.01)),
    "e": (dict(leakage="e"), dict(leak=1e-3)),
    "dead_zone": (dict(dead_zone=True), dict(dead_zone_width=0.05)),
    "projection": (dict(projection=True), dict(w_max=10.0, m_radius=1.0)),
    "freeze": (dict(freeze_on_saturation=True), dict(adapt_limit=(0.35, 0.35))),
}
"""The robust adaptive laws: {law: (the ``SMCConfig`` options it switches on, the default values of its
``SMCParams`` fields)} for 'sigma', 'e' (leakage), 'dead_zone', 'projection' and 'freeze' (conditional
adaptation); ``with_adaptive_law`` applies one, ``ADAPTIVE_LAW_DEFAULTS`` gives the reasons for the
values (``scvjax.control.smc``; docs/model.md, "Robust adaptive laws")."""
# Why each default value (evidence: the paper scenario, 10 s, dt = 1 ms, c_x0 nominal/+10 %/-10 %, 10 %
# planing disturbance, RMS e_z after 2 s of `recommended` = 0.83 / 11.8 / 2.27 mm; docs/model.md).
ADAPTIVE_LAW_DEFAULTS = {
    "leak (sigma)": "0.01 1/s: a time constant of 100 s, ten times the scenario, and small against the weights' "
                    "adaptation rate xi ||s|| ~ 10 1/s of the reaching phase; RMS e_z 0.82 / 11.1 / 2.32 mm "
                    "(0.1 1/s: up to 4.07 mm; 1 1/s diverges for -10 %)",
    "leak (e)": "1e-3 1/(s [s]): the leak k = leak ||s|| is 0.1 1/s in the reaching phase (||s|| ~ 100) and "
                "<= 2e-4 1/s once ||s|| < 0.2; at equilibrium w_i = xi phi_i / leak, far above the weights "
                "learnt (<= 1.6); RMS e_z 0.83 / 11.7 / 2.27 mm (0.1: up to 21.5 mm)",
    "dead_zone_width": "0.05 (units of s): the sliding variable of a 1 cm depth error, G_11 x 1 cm = 0.055 m/s, "
                       "a sensor-noise level; adaptation stops once ||s|| < 0.05 (the settled ||s|| of the "
                       "nominal case is ~0.004, of +10 % ~0.19); RMS e_z 0.83 / 11.6 / 2.27 mm",
    "w_max": "10 = twice the fixed-gain twin's gamma (fixed_gamma = 5): a priori bound of every weight, "
             "inactive in these cases (weights <= 1.6, gamma_hat <= 6.1)",
    "m_radius": "1.0 (Frobenius, about the nominal [M1T M2], norm 5.6): contains the matching M of every plant "
                "of c_x0 +-10 % (0.51 at +10 %, 0.62 at -10 %), as projection requires; eq. (35) moves M by "
                "< 1e-3 here with Gamma = 1e-6 I, so it is inactive",
    "adapt_limit": "0.35 rad in both channels: the admissible servos' amplitude limit (scenario 'admissible'). "
                   "In the paper scenario, which has no servo model, the raw command reaches 12.8-19.3 rad in the "
                   "reaching phase and adaptation freezes there: the +10 % case ends 11.6 m RMS off and the -10 % "
                   "case diverges. The law is meant for actuated scenarios: on the committed admissible gains "
                   "(docs/figures/admissible/gains.json, scenario 'admissible') |u_raw| stays below 0.34 rad in "
                   "the three cases, so it never freezes and changes nothing there",
}


def with_adaptive_law(preset: Preset, law: str, **values) -> Preset:
    """``preset`` (sliding-mode) with the robust adaptive law ``law`` on (``ADAPTIVE_LAWS``).

    ``values`` override the law's default values (``ADAPTIVE_LAW_DEFAULTS``); only the law's own
    fields are accepted. The other options of ``preset.config`` are kept, so laws compose
    ('sigma' and 'e' are the two values of one option: the later one wins). Named
    ``<preset>_<law>``.

    Arguments:
      preset: a sliding-mode ``Preset`` (``SMCConfig``).
      law: 'sigma', 'e', 'dead_zone', 'projection' or 'freeze'.
      **values: the law's parameters (``SMCParams`` fields: leak; dead_zone_width; w_max, m_radius;
        adapt_limit), in the dtype of ``preset.params.G``.

    Returns:
      ``Preset`` named ``<preset.name>_<law>``, its description naming the law and its values.

    Raises:
      ValueError: not a sliding-mode preset, an unknown law, a value for another law's field, or a
        value the controller refuses (e.g. a negative leak).

    Examples:
      >>> import scvjax
      >>> p = scvjax.with_adaptive_law(scvjax.get_preset("recommended"), "sigma", leak=0.02)
      >>> p.name, p.config.leakage, float(p.params.leak)
      ('recommended_sigma', 'sigma', 0.02)
    """
    if not isinstance(preset.config, SMCConfig):
        raise ValueError(f"preset: {preset.name!r} is not a sliding-mode preset (no adaptive laws)")
    if law not in ADAPTIVE_LAWS:
        raise ValueError(f"law: unknown adaptive law {law!r}; expected one of {tuple(ADAPTIVE_LAWS)}")
    options, defaults = ADAPTIVE_LAWS[law]
    for k in values:
        if k not in defaults:
            raise ValueError(f"{k}: not a parameter of the adaptive law {law!r} (its parameters: {tuple(defaults)})")
    dtype = jnp.result_type(preset.params.G)
    params = preset.params._replace(**{k: jnp.asarray(values.get(k, d), dtype=dtype) for k, d in defaults.items()})
    config = dataclasses.replace(preset.config, **options)
    config.validate(params, "params")
    vals = ", ".join(f"{k}={np.asarray(getattr(params, k)).tolist()}" for k in defaults)
    return Preset(f"{preset.name}_{law}", f"{preset.description}; robust adaptive law {law!r} ({vals})", config,
                  params)


def _lqr() -> Preset:
    return Preset("lqr", "LQR with integral action on depth, Bryson's-rule weights (scvjax.control.lqr)", lqr.LQRConfig(),
                  lqr.default_params())


def _pid() -> Preset:
    return Preset("pid", "cascade PID depth -> pitch -> fins with anti-windup (scvjax.control.pid)", pid.PIDConfig(),
                  pid.default_params())


PRESETS: Dict[str, Callable[[], Preset]] = {
    "paper": _paper,
    "paper_no_rbf": _paper_no_rbf,
    "recommended": _recommended,
    "recommended_no_rbf": _recommended_no_rbf,
    **{f"recommended_{law}": (lambda law=law: with_adaptive_law(_recommended(), law)) for law in ADAPTIVE_LAWS},
    "lqr": _lqr,
    "pid": _pid,
}
"""The named presets: {name: a function of no arguments that builds the ``Preset``} (call
``get_preset(name)``): 'paper', 'paper_no_rbf', 'recommended', 'recommended_no_rbf', 'recommended_<law>'
for each law of ``ADAPTIVE_LAWS``, 'lqr' and 'pid' (the module docstring of ``scvjax.control.presets``)."""


def get_preset(name: str) -> Preset:
    """The named preset (fresh arrays each call).

    Arguments:
      name: a key of ``PRESETS``: 'paper', 'paper_no_rbf', 'recommended', 'recommended_no_rbf',
        'recommended_sigma', 'recommended_e', 'recommended_dead_zone', 'recommended_projection',
        'recommended_freeze', 'lqr' or 'pid'.

    Returns:
      ``Preset`` (config and params of its family; float leaves in the default dtype).

    Raises:
      ValueError: an unknown name (the message lists the known ones).

    Examples:
      >>> import scvjax
      >>> pre = scvjax.get_preset("paper")
      >>> type(pre.config).__name__, pre.params.G.shape, pre.params.centres.shape
      ('SMCConfig', (2, 4), (4, 9))
    """
    if name not in PRESETS:
        raise ValueError(f"preset: unknown preset {name!r}; expected one of {tuple(PRESETS)}")
    return PRESETS[name]()


def without_rbf(preset: Preset) -> Preset:
    """The fixed-gain baseline of a sliding-mode preset (same gains, gamma = params.fixed_gamma).

    Arguments:
      preset: a sliding-mode ``Preset``.

    Returns:
      ``Preset`` named ``<name>_no_rbf`` with ``config.use_rbf = False`` (Fig. 11); the parameters
      are unchanged (the RBF fields are then unused).

    Raises:
      ValueError: not a sliding-mode preset.
    """
    if not isinstance(preset.config, SMCConfig):
        raise ValueError(f"preset: {preset.name!r} is not a sliding-mode preset (no RBF network to remove)")
    return preset._replace(name=preset.name + "_no_rbf", config=dataclasses.replace(preset.config, use_rbf=False))

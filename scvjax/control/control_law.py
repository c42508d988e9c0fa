"""The interface every controller family implements, and the table of families.

A family is a static configuration class (a frozen dataclass, not a pytree node: changing it
recompiles) paired with a NamedTuple of traced, tunable parameters. The configuration object
carries the family's pure functions, so the closed loop (``scvjax.sim.loop``), the batch layout,
validation, the tuner and the sweeps call them without knowing which family they drive:

  config.family                                  name ('smc', 'lqr', 'pid')
  config.params_type                             the NamedTuple of its parameters
  config.shapes(params) -> {field: shape}        one sample's shapes (the one shape table; the
                                                 'model' field, a PlantParams of scalars, aside)
  config.validate(params, name, batched=False)   named ValueErrors, before compilation
  config.prepare(params, reference, dt) -> consts    once per rollout (e.g. the LQR's Riccati solve)
  config.init(params, consts, reference, u0) -> state
  config.step(state, x, x_d, u_d, params, consts, dt) -> (state, out)
                                                 out has u (2,), u_raw (2,) (the command before any
                                                 saturation of the controller's own) and e (4,)
  config.record(state, out) -> NamedTuple        what a recorded rollout keeps per sample
  config.for_training(surrogate) -> config       the structure trained with smooth surrogates

Every array may carry the same trailing batch axes (``scvjax._linalg``). Adding a family is a
new module with such a pair and one line in ``FAMILIES``; the loop is not touched.

Families:
  smc  ``scvjax.control.smc``: the paper's RBF adaptive sliding-mode controller (eqs. 17-37)
       and its fixed-gain baseline (``use_rbf=False``)
  lqr  ``scvjax.control.lqr``: LQR with integral action on depth, designed in JAX (``scvjax.riccati``)
  pid  ``scvjax.control.pid``: cascade PID depth -> pitch -> pitch rate -> fins, with anti-windup
"""
from __future__ import annotations

from scvjax.control.smc import SMCConfig, SMCParams
from scvjax.control.lqr import LQRConfig, LQRParams
from scvjax.control.pid import PIDConfig, PIDParams
from scvjax.model.plant import PlantParams

FAMILIES = {
    "smc": (SMCConfig, SMCParams),
    "lqr": (LQRConfig, LQRParams),
    "pid": (PIDConfig, PIDParams),
}
"""The controller families: {name: (config class, parameter class)}: 'smc' (``SMCConfig``,
``SMCParams``), 'lqr' (``LQRConfig``, ``LQRParams``), 'pid' (``PIDConfig``, ``PIDParams``). A gains
file's "family" key is one of these names (``load_gains``)."""


def config_types() -> tuple:
    return tuple(c for c, _ in FAMILIES.values())


def check_config(config, name: str = "config") -> None:
    if not isinstance(config, config_types()):
        raise ValueError(f"{name}: expected one of {tuple(c.__name__ for c in config_types())}, "
                         f"got {type(config).__name__}")


def check_pair(config, params, name: str = "controller") -> None:
    """The parameters are of the configuration's family."""
    check_config(config)
    want = FAMILIES[config.family][1]
    if not isinstance(params, want):
        raise ValueError(f"{name}: expected {want.__name__} for {type(config).__name__}, got {type(params).__name__}")


def natural_ndims(config, params):
    """``params`` with each leaf replaced by its one-sample number of axes (the batch layout)."""
    shp = config.shapes(params)
    return params._replace(model=PlantParams(*([0] * len(PlantParams._fields))),
                           **{f: len(s) for f, s in shp.items()})


def family_of(config) -> str:
    check_config(config)
    return config.family

"""The controller families the comparison studies tune, each with its documented start.

  rbf    the RBF adaptive sliding-mode controller (eqs. 17-37), from the ``recommended`` preset
  fixed  the same sliding-mode controller with a fixed gamma (Fig. 11), from ``recommended_no_rbf``
  lqr    LQR with integral action on depth (``scvjax.lqr``), from Bryson's rule (preset ``lqr``)
  pid    cascade PID with anti-windup (``scvjax.pid``), from loop separation (preset ``pid``)
  rbf_<law>  the RBF SMC with a robust adaptive law (``scvjax.presets.with_adaptive_law``: sigma, e,
         dead_zone, projection, freeze), from ``recommended_<law>``

Used by ``experiments.compare_controllers`` and ``experiments.pareto``.
"""
from __future__ import annotations

LAWS = ("sigma", "e", "dead_zone", "projection", "freeze")
FAMILY_STARTS = {"rbf": "recommended", "fixed": "recommended_no_rbf", "lqr": "lqr", "pid": "pid",
                 **{f"rbf_{law}": f"recommended_{law}" for law in LAWS}}
LABELS = {"rbf": "RBF adaptive SMC", "fixed": "fixed-gain SMC", "lqr": "LQR + integral", "pid": "cascade PID",
          **{f"rbf_{law}": f"RBF SMC + {law.replace('_', ' ')}" for law in LAWS}}
COLORS = {"rbf": "C0", "fixed": "C1", "lqr": "C2", "pid": "C3",
          **{f"rbf_{law}": f"C{4 + i}" for i, law in enumerate(LAWS)}}


def start_preset(family: str, sc):
    """The documented start of a family; LQR / PID get the scenario's amplitude limits for anti-windup."""
    import jax.numpy as jnp
    import scvjax
    pre = scvjax.get_preset(FAMILY_STARTS[family])
    if family in ("lqr", "pid") and sc.actuators:
        pre = pre._replace(params=pre.params._replace(u_max=jnp.asarray(sc.u_max, float)))
    return pre


def parse_families(text: str, parser) -> list:
    """The families named in a comma-separated ``--families`` value (a parser error otherwise)."""
    fams = [f.strip() for f in text.split(",") if f.strip()]
    bad = [f for f in fams if f not in FAMILY_STARTS]
    if bad or not fams:
        parser.error(f"--families: unknown {bad}; expected some of {','.join(FAMILY_STARTS)}")
    return fams

"""The paper's study setting (Section IV), shared by the main job and the ablation.

Three plants (c_x0 nominal, +10 %, -10 %), an extra 10 % of F_p through D_p, the paper's
reference and x(0); ``run_preset`` runs a preset on the three cases with the public
``scvjax.rollout`` under ``jax.vmap`` (one compiled call).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import scvjax

CASES = (("nominal", 1.0), ("+10%", 1.1), ("-10%", 0.9))  # c_x0 multipliers
DISTURBANCE_FRACTION = 0.1
TRACK_TOL = 0.2  # m: "tracks the reference" = |e_z| < 10 % of the sine amplitude


def run_preset(preset, sim, x0, dist):
    """Run a preset on the three cases in one vmapped call; returns numpy trajectories."""
    nominal = scvjax.PlantParams()
    cx0s = jnp.asarray([nominal.cx0 * m for _, m in CASES])
    scvjax.sim.closed_loop.validate_inputs(nominal, preset.params, x0, scvjax.paper_reference(), dist, preset.config, sim)

    def one(cx0):  # validated once above; the values are tracers here
        return scvjax.rollout(nominal._replace(cx0=cx0), preset.params, x0, reference=scvjax.paper_reference(),
                              disturbance=dist, config=preset.config, sim=sim, check=False)
    out = jax.jit(jax.vmap(one))(cx0s)
    return jax.tree_util.tree_map(np.asarray, out), np.asarray(cx0s)

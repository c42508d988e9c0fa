"""Shared fixtures for the rollout tests: a smooth configuration that does not diverge within 1 s.

The faithful preset leaves the state bounds within ~60 ms (a result, see docs/model.md), so
tests that need a long non-diverging run use no integral term, feedforward, tanh switching
and a small adaptation gain Gamma.
"""
import jax.numpy as jnp

import scvjax

SMOOTH_CONFIG = scvjax.SMCConfig(integral=False, feedforward=True, switching="tanh")


def smooth_params():
    p = scvjax.get_preset("paper").params
    return p._replace(w0=jnp.full(9, 0.5), boundary_layer=jnp.asarray(2.0), eta=jnp.asarray(0.5), Gamma=1e-6 * jnp.eye(2),
                      alpha=jnp.asarray(0.1), xi=jnp.asarray(0.3))


def short_sim(horizon=0.2, **kw):
    return scvjax.SimConfig(horizon=horizon, **kw)

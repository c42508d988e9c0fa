"""Batches of a scenario's samples: drawn from its uncertainty set and started as the scenario starts.

``draw(sc, key, n, spec)`` is ``Scenario.samples``' compiled program: one per (scenario, n, spec),
``sample_scenarios`` followed by ``Scenario.start`` (each sample at its own plant's trim, servos at the
trim inputs, sensors and faults drawn from the key). Drawn eagerly, the ~100 small operations of a
draw would each be compiled on first use (about 4 s before a tuning run's first step).
"""
from __future__ import annotations

import functools

import jax

from scvjax.model.reference import PAPER_X0
from scvjax.study.uncertainty import Samples, UncertaintySpec, sample_scenarios


@functools.partial(jax.jit, static_argnums=(0, 2, 3))
def draw(scenario: "Scenario", key, n: int, spec: UncertaintySpec) -> Samples:
    return scenario.start(sample_scenarios(key, n, spec, x0=PAPER_X0 if scenario.x0 == "trim" else scenario.x0), key)

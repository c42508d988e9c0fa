"""Scenario.authority: can each sample's true plant fly the path within the servo limits at all?"""
import dataclasses

import jax
import numpy as np
import pytest

from scvjax.fault import fault
from scvjax.scenario import get_scenario


def _batch(sc, plants, faults=None):
    s = sc.nominal()
    stack = lambda trees: jax.tree_util.tree_map(lambda *a: np.stack([np.reshape(x, ()) for x in a]), *trees)
    return s._replace(plant=stack(plants), fault=None if faults is None else stack(faults))


def test_nominal_peak_equals_the_scenario_feasibility_and_a_weak_fin_lies_beyond_authority():
    sc = get_scenario("admissible")
    nom = sc.nominal().plant
    p0 = jax.tree_util.tree_map(lambda a: np.reshape(a, ()), nom)
    weak = p0._replace(n=p0.n * 0.8)  # 20 % less fin effectiveness: more deflection for the same lift
    a = sc.authority(_batch(sc, [p0, weak, weak]))
    f = sc.feasibility(p0, n=601)
    np.testing.assert_allclose(a.u_ff_peak[0], f.u_ff_peak, rtol=1e-12)
    assert a.within[0] and not a.within[1]
    assert a.u_ff_peak[1, 0] > sc.u_max[0] > a.u_ff_peak[0, 0]


def test_a_fin_loss_counts_only_from_its_onset():
    sc = get_scenario("admissible")
    p0 = jax.tree_util.tree_map(lambda a: np.reshape(a, ()), sc.nominal().plant)
    early, late = fault(t_fault=0.5, fin_loss=0.3), fault(t_fault=5.9, fin_loss=0.3)
    a = sc.authority(_batch(sc, [p0, p0, p0], [fault(), early, late]))
    assert a.within[0] and not a.within[1]
    # after the dive (3 s) the feedforward is the level trim: a 30 % loss raises it, but far less than mid-dive
    assert a.u_ff_peak[2, 0] >= a.u_ff_peak[0, 0] - 1e-12 and a.u_ff_peak[1, 0] > a.u_ff_peak[2, 0]
    assert np.all(np.isfinite(a.u_ff_rate_peak))  # the jump at the onset is not a rate


def test_n_is_checked_before_any_work():
    sc = get_scenario("sensed")
    with pytest.raises(ValueError, match="Scenario.authority: n must be an int >= 3"):
        sc.authority(None, n=2)

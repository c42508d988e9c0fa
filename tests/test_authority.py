"""Scenario.authority: can each sample's true plant fly the path within the servo limits at all?"""
import dataclasses

import jax
import numpy as np
import pytest

from scvjax.model.fault import fault
from scvjax.study.scenario import get_scenario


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


def test_within_authority_training_samples_are_within_in_draw_order_and_a_hopeless_set_is_refused():
    from tuning.train import TuneConfig, within_authority_samples
    sc = get_scenario("sensed")
    key = jax.random.PRNGKey(3)
    got = within_authority_samples(sc, key, 4, sc.uncertainty)
    cand = sc.samples(key, 16, sc.uncertainty)
    ok = sc.authority(cand).within
    np.testing.assert_array_equal(np.asarray(got.plant.V), np.asarray(cand.plant.V)[np.flatnonzero(ok)[:4]])
    tight = dataclasses.replace(sc, u_max=(0.2, 0.35))  # below the level trim's fin: nothing is within
    with pytest.raises(ValueError, match="TuneConfig.within_authority: only 0 of 16"):
        within_authority_samples(tight, key, 4, sc.uncertainty)
    assert "within_authority" not in TuneConfig().to_dict()  # the default leaves old fingerprints unchanged
    assert TuneConfig(within_authority=True).to_dict()["within_authority"] is True


def test_the_report_gives_rates_within_authority_only_when_some_sample_lies_beyond():
    from collections import namedtuple
    from types import SimpleNamespace
    from tuning.report import report_markdown, summarize
    M = namedtuple("M", "rms_z_settled in_validity u_sq_int")
    out = SimpleNamespace(diverged=np.array([False, False, True, False]),
                          metrics=M(np.array([0.01, 0.2, np.nan, 0.01]), np.array([True, True, False, True]),
                                   np.ones((4, 2))))
    terms = SimpleNamespace(cost=np.ones(4))
    assert "authority_rate" not in summarize(out, terms, 1.0, tol=0.05, within=np.ones(4, bool))
    d = summarize(out, terms, 1.0, tol=0.05, within=np.array([True, True, False, False]))
    assert d["authority_rate"] == 0.5 and d["stable_rate_within_authority"] == 1.0
    assert d["success_rate_within_authority"] == 0.5 and d["validity_rate_within_authority"] == 1.0
    sc = get_scenario("sensed").to_dict()
    rep = dict(before=d, after=d, scenario=sc, horizon_s=6, dt_s=1e-3, rms_window_start_s=3, holdout_samples=4,
               holdout_seed=1, switching="sat", aggregation="cvar", improvement=1.0, effort_ratio=None)
    assert "50.0% of the held-out samples lie beyond the servos' authority" in report_markdown(rep, "cmd")


def test_the_comparison_table_gives_each_family_its_rates_within_authority():
    from experiments.compare_controllers import authority_note
    tuned = dict(authority_rate=0.92, success_rate_within_authority=0.995, stable_rate_within_authority=1.0,
                 validity_rate_within_authority=None)
    note = authority_note(dict(within_authority=True, families={"lqr": dict(tuned=tuned), "pid": dict(tuned={})}))
    assert "8.0% of the held-out samples lie beyond" in note and "`--within-authority`" in note
    assert "| LQR + integral | 99.5% | 100.0% | undefined |" in note and "cascade PID" not in note
    assert authority_note(dict(families={"lqr": dict(tuned={})})) == ""

"""The studies of the sensed scenario (experiments.noise_frontier, experiments.uncertainty_classes) on a
short version of it: schemas, refusals, and the numbers' sense."""
import dataclasses
import json
from pathlib import Path

import pytest

from scvjax.study.scenario import get_scenario

ROOT = Path(__file__).resolve().parents[1]
RBF = ROOT / "docs/configs/sensed_start_rbf.json"  # flies the nominal sensed plant


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    p = tmp_path_factory.mktemp("sc") / "short_sensed.json"
    dataclasses.replace(get_scenario("sensed"), name="short_sensed", horizon=2.5, settle_time=2.2).save(p)
    return p


def test_noise_frontier_schema_and_refusals(short, tmp_path, capsys):
    from experiments import noise_frontier
    out = tmp_path / "nf"
    argv = ["--scenario", str(short), "--out", str(out), "--samples", "2", "--scales", "0", "2",
            "--no-default-entries", "--entry", f"rbf={RBF}", "--entry", f"rbf_dz={RBF}:dead_zone"]
    assert noise_frontier.main(argv) == 0
    res = json.loads((out / "frontier.json").read_text())
    assert [r["entry"] for r in res["rows"]] == ["rbf", "rbf", "rbf_dz", "rbf_dz"]
    assert set(res["flies_up_to"]) == {"rbf", "rbf_dz"} == set(res["flies_up_to_within_authority"])
    assert 0.0 < res["authority_rate"] <= 1.0
    assert all(r["success_rate_within_authority"] is not None for r in res["rows"])
    for r in res["rows"]:
        assert 0.0 <= r["stable_rate"] <= 1.0 and r["samples"] == 2
    assert (out / "frontier.png").exists() and "| entry |" in (out / "frontier.md").read_text()
    with pytest.raises(SystemExit):             # an earlier frontier is kept
        noise_frontier.main(argv)
    assert "pass --overwrite" in capsys.readouterr().err
    with pytest.raises(SystemExit):             # a scenario without sensors has nothing to scale
        noise_frontier.main(["--scenario", "admissible", "--out", str(tmp_path / "x"), "--no-default-entries",
                             "--entry", f"rbf={RBF}"])
    assert "no sensor suite" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        noise_frontier.main(["--out", str(tmp_path / "y"), "--entry", f"a={RBF}:nolaw"])
    assert "unknown robust law 'nolaw'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_uncertainty_classes_schema_and_ranges(short, tmp_path, capsys):
    from experiments import uncertainty_classes as uc
    out = tmp_path / "uc"
    argv = ["--scenario", str(short), "--out", str(out), "--samples", "2", "--points", "3",
            "--classes", "cx0_rel", "fin_loss"]
    assert uc.main(argv) == 0
    res = json.loads((out / "classes.json").read_text())
    assert set(res["ranges"]) == {"cx0_rel", "fin_loss"}
    vals = [r["value"] for r in res["rows"] if r["cls"] == "fin_loss"]
    assert vals == [0.0, 0.4, 0.8]
    nominal = [r for r in res["rows"] if r["value"] == 0.0]
    assert all(r["stable_rate"] == 1.0 for r in nominal)       # these gains fly the nominal plant
    assert res["ranges"]["cx0_rel"]["stable"][0] <= 0.0 <= res["ranges"]["cx0_rel"]["stable"][1]
    with pytest.raises(SystemExit):
        uc.main(argv[:-3] + ["--points", "4"])
    assert "--points: must be an odd int" in capsys.readouterr().err


def test_interval_around_nominal():
    from scvjax.study.sweep import interval_around_zero as interval
    assert interval([-1, -0.5, 0, 0.5, 1], [False, True, True, True, False]) == [-0.5, 0.5]
    assert interval([-1, 0, 1], [True, False, True]) is None


def test_planing_recovery_helpers_and_refusals(tmp_path, capsys):
    import math
    import jax
    import numpy as np
    from experiments import planing_recovery as pr
    assert pr.recovery_limit([0.0, 1.0, 2.0], [True, True, False]) == 1.0
    assert pr.recovery_limit([0.0, 1.0], [False, True]) is None
    sc = get_scenario("sensed")
    open_ = pr.loop_scenario(sc, (False, False, False, "true state"))
    assert open_.u_max == (math.inf, math.inf) and open_.tau == (0.0, 0.0) and not open_.sensing.active
    assert pr.loop_scenario(sc, (False, False, False, "no latency")).sensing.latency == 0
    assert pr.loop_scenario(sc, (False, False, False, "full rate")).sensing.control_every == 1
    kept = pr.loop_scenario(sc, (True, False, True, "kept"))
    assert kept.u_max == sc.u_max and kept.rate_max == (math.inf, math.inf) and kept.sensing == sc.sensing
    s = pr.grid_samples(sc, [(0.0, 0.0), (2.0, 0.3)], 3, jax.random.PRNGKey(1))
    x0 = np.asarray(s.x0)
    np.testing.assert_allclose(x0[3:, 2] - x0[:3, 2], 2.0)  # the same starts, w offset by the cell's w0
    np.testing.assert_allclose(np.asarray(s.disturbance.planing_fraction), [0, 0, 0, 0.3, 0.3, 0.3])
    for a, b in zip(jax.tree_util.tree_leaves(s.sensors), jax.tree_util.tree_leaves(s.sensors)):
        np.testing.assert_array_equal(np.asarray(a)[:3], np.asarray(b)[3:])  # the same sensor realisations
    assert pr.growth_rate(sc, 0.0) < 1.0 < 100.0 < pr.growth_rate(sc, 2.0)  # the planing region's instability
    for argv, flag in ((["--w0", "2", "1"], "--w0"), (["--planing-fraction", "-1"], "--planing-fraction"),
                       (["--samples", "0"], "--samples"), (["--gains", str(tmp_path / "none.json")], "--gains")):
        with pytest.raises(SystemExit):
            pr.main(argv + ["--out", str(tmp_path / "o")])
        assert flag in capsys.readouterr().err


@pytest.mark.slow  # ~40 s: 6 loop configurations of a short sensed run
def test_planing_recovery_end_to_end(short, tmp_path):
    from experiments import planing_recovery as pr
    out = tmp_path / "pr"
    assert pr.main(["--scenario", str(short), "--gains", str(RBF), "--w0", "0", "2.5", "--planing-fraction", "0",
                    "--samples", "1", "--out", str(out)]) == 0
    res = json.loads((out / "planing.json").read_text())
    assert len(res["rows"]) == 2 * len(pr.LOOPS) and len(res["limits"]) == len(pr.LOOPS)
    assert all(0.0 <= r["stable_rate"] <= 1.0 for r in res["rows"])
    assert (out / "planing.png").exists() and "| loop | gains | recovery limit |" in (out / "planing.md").read_text()


def test_authority_study_schema_and_refusals(tmp_path, capsys):
    from experiments import authority
    out = tmp_path / "au"
    assert authority.main(["--scenarios", "sensed_faults", "--samples", "12", "--out", str(out)]) == 0
    res = json.loads((out / "authority.json").read_text())
    (r,) = res["rows"]
    assert r["scenario"] == "sensed_faults" and len(r["fin_ff_peak_rad"]) == 12
    fin_beyond = sum(x > r["u_max_rad"] for x in r["fin_ff_peak_rad"]) / 12  # beyond by the fin's amplitude
    assert r["beyond_amplitude_rate"] >= fin_beyond and r["within_rate"] <= 1.0 - fin_beyond
    assert r["within_rate"] >= 1.0 - r["beyond_amplitude_rate"] - r["beyond_rate_rate"]
    assert {"fin_loss", "t_fault", "n_rel"} <= set(r["by_class"]) and "planing_fraction" not in r["by_class"]
    assert (out / "authority.png").exists() and "| sensed_faults |" in (out / "authority.md").read_text()
    with pytest.raises(SystemExit):
        authority.main(["--samples", "0", "--out", str(tmp_path / "x")])
    assert "--samples" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        authority.main(["--scenarios", "nowhere", "--out", str(tmp_path / "x")])
    assert "--scenarios" in capsys.readouterr().err

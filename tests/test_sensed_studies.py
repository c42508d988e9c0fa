"""The studies of the sensed scenario (experiments.noise_frontier, experiments.uncertainty_classes) on a
short version of it: schemas, refusals, and the numbers' sense."""
import dataclasses
import json
from pathlib import Path

import pytest

from scvjax.study.scenario import get_scenario

ROOT = Path(__file__).resolve().parents[1]
RBF = ROOT / "docs/figures/controllers/admissible/rbf/gains.json"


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
    assert set(res["flies_up_to"]) == {"rbf", "rbf_dz"}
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

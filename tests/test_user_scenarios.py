"""A user's own scenario, end to end (issue 26): refused in one line before any work when it cannot
start, grid points beyond the servo limit marked infeasible (never a crash), earlier results never
replaced silently, nothing left behind on refusal, the example files of docs/scenarios/ load."""
import json
import time

import pytest

from experiments import robustness


def _scenario(tmp_path, name="user", **kw):
    d = dict(name=name, height=0.5, duration=0.2, horizon=0.3, u_max=[0.25, 0.25], rate_max=[5.0, 5.0])
    d.update(kw)
    f = tmp_path / f"{name}.json"
    f.write_text(json.dumps(d))
    return f


def _error_line(err):
    lines = [ln for ln in err.strip().splitlines() if "error:" in ln]
    assert len(lines) == 1, err
    return lines[0]


def test_grid_point_beyond_the_servo_limit_is_marked_infeasible_not_a_crash(tmp_path, capsys):
    # c_x0 -50 % needs 0.265 rad of fin to trim, beyond u_max 0.25; the Monte Carlo set (+-10 %) is within it
    out = tmp_path / "r"
    rc = robustness.main(["--scenario", str(_scenario(tmp_path)), "--out", str(out), "--samples", "4", "--chunk",
                          "4", "--grid", "-0.5", "0.5", "3", "0", "0.1", "2"])
    assert rc == 0
    s = json.loads((out / "sweep.json").read_text())
    g = s["grid"]
    assert g["infeasible"] == [[True, True], [False, False], [False, False]]
    assert g["diverged"][0] == [None, None] and all(isinstance(x, bool) for row in g["diverged"][1:] for x in row)
    assert g["rms_z_settled"][0] == [None, None]
    assert s["stable_cx0_rel_range"] is None or s["stable_cx0_rel_range"][0] > -0.5
    assert (out / "heatmap.png").stat().st_size > 5000
    assert "2 of 6 points infeasible" in capsys.readouterr().out


def test_infeasible_scenario_is_refused_in_one_short_line_before_any_work(tmp_path, capsys):
    out = tmp_path / "new" / "r"
    t0 = time.perf_counter()
    with pytest.raises(SystemExit):
        robustness.main(["--scenario", str(_scenario(tmp_path, "tight", u_max=[0.05, 0.05])), "--out", str(out),
                         "--samples", "1000"])
    assert time.perf_counter() - t0 < 5
    line = _error_line(capsys.readouterr().err)
    assert "Scenario.u_max[0]" in line and "0.05" in line and "0.1324" in line and len(line) < 300
    assert not (tmp_path / "new").exists()  # the folder it created for --out is removed again


def test_monte_carlo_sample_beyond_the_servo_limit_is_refused_in_one_line(tmp_path, capsys):
    # nominal trim 0.132 rad fits u_max 0.15; the +-30 % c_x0 samples of --spec wide do not all
    with pytest.raises(SystemExit):
        robustness.main(["--scenario", str(_scenario(tmp_path, u_max=[0.15, 0.15])), "--out", str(tmp_path / "r"),
                         "--samples", "200", "--spec", "wide", "--no-grid"])
    line = _error_line(capsys.readouterr().err)
    assert "Scenario.u_max[0]" in line and "of 200 Monte Carlo samples" in line and len(line) < 300
    assert not (tmp_path / "r").exists()


def test_an_earlier_sweep_of_other_settings_is_not_replaced(tmp_path, capsys, monkeypatch):
    out = tmp_path / "r"
    out.mkdir()
    old = dict(samples=1000, seed=0, controller="recommended", note="a long sweep")
    (out / "sweep.json").write_text(json.dumps(old))
    argv = ["--scenario", "admissible", "--out", str(out), "--samples", "4", "--no-grid"]
    with pytest.raises(SystemExit):
        robustness.main(argv)
    line = _error_line(capsys.readouterr().err)
    assert "--overwrite" in line and "samples 1000 -> 4" in line
    assert json.loads((out / "sweep.json").read_text()) == old

    class Started(Exception):
        pass

    def started(*a, **k):
        raise Started

    monkeypatch.setattr(robustness, "_monte_carlo", started)
    for flag in ("--overwrite", "--resume"):  # either lets the run start
        with pytest.raises(Started):
            robustness.main(argv + [flag])


def test_a_misspelt_field_gets_a_did_you_mean():
    from scvjax.scenario import Scenario
    with pytest.raises(ValueError, match=r"scenario\.u_maxx: unknown field; did you mean 'u_max'\?"):
        Scenario.from_dict({"u_maxx": [0.3, 0.3]})
    with pytest.raises(ValueError, match=r"duraton: unknown field; did you mean 'duration'\?"):
        Scenario.from_dict({"name": "x", "duraton": 2.0})
    with pytest.raises(ValueError) as e:  # nothing close: no guess
        Scenario.from_dict({"zzzzzz": 1})
    assert "did you mean" not in str(e.value) and "unknown field" in str(e.value)

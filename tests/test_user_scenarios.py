"""A user's own scenario, end to end: refused in one line before any work when it cannot
start, grid points beyond the servo limit marked infeasible (never a crash), earlier results never
replaced silently, nothing left behind on refusal, the example files of docs/scenarios/ load."""
import json
import time

import pytest

from pathlib import Path

from experiments import robustness

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "docs" / "scenarios"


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
    from scvjax.study.scenario import Scenario
    with pytest.raises(ValueError, match=r"scenario\.u_maxx: unknown field; did you mean 'u_max'\?"):
        Scenario.from_dict({"u_maxx": [0.3, 0.3]})
    with pytest.raises(ValueError, match=r"duraton: unknown field; did you mean 'duration'\?"):
        Scenario.from_dict({"name": "x", "duraton": 2.0})
    with pytest.raises(ValueError) as e:  # nothing close: no guess
        Scenario.from_dict({"zzzzzz": 1})
    assert "did you mean" not in str(e.value) and "unknown field" in str(e.value)


def _summary(rng, n=4, diverged=(), robust=1.0):
    from types import SimpleNamespace
    import numpy as np
    from scvjax.sim.metrics import Metrics
    from tuning.report import summarize
    two = ("u_max_abs", "u_abs_int", "u_sq_int", "u_tv", "u_excess_sq", "rate_max_abs", "u_dev_sq_int",
           "u_rate_sq_int", "rate_rms_settled")
    m = {f: rng.uniform(0.01, 0.2, (n, 2) if f in two else (n,)) / 3.0 for f in Metrics._fields}
    m["u_max_abs"] = np.stack([np.full(n, 0.3123456789012345), np.full(n, 0.0442)], -1)  # sum 0.3565 > 0.35
    m["in_validity"] = np.ones(n, bool)
    m["reached"] = np.ones(n, bool)
    div = np.zeros(n, bool)
    div[list(diverged)] = True
    out = SimpleNamespace(metrics=Metrics(**m), diverged=div)
    return summarize(out, SimpleNamespace(cost=np.full(n, robust)), robust, tol=0.01)


def _rep(before, after):
    from scvjax.study.scenario import ADMISSIBLE
    return dict(before=before, after=after, scenario=ADMISSIBLE.to_dict(), horizon_s=6.0, dt_s=0.001,
                rms_window_start_s=3.0, holdout_samples=4, holdout_seed=1, switching="tanh", aggregation="cvar",
                improvement=before["robust_cost"] / after["robust_cost"], effort_ratio=1.0)


def test_report_rows_per_input_escaped_short_numbers_and_no_none_rows():
    import re
    import numpy as np
    from tuning.report import report_markdown
    rng = np.random.default_rng(0)
    md = report_markdown(_rep(_summary(rng, robust=2.0), _summary(rng, robust=1.0)), "python -m tuning")
    assert "| u_max_abs (fin) | 0.3123 |" in md and "| u_max_abs (cavitator) | 0.0442 |" in md
    assert "0.3565" not in md and "| u_max_abs |" not in md  # no row that sums the inputs unnamed
    assert "None" not in md
    for num in re.findall(r"\d+\.\d+", md):  # at most 4 significant digits
        assert len(num.replace(".", "").lstrip("0")) <= 4, num
    for line in md.splitlines():  # every bar of a table row is a cell border or escaped
        if line.startswith("|"):
            assert "\\|u\\|" in line or "|u|" not in line
            assert "|theta|" not in line and "|rate|" not in line.replace("\\|rate\\|", "")
    assert "\\|u\\|" in md
    assert "worse than the start" not in md
    # every stable sample gone after tuning: no [None, None] peak rows, the verdict leads
    md = report_markdown(_rep(_summary(rng, robust=1.0), _summary(rng, diverged=range(4), robust=5.0)), "cmd")
    assert "None" not in md and "[None" not in md
    first = [ln for ln in md.splitlines()[1:] if ln.strip()][0]
    assert "tuned gains are worse than the start" in first
    # more divergences alone also make it worse, even at a lower robust cost
    md = report_markdown(_rep(_summary(rng, robust=2.0), _summary(rng, diverged=[0], robust=1.0)), "cmd")
    assert "tuned gains are worse than the start" in [ln for ln in md.splitlines()[1:] if ln.strip()][0]


# ---- the example scenarios of docs/scenarios/ ----------------------------------------------------------
from pathlib import Path  # noqa: E402

EXAMPLES = Path(__file__).resolve().parent.parent / "docs" / "scenarios"


def test_every_example_scenario_loads_round_trips_and_is_documented():
    from scvjax.study.scenario import Scenario, get_scenario
    files = sorted(EXAMPLES.glob("*.json"))
    assert {f.stem for f in files} == {"short_dive", "slow_servos", "infeasible_tight_fins"}
    readme = (EXAMPLES / "README.md").read_text()
    for f in files:
        sc = get_scenario(str(f))
        assert sc.name == f.stem and f"`{f.name}`" in readme
        assert Scenario.from_dict(sc.to_dict()) == sc
        feasible = f.stem != "infeasible_tight_fins"
        assert sc.feasibility().within_amplitude == feasible and sc.feasibility().within_rate
    from scvjax.study.scenario import ADMISSIBLE
    import dataclasses
    for name in (f.name for f in dataclasses.fields(ADMISSIBLE)):  # every field explained
        assert f"`{name}`" in readme, name


def test_the_infeasible_example_is_refused_by_robustness_in_one_line_within_5_s(tmp_path, capsys):
    out = tmp_path / "r"
    t0 = time.perf_counter()
    with pytest.raises(SystemExit) as e:
        robustness.main(["--scenario", str(EXAMPLES / "infeasible_tight_fins.json"), "--out", str(out)])
    assert time.perf_counter() - t0 < 5 and e.value.code == 2
    line = _error_line(capsys.readouterr().err)
    assert "Scenario.u_max[0] (fin) is 0.05 rad" in line and "needs up to 0.1324 rad" in line
    assert not out.exists()


@pytest.mark.slow  # ~1.5 min: the default grid (41 x 5) on both feasible examples, short horizons
def test_robustness_writes_sweep_json_for_the_feasible_examples_with_the_default_grid(tmp_path):
    for name in ("short_dive", "slow_servos"):
        out = tmp_path / name
        assert robustness.main(["--scenario", str(EXAMPLES / f"{name}.json"), "--out", str(out), "--samples", "8",
                                "--chunk", "256", "--horizon", "0.5"]) == 0
        s = json.loads((out / "sweep.json").read_text())
        assert len(s["grid"]["infeasible"]) == 41 and (out / "heatmap.png").exists()
        if name == "slow_servos":  # c_x0 -50 % needs 0.265 rad of fin to trim, beyond 0.25
            assert s["grid"]["infeasible"][0] == [True] * 5 and not any(s["grid"]["infeasible"][20])


def test_robustness_refuses_preset_with_gains(tmp_path, capsys):
    with pytest.raises(SystemExit):
        robustness.main(["--out", str(tmp_path / "r"), "--preset", "lqr", "--gains", "g.json", "--samples", "2"])
    assert "--preset: given with --gains" in capsys.readouterr().err and not (tmp_path / "r").exists()


def test_ctrl_c_in_robustness_is_one_line_and_resumable(tmp_path, capsys, monkeypatch):
    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(robustness, "_monte_carlo", interrupted)
    with pytest.raises(SystemExit) as e:
        robustness.main(["--out", str(tmp_path / "r"), "--samples", "2", "--no-grid"])
    assert e.value.code == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("interrupted:") and "--resume" in err[-1] and "Traceback" not in "".join(err)


def test_tuning_refuses_an_infeasible_scenario_in_one_line_and_leaves_nothing(tmp_path, capsys):
    # the tuner checks the level trim against the servo limits before any tuning (it ran 147 s to
    # 256/256 diverged before)
    from tuning.__main__ import main
    out = tmp_path / "t"
    t0 = time.perf_counter()
    rc = main(["--scenario", str(SCEN / "infeasible_tight_fins.json"), "--out", str(out), "--no-progress"])
    assert rc == 2 and time.perf_counter() - t0 < 30
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "Scenario.u_max[0] (fin) is 0.05 rad" in err[0]
    assert "give u_max[0] >=" in err[0]
    assert not out.exists()


def test_tuning_help_states_each_default_once_and_refuses_preset_with_gains(capsys):
    from tuning.__main__ import main
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    assert "(default: None)" not in text and "``" not in text
    assert "(default 200" in text or "default 200" in text
    with pytest.raises(SystemExit):
        main(["--preset", "lqr", "--gains", str(ROOT / "docs/figures/admissible/gains.json"), "--out", "/tmp/x"])
    assert "--preset: conflicts with --gains" in capsys.readouterr().err


def test_compare_controllers_refuses_an_infeasible_scenario_before_any_work(tmp_path, capsys):
    from experiments import compare_controllers
    with pytest.raises(SystemExit):
        compare_controllers.main(["--scenario", str(SCEN / "infeasible_tight_fins.json"), "--out",
                                  str(tmp_path / "c"), "--quick"])
    assert "Scenario.u_max[0] (fin) is 0.05 rad" in _error_line(capsys.readouterr().err)
    assert not (tmp_path / "c").exists()


@pytest.mark.slow  # 40 s: a tuning run's compilation
def test_ctrl_c_during_the_held_out_evaluation_of_tuning_is_one_line(tmp_path, capsys, monkeypatch):
    import tuning.report as rp
    from tuning.__main__ import main

    def interrupt(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(rp, "compare", interrupt)
    out = tmp_path / "t"
    rc = main(["--out", str(out), "--steps", "2", "--batch", "2", "--horizon", "0.05", "--holdout", "2",
               "--patience", "0", "--no-progress", "--population", "1"])
    assert rc == 130 and (out / "gains.json").exists()
    err = capsys.readouterr().err
    assert "Traceback" not in err and "interrupted during the held-out evaluation" in err

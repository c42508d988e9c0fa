"""The experiments run end to end on short horizons and write what they promise."""
import json

import pytest

from experiments import reproduce_paper


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    rc = reproduce_paper.main(["--out", str(out), "--horizon", "2.5", "--dt", "0.002"])
    assert rc == 0
    return out


FIGS = ["fig04_depth.png", "fig05_error.png", "fig06_states.png", "fig07_planing.png", "fig08_switching.png",
        "fig09_gamma.png", "fig10_11_control.png", "fig12_estimates.png"]


def test_writes_every_file(paper_run):
    for preset in ("paper", "recommended"):
        for f in FIGS:
            p = paper_run / preset / f
            assert p.exists() and p.stat().st_size > 5000, p
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (paper_run / "paper" / "divergence_zoom.png").exists()  # the faithful preset diverges
    assert (paper_run / "summary.md").read_text().startswith("# Reproduction")


def test_summary_schema_and_claims_come_from_runs(paper_run):
    s = json.loads((paper_run / "summary.json").read_text())
    assert set(s) >= {"settings", "runs", "claims"}
    assert len(s["runs"]) == 2 * 2 * 3  # presets x controllers x cases
    for r in s["runs"]:
        assert set(r) >= {"preset", "controller", "case", "cx0", "diverged", "metrics"}
        assert r["controller"] in ("rbf", "fixed") and r["case"] in ("nominal", "+10%", "-10%")
        assert set(r["metrics"]) >= {"iae_z", "ise_z", "itae_z", "reach_time", "rms_z_settled", "u_max_abs", "u_tv"}
    keys = {(c["preset"], c["key"]) for c in s["claims"]}
    assert keys == {(p, k) for p in ("paper", "recommended") for k in reproduce_paper.CRITERIA}
    for c in s["claims"]:
        assert set(c) >= {"claim", "preset", "measured", "holds"}
        assert isinstance(c["holds"], bool)
    # Claims are computed, not written: the faithful preset diverges, so nothing of it holds,
    # and the track claim matches the runs' own reach metric.
    paper_runs = [r for r in s["runs"] if r["preset"] == "paper" and r["controller"] == "rbf"]
    assert all(r["diverged"] for r in paper_runs)
    assert not any(c["holds"] for c in s["claims"] if c["preset"] == "paper")
    rec = {r["case"]: r for r in s["runs"] if r["preset"] == "recommended" and r["controller"] == "rbf"}
    track = next(c for c in s["claims"] if c["preset"] == "recommended" and c["key"] == "track")
    for case, r in rec.items():
        want = r["metrics"]["reach_time"] if r["metrics"]["reached"] else None
        assert track["measured"]["reach_time_s"][case] == pytest.approx(want) if want is not None else \
            track["measured"]["reach_time_s"][case] is None
    assert track["holds"] == all(r["metrics"]["reached"] and r["metrics"]["reach_time"] <= 1.5 for r in rec.values())


def test_cli_rejects_bad_flags(tmp_path, capsys):
    for argv, msg in ((["--horizon", "-1"], "--horizon"), (["--dt", "0"], "--dt"), (["--preset", "nope"], "--preset"),
                      (["--gains", str(tmp_path / "missing.json")], "--gains")):
        with pytest.raises(SystemExit):
            reproduce_paper.main(["--out", str(tmp_path)] + argv)
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "summary.json").exists()


@pytest.mark.slow  # 35 s; the main job itself runs in the paper_run fixture
def test_gains_file_runs_as_extra_preset(tmp_path):
    import scvjax
    from scvjax.control.gains_io import save_gains
    g = tmp_path / "g.json"
    save_gains(g, scvjax.get_preset("recommended")._replace(name="mine"))
    rc = reproduce_paper.main(["--out", str(tmp_path / "o"), "--horizon", "2.5", "--dt", "0.005", "--preset",
                               "recommended", "--gains", str(g)])
    assert rc == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    mine = [r for r in s["runs"] if r["preset"] == "mine"]
    ref = [r for r in s["runs"] if r["preset"] == "recommended"]
    assert len(mine) == 6
    for a, b in zip(mine, ref):
        assert a["metrics"]["iae_z"] == b["metrics"]["iae_z"]  # same gains, same result


def test_main_job_has_the_admissible_part(paper_run):
    s = json.loads((paper_run / "summary.json").read_text())
    adm = s["admissible"]
    assert adm is not None and {c["key"] for c in adm["claims"]} == {"dive", "track", "converge", "coincide",
                                                                       "smaller_input", "admissible"}
    assert len(adm["runs"]) == 6
    assert (paper_run / "admissible" / "admissible_fig.png").stat().st_size > 5000
    assert "## Under admissible actuators" in (paper_run / "summary.md").read_text()
    assert "Does the RBF network earn its place?" in (paper_run / "summary.md").read_text()


@pytest.mark.slow  # ~2 min; the default suite checks the frontier's flag validation (test_frontier_rejects_bad_flags)
def test_quick_frontier_writes_its_schema(tmp_path):
    from experiments import frontier
    out = tmp_path / "f"
    assert frontier.main(["--quick", "--out", str(out), "--no-progress"]) == 0
    s = json.loads((out / "frontier.json").read_text())
    assert set(s) >= {"cells", "frontier", "settings", "wall_s", "devices", "fly_threshold"}
    assert len(s["cells"]) == 4  # 2 amplitude limits x 1 rate x 1 duration x {rbf, fixed}
    for c in s["cells"]:
        assert set(c) >= {"U", "rate_max", "duration", "family", "success_rate", "stable_rate", "validity_rate",
                          "rms_z_settled_median", "planing_time_median", "tune_wall_s", "warm_start"}
        assert 0 <= c["success_rate"] <= 1
    assert [c["warm_start"] is not None for c in s["cells"] if c["family"] == "rbf"] == [False, True]
    assert set(s["frontier"]["3"]) == {"rbf", "fixed"}
    # the quick cells include the admissible dive (U 0.35, R 10, T 3 s): at least one cell flies
    assert any(c["success_rate"] >= frontier.FLY_RATE for c in s["cells"])
    assert any(f["smallest_u_max"] is not None for f in s["frontier"]["3"].values())
    for f in ("success.png", "tracking.png", "validity.png", "planing.png", "frontier.png", "rbf_vs_fixed.png"):
        assert (out / f).stat().st_size > 3000, f
    # resume: finished cells are read back, not recomputed
    before = {c["U"]: c["tune_wall_s"] for c in s["cells"]}
    assert frontier.main(["--quick", "--out", str(out), "--no-progress", "--resume"]) == 0
    s2 = json.loads((out / "frontier.json").read_text())
    assert {c["U"]: c["tune_wall_s"] for c in s2["cells"]} == before


def test_frontier_rejects_bad_flags(tmp_path, capsys):
    from experiments import frontier
    for argv, msg in ((["--u-max", "-1"], "--u-max"), (["--budget-mode", "equal", "--steps", "0"], "--steps"),
                      (["--max-steps", "0"], "--max-steps"), (["--horizon-pad", "0"], "--horizon-pad")):
        with pytest.raises(SystemExit):
            frontier.main(["--out", str(tmp_path / "f")] + argv)
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "f" / "frontier.json").exists()


def test_compare_and_pareto_reject_bad_flags_before_any_work(tmp_path, capsys):
    from experiments import compare_controllers, pareto
    for mod, argv, msg in ((compare_controllers, ["--families", "rbf,bogus"], "--families"),
                           (compare_controllers, ["--budget-mode", "equal", "--budget-s", "0"], "--budget-s"),
                           (compare_controllers, ["--val-batch", "0"], "--val-batch"),
                           (compare_controllers, ["--budget-mode", "equal", "--steps-from",
                                                  str(tmp_path / "none.json")], "--steps-from"),
                           (pareto, ["--factors", "1", "0.1", "3"], "--factors"),
                           (pareto, ["--budget-mode", "equal", "--steps", "0"], "--steps")):
        with pytest.raises(SystemExit):
            mod.main(["--out", str(tmp_path / "o")] + argv)
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(SystemExit):
        compare_controllers.main(["--out", str(tmp_path / "file")])
    assert "--out" in capsys.readouterr().err


@pytest.mark.slow  # 4-5 min: four families probed, tuned and evaluated
def test_quick_compare_controllers_writes_its_table(tmp_path):
    from experiments import compare_controllers
    assert compare_controllers.main(["--out", str(tmp_path), "--quick"]) == 0
    res = json.loads((tmp_path / "compare.json").read_text())
    assert set(res["families"]) == {"rbf", "fixed", "lqr", "pid"}
    for r in res["families"].values():
        assert r["steps"] >= 5 and r["tuned"]["stable_rate"] is not None
        assert "fin_rate_rms_settled_median" in r["tuned"]
    for f in ("compare.md", "tradeoff.png", "stability.png", "nominal.png"):
        assert (tmp_path / f).exists()


@pytest.mark.slow  # 2-3 min
def test_quick_pareto_writes_its_fronts(tmp_path):
    from experiments import pareto
    assert pareto.main(["--out", str(tmp_path), "--quick", "--families", "lqr,pid"]) == 0
    res = json.loads((tmp_path / "pareto.json").read_text())
    assert [len(r["points"]) for r in res["families"].values()] == [3, 3]
    assert (tmp_path / "pareto.png").exists()


def test_tuning_seeds_collects_runs_and_refuses_mixed_settings(tmp_path, capsys):
    import json
    import shutil
    from pathlib import Path
    from experiments import tuning_seeds
    src = Path(__file__).resolve().parent.parent / "docs" / "figures" / "tuning_seeds"
    out = tmp_path / "seeds"
    for s in (6, 7):  # committed runs: collected, not rerun
        shutil.copytree(src / "continuation" / f"seed_{s}", out / f"seed_{s}")
    # seed 6 made a failed run: its report's tuned gains replaced by its start, which diverges on every sample
    rep6 = json.loads((out / "seed_6" / "report.json").read_text())
    assert rep6["before"]["diverged"] == rep6["before"]["samples"] == 256
    (out / "seed_6" / "report.json").write_text(json.dumps(dict(rep6, after=rep6["before"])))
    assert tuning_seeds.main(["--out", str(out), "--seeds", "6", "7", "--", "--limit-schedule", "3", "1.5", "1"]) == 0
    res = json.loads((out / "seeds.json").read_text())
    assert [r["seed"] for r in res["runs"]] == [6, 7]
    assert [r["diverged"] for r in res["runs"]] == [256, 0] and res["runs_without_divergence"] == 1
    assert res["runs"][0]["rms_z_settled_median_m"] is None  # undefined for a run with no stable sample
    assert res["rms_worst_over_best"] is None and res["runs_success_995"] == 1  # the spread is undefined then
    assert res["runs"][1]["validity_rate"] == 1.0 and max(res["runs"][1]["u_peak_rad"]) <= 0.35  # the servo limit
    assert "**1 / 2**" in (out / "seeds.md").read_text()
    shutil.copytree(src / "default" / "seed_3", out / "seed_3")  # other settings: refused
    assert tuning_seeds.main(["--out", str(out), "--seeds", "6", "3", "--", "--limit-schedule", "3", "1.5", "1"]) == 2
    assert "other settings" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        tuning_seeds.main(["--out", str(out), "--", "--seed", "4"])


# ---- outputs checked first, never overwritten silently, nothing left behind ------------------------

def _no_run(monkeypatch, module, name):
    class Started(Exception):
        pass

    def started(*a, **k):
        raise Started(name)
    monkeypatch.setattr(module, name, started)
    return Started


def test_lqr_anchor_checks_its_output_before_running(tmp_path, capsys, monkeypatch):
    import os
    from experiments import lqr_anchor as la
    Started = _no_run(monkeypatch, la, "simulate_lqr")
    f = tmp_path / "existing.txt"
    f.write_text("x")
    with pytest.raises(SystemExit):
        la.main(["--out", str(f)])
    assert "exists and is not a folder" in capsys.readouterr().err and f.read_text() == "x"
    d = tmp_path / "earlier"
    d.mkdir()
    (d / "lqr_anchor.json").write_text("{}")
    with pytest.raises(SystemExit):
        la.main(["--out", str(d)])
    assert "--overwrite" in capsys.readouterr().err and (d / "lqr_anchor.json").read_text() == "{}"
    with pytest.raises(Started):  # --overwrite lets it run
        la.main(["--out", str(d), "--overwrite"])
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, m, **k: False if str(p) == str(ro) else real(p, m, **k))
    with pytest.raises(SystemExit):  # a read-only folder (root ignores the mode bits, so os.access says so)
        la.main(["--out", str(ro / "sub")])
    err = capsys.readouterr().err
    assert [ln for ln in err.splitlines() if "error:" in ln] == [f"{la.build_parser().prog}: error: --out: {ro} is "
                                                                 "not writable"]
    assert not (ro / "sub").exists()


def test_benchmark_refuses_an_existing_json_unless_overwrite(tmp_path, capsys, monkeypatch):
    from experiments.benchmarks import benchmark
    Started = _no_run(monkeypatch, benchmark, "cpu_peak")
    f = tmp_path / "existing.json"
    f.write_text("{}")
    with pytest.raises(SystemExit):
        benchmark.main(["--quick", "--json", str(f)])
    assert "--json" in capsys.readouterr().err and f.read_text() == "{}"
    with pytest.raises(Started):
        benchmark.main(["--quick", "--json", str(f), "--overwrite"])
    with pytest.raises(Started):
        benchmark.main(["--quick", "--json", str(tmp_path / "new.json")])


def test_a_refusing_cli_leaves_no_empty_out_folder(tmp_path, capsys):
    from experiments import robustness
    out = tmp_path / "a" / "b"
    with pytest.raises(SystemExit):
        robustness.main(["--scenario", "nope", "--out", str(out), "--samples", "2"])
    assert "scenario" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()


def test_admissible_gains_of_another_family_are_refused_before_any_work(tmp_path, capsys, monkeypatch):
    from pathlib import Path
    pid = Path(__file__).resolve().parent.parent / "docs" / "figures" / "controllers" / "admissible" / "pid" / "gains.json"
    Started = _no_run(monkeypatch, reproduce_paper, "run_preset")
    out = tmp_path / "o"
    with pytest.raises(SystemExit):
        reproduce_paper.main(["--out", str(out), "--horizon", "2.5", "--admissible-gains", str(pid)])
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]
    assert len(err) == 1 and "--admissible-gains" in err[0] and "'pid'" in err[0], err
    assert not out.exists()
    with pytest.raises(Started):  # sliding-mode gains pass the check
        reproduce_paper.main(["--out", str(out), "--horizon", "2.5"])


def test_frontier_with_no_flying_cell_says_none_flies_and_draws_no_empty_axes(tmp_path, capsys, monkeypatch):
    import argparse
    from experiments import frontier
    figs = {}
    monkeypatch.setattr(frontier, "save_figure", lambda fig, path, **k: figs.__setitem__(path.name, fig))
    args = argparse.Namespace(rate_max=[10.0], durations=[0.3], steps=2, batch=2, holdout=4, seed=0, horizon_pad=0.2,
                              out=tmp_path)
    cell = dict(rate_max=10.0, duration=0.3, success_rate=0.0, stable_rate=0.0, validity_rate=0.0,
                rms_z_settled_median=None, planing_time_median=None)
    results = {frontier.cell_key(U, 10.0, 0.3, fam): dict(cell, U=U, family=fam)
               for U in (1.0, 0.35) for fam in ("rbf", "fixed")}
    assert frontier._finish(results, [1.0, 0.35], args, ("rbf", "fixed"), 0.0, 4) == 0
    out = capsys.readouterr().out
    assert "None" not in out and out.count("none flies") == 2
    for name in ("tracking.png", "planing.png", "frontier.png"):
        axes = [a for a in figs[name].axes if a.get_label() != "<colorbar>"]
        assert axes and not any(a.axison for a in axes), name  # every panel of empty data is switched off
        assert not any(a.get_label() == "<colorbar>" for a in figs[name].axes), name
    assert any(a.axison for a in figs["success.png"].axes)  # 0 % success is data, drawn


def test_frontier_refuses_a_u_max_below_the_trim_before_any_cell(tmp_path, capsys):
    from experiments import frontier
    out = tmp_path / "f"
    with pytest.raises(SystemExit):
        frontier.main(["--out", str(out), "--u-max", "0.35", "0.1", "--rate-max", "10", "--durations", "3",
                       "--no-progress"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]
    assert len(err) == 1 and "--u-max 0.1" in err[0] and "Scenario.u_max[0]" in err[0] and len(err[0]) < 300
    assert not out.exists()


def test_main_job_finds_the_admissible_gains_of_the_clone_when_installed_without_e(tmp_path, monkeypatch):
    from pathlib import Path
    Started = _no_run(monkeypatch, reproduce_paper, "run_preset")
    # installed into site-packages: the package-relative docs/ is absent; the clone is the working folder
    monkeypatch.setattr(reproduce_paper, "ADMISSIBLE_GAINS", tmp_path / "site-packages" / "docs" / "gains.json")
    monkeypatch.chdir(Path(__file__).resolve().parent.parent)
    with pytest.raises(Started):
        reproduce_paper.main(["--out", str(tmp_path / "o"), "--horizon", "2.5"])

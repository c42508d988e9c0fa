"""experiments.regenerate: discovery of recorded commands, the output-path substitution, the
numeric diff, a failing command reported while the run goes on, --list and --replace. The fake
results are made by two tiny modules written into tmp_path (no JAX, no tuning)."""
import json
import math
import textwrap

import pytest

from experiments import regenerate as rg

STUDY = '''
import argparse, json, sys, time
from pathlib import Path
ap = argparse.ArgumentParser()
ap.add_argument("--out", type=Path, default=Path("results/fakestudy"), help="output folder")
ap.add_argument("--scale", type=float, default=1.0)
ap.add_argument("--fail", action="store_true")
a = ap.parse_args()
if a.fail:
    print("boom: the study failed", file=sys.stderr)
    sys.exit(3)
cmd = "python -m fakestudy " + " ".join(sys.argv[1:])
a.out.mkdir(parents=True, exist_ok=True)
(a.out / "result.json").write_text(json.dumps(dict(command=cmd, value=2.5 * a.scale, same=[1, 2, 3],
                                                   label="new", extra=1, wall_s=time.time() % 1)))
(a.out / "manifest.json").write_text(json.dumps(dict(command=cmd, files=["result.json", "notes.md"])))
(a.out / "notes.md").write_text(f"# Notes\\n\\nCommand: `{cmd}`\\n")
(a.out / "sub").mkdir(exist_ok=True)
(a.out / "sub" / "report.md").write_text("Command: `python -m fakestudy --out /elsewhere/sub`\\n")
'''

BENCH = '''
import argparse, json, sys
from pathlib import Path
ap = argparse.ArgumentParser()
ap.add_argument("--json", type=Path, default=Path("results/fakebench.json"), help="output JSON")
a = ap.parse_args()
a.json.parent.mkdir(parents=True, exist_ok=True)
a.json.write_text(json.dumps(dict(command="python -m fakebench", x=2, rows=[dict(t=1.0)])))
'''


def _write(p, text):
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)


@pytest.fixture
def tree(tmp_path):
    """A repository root with two fake modules and a docs/figures of four results and two
    hand-made files: study (moved: value 2.0 -> 2.5, label old -> new, a key missing and one new),
    broken (its command exits 3), bench.json (identical) and a subrun inside study."""
    _write(tmp_path / "fakestudy.py", STUDY)
    _write(tmp_path / "fakebench.py", BENCH)
    fig = tmp_path / "docs" / "figures"
    cmd = "python -m fakestudy --out docs/figures/study"
    _write(fig / "study" / "manifest.json", json.dumps(dict(command=cmd, files=["result.json", "notes.md"])))
    _write(fig / "study" / "result.json", json.dumps(dict(command=cmd, value=2.0, same=[1, 2, 3], label="old",
                                                          gone=5, wall_s=12.0)))
    _write(fig / "study" / "notes.md", f"# Notes\n\nCommand: `{cmd}`\n")
    _write(fig / "study" / "sub" / "report.md", "Command: `python -m fakestudy --out /elsewhere/sub`\n")
    _write(fig / "broken" / "manifest.json", json.dumps(dict(command="python -m fakestudy --out docs/figures/broken "
                                                                     "--fail", files=[])))
    _write(fig / "bench.json", json.dumps(dict(command="python -m fakebench", x=2, rows=[dict(t=1.0)])))
    _write(fig / "handmade" / "fig.png", "not a png")
    _write(fig / "claims.md", "| claim | holds |\n")
    return tmp_path


def _argv(tree, *extra):
    return ["--root", str(tree), "--figures", str(tree / "docs" / "figures"), *extra]


def _never(*a, **k):
    raise AssertionError("a command ran")


def test_discovery_of_a_fake_tree(tree):
    found = rg.discover(tree / "docs" / "figures", tree)
    by = {r.name: r for r in found.records}
    assert list(by) == ["bench.json", "broken", "study"]
    s = by["study"]
    assert (s.kind, s.flag, s.recorded_out, s.source, s.subruns) == ("dir", "--out", "docs/figures/study",
                                                                      "study/manifest.json", 1)
    assert set(s.files) == {"manifest.json", "result.json", "notes.md", "sub/report.md"}
    assert s.default_out == "results/fakestudy" and s.cost_s == 12.0
    b = by["bench.json"]  # its output flag and default come from the module's source
    assert (b.kind, b.flag, b.recorded_out, b.default_out, b.files) == ("file", "--json", None,
                                                                        "results/fakebench.json", ("bench.json",))
    assert {u.name: u.files for u in found.unrecorded} == {"claims.md": 1, "handmade/": 1}


def test_out_path_substitution():
    args = ["--out", "docs/figures/a", "--seed", "7"]
    assert rg.redirect(args, "--out", "S") == ["--out", "S", "--seed", "7"]
    assert rg.redirect(["--out=docs/x", "-q"], "--out", "S") == ["--out=S", "-q"]
    # left to the default: added, before the '--' whose flags the command passes on
    assert rg.redirect(["--seeds", "1", "--", "--out", "kept", "--batch", "32"], "--out", "S") == \
        ["--seeds", "1", "--out", "S", "--", "--out", "kept", "--batch", "32"]
    assert rg.flag_value(["--", "--out", "x"], "--out") is None and rg.flag_value(args, "--out") == "docs/figures/a"
    src = 'ap.add_argument("--json", type=Path, default=Path("results/b.json"), help="x")\n'
    assert rg.output_flag([], src) == ("--json", "results/b.json")
    assert rg.output_flag(["--out", "d"], src + 'ap.add_argument("--out", type=Path)\n') == ("--out", None)
    assert rg.output_flag([], "no flags here") == (None, None)
    env, module, rest = rg.split_command("XLA_FLAGS=--x=1 python -m tuning --out 'a b'")
    assert (env, module, rest) == ({"XLA_FLAGS": "--x=1"}, "tuning", ["--out", "a b"])
    with pytest.raises(ValueError):
        rg.split_command("bash make_figure.sh")


def test_numeric_diff():
    old = dict(a=1.0, b=dict(c=[1, 2, 3], d="x"), z=0.0, wall_s=3.0, gone=1, n=None)
    assert rg.diff_json(old, old)[1:] == ((), (), (), ())
    new = dict(a=1.5, b=dict(c=[1, 2, 4], d="y"), z=0.5, wall_s=9.0, added=[], n=2.0)
    compared, moved, changed, missing, added = rg.diff_json(old, new)
    assert compared == 6  # a, c[0..2], z, wall_s (gone: missing; n: null -> number is a change)
    m = {x.path: x for x in moved}
    assert set(m) == {"a", "b/c[2]", "z", "wall_s"}
    assert m["a"].abs_diff == pytest.approx(0.5) and m["a"].rel_diff == pytest.approx(0.5)
    assert m["b/c[2]"].rel_diff == pytest.approx(1 / 3) and math.isinf(m["z"].rel_diff)
    assert m["wall_s"].timing and not m["a"].timing
    assert [x.path for x in moved][:1] == ["z"]  # largest relative change first
    assert {x.path for x in changed} == {"b/d", "n"}
    assert missing == ("gone",) and added == ("added",)


def test_compare_file_writes_the_scratch_path_back(tmp_path):
    (tmp_path / "old.md").write_text("Command: `python -m m --out docs/figures/r`\n")
    (tmp_path / "new.md").write_text("Command: `python -m m --out work/runs/01-r`\n")
    norm = rg.normaliser("m", ["--out", "docs/figures/r"], ["--out", "work/runs/01-r"], "work/runs/01-r",
                         "docs/figures/r", None)
    f = rg.compare_file(tmp_path / "old.md", tmp_path / "new.md", "x.md", norm)
    assert f.status == "identical"
    assert rg.compare_file(tmp_path / "old.md", tmp_path / "new.md", "x.md").status == "differs"
    assert rg.compare_file(tmp_path / "old.md", tmp_path / "none.md", "x.md").status == "missing"
    # a command recorded without its output flag: the flag the rerun added is dropped again
    norm = rg.normaliser("m", [], ["--json", "w/b.json"], "w/b.json", None, "results/b.json")
    assert norm("cmd: python -m m --json w/b.json; wrote w/b.json") == "cmd: python -m m; wrote results/b.json"
    (tmp_path / "a.json").write_text(json.dumps(dict(v=1.0, wall_s=1.0)))
    (tmp_path / "b.json").write_text(json.dumps(dict(v=1.0, wall_s=2.0)))
    f = rg.compare_file(tmp_path / "a.json", tmp_path / "b.json", "a.json")
    assert f.status == "identical" and f.note == "only timings moved" and len(f.moved) == 1
    (tmp_path / "c.json").write_text(json.dumps(dict(v=1.0 + 1e-12, wall_s=1.0)))
    assert rg.compare_file(tmp_path / "a.json", tmp_path / "c.json", "a.json").status == "moved"
    f = rg.compare_file(tmp_path / "a.json", tmp_path / "c.json", "a.json", rtol=1e-9)
    assert f.status == "identical" and f.moved[0].rel_diff == pytest.approx(1e-12, rel=1e-3)


def test_rerun_reports_moves_and_failures_and_goes_on(tree, capsys):
    work = tree / "work"
    before = (tree / "docs/figures/study/result.json").read_text()
    rc = rg.main(_argv(tree, "--work", str(work)))
    assert rc == 1  # one command failed
    out = capsys.readouterr()
    assert "[1 / 3] bench.json" in out.out and "[2 / 3] broken" in out.out and "[3 / 3] study" in out.out
    rep = json.loads((work / "regenerate.json").read_text())
    res = {r["name"]: r for r in rep["results"]}
    assert res["bench.json"]["status"] == "identical"
    assert res["bench.json"]["run_command"].endswith("--json work/runs/01-bench.json/bench.json")
    assert res["broken"]["status"] == "failed" and res["broken"]["rc"] == 3
    assert "boom: the study failed" in res["broken"]["stderr_tail"]
    s = res["study"]  # ran after the failure
    assert s["status"] == "moved" and s["run_command"] == "python -m fakestudy --out work/runs/03-study"
    files = {f["file"]: f for f in s["files"]}
    v = next(m for m in files["result.json"]["moved"] if m["path"] == "value")
    assert (v["old"], v["new"], v["abs"], v["rel"]) == (2.0, 2.5, 0.5, 0.25)
    assert files["result.json"]["missing_keys"] == ["gone"] and files["result.json"]["new_keys"] == ["extra"]
    assert [(c["path"], c["old"], c["new"]) for c in files["result.json"]["changed"]] == [("label", "old", "new")]
    assert files["result.json"]["timings_moved"] == 1 and files["result.json"]["numbers_moved"] == 1
    # the recorded command, with the scratch path written back, is the committed one
    assert files["notes.md"]["status"] == "identical" and files["manifest.json"]["status"] == "identical"
    assert files["sub/report.md"]["status"] == "identical"
    assert "folders rerun 3: identical 1, moved 1, failed 1" in rep["summary"]
    md = (work / "regenerate.md").read_text()
    assert "| result.json: value | 2 | 2.5 | 0.5 | 0.25 |" in md and "Exit status 3" in md
    assert "`handmade/` (1 file)" in md
    assert (tree / "docs/figures/study/result.json").read_text() == before  # no --replace: untouched


def test_work_must_be_empty(tree):
    (tree / "w").mkdir()
    (tree / "w" / "x").write_text("")
    with pytest.raises(SystemExit) as e:
        rg.main(_argv(tree, "--work", str(tree / "w")))
    assert e.value.code == 2


def test_replace_copies_with_the_recorded_path(tree):
    rc = rg.main(_argv(tree, "--only", "stu*", "--work", str(tree / "w"), "--replace"))
    assert rc == 0
    new = json.loads((tree / "docs/figures/study/result.json").read_text())
    assert new["value"] == 2.5 and new["command"] == "python -m fakestudy --out docs/figures/study"
    assert not (tree / "docs/figures/study/extra.json").exists()
    assert json.loads((tree / "docs/figures/bench.json").read_text())["x"] == 2


def test_list_runs_nothing(tree, capsys):
    assert rg.main(_argv(tree, "--list"), runner=_never) == 0
    out = capsys.readouterr().out
    assert "python -m fakestudy --out docs/figures/study" in out and "1 subrun folder" in out
    assert "no recorded command (2): claims.md (1), handmade/ (1)" in out
    assert not (tree / "results").exists()
    with pytest.raises(SystemExit):  # nothing matches
        rg.main(_argv(tree, "--list", "--only", "nothing*"), runner=_never)


def test_interrupt_keeps_the_report(tree):
    calls = []

    def runner(*a, **k):
        calls.append(a)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return rg.run_command(*a, **k)
    assert rg.main(_argv(tree, "--work", str(tree / "w")), runner=runner) == 130
    rep = json.loads((tree / "w" / "regenerate.json").read_text())
    assert [(r["name"], r["status"]) for r in rep["results"]] == [("bench.json", "identical"),
                                                                  ("broken", "interrupted"), ("study", "not run")]


def test_every_flag_has_help():
    for a in rg.build_parser()._actions:
        assert a.help, a.option_strings


def test_list_over_the_real_figures_finds_the_tuned_results(capsys):
    assert rg.main(["--list"], runner=_never) == 0
    out = capsys.readouterr().out
    names = {ln.split()[3] for ln in out.splitlines() if len(ln.split()) > 3 and ln.split()[1] == "/"}
    assert "admissible/" in names and "admissible/robustness/" in names
    assert any(n.startswith("sensed/") for n in names)
    assert "python -m tuning --out docs/figures/admissible" in out
    assert "python -m experiments.frontier --budget-mode equal --steps 12 --out docs/figures/frontier" in out
    assert not any(n.startswith("tuning_seeds/batch32/seed_") for n in names)  # subruns: the parent only


def test_module_docstring_names_the_command():
    assert textwrap.dedent(rg.__doc__).splitlines()[3].strip().startswith("python -m experiments.regenerate")


def test_timing_keys_are_wall_clock_times_not_physical_ones():
    from experiments.regenerate import is_timing
    for key in ("total_wall_s", "families/lqr/per_step_s", "history[3]/step_time_s", "grad_compile_s"):
        assert is_timing(key), key
    for key in ("reach_time_s", "t_reach_19m_s", "rms_z_settled", "families/lqr/tuned/fin_rate_rms_settled_median"):
        assert not is_timing(key), key


def test_committed_equal_budget_studies_record_the_budget_mode():
    """The comparison, Pareto and frontier studies tune to convergence by default: a committed result
    tuned at an equal budget must say so in the command regenerate reruns, or that rerun would tune
    it to convergence instead."""
    figures = rg.REPO / "docs" / "figures"
    studies = {f"python -m experiments.{m} ": f for m, f in
               (("compare_controllers", "compare.json"), ("pareto", "pareto.json"), ("frontier", "frontier.json"))}
    checked = 0
    for r in rg.discover(figures).records:
        study = next((f for m, f in studies.items() if r.command.startswith(m)), None)
        if study is None:
            continue
        rec = json.loads((figures / r.name / study).read_text())
        # a record from before the converged mode existed has no budget_mode: it was tuned at an equal budget
        mode = rec.get("budget_mode") or rec.get("settings", {}).get("budget_mode") or "equal"
        if mode == "equal":
            assert "--budget-mode equal" in r.command, (r.name, r.command)
            checked += 1
    assert checked >= 5  # the equal-budget comparisons on admissible, paper and sensed, the front and the frontier

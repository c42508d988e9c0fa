"""The CLI kit of experiments (experiments._cli): the recorded command line, the manifest written
atomically with the command and the files, the start-up switch (idempotent), the shared flags; and
that every command of experiments records its command. Fast: no rollout runs."""
import argparse
import json
import os
import shlex

import pytest

from experiments import _cli, regenerate as rg


def test_command_line_is_python_m_module_and_the_arguments():
    assert _cli.command_line("experiments.ablation", []) == "python -m experiments.ablation"
    assert _cli.command_line("python -m experiments.ablation", ["--out", "r/a", "--dt", "0.001"]) == \
        "python -m experiments.ablation --out r/a --dt 0.001"
    # an argument that needs quoting is quoted, so that the command splits back into the same arguments
    argv = ["--entry", "a b=c.json:sigma", "--", "--seed", "4"]
    cmd = _cli.command_line("experiments.noise_frontier", argv)
    assert shlex.split(cmd)[3:] == argv
    assert rg.split_command(cmd) == ({}, "experiments.noise_frontier", argv)
    with pytest.raises(ValueError):
        _cli.command_line("python experiments/x.py", [])


def test_finish_writes_the_command_and_the_files_atomically(tmp_path, monkeypatch):
    out = tmp_path / "o"
    m = _cli.finish(out, ["--out", str(out), "--quick"], ["a.json", out / "b.png", "a.json", "sub/c.md"],
                    prog="experiments.fake", wall_s=1.5)
    got = json.loads((out / "manifest.json").read_text())
    assert got == m == dict(command=f"python -m experiments.fake --out {out} --quick",
                            files=["a.json", "b.png", "sub/c.md"], wall_s=1.5)
    # the default prog is the calling module
    assert _cli.finish(out, [], [])["command"] == f"python -m {__name__}"
    # a failure while writing leaves the earlier manifest whole, and no temporary file behind
    before = (out / "manifest.json").read_bytes()

    def broken(src, dst):
        raise OSError("disk full")
    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(OSError):
        _cli.finish(out, ["--x"], ["z.json"], prog="experiments.fake")
    assert (out / "manifest.json").read_bytes() == before
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]


def test_setup_is_idempotent_and_switches_x64_and_the_backend():
    import jax
    import matplotlib
    was = jax.config.jax_enable_x64
    try:
        for _ in range(2):
            _cli.setup(precision="float64", backend="Agg")
            assert jax.config.jax_enable_x64 and matplotlib.get_backend().lower() == "agg"
        _cli.setup(precision="float32", backend=None)  # float32 never switches x64 off
        _cli.setup(precision=None, backend=None)
        assert jax.config.jax_enable_x64
        with pytest.raises(ValueError):
            _cli.setup(precision="float16")
    finally:
        jax.config.update("jax_enable_x64", was)


def test_parent_flags_keep_the_commands_defaults_and_help():
    ap = argparse.ArgumentParser(parents=[_cli.out_flag("results/x", help="output folder (default results/x)"),
                                          _cli.seed_flag(7, help="seed"), _cli.precision_flag(),
                                          _cli.gains_flag(help="gains file(s)", append=True),
                                          _cli.horizon_flag(None, help="simulated time, s")])
    a = ap.parse_args([])
    assert (str(a.out), a.seed, a.float32, a.gains, a.horizon) == ("results/x", 7, False, [], None)
    assert _cli.precision_of(a) == "float64"
    a = ap.parse_args(["--out", "y", "--seed", "3", "--float32", "--gains", "g1", "--gains", "g2"])
    assert (str(a.out), a.seed, _cli.precision_of(a), [str(g) for g in a.gains]) == ("y", 3, "float32", ["g1", "g2"])
    assert ap.parse_args([]).gains == []  # the repeatable default is not shared between parses
    helps = {x.dest: x.help for x in ap._actions}
    assert helps["out"] == "output folder (default results/x)" and helps["seed"] == "seed"


def test_regenerate_reads_the_default_output_of_a_kit_parser():
    src = 'ap = argparse.ArgumentParser(parents=[_cli.out_flag("results/ablation", help="output folder")])'
    assert rg.output_flag([], src) == ("--out", "results/ablation")
    assert rg.output_flag([], 'parents=[_cli.json_flag("results/profile.json", help="x")]') == \
        ("--json", "results/profile.json")
    assert rg.output_flag(["--json", "f.json"], "parents=[json_flag(None, help='x')]") == ("--json", None)


PAPER = '''
import argparse, json, sys
from pathlib import Path
ap = argparse.ArgumentParser()
ap.add_argument("--out", type=Path, default=Path("results/fakepaper"), help="output folder")
ap.add_argument("--docs-dir", type=Path, default=None, help="small copies here")
a = ap.parse_args()
cmd = "python -m fakepaper " + " ".join(sys.argv[1:])
a.out.mkdir(parents=True, exist_ok=True)
(a.out / "summary.json").write_text(json.dumps(dict(value=1)))
(a.out / "manifest.json").write_text(json.dumps(dict(command=cmd, files=["summary.json"])))
if a.docs_dir is not None:
    a.docs_dir.mkdir(parents=True, exist_ok=True)
    (a.docs_dir / "claims.md").write_text("| claim | holds |\\n")
    (a.docs_dir / "manifest.json").write_text(json.dumps(dict(command=cmd, files=["claims.md"])))
'''


def test_regenerate_reruns_a_docs_dir_record_into_scratch_never_over_the_committed_files(tmp_path):
    import subprocess
    import sys
    (tmp_path / "fakepaper.py").write_text(PAPER)
    fig = tmp_path / "docs" / "figures"
    subprocess.run([sys.executable, "-m", "fakepaper", "--out", "results/paper", "--docs-dir", "docs/figures"],
                   cwd=tmp_path, check=True)
    (fig / "handmade.png").write_text("x")
    committed = {p.name: p.read_bytes() for p in fig.iterdir()}
    found = rg.discover(fig, tmp_path)
    (rec,) = found.records
    assert (rec.name, rec.kind, rec.via, set(rec.files)) == ("manifest.json", "file", "--docs-dir",
                                                           {"manifest.json", "claims.md"})
    assert [u.name for u in found.unrecorded] == ["handmade.png"]
    ran = []

    def runner(argv, cwd, log_stem, env=None, show=False):
        ran.append(argv)
        return rg.run_command(argv, cwd, log_stem, env=env, show=show)
    o = rg.regenerate_one(rec, 1, fig, tmp_path, tmp_path / "work", runner=runner)
    docs = rg.flag_value(ran[0][3:], "--docs-dir")
    assert docs != "docs/figures" and (tmp_path / docs / "claims.md").exists()
    assert o.status == "identical", o
    assert {p.name: p.read_bytes() for p in fig.iterdir()} == committed


# ---- every command of experiments records its command; one start-up switch; one timer ----------------

import ast  # noqa: E402
import re  # noqa: E402
from pathlib import Path  # noqa: E402

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
STUDIES = {"ablation", "authority", "dt_study", "frontier", "lqr_anchor", "noise_frontier", "pareto",
           "planing_recovery", "reproduce_paper", "robustness", "tuning_race", "uncertainty_classes",
           "compare_controllers", "tuning_seeds"}
BENCHMARKS = {"benchmark", "benchmark_grad", "benchmark_layout", "benchmark_population", "benchmark_profile",
              "benchmark_scaling", "benchmark_sweep", "benchmark_tuning_step"}
# converted to the kit once the long studies they were running had finished (they record a command by hand)
PENDING = set()


def _commands():
    """{name: (path, source, ast)} of the modules of experiments/ (benchmarks/ included) that define main."""
    out = {}
    for f in sorted(EXPERIMENTS.rglob("*.py")):
        if f.name.startswith("_"):
            continue
        src = f.read_text()
        tree = ast.parse(src)
        if any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in tree.body):
            out[f.stem] = (f, src, tree)
    return out


def _called(tree):
    return {n.func.id if isinstance(n.func, ast.Name) else n.func.attr for n in ast.walk(tree)
            if isinstance(n, ast.Call) and isinstance(n.func, (ast.Name, ast.Attribute))}


def _declares(tree, flag):
    """Whether the module declares ``flag``: add_argument("--flag", ...) or the kit's parent flag_flag(...)."""
    for n in ast.walk(tree):
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr == "add_argument" \
                and n.args and isinstance(n.args[0], ast.Constant) and n.args[0].value == flag:
            return True
    return f"{flag[2:]}_flag" in _called(tree)


def test_every_command_that_writes_results_records_its_command():
    cmds = _commands()
    assert STUDIES | BENCHMARKS | {"regenerate"} <= set(cmds)
    for name, (f, src, tree) in cmds.items():
        calls = _called(tree)
        if name in PENDING:
            assert re.search(r"command\s*=", src), f"{f}: records no command"
        elif _declares(tree, "--out"):  # a folder of results: OUT/manifest.json
            assert "finish" in calls, f"{f}: writes --out without calling finish()"
        elif _declares(tree, "--json") or _declares(tree, "--work"):  # one file (or a report): its command in it
            assert "command_line" in calls or "finish" in calls, f"{f}: records no command_line()"
        else:
            assert name not in STUDIES | BENCHMARKS, f"{f}: declares no output flag"


def test_x64_and_the_backend_are_switched_only_by_setup():
    for f in sorted(EXPERIMENTS.rglob("*.py")):
        if f.name == "_cli.py" or f.stem in PENDING:
            continue
        src = f.read_text()
        assert "jax_enable_x64" not in src and "matplotlib.use(" not in src, f"{f}: call experiments._cli.setup"
    for name, (f, src, tree) in _commands().items():
        # a command that uses JAX or matplotlib itself (scvjax.outputs alone is neither)
        if name in STUDIES - PENDING and re.search(r"^\s*(import jax|from jax|import matplotlib|from matplotlib)",
                                                   src, re.M):
            assert "setup" in _called(tree), f"{f}: main does not call setup()"


def _import_time_calls(tree):
    """The calls a module makes when imported (outside functions, classes and the __main__ block), but for
    Path(...) constants."""
    calls = []
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef, ast.Import, ast.ImportFrom)):
            continue
        if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test):
            continue
        for n in ast.walk(node):
            if isinstance(n, ast.Call) and not ast.unparse(n).startswith("Path("):
                calls.append(ast.unparse(n))
    return calls


def test_the_benchmarks_share_one_timer_and_do_nothing_at_import():
    for name in BENCHMARKS:
        f = EXPERIMENTS / "benchmarks" / f"{name}.py"
        src = f.read_text()
        assert "perf_counter" not in src and "statistics" not in src, f"{f}: time with experiments.benchmarks._timer"
        # benchmark_profile reads the kernels' times from the profiler's trace: no wall clock
        assert "_timer" in src or name == "benchmark_profile", f
        assert _import_time_calls(ast.parse(src)) == [], f
        assert f"prog=\"python -m experiments.benchmarks.{name}\"" in src or "MODULE" in src, f
    assert not any(EXPERIMENTS.glob("benchmark*.py"))  # moved into experiments/benchmarks/
    readme = (EXPERIMENTS / "benchmarks" / "README.md").read_text()
    assert all(f"python -m experiments.benchmarks.{name}" in readme for name in BENCHMARKS)

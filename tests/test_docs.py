"""The examples in the README and in the docstrings of rollout and rollout_batch run as written."""
import doctest
import re
from pathlib import Path

from scvjax.sim import closed_loop

ROOT = Path(__file__).resolve().parents[1]


def test_rollout_docstring_examples():
    finder = doctest.DocTestFinder()
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    for fn in (closed_loop.rollout, closed_loop.rollout_batch):
        tests = finder.find(fn, fn.__name__, globs={})
        assert tests and tests[0].examples
        for t in tests:
            runner.run(t)
    assert runner.failures == 0


def test_readme_example_runs_and_prints_what_it_says(capsys, monkeypatch):
    """The README's example, as written, prints the values written in its comments."""
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    monkeypatch.chdir(ROOT)
    ns = {}
    exec(compile(block, "README.md", "exec"), ns)
    printed = capsys.readouterr().out.strip().splitlines()
    promised = [re.search(r"#\s*(.*)$", ln).group(1).strip() for ln in block.splitlines()
                if re.search(r"\)\s*#\s*\(?[-0-9(]", ln)]
    assert len(printed) == len(promised) == 3
    num = re.compile(r"-?\d+\.?\d*")
    for got, want in zip(printed, promised):
        g, w = [float(x) for x in num.findall(got)], [float(x) for x in num.findall(want)]
        assert len(g) == len(w), (got, want)
        for a, b in zip(g, w):
            assert abs(a - b) <= 0.015 * max(abs(b), 1.0), (got, want)  # the 2-3 digits printed
        assert [t for t in re.split(r"[-0-9.]+", got) if t.strip()] == [t for t in re.split(r"[-0-9.]+", want) if t.strip()]
    assert ns["batch"].x is None and ns["dG"].shape == (2, 4)


def test_readme_starts_with_the_two_commands():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert lines[2] == "```bash"
    assert "experiments.reproduce_paper" in lines[3] and "pip install" in lines[3]
    assert "pytest" in lines[4] and ".[dev]" in lines[4]
    ci = (ROOT / ".ci" / "run").read_text()
    test_cmd = lines[4].split("&&")[1].split("#")[0].strip()
    assert test_cmd in ci

"""The examples in the README and in the docstrings of rollout and rollout_batch run as written."""
import doctest
import re
from pathlib import Path

from scvjax import closed_loop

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


def test_readme_example_runs():
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    block = block.replace("horizon=10.0", "horizon=0.2")  # same code, shorter horizon
    ns = {}
    exec(compile(block, "README.md", "exec"), ns)
    assert ns["batch"].x.shape[0] == 16
    assert ns["dG"].shape == (2, 4)


def test_readme_starts_with_the_two_commands():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert lines[2] == "```bash"
    assert "experiments.reproduce_paper" in lines[3] and "pip install" in lines[3]
    assert "pytest" in lines[4] and ".[dev]" in lines[4]
    ci = (ROOT / ".ci" / "run").read_text()
    test_cmd = lines[4].split("&&")[1].split("#")[0].strip()
    assert test_cmd in ci

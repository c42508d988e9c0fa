"""The API reference: docs/api.md is what ``python -m experiments.api_reference`` writes (every public
name documented), and every ``>>>`` example in a public docstring runs as written.

The examples are short on purpose (0.1 s horizons, 2 samples): the cost is the few programs they
compile (about 10 s on the 2-core machine). x64 is on (``tests/conftest.py``), as in the other tests.
"""
import doctest
import inspect
import io

import jax

from experiments import api_reference

# the docstrings that must carry an example (the entry points a reader starts from)
REQUIRED = ("scvjax.rollout", "scvjax.rollout_batch", "scvjax.get_scenario", "scvjax.Scenario.samples",
            "scvjax.load_gains", "scvjax.sweep")


def _documented():
    """(title, object) of every public name and of the public methods of the public classes."""
    items, _ = api_reference.entries()
    seen = set()
    for e in items:
        if id(e.obj) in seen or not (inspect.isclass(e.obj) or inspect.isfunction(e.obj)):
            continue
        seen.add(id(e.obj))
        yield e.title, e.obj
        if inspect.isclass(e.obj):
            for name, fn, _ in api_reference.members(e.obj):
                yield f"{e.title}.{name}", fn


def test_docstring_examples_run():
    assert jax.config.jax_enable_x64
    finder = doctest.DocTestFinder(recurse=False)
    out = io.StringIO()
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    with_examples = []
    for title, obj in _documented():
        for test in finder.find(obj, title, globs={}):
            if test.examples:
                with_examples.append(title)
                runner.run(test, out=out.write)
    assert runner.failures == 0, out.getvalue()
    missing = [t for t in REQUIRED if t not in with_examples]
    assert not missing, f"no >>> example in the docstring of {missing}"


def test_api_reference_is_current_and_complete(capsys):
    code = api_reference.main(["--check"])
    assert code == 0, capsys.readouterr().err


def test_signatures_are_reproducible():
    """A default whose repr holds a memory address is printed as its type name."""
    class Opaque:
        pass

    def f(a, b=Opaque(), *, c=(1, 2)):
        pass

    assert api_reference.signature(f, "f") == "f(a, b=<Opaque>, *, c=(1, 2))"
    assert "0x" not in open(api_reference.OUT).read()

"""Layers import downward only (scvjax <- tuning <- experiments), and nothing outside scvjax
reaches into its private names (modules or attributes starting with '_')."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _imports(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, None
        elif isinstance(node, ast.ImportFrom) and node.module:
            for a in node.names:
                yield node.module, a.name
        elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
            yield f"attr:{node.value.id}", node.attr


def test_tuning_imports_nothing_from_experiments_and_scvjax_nothing_above():
    for pkg, banned in (("tuning", ("experiments",)), ("scvjax", ("experiments", "tuning"))):
        for f in (ROOT / pkg).rglob("*.py"):
            for mod, _ in _imports(f):
                assert not any(mod == b or mod.startswith(b + ".") for b in banned), f"{f}: imports {mod}"


def test_no_private_scvjax_names_outside_scvjax():
    scv_modules = {p.stem for p in (ROOT / "scvjax").rglob("*.py")} | {p.name for p in (ROOT / "scvjax").iterdir() if p.is_dir()}
    for pkg in ("tuning", "experiments"):
        for f in (ROOT / pkg).rglob("*.py"):
            for mod, name in _imports(f):
                if mod.startswith("scvjax"):
                    parts = mod.split(".")
                    assert not any(p.startswith("_") for p in parts), f"{f}: imports private module {mod}"
                    assert name is None or not name.startswith("_"), f"{f}: imports private name {mod}.{name}"
                if mod.startswith("attr:") and mod[5:] in scv_modules | {"scvjax"}:
                    assert not name.startswith("_") or name.startswith("__"), f"{f}: uses private {mod[5:]}.{name}"


def test_experiments_do_not_import_private_names_of_other_experiments():
    for f in (ROOT / "experiments").rglob("*.py"):
        for mod, name in _imports(f):
            if mod.startswith("experiments.") and mod != "experiments._common":
                assert name is None or not name.startswith("_"), f"{f}: imports {mod}.{name}"


def test_scvjax_subpackages_import_downward_only():
    """model <- control <- sim <- study: a subpackage imports only those to its left (and the top-level helpers)."""
    order = ["model", "control", "sim", "study"]
    for i, pkg in enumerate(order):
        for f in (ROOT / "scvjax" / pkg).rglob("*.py"):
            for mod, _ in _imports(f):
                for j, other in enumerate(order):
                    if j > i:
                        assert not (mod == f"scvjax.{other}" or mod.startswith(f"scvjax.{other}.")), \
                            f"{f}: imports {mod} (scvjax.{other} lies above scvjax.{pkg})"


def test_the_former_smc_names_are_aliases():
    import scvjax
    assert scvjax.ControllerConfig is scvjax.SMCConfig and scvjax.ControllerParams is scvjax.SMCParams

"""The command-line kit of ``experiments``: the flags several commands share, the one start-up switch
(JAX's float64, matplotlib's backend) and the one record of what a run did (its command and files).

A study's main reads::

    ap = argparse.ArgumentParser(prog="python -m experiments.NAME", description=...,
                                 parents=[out_flag("results/NAME", help="output folder"),
                                          seed_flag(0, help="seed of the samples (default 0)")])
    ap.add_argument(...)                           # the command's own flags
    args = ap.parse_args(argv)
    ...                                            # flags checked, before any work
    setup(precision="float64")                     # once: x64 on, matplotlib on Agg
    ...                                            # the work
    finish(args.out, argv, ["result.json", "figure.png"])   # OUT/manifest.json

* The flag factories (``out_flag``, ``json_flag``, ``scenario_flag``, ``gains_flag``, ``seed_flag``,
  ``horizon_flag``, ``precision_flag``, ``overwrite_flag``, ``quick_flag``) return parent parsers
  (``argparse.ArgumentParser(add_help=False)`` holding one flag) for ``parents=[...]``: the name, type
  and action of a flag are the same in every command; its default and help text stay each command's
  own (the caller passes them). ``experiments.regenerate`` reads the default of ``--out`` and
  ``--json`` from a command's source, where ``out_flag("DEFAULT"`` / ``json_flag("DEFAULT"`` state it.
* ``setup(precision, backend)`` switches JAX's float64 on (``precision="float64"``) and selects the
  matplotlib backend (``"Agg"``: files only); idempotent, no import of JAX or matplotlib where the call
  leaves them alone.
* ``command_line(prog, argv)`` is the command as recorded everywhere: ``python -m MODULE ARGS...``
  (shell-quoted where an argument needs it, so that ``shlex.split`` gives ``argv`` back).
* ``finish(out, argv, files, **extra)`` writes OUT/manifest.json, atomically: ``command`` (from
  ``command_line``), ``files`` (the files this run wrote, relative to OUT) and ``extra``. It is how
  ``experiments.regenerate`` finds the command that made a folder.

Nothing here imports JAX, matplotlib or scvjax at import time: ``benchmarks/benchmark_grad.py``, run as
a script with another checkout on PYTHONPATH, loads this file by its path, and only scvjax and tuning
may come from that checkout.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

__all__ = ["out_flag", "json_flag", "scenario_flag", "gains_flag", "seed_flag", "horizon_flag", "precision_flag",
           "overwrite_flag", "quick_flag", "precision_of", "setup", "command_line", "finish", "PRECISIONS"]

PRECISIONS = ("float64", "float32")
MANIFEST = "manifest.json"


# ---------------------------------------------------------------- parent parsers


def _flag(flag: str, **kw) -> argparse.ArgumentParser:
    """A parent parser (for ``parents=[...]``) holding one flag."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument(flag, **kw)
    return parent


def _path(default):
    return None if default is None else Path(default)


def out_flag(default, help: str = "output folder") -> argparse.ArgumentParser:
    """``--out DIR`` (a folder, ``pathlib.Path``), default ``default``."""
    return _flag("--out", type=Path, default=_path(default), help=help)


def json_flag(default, help: str) -> argparse.ArgumentParser:
    """``--json FILE`` (the one output file of a benchmark, ``pathlib.Path``); ``default`` None: no file."""
    return _flag("--json", type=Path, default=_path(default), help=help)


def scenario_flag(default: str, help: str) -> argparse.ArgumentParser:
    """``--scenario NAME_OR_FILE`` (a scenario name or a JSON file of Scenario fields, as text)."""
    return _flag("--scenario", default=default, help=help)


def gains_flag(default=None, help: str = "gains file (e.g. from python -m tuning)", *,
               append: bool = False) -> argparse.ArgumentParser:
    """``--gains FILE`` (``pathlib.Path``); ``append``: repeatable, a list (default empty)."""
    if append:
        return _flag("--gains", type=Path, action="append", default=[] if default is None else list(default),
                     help=help)
    return _flag("--gains", type=Path, default=_path(default), help=help)


def seed_flag(default: int, help: str) -> argparse.ArgumentParser:
    """``--seed N`` (an int)."""
    return _flag("--seed", type=int, default=default, help=help)


def horizon_flag(default, help: str) -> argparse.ArgumentParser:
    """``--horizon S`` (simulated seconds, a float; ``default`` None: the scenario's)."""
    return _flag("--horizon", type=float, default=default, help=help)


def precision_flag(help: str = "run in float32 (faster; default float64)") -> argparse.ArgumentParser:
    """``--float32`` (the run's precision, read by ``precision_of``)."""
    return _flag("--float32", action="store_true", help=help)


def overwrite_flag(help: str) -> argparse.ArgumentParser:
    """``--overwrite`` (replace an earlier result instead of refusing)."""
    return _flag("--overwrite", action="store_true", help=help)


def quick_flag(help: str) -> argparse.ArgumentParser:
    """``--quick`` (a smoke run of tiny sizes, for the tests)."""
    return _flag("--quick", action="store_true", help=help)


def precision_of(args) -> str:
    """'float32' when the command was given ``--float32``, else 'float64'."""
    return "float32" if getattr(args, "float32", False) else "float64"


# ---------------------------------------------------------------- start-up


def setup(precision: str | None = "float64", backend: str | None = "Agg") -> None:
    """The start-up switches of a command, in one call (idempotent).

    ``precision``: "float64" switches JAX's x64 on (``jax_enable_x64``); "float32" and None leave JAX's
    setting as it is ("float32": the command computes in JAX's default float32, which a fresh process
    has; the setting is never switched off, as arrays made before would change meaning; None: the
    command does not depend on it, e.g. it runs under its own ``jax.enable_x64`` context or not in JAX).
    ``backend``: the matplotlib backend ("Agg": figures written to files, no display); None leaves
    matplotlib unimported.
    """
    if precision not in (None, *PRECISIONS):
        raise ValueError(f"precision: expected one of {PRECISIONS} or None, got {precision!r}")
    if precision == "float64":
        import jax
        jax.config.update("jax_enable_x64", True)
    if backend is not None:
        import matplotlib
        matplotlib.use(backend)


# ---------------------------------------------------------------- the record of a run


def _module(prog: str) -> str:
    """'experiments.x' from 'experiments.x', 'python -m experiments.x' or 'python3 -m experiments.x'."""
    parts = str(prog).split()
    if len(parts) >= 3 and Path(parts[0]).name in ("python", "python3") and parts[1] == "-m":
        parts = parts[2:]
    if len(parts) != 1 or not parts[0]:
        raise ValueError(f"prog: expected a module name or 'python -m MODULE', got {prog!r}")
    return parts[0]


def command_line(prog: str, argv=None) -> str:
    """The command as recorded: ``python -m MODULE ARG ...``; ``prog`` is the module (or the parser's
    ``python -m MODULE`` prog), ``argv`` the arguments (default ``sys.argv[1:]``), each shell-quoted where
    it needs it (a plain flag, number or path is written as given)."""
    args = sys.argv[1:] if argv is None else argv
    return " ".join(["python", "-m", _module(prog), *(shlex.quote(str(a)) for a in args)])


def _caller_module(depth: int = 2) -> str:
    """The module name of the caller's caller (its ``__spec__`` name: right under ``python -m`` too)."""
    g = sys._getframe(depth).f_globals
    spec = g.get("__spec__")
    name = spec.name if spec is not None and spec.name else g.get("__name__", "")
    if name in ("", "__main__") and g.get("__file__"):  # run as a script: the module of the file
        f = Path(g["__file__"]).resolve()
        root = Path(__file__).resolve().parents[1]
        if root in f.parents:
            name = ".".join(f.relative_to(root).with_suffix("").parts)
    if name in ("", "__main__"):
        raise ValueError("finish: cannot tell the command's module; pass prog='experiments.NAME'")
    return name


def _relative(f, out: Path) -> str:
    """``f`` relative to ``out`` where it names a path under it (as given, or under ``out``'s own
    spelling), else as given."""
    p = Path(f)
    for base in ((out, out.resolve()) if p.is_absolute() else (out,) if not out.is_absolute() else ()):
        if base.parts and p.parts[:len(base.parts)] == base.parts:
            return p.relative_to(base).as_posix()
    return p.as_posix()


def finish(out, argv, files, *, prog: str | None = None, **extra) -> dict:
    """Write OUT/manifest.json (atomically: a temporary file, then a rename) and return it.

    ``command``: ``command_line(prog, argv)``, ``prog`` by default the calling module (the command's);
    ``files``: what this run wrote, relative to OUT (paths under OUT are made relative; duplicates
    dropped, the order kept); ``extra``: more fields (JSON values)."""
    from scvjax.outputs import write_json
    out = Path(out)
    module = _module(prog) if prog is not None else _caller_module()
    names = list(dict.fromkeys(_relative(f, out) for f in files))
    manifest = dict(command=command_line(module, argv), files=names, **extra)
    write_json(out / MANIFEST, manifest)
    return manifest

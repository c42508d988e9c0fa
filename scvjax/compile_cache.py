"""JAX's persistent compilation cache for the command-line tools (``--compile-cache``).

The first step of a tuning run spends about 20 s compiling its value-and-grad program
(docs/BENCHMARKS.md). With the cache, a later run with the same settings and package version
loads the compiled programs from disk instead. The cache holds XLA executables keyed by the
program, the compiler flags and the JAX version; never results: every number is computed anew.

Only the CLIs call ``configure``; the library itself never changes JAX's configuration. If the
environment already sets ``JAX_COMPILATION_CACHE_DIR`` (as the test suite does), that wins.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

DEFAULT = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "scvjax" / "jax"
OFF = "none"
AUTO = "auto"  # DEFAULT, or no cache (with a warning) if it cannot be made


def add_argument(ap) -> None:
    ap.add_argument("--compile-cache", default=AUTO, metavar="DIR",
                    help=f"folder of JAX's persistent compilation cache ('{AUTO}': {DEFAULT}, skipped with a "
                         f"warning if it cannot be made): a rerun with the same settings loads its compiled "
                         f"programs instead of compiling them; '{OFF}' turns it off")


def configure(value, parser=None):
    """Turn the cache on in folder ``value`` (None or ``'auto'``: ``DEFAULT``; ``'none'``: off).

    Returns the folder used, or None. A folder given explicitly that cannot be used is an error
    (through ``parser.error`` if given); the default folder is skipped with a warning instead,
    so that a read-only home never stops a run.
    """
    import jax
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    if value is not None and str(value).lower() == OFF:
        return None
    if value is not None and str(value).lower() == AUTO:
        value = None
    path = DEFAULT if value is None else Path(value).expanduser()
    problem = None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        problem = f"cannot create {path} ({e.strerror})"
    if problem is None and not os.access(path, os.W_OK | os.X_OK):
        problem = f"{path} is not writable"
    if problem is not None:
        if value is None:  # the default folder: never stop a run for it
            print(f"warning: --compile-cache: {problem}; running without the compilation cache", file=sys.stderr)
            return None
        msg = f"--compile-cache: {problem}; pass '{OFF}' to run without a cache"
        if parser is not None:
            parser.error(msg)
        raise ValueError(msg)
    jax.config.update("jax_compilation_cache_dir", str(path))
    # every program: JAX's default (1 s) leaves out ~190 small ones, 5 s of a warm tuning run
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path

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
    msg = None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        msg = f"--compile-cache: cannot create {path} ({e.strerror}); pass '{OFF}' to run without a cache"
    if msg is None and not os.access(path, os.W_OK | os.X_OK):
        msg = f"--compile-cache: {path} is not writable; pass '{OFF}' to run without a cache"
    if msg is not None:
        if value is None:
            print(f"warning: {msg.replace(f'; pass {OFF!r} to run without a cache', '')}; running without "
                  f"the compilation cache", file=sys.stderr)
            return None
        if parser is not None:
            parser.error(msg)
        raise ValueError(msg)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)  # the large programs only
    return path

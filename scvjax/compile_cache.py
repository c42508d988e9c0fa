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
from pathlib import Path

DEFAULT = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "scvjax" / "jax"
OFF = "none"


def add_argument(ap) -> None:
    ap.add_argument("--compile-cache", default=str(DEFAULT), metavar="DIR",
                    help=f"folder of JAX's persistent compilation cache: a rerun with the same settings loads "
                         f"its compiled programs instead of compiling them; '{OFF}' turns it off")


def configure(value, parser=None):
    """Turn the cache on in folder ``value`` (``'none'``: off). Returns the folder used, or None."""
    import jax
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    if value is None or str(value).lower() == OFF:
        return None
    path = Path(value).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        msg = f"--compile-cache: cannot create {path} ({e.strerror}); pass '{OFF}' to run without a cache"
        if parser is not None:
            parser.error(msg)
        raise ValueError(msg) from None
    if not os.access(path, os.W_OK | os.X_OK):
        msg = f"--compile-cache: {path} is not writable; pass '{OFF}' to run without a cache"
        if parser is not None:
            parser.error(msg)
        raise ValueError(msg)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)  # the large programs only
    return path

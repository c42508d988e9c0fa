"""Tests run in float64 (the library itself runs in float32 or float64).

Compilation dominates the suite's time (short horizons, small batches: the programs run in
milliseconds and compile in seconds), so two settings, for the tests only, make it cheaper:

* a persistent compilation cache shared by every test process of one run (the xdist workers
  and the subprocesses the CLI tests start), in a temporary folder made for that run and
  removed after it: a program compiled once in the run is loaded, not recompiled, by any
  module or process that needs it again. Nothing survives the run, so CI times are those of a
  fresh machine;
* XLA's CPU backend at optimisation level 0 with LLVM's expensive passes off: about a third
  less compile time for the gradient programs; and XLA's older CPU emitters
  (``--xla_cpu_use_fusion_emitters=false``): another quarter less (the suite took 236 s
  instead of 293 s on the 2-core machine). They change how fast the code runs, not what it
  computes to rounding (IEEE arithmetic, no fast-math either way), but the older emitters may
  round one program differently from another in the last bits: seen once, a metric 9e-16 apart
  with and without recording. The one test that asserts such bit-for-bit equality between two
  programs runs them in a subprocess without these flags (``tests/test_rollout.py``). The
  benchmark numbers in docs/ come from the CLIs, which never set these flags.
"""
import gc
import os
import shutil
import tempfile

_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true --xla_cpu_use_fusion_emitters=false"
os.environ["SCVJAX_TEST_XLA_FLAGS"] = _FLAGS  # so that a test can run a subprocess without them
if _FLAGS not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAGS).strip()
_run = os.environ.get("PYTEST_XDIST_TESTRUNUID") or str(os.getpid())
_CACHE = os.path.join(tempfile.gettempdir(), f"scvjax-test-jax-cache-{_run}")
_OWNER = "PYTEST_XDIST_WORKER" not in os.environ or os.environ.get("PYTEST_XDIST_WORKER") == "gw0"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax  # noqa: E402  (after the environment above)
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs_after_each_module():
    """Drop the compiled programs of a test module once it is done: the suite compiles hundreds of
    closed loops, and holding them all made XLA's compiler crash late in a full run (a segfault
    in backend_compile, seen once on this 2-core / 24 GB machine, never in a module run alone).
    The likely cause is the limit that stopped a nine-family comparison: every compiled program
    maps its code into the process, and the maps reach ``vm.max_map_count``; the long studies
    release their programs the same way (``experiments._common.release_compiled``). A later
    module that needs one of them again reads it from the run's persistent cache."""
    yield
    jax.clear_caches()
    gc.collect()


def pytest_sessionfinish(session, exitstatus):
    if _OWNER and os.environ.get("JAX_COMPILATION_CACHE_DIR") == _CACHE and "PYTEST_XDIST_WORKER" not in os.environ:
        shutil.rmtree(_CACHE, ignore_errors=True)

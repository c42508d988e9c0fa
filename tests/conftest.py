"""Tests run in float64 (the library itself runs in float32 or float64)."""
import gc

import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs_after_each_module():
    """Drop the compiled programs of a test module once it is done: the suite compiles hundreds of
    closed loops, and holding them all made XLA's compiler crash late in a full run (a segfault
    in backend_compile, seen once on this 2-core / 24 GB machine, never in a module run alone)."""
    yield
    jax.clear_caches()
    gc.collect()

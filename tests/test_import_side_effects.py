"""Importing the package creates no JAX array: jax.distributed.initialize must still be able to start."""
import subprocess
import sys


def test_importing_scvjax_and_tuning_leaves_the_jax_backend_unstarted():
    code = ("import scvjax, scvjax.study.feasibility, tuning.train, tuning.report\n"
            "from jax._src import xla_bridge\n"
            "assert not xla_bridge.backends_are_initialized(), 'a JAX backend was started at import'\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]

"""The gradient's cost against the forward's, for an A/B of two checkouts on one machine state.

    python -m experiments.benchmarks.benchmark_grad [--json FILE]
    # another checkout (e.g. an older commit in a git worktree at DIR), the same script:
    PYTHONPATH=DIR python experiments/benchmarks/benchmark_grad.py --json FILE

Times section 2 of ``experiments.benchmarks.benchmark`` (value_and_grad of the tuning loss against its
forward, ``recommended`` preset, tanh surrogate, batch 256, 1000 steps, float32) and the
batch-4096 float32 forward; medians of 7 calls after compilation. Prints (and writes) one JSON
object: command, forward_256_s, grad_256_s, ratio, forward_4096_rate (sample-steps/s). The package
imported is the first on the path (printed to stderr), so alternate checkouts run by run.
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _load(name: str, path: Path):
    """The module in the file ``path`` of this checkout, by its path (not through the package)."""
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _harness():
    """(the CLI kit, the timer): this checkout's files. Run from another checkout with PYTHONPATH=DIR (whose
    experiments package may predate them), as a script, they are loaded by their paths, so that this script
    imports nothing of DIR but scvjax and tuning, which are what it times; neither file imports anything of the
    repository at import time."""
    if __package__:
        import experiments._cli
        import experiments.benchmarks._timer
        return experiments._cli, experiments.benchmarks._timer
    return _load("_benchmark_grad_cli", HERE.parent / "_cli.py"), _load("_benchmark_grad_timer", HERE / "_timer.py")


def main(argv=None):
    _cli, _timer = _harness()
    _median = lambda f, *args, n=7: _timer.median_time(f, *args, repeats=n)  # noqa: E731
    ap = argparse.ArgumentParser(prog="python -m experiments.benchmarks.benchmark_grad",
                                 description=__doc__.split("\n\n")[0],
                                 parents=[_cli.json_flag(None, help="also write the result to this file")])
    args = ap.parse_args(argv)
    _cli.setup(precision="float64", backend=None)
    import jax
    import jax.numpy as jnp
    import scvjax
    from scvjax.study.uncertainty import sample_scenarios
    from tuning.objective import ObjectiveConfig, batch_rollout, robust_loss
    from tuning.parameterization import DEFAULT_MASK, from_raw, to_raw
    print(f"scvjax from {importlib.util.find_spec('scvjax').origin}", file=sys.stderr)
    f32 = lambda t: scvjax.cast_floats(t, jnp.float32)
    pre = scvjax.get_preset("recommended")
    sim = scvjax.SimConfig(horizon=1.0, record=False)
    obj = ObjectiveConfig(aggregation="mean")
    base, raw = f32(pre.params), f32(to_raw(pre.params, DEFAULT_MASK))
    cfg = dataclasses.replace(pre.config, switching="tanh")
    loss = lambda r, s: robust_loss(from_raw(r, base), s, config=cfg, sim=sim, obj=obj)[0]
    sc = f32(sample_scenarios(jax.random.PRNGKey(1), 256))
    tf = _median(jax.jit(loss), raw, sc)
    tg = _median(jax.jit(jax.value_and_grad(loss)), raw, sc)
    sc4 = f32(sample_scenarios(jax.random.PRNGKey(0), 4096))
    t4 = _median(jax.jit(lambda s: batch_rollout(base, s, config=pre.config, sim=sim).metrics.ise_z), sc4, n=5)
    res = dict(command=_cli.command_line(ap.prog, argv), forward_256_s=tf, grad_256_s=tg, ratio=tg / tf,
               forward_4096_rate=4096 * sim.n_steps / t4)
    print(json.dumps(res))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

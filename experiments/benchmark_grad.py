"""The gradient's cost against the forward's, for an A/B of two checkouts on one machine state.

    python -m experiments.benchmark_grad [--json FILE]
    # another checkout (e.g. an older commit in a git worktree at DIR), the same script:
    PYTHONPATH=DIR python experiments/benchmark_grad.py --json FILE

Times section 2 of ``experiments.benchmark`` (value_and_grad of the tuning loss against its
forward, ``recommended`` preset, tanh surrogate, batch 256, 1000 steps, float32) and the
batch-4096 float32 forward; medians of 7 calls after compilation. Prints (and writes) one JSON
object: forward_256_s, grad_256_s, ratio, forward_4096_rate (sample-steps/s). The package
imported is the first on the path (printed to stderr), so alternate checkouts run by run.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path


# Self-contained on purpose (not experiments.benchmark's timer): run from another checkout with
# PYTHONPATH=DIR, it must import nothing of this package but scvjax and tuning, which are what it times.
def _median(f, *args, n=7):
    import jax
    import numpy as np
    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.benchmark_grad", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, default=None, help="also write the result to this file")
    args = ap.parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import scvjax
    from scvjax.study.uncertainty import sample_scenarios
    from tuning.objective import ObjectiveConfig, batch_rollout, robust_loss
    from tuning.parameterization import DEFAULT_MASK, from_raw, to_raw
    import importlib.util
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
    res = dict(forward_256_s=tf, grad_256_s=tg, ratio=tg / tf, forward_4096_rate=4096 * sim.n_steps / t4)
    print(json.dumps(res))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

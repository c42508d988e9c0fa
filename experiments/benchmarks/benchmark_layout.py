"""Layout probe for the performance work: the RK4 plant alone, batch-major against state-major.

    python -m experiments.benchmarks.benchmark_layout [--json FILE]

Steps 4096 copies of the plant (eq. 13 with planing, fixed input) for 1000 RK4 steps in
float32, once with the state as (N, 4) (the layout ``jax.vmap`` of the one-sample rollout gives)
and once as (4, N) with the small matrix products written out, and prints sample-steps/s
(median of 5 after compilation). It isolates the effect of the layout of the batch axis on
this CPU (docs/BENCHMARKS.md). With ``--json FILE`` it also writes the rates and the command.
Importing it does nothing: the plant is built when ``main`` runs.
"""
from __future__ import annotations

import argparse
import sys

from experiments._cli import command_line, json_flag, setup
from experiments.benchmarks._timer import median_time

N = 4096  # samples
T = 1000  # RK4 steps
DT = 1e-3  # s
LAYOUTS = ("batch-major (N,4)", "state-major (4,N)")


def plant_steppers():
    """{layout: (jitted T-step RK4 of the float32 plant, its initial state)}, both layouts."""
    import jax
    import jax.numpy as jnp

    import scvjax
    from scvjax.model.plant import plant_matrices, planing_constants, planing_force_from
    p = scvjax.PlantParams()
    m = plant_matrices(p)
    pc = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), planing_constants(p))
    A = jnp.asarray(m.A, jnp.float32)
    B = jnp.asarray(m.B, jnp.float32)
    Dp = jnp.asarray(m.Dp, jnp.float32)
    u = jnp.full((N, 2), 0.01, jnp.float32)

    def f_bm(x):  # batch-major (N, 4), the layout under vmap
        F = planing_force_from(x[:, 2], pc)
        return x @ A.T + u @ B.T + Dp[None] * F[:, None]

    def f_sm(x):  # state-major (4, N): batch on the minor axis, products expanded by hand
        F = planing_force_from(x[2], pc)
        rows = [sum(A[i, j] * x[j] for j in range(4)) + B[i, 0] * u[:, 0] + B[i, 1] * u[:, 1] + Dp[i] * F
                for i in range(4)]
        return jnp.stack(rows)

    def rk4(f):
        def step(x, _):
            k1 = f(x); k2 = f(x + 0.5 * DT * k1); k3 = f(x + 0.5 * DT * k2); k4 = f(x + DT * k3)
            return x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4), None
        return jax.jit(lambda x: jax.lax.scan(step, x, None, length=T)[0])

    x0 = jnp.tile(jnp.asarray([0, 0, 0.5, 0], jnp.float32), (N, 1))
    return {LAYOUTS[0]: (rk4(f_bm), x0), LAYOUTS[1]: (rk4(f_sm), x0.T)}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.benchmarks.benchmark_layout",
                                 description=__doc__.split("\n\n")[0],
                                 parents=[json_flag(None, help="also write the rates (and the command) to this file")])
    args = ap.parse_args(argv)
    setup(precision="float32", backend=None)  # the plant in float32, as the arrays are built
    rates = {}
    for name, (g, x) in plant_steppers().items():
        rates[name] = N * T / median_time(g, x, repeats=5)
        print(name, f"{rates[name]:.3g} sample-steps/s (RK4 plant only, float32)")
    if args.json is not None:
        from scvjax.outputs import write_json
        write_json(args.json, dict(command=command_line(ap.prog, argv), samples=N, steps=T, dtype="float32",
                                   sample_steps_per_s=rates))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

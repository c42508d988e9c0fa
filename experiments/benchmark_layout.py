"""Layout probe for the performance work: the RK4 plant alone, batch-major against state-major.

    python -m experiments.benchmark_layout

Steps 4096 copies of the plant (eq. 13 with planing, fixed input) for 1000 RK4 steps in
float32, once with the state as (N, 4) (the layout ``jax.vmap`` of the one-sample rollout gives)
and once as (4, N) with the small matrix products written out, and prints sample-steps/s
(median of 5 after compilation). It isolates the effect of the layout of the batch axis on
this CPU (docs/BENCHMARKS.md).
"""
import time

import jax
import jax.numpy as jnp
import numpy as np

import scvjax
from scvjax.model.plant import plant_matrices, planing_constants, planing_force_from
p = scvjax.PlantParams(); m = plant_matrices(p); pc = planing_constants(p)
A = jnp.asarray(m.A, jnp.float32); B = jnp.asarray(m.B, jnp.float32); Dp = jnp.asarray(m.Dp, jnp.float32)
pc = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), pc)
N = 4096; T = 1000; dt = 1e-3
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
        k1 = f(x); k2 = f(x + 0.5 * dt * k1); k3 = f(x + 0.5 * dt * k2); k4 = f(x + dt * k3)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), None
    return jax.jit(lambda x: jax.lax.scan(step, x, None, length=T)[0])
x0 = jnp.tile(jnp.asarray([0, 0, 0.5, 0], jnp.float32), (N, 1))
def main():
    for name, f, x in (("batch-major (N,4)", f_bm, x0), ("state-major (4,N)", f_sm, x0.T)):
        g = rk4(f)
        g(x).block_until_ready()
        ts = []
        for _ in range(5):
            t0 = time.perf_counter()
            g(x).block_until_ready()
            ts.append(time.perf_counter() - t0)
        print(name, f"{N * T / float(np.median(ts)):.3g} sample-steps/s (RK4 plant only, float32)")


if __name__ == "__main__":
    main()

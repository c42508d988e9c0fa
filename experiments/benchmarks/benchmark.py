"""Benchmark harness of the closed loop (RK4 plant, RBF adaptive SMC, ``recommended`` preset).

    python -m experiments.benchmarks.benchmark [--json results/benchmark.json] [--quick] [--only sensing]

Measures in one run (medians of several timed calls after compilation):
  1. forward throughput (sample-steps/s) at batch 1, 16, 256, 4096 in float32 and float64;
  2. time of value_and_grad of the tuning objective / time of the forward, same batch and horizon;
  3. peak memory of that gradient for horizons 1e3, 1e4, 1e5 steps, with and without
     ``jax.checkpoint`` (XLA's memory analysis of the compiled program: arguments + outputs +
     temporaries, no execution);
  4. compile time against horizon;
  5. baselines on the same closed loop: NumPy stepping all samples together in a Python loop,
     and one SciPy ``solve_ivp`` per sample per control interval (``experiments._numpy_loop``; one timed
     call after a one-step warm-up);
  6. FLOPs per sample-step from XLA's cost analysis and the fraction of this CPU's peak rate
     (cores x clock x SIMD lanes x FMA units x 2);
  7. the cost of the sensing model (``scvjax.model.sensing``: the ``sensed`` scenario's suite, Kalman
     estimate of w, latency, 500 Hz control) against the noise-free forward on the same samples,
     batch and dtype, the two timed alternately in one run (``--only sensing`` runs this alone).
``--quick`` shrinks every size (for the test suite); its numbers are not meaningful. Every time is
taken by the benchmarks' one timer (``experiments.benchmarks._timer``). The JSON records the command
(``command``).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments._cli import command_line, json_flag, overwrite_flag, quick_flag, setup
from experiments.benchmarks._timer import median, median_time, stopwatch, time_calls

ROOT = Path(__file__).resolve().parents[2]


def cpu_peak():
    """(peak float32 FLOP/s, peak float64 FLOP/s, description) from /proc/cpuinfo."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        info = ""
    cores = os.cpu_count() or 1
    mhz = [float(m) for m in re.findall(r"cpu MHz\s*:\s*([\d.]+)", info)]
    ghz = (max(mhz) / 1e3) if mhz else float("nan")
    flags = set(re.findall(r"^flags\s*:\s*(.*)$", info, re.M)[0].split()) if "flags" in info else set()
    bits = 512 if "avx512f" in flags else 256 if "avx2" in flags else 128
    fma_units = 2 if "fma" in flags else 1
    lanes32, lanes64 = bits // 32, bits // 64
    p32 = cores * ghz * 1e9 * lanes32 * fma_units * 2
    p64 = cores * ghz * 1e9 * lanes64 * fma_units * 2
    model = (re.findall(r"model name\s*:\s*(.*)", info) or [platform.processor()])[0]
    desc = (f"{cores} cores x {ghz:.2f} GHz x {lanes32} float32 lanes ({bits}-bit SIMD) x {fma_units} FMA units x "
            f"2 flops/FMA = {p32 / 1e9:.1f} GFLOP/s float32, {p64 / 1e9:.1f} GFLOP/s float64 ({model}; FMA units per "
            "core assumed 2 where the fma flag is present)")
    return p32, p64, desc


TWO_DEVICE_CHILD = r"""
import os, sys, json
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=%(nd)d"
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
import scvjax
from experiments.benchmarks._timer import median_time
from scvjax.study.uncertainty import sample_scenarios
from tuning.objective import batch_rollout
pre = scvjax.get_preset("recommended")
cast = lambda t: scvjax.cast_floats(t, jnp.float32)
mesh = Mesh(np.asarray(jax.devices()), ("samples",))
sim = scvjax.SimConfig(horizon=%(steps)d * 1e-3, record=False)
params = cast(pre.params)
out = {}
for B in %(batches)r:
    sc = cast(sample_scenarios(jax.random.PRNGKey(0), B))
    sc = jax.tree_util.tree_map(lambda a: jax.device_put(a, NamedSharding(mesh, P("samples", *([None] * (a.ndim - 1))))), sc)
    f = jax.jit(lambda s: batch_rollout(params, s, config=pre.config, sim=sim).metrics.ise_z)
    out[str(B)] = B * sim.n_steps / median_time(f, sc, repeats=%(repeats)d)
print(json.dumps(dict(devices=len(jax.devices()), rates=out)))
"""


def two_device_forward(steps, batches, repeats):
    """float32 forward on 2 forced host devices (one per core), batch sharded: {batch: rate}."""
    import json
    import subprocess
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")  # the timer, from any folder
    code = TWO_DEVICE_CHILD % dict(nd=2, steps=steps, batches=tuple(batches), repeats=repeats)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    if r.returncode != 0:
        raise RuntimeError(f"two-device probe failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _cast(tree, dtype):
    import scvjax
    return scvjax.cast_floats(tree, dtype)


def sensing_cost(batches, steps, repeats, dtypes=("float32", "float64")):
    """{dtype: {batch: {forward_s, sensing_s, ratio}}}: the sensed scenario's samples flown with and without
    their sensors (the same jitted path, ``tuning.objective.batch_rollout``), timed alternately, medians."""
    import scvjax
    from scvjax.study.scenario import get_scenario
    from tuning.objective import batch_rollout
    sc = get_scenario("sensed")
    pre = scvjax.get_preset("recommended")
    ref = sc.reference()
    sim_s = sc.sim(horizon=steps * sc.dt, record=False)
    sim_0 = dataclasses.replace(sim_s, sensing=scvjax.SimConfig().sensing)
    out = {}
    for dtype in dtypes:
        out[dtype] = {}
        params, r = _cast(pre.params, dtype), _cast(ref, dtype)
        for B in batches:
            s = _cast(sc.samples(jax.random.PRNGKey(0), B), dtype)
            f0 = jax.jit(lambda s: batch_rollout(params, s._replace(sensors=None), config=pre.config, sim=sim_0,
                                                 reference=r).metrics.ise_z)
            fs = jax.jit(lambda s: batch_rollout(params, s, config=pre.config, sim=sim_s, reference=r).metrics.ise_z)
            ts = time_calls(dict(forward=f0, sensing=fs), s, repeats=repeats)  # alternating: a load change hits both
            a, b = median(ts["forward"]), median(ts["sensing"])
            out[dtype][str(B)] = dict(forward_s=a, sensing_s=b, ratio=b / a)
            print(f"sensing {dtype} batch {B}: forward {a:.3f} s, with sensing {b:.3f} s, ratio {b / a:.2f}", flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python -m experiments.benchmarks.benchmark", description=__doc__.split("\n\n")[0],
        parents=[json_flag("results/benchmark.json", help="output JSON (default results/benchmark.json)"),
                 quick_flag(help="tiny sizes, for the tests"),
                 overwrite_flag(help="replace an existing --json file (refused otherwise)")])
    ap.add_argument("--only", choices=("sensing",), default=None,
                    help="run one section alone: 'sensing' (the sensing model against the noise-free forward)")
    args = ap.parse_args(argv)
    from experiments._common import check_out_file
    check_out_file(args.json, ap, flag="--json", overwrite=args.overwrite)  # before any measurement
    setup(precision="float64", backend=None)  # float64 available; each measurement picks its dtype
    import scvjax
    from scvjax.study.uncertainty import sample_scenarios
    from tuning.objective import ObjectiveConfig, batch_rollout, robust_loss
    from tuning.parameterization import DEFAULT_MASK, from_raw, to_raw
    from experiments._common import write_json
    from experiments._numpy_loop import numpy_rollout, scipy_rollout

    q = args.quick
    batches = (1, 16, 256, 4096)
    accel = jax.default_backend() != "cpu"
    ladder = () if q or not accel else (16_384, 65_536, 262_144, 1_048_576)  # an accelerator: up to 1e6 samples
    steps = 20 if q else 1000
    repeats = 2 if q else 5
    pre = scvjax.get_preset("recommended")
    res = dict(command=command_line(ap.prog, argv), quick=q, preset=pre.name,
               machine=dict(platform=platform.platform(), python=sys.version.split()[0], jax=jax.__version__,
                            devices=[str(d) for d in jax.devices()], cpu_count=os.cpu_count(),
                            backend=jax.default_backend(), device_kind=jax.devices()[0].device_kind))
    p32, p64, desc = cpu_peak()
    res["peak_flops"] = dict(float32=p32, float64=p64, derivation=desc)
    sens_batches, sens_steps = ((16,), 20) if q else ((256, 4096), 1000)
    if args.only == "sensing":
        res["sensing_over_forward"] = sensing_cost(sens_batches, sens_steps, repeats)
        res["sensing_setup"] = dict(steps=sens_steps, scenario="sensed", preset=pre.name)
        write_json(args.json, res)
        print(f"wrote {args.json}")
        return 0

    def forward_fn(sim, dtype, B):
        sc = _cast(sample_scenarios(jax.random.PRNGKey(0), B), dtype)
        params = _cast(pre.params, dtype)
        return jax.jit(lambda s: batch_rollout(params, s, config=pre.config, sim=sim).metrics.ise_z), sc

    # 1. forward throughput
    fwd = {}
    sim = scvjax.SimConfig(horizon=steps * 1e-3, record=False)
    for dtype in ("float32", "float64"):
        fwd[dtype] = {}
        for B in batches:
            f, sc = forward_fn(sim, dtype, B)
            t = median_time(f, sc, repeats=repeats)
            fwd[dtype][str(B)] = B * sim.n_steps / t
            print(f"forward {dtype} batch {B}: {fwd[dtype][str(B)]:.3g} sample-steps/s", flush=True)
    for B in ladder:  # float32 only: float64 is a fraction of the rate on most accelerators
        f, sc = forward_fn(sim, "float32", B)
        t = median_time(f, sc, repeats=repeats)
        fwd["float32"][str(B)] = B * sim.n_steps / t
        print(f"forward float32 batch {B}: {fwd['float32'][str(B)]:.3g} sample-steps/s", flush=True)
    res["forward_sample_steps_per_s"] = fwd
    res["forward_steps"] = sim.n_steps
    res["forward_path"] = ("tuning.objective.batch_rollout = scvjax.rollout_batch's jitted core (structure of arrays, "
                           "batch as the minor axis), one CPU device")

    # 1b. the same forward as jax.vmap of the one-sample rollout (the layout before the rewrite)
    Bv = 16 if q else 4096
    scv = _cast(sample_scenarios(jax.random.PRNGKey(0), Bv), "float32")
    pv = _cast(pre.params, "float32")
    refv = _cast(scvjax.paper_reference(), "float32")
    fv = jax.jit(lambda s: jax.vmap(lambda pl, d, x: scvjax.rollout(
        pl, pv, x, reference=refv, disturbance=d, config=pre.config, sim=sim, check=False).metrics.ise_z)(
        s.plant, s.disturbance, s.x0))
    vm = Bv * sim.n_steps / median_time(fv, scv, repeats=repeats)
    res["vmap_forward_float32"] = {str(Bv): vm}
    res["batched_over_vmap_float32"] = fwd["float32"][str(Bv)] / vm
    print(f"vmap of the single rollout, float32 batch {Bv}: {vm:.3g} sample-steps/s "
          f"(batched path {res['batched_over_vmap_float32']:.2f}x faster)", flush=True)

    # 1c. two forced host devices, batch sharded (one XLA CPU device runs a step on one core)
    if not accel:  # forced host devices are a CPU measurement
        two = two_device_forward(steps, (256, 1024, 4096) if not q else (16,), repeats)
        res["forward_float32_two_devices"] = two["rates"]
        print("2 host devices, float32: " + ", ".join(f"batch {b}: {r:.3g}" for b, r in two["rates"].items()), flush=True)

    # 2. grad / forward (float32, batch 256)
    Bg = 16 if q else 256
    obj = ObjectiveConfig(aggregation="mean")
    sc = _cast(sample_scenarios(jax.random.PRNGKey(1), Bg), "float32")
    base = _cast(pre.params, "float32")
    raw = _cast(to_raw(pre.params, DEFAULT_MASK), "float32")
    tcfg = dataclasses.replace(pre.config, switching="tanh")
    loss = lambda r, s, sim_: robust_loss(from_raw(r, base), s, config=tcfg, sim=sim_, obj=obj)[0]
    simg = scvjax.SimConfig(horizon=steps * 1e-3, record=False)
    t_f = median_time(jax.jit(lambda r, s: loss(r, s, simg)), raw, sc, repeats=repeats)
    t_g = median_time(jax.jit(jax.value_and_grad(lambda r, s: loss(r, s, simg))), raw, sc, repeats=repeats)
    res["grad_over_forward"] = t_g / t_f
    res["grad_over_forward_setup"] = dict(batch=Bg, steps=simg.n_steps, dtype="float32", forward_s=t_f, grad_s=t_g)
    print(f"value_and_grad / forward = {t_g / t_f:.2f} (batch {Bg}, {simg.n_steps} steps)", flush=True)

    # 3. gradient memory and 4. compile time against horizon (compile only)
    horizons = (100,) if q else (1000, 10_000, 100_000)  # quick: one horizon (compiles dominate)
    mem, comp = {}, {}
    Bm = 16 if q else 256
    scm = _cast(sample_scenarios(jax.random.PRNGKey(2), Bm), "float32")
    from tuning.train import block_size
    for n in horizons:
        mem[str(n)] = {}
        for ck in (False, True):
            s_ = scvjax.SimConfig(horizon=n * 1e-3, record=False, checkpoint=ck, record_every=block_size(n) if ck else 1)
            compiled, t_c = stopwatch(lambda: jax.jit(jax.value_and_grad(lambda r, s: loss(r, s, s_))).lower(
                raw, scm).compile())
            ma = compiled.memory_analysis()
            total = int(ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes
                        - getattr(ma, "alias_size_in_bytes", 0))
            mem[str(n)]["checkpoint" if ck else "no_checkpoint"] = total
            print(f"grad memory, {n} steps x {Bm} samples, checkpoint={ck}: {total / 2**20:.1f} MiB "
                  f"(compile {t_c:.1f} s)", flush=True)
        s_ = scvjax.SimConfig(horizon=n * 1e-3, record=False)
        f, scf = forward_fn(s_, "float32", Bm)
        ts = []
        for _ in range(1 if q else 3):  # trace + lower + compile, from scratch each time
            jax.clear_caches()  # else a repeated lowering is served from JAX's in-memory executable cache
            ts.append(stopwatch(lambda: f.lower(scf).compile())[1])
        comp[str(n)] = float(np.median(ts))
        print(f"forward compile, {n} steps: {comp[str(n)]:.2f} s (median of {len(ts)})", flush=True)
    res["grad_peak_bytes"] = mem
    res["grad_peak_bytes_setup"] = dict(batch=Bm, dtype="float32", source="XLA memory_analysis of the compiled "
                                        "value_and_grad: arguments + outputs + temporaries")
    res["compile_s"] = comp

    # 5. baselines (a warm-up call first: the per-sample plant constants are cached, not benchmarked)
    def rate(fn, n_samples, n_steps):
        fn(1)  # the warm-up: one step (the per-sample plant constants are cached), then one timed call
        return n_samples * n_steps / median_time(fn, n_steps, repeats=1, warmup=0)
    Bn = 64 if q else 4096
    n_np = 5 if q else 20
    cx = np.asarray(sample_scenarios(jax.random.PRNGKey(3), Bn).plant.cx0)
    np_rate = rate(lambda n: numpy_rollout(pre.params, pre.config, cx, 0.1, n), Bn, n_np)
    np1_rate = rate(lambda n: numpy_rollout(pre.params, pre.config, cx[:1], 0.1, n), 1, 20 if q else 500)
    n_sp = 5 if q else 50
    sp_rate = rate(lambda n: scipy_rollout(pre.params, pre.config, 0.82, 0.1, n), 1, n_sp)
    jax_rate = fwd["float64"]["4096"]
    res["baselines"] = dict(numpy_sample_steps_per_s=np_rate, numpy_batch=Bn, numpy_steps=n_np,
                            numpy_single_sample_steps_per_s=np1_rate,
                            scipy_sample_steps_per_s=sp_rate, scipy_steps=n_sp,
                            jax_float64_batch4096_sample_steps_per_s=jax_rate,
                            note="the NumPy loop steps all samples together (float64); SciPy: one solve_ivp "
                                 "(RK45, rtol 1e-8) per sample per control interval; JAX compared in float64")
    res["speedup_vs_numpy"] = jax_rate / np_rate
    res["speedup_vs_numpy_single_sample"] = jax_rate / np1_rate
    res["speedup_vs_scipy"] = jax_rate / sp_rate
    print(f"NumPy loop {np_rate:.3g} sample-steps/s at batch {Bn}, {np1_rate:.3g} for one sample; SciPy "
          f"{sp_rate:.3g}; JAX (batch 4096) / NumPy (same batch) {res['speedup_vs_numpy']:.3g}x, / NumPy (one sample) "
          f"{res['speedup_vs_numpy_single_sample']:.3g}x, / SciPy {res['speedup_vs_scipy']:.3g}x", flush=True)

    # 6. FLOPs per sample-step (the scan body is one step; XLA counts a loop body once)
    Bf = 256
    flops = {}
    for n in (50, 100):
        f, scf = forward_fn(scvjax.SimConfig(horizon=n * 1e-3, record=False), "float32", Bf)
        ca = f.lower(scf).compile().cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        flops[n] = float(ca.get("flops", float("nan")))
    per_step = flops[100] / Bf if abs(flops[100] - flops[50]) < 1e-6 * max(flops[100], 1) else \
        (flops[100] - flops[50]) / (50 * Bf)
    res["flops_per_sample_step"] = per_step
    res["flops_note"] = ("XLA cost analysis of the float32 forward at batch 256; the analysis counts a while-loop "
                         "body once, so the count for one closed-loop step is the total / batch")
    achieved = per_step * fwd["float32"]["4096"]
    res["achieved_flops_float32_batch4096"] = achieved
    res["roofline_fraction"] = achieved / p32
    print(f"{per_step:.0f} FLOPs per sample-step; {achieved / 1e9:.2f} GFLOP/s at batch 4096 float32 = "
          f"{100 * res['roofline_fraction']:.2f} % of {p32 / 1e9:.0f} GFLOP/s peak", flush=True)
    # 7. the sensing model against the noise-free forward
    res["sensing_over_forward"] = sensing_cost(sens_batches, sens_steps, repeats)
    res["sensing_setup"] = dict(steps=sens_steps, scenario="sensed", preset=pre.name)
    write_json(args.json, res)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

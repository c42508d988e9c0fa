"""Where the time of the closed loop goes: kernels per step, bytes per sample-step, top kernels.

    python -m experiments.benchmarks.benchmark_profile [--batch 4096] [--steps 50] [--json results/profile.json]

For the float32 forward of the ``recommended`` preset (the batched path, ``tuning.objective.
batch_rollout``) and for value_and_grad of the tuning objective (batch 256): counts the
kernels (XLA fusions) in the compiled while-loop body, reads XLA's cost analysis (FLOPs and
bytes accessed per sample-step; the analysis counts a loop body once), and runs one call under
``jax.profiler`` to list the kernels that take the most time (the trace's per-kernel events,
summed over the steps). It backs the "what limits the speed" part of docs/BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import glob
import gzip
import json
import re
import shutil
import sys
import tempfile

import jax

import scvjax as _scvjax
from experiments._cli import command_line, json_flag, setup


def _cast(tree):
    return _scvjax.cast_floats(tree, "float32")


def _analyse(f, args, samples, steps, top):
    compiled = f.lower(*args).compile()
    text = compiled.as_text()
    body = sum(1 for line in text.split("\n") if " fusion(" in line and "/while/body" in line)
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    jax.block_until_ready(f(*args))
    tmp = tempfile.mkdtemp()
    try:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            jax.block_until_ready(f(*args))
        path = glob.glob(f"{tmp}/**/*.json.gz", recursive=True)[0]
        events = json.load(gzip.open(path))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    events = events["traceEvents"] if isinstance(events, dict) else events
    dur, count = collections.Counter(), collections.Counter()
    kernel = re.compile(r"(fusion|copy|wrapped_|dynamic|cond|select|concatenate)")
    for e in events:
        if e.get("ph") == "X" and kernel.search(e.get("name", "")) and not e["name"].startswith("$"):
            dur[e["name"]] += e.get("dur", 0.0)
            count[e["name"]] += 1
    n_kernels = sum(count.values())
    return dict(
        while_body_fusions=body,
        kernels_executed_per_step=n_kernels / steps,
        flops_per_sample_step=float(ca.get("flops", float("nan"))) / samples,
        bytes_accessed_per_sample_step=float(ca.get("bytes accessed", float("nan"))) / samples,
        kernel_time_per_step_us=sum(dur.values()) / steps,
        top_kernels=[dict(name=k, us_per_step=v / steps, calls=count[k]) for k, v in dur.most_common(top)],
    )


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.benchmarks.benchmark_profile",
                                 description=__doc__.split("\n\n")[0],
                                 parents=[json_flag("results/profile.json", help="output JSON (default "
                                                                                 "results/profile.json)")])
    ap.add_argument("--batch", type=int, default=4096, help="samples per rollout (default 4096)")
    ap.add_argument("--steps", type=int, default=50, help="control steps profiled (default 50)")
    ap.add_argument("--top", type=int, default=8, help="most expensive ops listed (default 8)")
    args = ap.parse_args(argv)
    if args.batch < 1 or args.steps < 2:
        ap.error("--batch >= 1 and --steps >= 2")
    setup(precision="float32", backend=None)  # float32 throughout (x64 left as it is, off in a fresh process)
    import scvjax
    from experiments._common import write_json
    from scvjax.study.uncertainty import sample_scenarios
    from tuning.objective import ObjectiveConfig, batch_rollout, robust_loss
    from tuning.parameterization import DEFAULT_MASK, from_raw, to_raw

    pre = scvjax.get_preset("recommended")
    sim = scvjax.SimConfig(horizon=args.steps * 1e-3, record=False)
    params = _cast(pre.params)
    sc = _cast(sample_scenarios(jax.random.PRNGKey(0), args.batch))
    fwd = jax.jit(lambda s: batch_rollout(params, s, config=pre.config, sim=sim).metrics.ise_z)
    res = dict(command=command_line(ap.prog, argv), steps=sim.n_steps)
    res["forward"] = dict(batch=args.batch, **_analyse(fwd, (sc,), args.batch, sim.n_steps, args.top))

    Bg = 256
    scg = _cast(sample_scenarios(jax.random.PRNGKey(1), Bg))
    raw = _cast(to_raw(pre.params, DEFAULT_MASK))
    cfg = dataclasses.replace(pre.config, switching="tanh")
    obj = ObjectiveConfig(aggregation="mean")
    loss = lambda r, s: robust_loss(from_raw(r, params), s, config=cfg, sim=sim, obj=obj)[0]
    res["value_and_grad"] = dict(batch=Bg, **_analyse(jax.jit(jax.value_and_grad(loss)), (raw, scg), Bg,
                                                       sim.n_steps, args.top))
    for k in ("forward", "value_and_grad"):
        r = res[k]
        print(f"{k} (batch {r['batch']}): {r['while_body_fusions']} fusions in the loop body, "
              f"{r['kernels_executed_per_step']:.0f} kernels executed per step, "
              f"{r['bytes_accessed_per_sample_step']:.0f} bytes and {r['flops_per_sample_step']:.0f} FLOPs per "
              f"sample-step (cost analysis), {r['kernel_time_per_step_us']:.0f} us of kernel time per step (profiled)")
        for t in r["top_kernels"]:
            print(f"    {t['us_per_step']:8.1f} us/step  {t['name']}")
    write_json(args.json, res)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Sweep throughput on 1 and 2 devices for the same total work.

    python -m experiments.benchmarks.benchmark_sweep [--json results/benchmark_sweep.json] [--samples 1024]
                                                     [--horizon 2] [--repeats 3]

On a CPU the two devices are forced host devices (XLA_FLAGS=--xla_force_host_platform_device_count=2),
so each device is a share of the same cores: the ratio measures how well the sharded sweep
uses both cores. Each configuration runs in its own subprocess (the flag must be set before
JAX starts); the median of ``--repeats`` timed sweeps after a warm-up is reported (the benchmarks'
timer, ``experiments.benchmarks._timer``). The JSON records the command.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from experiments._cli import command_line, horizon_flag, json_flag, setup
from experiments.benchmarks._timer import median

ROOT = Path(__file__).resolve().parents[2]
CHILD = r"""
import os, sys, json
if %(pin)r:
    os.sched_setaffinity(0, {0})
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=%(nd)d %(extra)s"
from experiments._cli import setup
setup(precision="float64", backend=None)
import jax
import scvjax
from experiments.benchmarks._timer import time_calls
from scvjax.study.sweep import sweep
from scvjax.study.uncertainty import sample_scenarios
pre = scvjax.get_preset("recommended")
sc = sample_scenarios(jax.random.PRNGKey(0), %(n)d)
sim = scvjax.SimConfig(horizon=%(h)r, record=False)
kw = dict(config=pre.config, sim=sim, chunk_size=%(n)d)
last = {}
def run():
    last["res"] = sweep(pre.params, sc, **kw)
    return last["res"]
ts = time_calls(run, repeats=%(r)d)["f"]   # after one untimed call: compile + warm up
print(json.dumps(dict(devices=last["res"].devices, times=ts, sample_steps=%(n)d * sim.n_steps)))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python -m experiments.benchmarks.benchmark_sweep", description=__doc__.split("\n\n")[0],
        parents=[json_flag("results/benchmark_sweep.json", help="output JSON (default results/benchmark_sweep.json)"),
                 horizon_flag(2.0, help="simulated time, s (default 2)")])
    ap.add_argument("--samples", type=int, default=1024, help="samples per sweep (default 1024)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats, the median is reported (default 3)")
    args = ap.parse_args(argv)
    if args.samples < 2 or args.repeats < 1 or not args.horizon > 0:
        ap.error("--samples >= 2, --repeats >= 1, --horizon > 0")
    setup(precision=None, backend=None)  # no JAX here: each child process sets up its own
    from experiments._common import write_json
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")  # the kit and the timer, from any folder
    modes = {
        # XLA's default: one CPU device already spreads a computation over the cores
        "default": "",
        # the flags that used to make a CPU device single-threaded (kept to show they do not here)
        "one_thread_per_device": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
    }
    res = dict(command=command_line(ap.prog, argv), samples=args.samples, horizon_s=args.horizon,
               repeats=args.repeats, cpu_count=os.cpu_count(),
               note="forced host devices on one 2-core CPU: both configurations share the same cores")
    for mode, extra in modes.items():
        out = {}
        for nd in (1, 2):
            code = CHILD % dict(nd=nd, n=args.samples, h=args.horizon, r=args.repeats, extra=extra, pin=False)
            r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
            if r.returncode != 0:
                print(r.stderr[-2000:], file=sys.stderr)
                return 1
            d = json.loads(r.stdout.strip().splitlines()[-1])
            med = median(d["times"])
            out[str(nd)] = dict(devices=d["devices"], median_s=med, times_s=d["times"],
                                sample_steps_per_s=d["sample_steps"] / med)
            print(f"[{mode}] {nd} device(s): median {med:.2f} s, {d['sample_steps'] / med:.3g} sample-steps/s",
                  flush=True)
        ratio = out["2"]["sample_steps_per_s"] / out["1"]["sample_steps_per_s"]
        res[mode] = dict(xla_flags=extra, by_devices=out, throughput_ratio_2_over_1=ratio)
        print(f"[{mode}] throughput ratio 2 / 1 devices: {ratio:.2f}", flush=True)
    # one device confined to one core: how much one device already gains from the second core
    code = CHILD % dict(nd=1, n=args.samples, h=args.horizon, r=args.repeats, extra="", pin=True)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    if r.returncode == 0:
        d = json.loads(r.stdout.strip().splitlines()[-1])
        med = median(d["times"])
        res["one_device_one_core"] = dict(median_s=med, sample_steps_per_s=d["sample_steps"] / med,
                                          intra_device_speedup=res["default"]["by_devices"]["1"]["sample_steps_per_s"]
                                          / (d["sample_steps"] / med))
        print(f"[1 device pinned to 1 core] median {med:.2f} s; one unpinned device is "
              f"{res['one_device_one_core']['intra_device_speedup']:.2f}x faster", flush=True)
    write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())

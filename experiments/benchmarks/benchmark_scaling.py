"""Scaling beyond one device: multi-process sweeps and data-parallel tuning, measured.

    python -m experiments.benchmarks.benchmark_scaling [--out docs/figures/scaling] [--samples 1000] [--chunk 250]
        [--batch 16] [--steps 6] [--quick]

1. Sweep of ``--samples`` admissible-scenario closed loops (exact laws, float64): one process
   with one CPU device; two processes (``python -m scvjax.study.launch 2``) with one device each; one
   process with two forced host devices. Each run first compiles on a warm-up sweep (same chunk
   shape), then times the sweep itself; the per-sample metrics of every run are compared with
   the one-process run (largest relative difference).
2. Tuning step (``tuning.train.tune``, the admissible scenario's defaults, ``--batch`` samples,
   ``--steps`` steps) on one and on two forced host devices, the batch split over them
   (``TuneConfig.data_parallel``): the median step time after the first (compiling) step, and
   the largest relative difference between the two runs' tuned gains.

Writes OUT/scaling.json (with the command) and OUT/manifest.json, and prints a table. Every run is a
fresh subprocess; times are taken by the benchmarks' timer (``experiments.benchmarks._timer``).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from experiments._cli import command_line, finish, horizon_flag, out_flag, quick_flag, setup
from experiments.benchmarks._timer import stopwatch

ROOT = Path(__file__).resolve().parents[2]
MODULE = "experiments.benchmarks.benchmark_scaling"


def _env(devices):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _worker_sweep(args):
    import jax
    from scvjax.study import distributed
    group = distributed.from_arguments(args, argparse.ArgumentParser())
    import numpy as np
    import scvjax
    from scvjax.study.scenario import get_scenario
    from scvjax.study.sweep import sweep
    sc = get_scenario("admissible")
    if args.horizon:
        import dataclasses
        sc = dataclasses.replace(sc, horizon=args.horizon)
    pre = scvjax.get_preset("recommended")
    scen = sc.samples(jax.random.PRNGKey(0), args.samples)
    kw = dict(config=pre.config, sim=sc.sim(record=False), reference=sc.reference(), chunk_size=args.chunk,
              processes=group)
    with distributed.session(group):
        from scvjax.study.uncertainty import take
        warm = take(scen, np.arange(min(args.chunk * group.count, args.samples)))
        sweep(pre.params, warm, resume_dir=Path(args.work) / "warm", **kw)  # compiles the chunk program
        res, wall = stopwatch(sweep, pre.params, scen, resume_dir=Path(args.work) / "run", **kw)
        if group.is_writer:
            np.savez(Path(args.work) / "result.npz", diverged=res.diverged,
                     **{f"m_{k}": v for k, v in res.metrics.items()})
            (Path(args.work) / "timing.json").write_text(json.dumps(dict(
                wall_s=wall, processes=res.processes, devices=res.devices, steps=sc.sim().n_steps,
                sample_steps_per_s=args.samples * sc.sim().n_steps / wall)))


def _worker_tune(args):
    import jax
    import numpy as np
    from tuning.train import TuneConfig, tune
    cfg = TuneConfig(steps=args.steps, batch=args.batch, holdout=4, checkpoint_every=10**6, val_every=10**6,
                     keep_best=False, horizon=args.horizon or None)
    res = tune(cfg, tempfile.mkdtemp())
    st = [h["step_time_s"] for h in res.history]
    (Path(args.work) / "tune.json").write_text(json.dumps(dict(
        devices=len(jax.devices()), step_time_s=st, median_step_s=float(np.median(st[1:])) if len(st) > 1 else None,
        loss=[h["loss"] for h in res.history], grad_norm=[h["grad_norm"] for h in res.history],
        params={k: np.asarray(v, float).tolist() for k, v in res.params._asdict().items() if k != "model"})))


def _max_rel(a, b):
    import numpy as np
    a, b = np.asarray(a, float), np.asarray(b, float)
    ok = np.isfinite(a) & np.isfinite(b)
    if not (np.isfinite(a) == np.isfinite(b)).all():
        return float("inf")
    if not ok.any():
        return 0.0
    return float(np.max(np.abs(a[ok] - b[ok]) / np.maximum(np.abs(a[ok]), 1e-300)))


def _run(cmd, env, label):
    print(f"running: {label}", flush=True)
    r, wall = stopwatch(subprocess.run, cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{label} failed (exit {r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}")
    return wall


def main(argv=None):
    ap = argparse.ArgumentParser(prog=f"python -m {MODULE}", description=__doc__.split("\n\n")[0],
                                 parents=[out_flag("results/scaling", help="output folder"),
                                          horizon_flag(None, help="simulated time, s (default: the scenario's)"),
                                          quick_flag(help="tiny sizes, for the tests")])
    ap.add_argument("--samples", type=int, default=1000, help="sweep samples (default 1000)")
    ap.add_argument("--chunk", type=int, default=250, help="sweep chunk (default 250)")
    ap.add_argument("--batch", type=int, default=16, help="tuning batch (default 16, the tuner's)")
    ap.add_argument("--steps", type=int, default=6, help="tuning steps per run (default 6)")
    ap.add_argument("--worker", choices=("sweep", "tune"), default=None, help=argparse.SUPPRESS)
    ap.add_argument("--work", default=None, help=argparse.SUPPRESS)
    from scvjax.study import distributed
    distributed.add_arguments(ap)
    args = ap.parse_args(argv)
    setup(precision="float64", backend=None)  # the workers sweep and tune in float64
    if args.worker == "sweep":
        return _worker_sweep(args)
    if args.worker == "tune":
        return _worker_tune(args)
    from scvjax.outputs import check_out_dir, write_json
    check_out_dir(args.out, ap)
    if args.quick:
        args.samples, args.chunk, args.batch, args.steps, args.horizon = 8, 4, 4, 2, 0.05
    import numpy as np
    me = [sys.executable, "-m", MODULE, "--samples", str(args.samples), "--chunk",
          str(args.chunk), "--batch", str(args.batch), "--steps", str(args.steps)] + (
        ["--horizon", str(args.horizon)] if args.horizon else [])
    res = dict(command=command_line(MODULE, argv), samples=args.samples, chunk=args.chunk, cpu_count=os.cpu_count(), sweep={}, tuning={})
    runs = {"1 process, 1 device": (1, 1), "2 processes, 1 device each": (2, 1), "1 process, 2 devices": (1, 2)}
    base = None
    with tempfile.TemporaryDirectory() as tmp:
        for label, (procs, devs) in runs.items():
            work = Path(tmp) / f"sweep_{procs}_{devs}"
            work.mkdir()
            cmd = me + ["--worker", "sweep", "--work", str(work)]
            if procs > 1:
                cmd = [sys.executable, "-m", "scvjax.study.launch", str(procs), "--devices-per-process", str(devs), "--"] + cmd
            total = _run(cmd, _env(devs), f"sweep, {label}")
            t = json.loads((work / "timing.json").read_text())
            got = np.load(work / "result.npz")
            if base is None:
                base = {k: got[k] for k in got.files}
            t["max_rel_diff_vs_one_process"] = max(_max_rel(base[k], got[k]) for k in got.files)
            t["diverged_identical"] = bool(np.array_equal(base["diverged"], got["diverged"]))
            t["total_wall_s_with_startup"] = total
            res["sweep"][label] = t
        one = res["sweep"]["1 process, 1 device"]["sample_steps_per_s"]
        for v in res["sweep"].values():
            v["speedup_vs_one"] = v["sample_steps_per_s"] / one
        for devs in (1, 2):
            work = Path(tmp) / f"tune_{devs}"
            work.mkdir()
            _run(me + ["--worker", "tune", "--work", str(work)], _env(devs), f"tuning, {devs} device(s)")
            res["tuning"][f"{devs} device(s)"] = json.loads((work / "tune.json").read_text())
    t1, t2 = res["tuning"]["1 device(s)"], res["tuning"]["2 device(s)"]
    res["tuning_step_speedup"] = (t1["median_step_s"] / t2["median_step_s"]) if t2["median_step_s"] else None
    res["tuning_max_rel_diff_params"] = max(_max_rel(t1["params"][k], t2["params"][k]) for k in t1["params"])
    # the first step's loss and gradient norm see the same gains and samples on both: equal to rounding
    res["tuning_first_step_rel_diff"] = dict(loss=_max_rel(t1["loss"][:1], t2["loss"][:1]),
                                             grad_norm=_max_rel(t1["grad_norm"][:1], t2["grad_norm"][:1]))
    res["tuning_loss_rel_diff_by_step"] = [_max_rel([a], [b]) for a, b in zip(t1["loss"], t2["loss"])]
    for d in (t1, t2):
        d.pop("params")
    write_json(args.out / "scaling.json", res)
    finish(args.out, argv, ["scaling.json"])
    print("\n| run | sweep sample-steps/s | speedup | max rel. diff vs 1 process |\n|---|---|---|---|")
    for label, v in res["sweep"].items():
        print(f"| {label} | {v['sample_steps_per_s']:.3g} | {v['speedup_vs_one']:.2f}x | "
              f"{v['max_rel_diff_vs_one_process']:.1e} |")
    sp = res["tuning_step_speedup"]
    print(f"\ntuning step (batch {args.batch}): 1 device {t1['median_step_s']:.3f} s, 2 devices "
          f"{t2['median_step_s']:.3f} s: {sp:.2f}x; first-step loss and gradient norm differ by "
          f"{res['tuning_first_step_rel_diff']['loss']:.1e} and {res['tuning_first_step_rel_diff']['grad_norm']:.1e}, "
          f"the loss by step {['%.0e' % d for d in res['tuning_loss_rel_diff_by_step']]}, the tuned gains by "
          f"{res['tuning_max_rel_diff_params']:.1e} (relative)\nwrote {args.out / 'scaling.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

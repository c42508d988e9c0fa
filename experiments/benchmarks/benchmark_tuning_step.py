"""The tuning step at its real size: forward against value-and-grad, and the kernels of each loop.

    python -m experiments.benchmarks.benchmark_tuning_step [--batches 16 32 64] [--calls 9]
        [--blocks B ...] [--devices D] [--json results/tuning_step.json]

The step ``python -m tuning`` pays 60 times is ``value_and_grad`` of the training loss
(``tuning.train``) on the default ``TuneConfig``: the admissible scenario, 6000 control steps,
batch 16, the sqrt(T) block checkpoint, split over one XLA host device per core as that command
does (``--devices D`` times it on D host devices instead). For each batch this times the loss
alone (forward) and its value-and-grad, medians of ``--calls`` calls in one process, alternating
the two so that both see the same machine state.

With ``--blocks``, the value-and-grad is also timed with those checkpoint blocks at every batch
(the rows name their ``block``; ``tuner_block`` marks the one ``tuning.train.block_size`` picks for
that batch), to measure the block rule.

It then counts, for the first batch, the kernels in the body of every while loop of the
compiled value-and-grad (the HLO text, one loop per ``lax.scan``), by kind: fusions that store
into a loop buffer in place (``dynamic-update-slice``: the residuals the backward pass reads and
the block carries), ``pad`` fusions (transposes of slices), reductions, other fusions, copies and
the rest. A loop's count is per iteration; the loops nest (blocks of steps). It backs the
"tuning step" part of docs/BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import re
import sys

import jax
import jax.numpy as jnp

from experiments._cli import command_line, horizon_flag, json_flag, setup
from experiments.benchmarks._timer import median, stopwatch, time_calls
from scvjax.outputs import write_atomic

_SKIP = ("parameter", "get-tuple-element", "tuple", "bitcast", "constant")


def _computations(text: str) -> dict:
    """HLO module text -> {computation name: its instruction lines}."""
    comps, cur = {}, None
    for line in text.split("\n"):
        if line.startswith("%") or line.startswith("ENTRY"):
            cur = re.match(r"(?:ENTRY )?%?([\w.\-]+)", line).group(1)
            comps[cur] = []
        elif cur is not None and line.startswith("  "):
            comps[cur].append(line)
    return comps


def _kind(line: str, comps: dict):
    m = re.search(r"= (?:\([^=]*?\)|\S+) ([a-z][\w\-]*)\(", line)
    if m is None or m.group(1) in _SKIP:
        return None
    op = m.group(1)
    if op != "fusion":
        return op
    called = re.search(r"calls=%?([\w.\-]+)", line)
    inner = " ".join(comps.get(called.group(1), [])) if called else ""
    if "dynamic-update-slice(" in inner:
        return "in-place store fusion"
    if " pad(" in inner:
        return "pad fusion"
    if " reduce(" in inner:
        return "reduction fusion"
    return "other fusion"


def loop_kernels(hlo_text: str) -> list:
    """Every while loop of a compiled module: [{path, kernels, by_kind}], outermost first.

    ``path`` names the loop by its nesting (``while 2/while 1`` is the first loop inside the
    second top-level loop); ``kernels`` counts the instructions of one iteration of its body
    that run as kernels (fusions, copies, library calls, conditionals; not tuples, parameters,
    bitcasts or constants), not counting those of the loops inside it."""
    comps = _computations(hlo_text)
    entry = next(k for k in reversed(list(comps)) if k.startswith("main"))
    out = []

    def walk(name, prefix, count):
        for line in comps.get(name, []):
            m = re.search(r" while\(.*?body=%?([\w.\-]+)", line)
            if m is None:  # XLA wraps loops in calls (and they may sit in conditionals): look inside
                called = re.findall(r"to_apply=%?([\w.\-]+)", line)
                for branches in re.findall(r"branch_computations=\{([^}]*)\}", line):
                    called += [c.strip().lstrip("%") for c in branches.split(",")]
                for c in called:
                    walk(c, prefix, count)
                continue
            count[0] += 1
            body, path = m.group(1), f"{prefix}while {count[0]}"
            kinds = collections.Counter(k for k in (_kind(l, comps) for l in comps.get(body, [])) if k)
            for k in ("while", "call"):
                kinds.pop(k, None)
            out.append(dict(path=path, kernels=sum(kinds.values()), by_kind=dict(kinds.most_common())))
            walk(body, path + "/", [0])

    walk(entry, "", [0])
    return out


def _median_alternating(fns: dict, calls: int) -> dict:
    """{name: median s} of ``calls`` rounds, each calling every function once (already compiled: no warm-up)."""
    return {k: median(v) for k, v in time_calls(fns, repeats=calls, warmup=0).items()}


def measure(batches=(16, 32, 64), calls: int = 9, horizon: float | None = None, blocks=None) -> dict:
    """Times and kernel counts (the JSON ``main`` writes); the value-and-grad is the tuner's own
    function (``jax.value_and_grad(tuning.train.training_loss)`` with the problem's static settings).
    ``batches``: training batch sizes, each >= 1; ``calls`` >= 1; ``horizon``: simulated s, > 0, or
    None for the scenario's; ``blocks``: checkpoint blocks (control steps, each dividing the horizon's
    steps) to time the value-and-grad with besides the tuner's own (``tuning.train.block_size``), one
    row each, all alternating with the forward; None: the tuner's block only."""
    if not batches or min(batches) < 1:
        raise ValueError(f"--batches: every batch must be >= 1, got {list(batches)}")
    if blocks is not None and (not blocks or min(blocks) < 1):
        raise ValueError(f"--blocks: every block must be >= 1, got {list(blocks)}")
    if calls < 1:
        raise ValueError(f"--calls: must be >= 1, got {calls}")
    if horizon is not None and not horizon > 0:
        raise ValueError(f"--horizon: must be > 0, got {horizon}")
    from scvjax.study import sharding
    from tuning import train as tr

    base = tr.TuneConfig() if horizon is None else tr.TuneConfig(horizon=horizon)
    n_steps = tr.training_sim(base).n_steps
    bad = [b for b in (blocks or ()) if n_steps % b]
    if bad:
        raise ValueError(f"--blocks: every block must divide the {n_steps} control steps, got {bad}")
    rows, kernels = [], None
    for batch in batches:
        cfg = dataclasses.replace(base, batch=batch)
        prob = tr.make_problem(cfg)
        raw = prob.raw0 if prob.mesh is None else sharding.replicate(prob.raw0, prob.mesh)
        args = (raw, prob.base.params, prob.sampler(0), prob.reference, jnp.asarray(1.0), jnp.asarray(1.0),
                jnp.asarray(0.01))
        kw = dict(config=prob.train_config, sim=prob.train_sim, obj=prob.objective, mesh=prob.mesh,
                  precision=prob.precision)
        forward = jax.jit(tr.training_loss, static_argnames=tuple(kw))
        print(f"batch {batch}: compiling the forward and the value-and-grad...", file=sys.stderr, flush=True)
        _, forward_compile = stopwatch(forward, *args, **kw)  # the first call: compiles
        vg = jax.jit(jax.value_and_grad(tr.training_loss, has_aux=True), static_argnames=tuple(kw))
        own = prob.train_sim.record_every
        timed = [own] + sorted(set(blocks or ()) - {own})
        compiled, grad_compile = {}, {}
        for b in timed:
            kw_b = dict(kw, sim=dataclasses.replace(prob.train_sim, record_every=b))
            print(f"batch {batch}: compiling the value-and-grad, block {b}...", file=sys.stderr, flush=True)

            def build():
                c = vg.lower(*args, **kw_b).compile()
                jax.block_until_ready(c(*args))
                return c
            compiled[b], grad_compile[b] = stopwatch(build)
        fns = dict(forward=lambda: forward(*args, **kw))
        fns.update({b: (lambda c=compiled[b]: c(*args)) for b in timed})
        med = _median_alternating(fns, calls)
        for b in timed:
            rows.append(dict(batch=batch, devices=1 if prob.mesh is None else sharding.size(prob.mesh),
                             control_steps=n_steps, block=b, tuner_block=b == own,
                             forward_s=med["forward"], value_and_grad_s=med[b],
                             ratio=med[b] / med["forward"], forward_compile_s=forward_compile,
                             grad_compile_s=grad_compile[b]))
            tag = " (the tuner's)" if b == own else ""
            print(f"batch {batch}, block {b}{tag}: forward {med['forward']:.4f} s, "
                  f"value_and_grad {med[b]:.4f} s, ratio {med[b] / med['forward']:.2f}", flush=True)
        if kernels is None:
            kernels = dict(batch=batch, loops=loop_kernels(compiled[own].as_text()))
    return dict(command="python -m experiments.benchmarks.benchmark_tuning_step", calls=calls,
                dtype=str(jnp.result_type(float)), rows=rows, kernels=kernels)


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python -m experiments.benchmarks.benchmark_tuning_step", description=__doc__.split("\n\n")[0],
        parents=[horizon_flag(None, help="simulated seconds (default: the scenario's, 6 s for the default admissible "
                                         "scenario)"),
                 json_flag("results/tuning_step.json", help="output JSON (default results/tuning_step.json)")])
    ap.add_argument("--batches", type=int, nargs="+", default=[16, 32, 64],
                    help="training batch sizes timed (default 16 32 64; the first is the one whose kernels are counted)")
    ap.add_argument("--blocks", type=int, nargs="+", default=None, metavar="B",
                    help="also time the value-and-grad with these checkpoint blocks (control steps, each dividing the "
                         "horizon's steps), alternating with the tuner's own block (default: the tuner's block only)")
    ap.add_argument("--calls", type=int, default=9, help="timed calls of each function per batch, median (default 9)")
    ap.add_argument("--devices", type=int, default=None,
                    help="XLA host devices the batch is split over (default: one per CPU core, as python -m tuning "
                         "does; 1 times the unsplit step)")
    args = ap.parse_args(argv)
    from scvjax.study import sharding  # before JAX starts its backend: the device count is fixed here
    try:
        sharding.use_host_cores() if args.devices is None else sharding.use_host_devices(args.devices)
    except ValueError as e:
        ap.error(f"--{e}")
    setup(precision="float64", backend=None)
    try:
        res = measure(tuple(args.batches), args.calls, args.horizon, args.blocks)
    except ValueError as e:  # checked before anything is compiled
        ap.error(str(e))
    res["command"] = command_line(ap.prog, argv)
    print(f"kernels per iteration of each loop (batch {res['kernels']['batch']}):")
    for loop in res["kernels"]["loops"]:
        top = ", ".join(f"{v} {k}" for k, v in list(loop["by_kind"].items())[:4])
        print(f"  {loop['path']}: {loop['kernels']} ({top})")
    write_atomic(args.json, json.dumps(res, indent=1))
    print(f"wrote {args.json}")
    return res


if __name__ == "__main__":
    main()

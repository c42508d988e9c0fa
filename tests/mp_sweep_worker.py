"""A small sweep run by every process of a multi-process test (tests/test_distributed.py).

    python -m scvjax.study.launch 2 -- python tests/mp_sweep_worker.py --out DIR [--samples N] [--chunk C]
        [--die PROCESS CHUNKS]

Process 0 writes DIR/result.npz (every per-sample metric, diverged, diverged_step) and
DIR/info.json; ``--die P K``: process P kills itself with SIGKILL after K of its own chunks
(the fault test).
"""
import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from scvjax.study import distributed  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, required=True, help="output and chunk folder")
    ap.add_argument("--samples", type=int, default=48, help="samples")
    ap.add_argument("--chunk", type=int, default=8, help="samples per chunk")
    ap.add_argument("--horizon", type=float, default=0.1, help="s")
    ap.add_argument("--die", type=int, nargs=2, default=None, metavar=("PROCESS", "CHUNKS"),
                    help="this process kills itself after that many of its chunks")
    distributed.add_arguments(ap)
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    group = distributed.from_arguments(args, ap)
    import numpy as np
    import scvjax
    from scvjax.study.sweep import sweep
    from scvjax.study.uncertainty import sample_scenarios

    def progress(done, total):
        if args.die is not None and args.die[0] == group.index and done >= args.die[1]:
            print(f"dying at t={time.time():.3f}", flush=True)
            os.kill(os.getpid(), signal.SIGKILL)
    pre = scvjax.get_preset("recommended")
    sc = sample_scenarios(jax.random.PRNGKey(3), args.samples)
    try:
        with distributed.session(group):
            res = sweep(pre.params, sc, config=pre.config, sim=scvjax.SimConfig(horizon=args.horizon, record=False),
                        chunk_size=args.chunk, resume_dir=args.out / "chunks", progress=progress, processes=group)
            if group.is_writer:
                np.savez(args.out / "result.npz", diverged=res.diverged, diverged_step=res.diverged_step,
                         **{f"m_{k}": v for k, v in res.metrics.items()})
                (args.out / "info.json").write_text(json.dumps(dict(
                    processes=res.processes, devices=res.devices, chunks=res.chunks, chunks_loaded=res.chunks_loaded)))
    except distributed.ProcessFailure as e:
        print(f"error (process {group.index}) at t={time.time():.3f}: {e}", file=sys.stderr, flush=True)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Start P processes of one command on this machine, joined by ``jax.distributed`` on 127.0.0.1.

    python -m scvjax.study.launch P [--devices-per-process D] [--heartbeat-timeout S] -- COMMAND ...

Every process runs ``COMMAND --coordinator 127.0.0.1:PORT --num-processes P --process-id I
--heartbeat-timeout S`` (PORT: a free port), with D XLA host devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=D``; default 1, i.e. one core each) and
unbuffered output. Process 0's output passes through; the others' lines are prefixed with
``[I]``. The command must accept those flags (``scvjax.study.distributed.add_arguments``):
``python -m experiments.robustness`` does. Cross-process collectives on CPU use gloo, which
this jaxlib ships; nothing else is needed.

When a process fails, the launcher says which and how (exit code or signal), gives the others
the heartbeat timeout plus 30 s to stop by themselves (they report the failure), then
terminates them; its exit code is the first failure's (128 + signal for a signal). Ctrl-C is
passed on to every process. On a cluster, use its own launcher instead (docs/scaling.md).
"""
from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pump(stream, prefix, out):
    for line in iter(stream.readline, b""):
        out.buffer.write(prefix + line)
        out.flush()


def _describe(rc: int) -> str:
    if rc < 0:
        try:
            return f"was killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"was killed by signal {-rc}"
    return f"exited with code {rc}"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--" not in argv:
        argv_head, cmd = argv, []
    else:
        i = argv.index("--")
        argv_head, cmd = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(prog="python -m scvjax.study.launch", description=__doc__.split("\n\n")[0])
    ap.add_argument("processes", type=int, help="number of processes P (>= 1)")
    ap.add_argument("--devices-per-process", type=int, default=1,
                    help="XLA host devices of each process (default 1: one core each)")
    ap.add_argument("--heartbeat-timeout", type=float, default=10.0,
                    help="seconds after which a silent process is declared dead (default 10)")
    args = ap.parse_args(argv_head)
    if args.processes < 1:
        ap.error(f"processes: must be >= 1, got {args.processes}")
    if args.devices_per_process < 1:
        ap.error(f"--devices-per-process: must be >= 1, got {args.devices_per_process}")
    if not args.heartbeat_timeout >= 1:
        ap.error(f"--heartbeat-timeout: must be >= 1 s, got {args.heartbeat_timeout}")
    if not cmd:
        ap.error("give the command after --, e.g. python -m scvjax.study.launch 2 -- python -m experiments.robustness")
    addr = f"127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    flags = re.sub(r"--xla_force_host_platform_device_count=\S+", "", env.get("XLA_FLAGS", "")).strip()
    env["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={args.devices_per_process}".strip()
    for k in [k for k in env if k.lower().endswith("_proxy")]:  # a proxy can stall the local coordinator
        env.pop(k)
    procs, pumps = [], []
    for i in range(args.processes):
        full = cmd + ["--coordinator", addr, "--num-processes", str(args.processes), "--process-id", str(i),
                      "--heartbeat-timeout", f"{args.heartbeat_timeout:g}"]
        if i == 0:
            p = subprocess.Popen(full, env=env)
        else:
            p = subprocess.Popen(full, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            t = threading.Thread(target=_pump, args=(p.stdout, f"[{i}] ".encode(), sys.stdout), daemon=True)
            t.start()
            pumps.append(t)
        procs.append(p)
    print(f"launch: {args.processes} processes of {' '.join(cmd)} (coordinator {addr})", file=sys.stderr, flush=True)
    first_failure, deadline = None, None
    try:
        while any(p.poll() is None for p in procs):
            for i, p in enumerate(procs):
                rc = p.poll()
                if rc not in (None, 0) and first_failure is None:
                    first_failure = (i, rc)
                    deadline = time.monotonic() + args.heartbeat_timeout + 30.0
                    print(f"launch: process {i} {_describe(rc)}; waiting up to {args.heartbeat_timeout + 30:g} s for "
                          f"the others to stop", file=sys.stderr, flush=True)
            if deadline is not None and time.monotonic() > deadline:
                for i, p in enumerate(procs):
                    if p.poll() is None:
                        print(f"launch: terminating process {i}", file=sys.stderr, flush=True)
                        p.terminate()
                deadline = None
            time.sleep(0.1)
    except KeyboardInterrupt:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            p.wait()
        return 130
    for t in pumps:
        t.join(timeout=5)
    if first_failure is None:
        bad = [(i, p.returncode) for i, p in enumerate(procs) if p.returncode != 0]
        first_failure = bad[0] if bad else None
    if first_failure is None:
        return 0
    i, rc = first_failure
    print("launch: " + ", ".join(f"process {j} {_describe(p.returncode)}" for j, p in enumerate(procs)),
          file=sys.stderr, flush=True)
    print(f"launch: failed: process {i} {_describe(rc)}; rerun the same command to resume from what was saved",
          file=sys.stderr, flush=True)
    return 128 - rc if rc < 0 else rc


if __name__ == "__main__":
    sys.exit(main())

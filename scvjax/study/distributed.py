"""Several processes on ``jax.distributed`` (JAX's multi-controller runtime): start, liveness, stop.

A run of P processes calls ``initialize`` once at start (before any other JAX call) with the
coordinator's address, P and its own index, or with ``auto=True`` on a cluster that
``jax.distributed.initialize`` detects by itself (SLURM, Open MPI). ``python -m scvjax.study.launch
P -- COMMAND`` starts P such processes on 127.0.0.1. Work is then split by process index
(``scvjax.study.sweep``: chunk c on process c mod P, each on its own devices, written to a shared
folder), or sharded over every device of every process (``tuning``: the gradient is reduced
by XLA's collectives, gloo on CPU).

Faults. The runtime runs in JAX's recoverable mode (``jax_enable_recoverability``): a process
that dies does not abort the others. Its heartbeats stop, and after ``heartbeat_timeout_s``
the coordination service marks it dead; ``live_processes`` (a barrier over the live
processes, ``jax.experimental.multihost_utils.live_devices``) then returns without it, so a
survivor reports which process died and what is saved, within that timeout, instead of
hanging. If process 0 (the coordinator) dies, JAX stops the others at once.

Leaving. Process 0 hosts the coordination service, so it must leave last, and in the
recoverable mode JAX's own shutdown is not a barrier. ``session`` ends a run in order: every
process waits at a last barrier over the live processes (nobody leaves while another still
works); then the others end at once (``os._exit``: no further call to the service, which could
find it gone) and process 0 shuts the service down. Code after a ``session`` block therefore
runs on process 0 only.
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
import re
import sys

import jax

DEFAULT_HEARTBEAT_S = 10.0   # s: a silent process is declared dead after this
DEFAULT_INIT_TIMEOUT_S = 120.0  # s: every process must have joined within this
DEFAULT_SHUTDOWN_S = 3600.0  # s: the final barrier waits this long for the slowest live process


class ProcessFailure(RuntimeError):
    """A process of a multi-process run stopped before it finished its share."""


@dataclasses.dataclass(frozen=True)
class ProcessGroup:
    index: int = 0            # this process, 0 .. count - 1 (process 0 merges and writes)
    count: int = 1            # processes in the run
    heartbeat_s: float = DEFAULT_HEARTBEAT_S  # s, the time after which a silent process is dead

    @property
    def is_writer(self) -> bool:
        return self.index == 0

    @property
    def distributed(self) -> bool:
        return self.count > 1


SINGLE = ProcessGroup()


def check_coordinator(address: str) -> None:
    if not isinstance(address, str) or not re.fullmatch(r"[^\s:]+:\d{1,5}", address) or not (
            0 < int(address.rsplit(":", 1)[1]) < 65536):
        raise ValueError(f"coordinator: must be HOST:PORT with a port in 1..65535, got {address!r}")


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None, *,
               auto: bool = False, heartbeat_timeout_s: float = DEFAULT_HEARTBEAT_S,
               init_timeout_s: float = DEFAULT_INIT_TIMEOUT_S) -> ProcessGroup:
    """Join a run of ``num_processes`` processes (or return ``SINGLE`` when none is asked for).

    Either all three of ``coordinator`` ('HOST:PORT' of process 0), ``num_processes`` and
    ``process_id``, or ``auto=True`` (cluster detection by ``jax.distributed.initialize``), or
    nothing (one process). Must run before any other JAX call in the process.
    """
    given = [a is not None for a in (coordinator, num_processes, process_id)]
    if not any(given) and not auto:
        return SINGLE
    if any(given) and not all(given):
        raise ValueError("coordinator, num_processes, process_id: give all three (or none, with auto=True on a "
                         f"cluster JAX detects), got {coordinator!r}, {num_processes!r}, {process_id!r}")
    for name, val in (("heartbeat_timeout_s", heartbeat_timeout_s), ("init_timeout_s", init_timeout_s)):
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not val >= 1:
            raise ValueError(f"{name}: must be a number of seconds >= 1, got {val!r}")
    if all(given):
        check_coordinator(coordinator)
        if isinstance(num_processes, bool) or not isinstance(num_processes, int) or num_processes < 1:
            raise ValueError(f"num_processes: must be an int >= 1, got {num_processes!r}")
        if isinstance(process_id, bool) or not isinstance(process_id, int) or not 0 <= process_id < num_processes:
            raise ValueError(f"process_id: must be an int in 0..{num_processes - 1}, got {process_id!r}")
        if num_processes == 1:
            return SINGLE
    jax.config.update("jax_enable_recoverability", True)  # a dead process must not abort the others
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id,
                               heartbeat_timeout_seconds=int(round(heartbeat_timeout_s)),
                               initialization_timeout=int(round(init_timeout_s)),
                               shutdown_timeout_seconds=int(DEFAULT_SHUTDOWN_S))
    jax.devices()  # every process starts its backend now (the topology exchange), not at its first use
    return ProcessGroup(index=jax.process_index(), count=jax.process_count(), heartbeat_s=float(heartbeat_timeout_s))


def live_processes(group: ProcessGroup) -> set:
    """The indices of the processes still alive: a barrier over them (each process must call it);
    a dead process is left out once the heartbeat timeout has passed."""
    if not group.distributed:
        return {0}
    from jax.experimental import multihost_utils
    try:
        with multihost_utils.live_devices(jax.devices()) as devs:
            live = {d.process_index for d in devs}
    except multihost_utils.ProcessFailureError as e:  # a process died inside the barrier itself
        failed = e.args[0] if e.args and isinstance(e.args[0], (set, frozenset, list, tuple)) else ()
        return set(range(group.count)) - {getattr(d, "process_index", -1) for d in failed}
    return live


def require_all_alive(group: ProcessGroup, what: str) -> None:
    """Barrier; raise ``ProcessFailure`` naming the dead processes if any died before it."""
    live = live_processes(group)
    dead = sorted(set(range(group.count)) - live)
    if dead:
        raise ProcessFailure(f"process(es) {dead} of {group.count} stopped before {what} (declared dead after "
                             f"{group.heartbeat_s:g} s without a heartbeat)")


def _flush():
    for f in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            f.flush()


@contextlib.contextmanager
def session(group: ProcessGroup):
    """Run the block, then leave the run in order (module docstring); nothing for one process.

    On a process other than 0 the block's end ends the process: exit code 0, 3 after a
    ``ProcessFailure`` (its message on stderr) and 1 after any other exception (its traceback).
    """
    if not group.distributed:
        yield group
        return
    code = 0
    try:
        yield group
        live_processes(group)  # the last barrier: wait for every live process to finish its share
    except ProcessFailure as e:
        code = 3
        if not group.is_writer:
            print(f"error (process {group.index}): {e}", file=sys.stderr)
        else:
            raise
    except BaseException:
        code = 1
        if group.is_writer:
            raise
        import traceback
        traceback.print_exc()
    finally:
        _flush()
        if group.is_writer:
            jax.distributed.shutdown()
        else:
            os._exit(code)


def run(group: ProcessGroup, body, *args) -> int:
    """``body(*args)`` inside ``session(group)``; its return value is the exit code, and a
    ``ProcessFailure`` on process 0 becomes its message on stderr and exit code 3 (the others
    exit inside ``session``). The entry point of every CLI that takes ``add_arguments``."""
    try:
        with session(group):
            return body(*args)
    except ProcessFailure as e:
        print(f"error (process {group.index}): {e}", file=sys.stderr, flush=True)
        return 3


def add_arguments(ap) -> None:
    """The multi-process flags of every command that supports them (argparse)."""
    g = ap.add_argument_group("multi-process (jax.distributed; python -m scvjax.study.launch P -- COMMAND starts P "
                              "processes on this machine)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="address of process 0's coordination service (with --num-processes and --process-id)")
    g.add_argument("--num-processes", type=int, default=None, help="number of processes in the run")
    g.add_argument("--process-id", type=int, default=None, help="index of this process, 0 .. num-processes - 1")
    g.add_argument("--distributed-auto", action="store_true",
                   help="let jax.distributed.initialize detect the cluster (SLURM, Open MPI) instead")
    g.add_argument("--heartbeat-timeout", type=float, default=DEFAULT_HEARTBEAT_S,
                   help="seconds after which a silent process is declared dead and the others stop with an "
                        "error (default %(default)s)")


def from_arguments(args, ap) -> ProcessGroup:
    """``initialize`` from the flags of ``add_arguments`` (an argparse error on bad ones)."""
    try:
        return initialize(args.coordinator, args.num_processes, args.process_id, auto=args.distributed_auto,
                          heartbeat_timeout_s=args.heartbeat_timeout)
    except ValueError as e:
        ap.error(str(e).replace("coordinator:", "--coordinator:").replace("num_processes:", "--num-processes:")
                 .replace("process_id:", "--process-id:").replace("heartbeat_timeout_s:", "--heartbeat-timeout:"))

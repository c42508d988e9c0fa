"""Vectorised robustness sweeps: one controller over many scenarios, chunked and sharded.

``sweep(params, scenarios, config=..., sim=...)`` runs the closed loop for every scenario
and returns per-sample metrics (and, if asked, decimated depth trajectories). The samples
are processed in chunks of ``chunk_size`` (memory stays bounded whatever the count; the last
chunk is padded so that one program is compiled), and each chunk is sharded across every
local JAX device along the sample axis (``scvjax.study.sharding``; XLA partitions the batched
rollout, the core of ``scvjax.rollout_batch``). The chunk is padded to a multiple of the
device count, so the number of samples need not divide it.

``resume_dir``: each finished chunk is saved atomically as ``chunk_<i>.npz``; a rerun with
the same directory loads finished chunks instead of recomputing them.

Several processes (``processes``, a ``scvjax.study.distributed.ProcessGroup``): chunk c is computed
by process c mod P on that process's own devices and saved in ``resume_dir``, which every
process must see (one machine, or a shared file system); no data crosses processes. Then a
barrier over the live processes (``distributed.require_all_alive``): if one died, the others
raise ``ProcessFailure`` within its heartbeat timeout, naming it (a rerun resumes from the
saved chunks); otherwise every process reads the others' chunks and returns the whole result,
identical to a one-process sweep (chunk boundaries depend on ``chunk_size`` only).
"""
from __future__ import annotations

import dataclasses
import functools
import io
import math
import time
import warnings
from pathlib import Path
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from scvjax.sim import closed_loop
from scvjax.study import distributed as dist_
from scvjax.study import sharding
from scvjax.outputs import digest_arrays, write_atomic
from scvjax.control.smc import SMCConfig, SMCParams
from scvjax.model.reference import Reference, paper_reference
from scvjax.study.uncertainty import Samples, scenario_count


class SweepResult(NamedTuple):
    """What ``sweep`` returns: per-sample metrics and divergence (NumPy arrays, n samples), the
    decimated depth with ``trajectories=True``, and how the work was split."""

    metrics: dict            # field -> (n, ...) numpy arrays (scvjax.sim.metrics.Metrics fields)
    diverged: np.ndarray     # (n,) bool
    diverged_step: np.ndarray  # (n,) int, -1 if none
    depth: Optional[np.ndarray]  # (n, T/K + 1) decimated z, m (only with trajectories=True)
    t: Optional[np.ndarray]      # (T/K + 1,) s
    devices: int             # devices the chunks were sharded over (over every process)
    chunks: int              # chunks of chunk_size samples (the last one padded)
    chunks_loaded: int       # this process's chunks read back from resume_dir instead of recomputed
    wall_s: float            # s, from this process's first chunk to the result (compilation included)
    processes: int = 1       # processes that shared the chunks (devices counts all of theirs)


def pad_rows(a, n_to):
    """``a`` with its last row repeated up to ``n_to`` rows (one compiled shape for every chunk)."""
    a = np.asarray(a)
    if a.shape[0] == n_to:
        return a
    return np.concatenate([a, np.repeat(a[-1:], n_to - a.shape[0], axis=0)], axis=0)


def _fingerprint(params, config, sim, scenarios, trajectories, decimate, reference=None, chunk=None):
    h = digest_arrays(jax.tree_util.tree_leaves((params, scenarios, reference)))
    h.update(repr((config, sim, trajectories, decimate, chunk)).encode())
    return h.hexdigest()[:16]


def _save_chunk(path: Path, arrays: dict, fingerprint: str):
    buf = io.BytesIO()
    np.savez(buf, __fingerprint__=np.asarray(fingerprint), **arrays)
    write_atomic(path, buf.getvalue())


def _load_chunk(path: Path, fingerprint: str):
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["__fingerprint__"]) != fingerprint:
                raise ValueError(f"{path}: written by a different sweep (other gains, samples or settings); "
                                 "use another resume directory")
            return {k: z[k] for k in z.files if k != "__fingerprint__"}
    except ValueError:
        raise
    except Exception:
        return None  # unreadable (e.g. truncated by a crash before the rename): recompute it


@functools.partial(jax.jit, static_argnames=("config", "sim"))
def _sweep_chunk(params, reference, plant, dist, x0, actuator, sensors=None, fault=None, *, config, sim):
    """One chunk (module level, so that repeated sweeps reuse the compiled program; the
    outputs follow the inputs' sharding along the sample axis)."""
    out = closed_loop.rollout_batch(plant, params, x0, reference=reference, disturbance=dist, actuator=actuator,
                                    sensors=sensors, fault=fault, config=config, sim=sim, check=False)
    z = out.x[:, :, 0] if sim.record else jnp.zeros((x0.shape[0], 0), out.metrics.iae_z.dtype)
    return out.metrics, out.diverged, out.diverged_step, z


def sweep(params: SMCParams, scenarios: Samples, *, config: SMCConfig,
          sim: closed_loop.SimConfig | None = None, reference: Reference | None = None, chunk_size: int = 1024,
          trajectories: bool = False, decimate: int = 50, devices=None, resume_dir: str | Path | None = None,
          progress: Callable[[int, int], None] | None = None,
          processes: dist_.ProcessGroup = dist_.SINGLE) -> SweepResult:
    """Run ``params`` on every scenario of the batch ``scenarios``; see the module docstring.

    ``devices``: this process's devices to shard each chunk over (default: all of its local
    devices). ``progress(done, total)``: called after each of this process's chunks.

    Arguments:
      params: the controller's parameters, shared by every sample (any family: ``SMCParams``,
        ``LQRParams``, ``PIDParams``).
      scenarios: a batch of ``Samples`` (leaves with a leading (n,)), e.g. ``Scenario.samples``.
      config: the controller's structure (its family's config).
      sim: ``SimConfig`` (default ``SimConfig()``: 10 s); ``record`` and ``record_every`` are set
        from ``trajectories`` and ``decimate``.
      reference: default ``paper_reference()``; pass ``Scenario.reference()`` for a scenario's
        samples (they carry no reference).
      chunk_size: samples per compiled call (an int >= 1): memory stays bounded whatever n.
      trajectories: also return the depth z every ``decimate`` steps.
      decimate: the record interval with ``trajectories`` (an int >= 1 dividing ``sim.n_steps``).
      devices: this process's devices to shard each chunk over (default: all of its local devices).
      resume_dir: a folder where each finished chunk is saved (``chunk_<i>.npz``); a rerun with the
        same folder and the same inputs loads them instead of recomputing.
      progress: ``progress(done, total)``, called after each of this process's chunks.
      processes: a ``scvjax.study.distributed.ProcessGroup`` (default one process); with several,
        chunk c runs on process c mod P and ``resume_dir`` must be shared.

    Returns:
      ``SweepResult``: metrics {field: (n, ...)} of every ``Metrics`` field, diverged (n,),
      diverged_step (n,), with ``trajectories`` depth (n, T/decimate + 1) m and t
      (T/decimate + 1,) s (else None); the same on every process.

    Raises:
      ValueError: a bad ``chunk_size`` or ``decimate``, an invalid sample (the message names the
        field and the first offending sample), a ``processes`` that is no ProcessGroup, a
        multi-process sweep without ``resume_dir``, or a chunk in ``resume_dir`` written by another
        sweep. ``scvjax.study.distributed.ProcessFailure``: a process of the group died (or a chunk
        is missing after every process finished).

    Examples:
      >>> import jax, scvjax
      >>> sc = scvjax.get_scenario("admissible")
      >>> pre = scvjax.get_preset("recommended")
      >>> res = scvjax.sweep(pre.params, sc.samples(jax.random.PRNGKey(0), 2), config=pre.config,
      ...                    sim=sc.sim(horizon=0.1), reference=sc.reference())
      >>> res.diverged.shape, res.metrics["iae_z"].shape, res.chunks, res.depth is None
      ((2,), (2,), 1, True)
    """
    sim = closed_loop.SimConfig() if sim is None else sim
    reference = paper_reference() if reference is None else reference
    n = scenario_count(scenarios)
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size: must be an int >= 1, got {chunk_size!r}")
    if trajectories and (not isinstance(decimate, int) or decimate < 1 or sim.n_steps % decimate):
        raise ValueError(f"decimate: must be an int >= 1 dividing the {sim.n_steps} steps, got {decimate!r}")
    # every sample is validated (vectorised checks; the message names the first bad sample)
    closed_loop.validate_inputs(scenarios.plant, params, scenarios.x0, reference, scenarios.disturbance, config, sim,
                                scenarios.actuator, scenarios.sensors, scenarios.fault, batched=True)
    if not isinstance(processes, dist_.ProcessGroup):
        raise ValueError(f"processes: expected a scvjax.study.distributed.ProcessGroup, got {type(processes).__name__}")
    if processes.distributed and resume_dir is None:
        raise ValueError("resume_dir: a multi-process sweep needs a folder that every process shares (the chunks "
                         "are exchanged through it)")
    mesh = sharding.sample_mesh(jax.local_devices() if devices is None else devices)
    nd = sharding.size(mesh)
    chunk = min(chunk_size, n)           # chunk boundaries: independent of the device and process counts
    padded = int(math.ceil(chunk / nd) * nd)  # each chunk padded to a multiple of the devices
    run_sim = dataclasses.replace(sim, record=trajectories, record_every=decimate if trajectories else sim.record_every)

    fn = lambda plant, dist, x0, a, sen, flt: _sweep_chunk(params, reference, plant, dist, x0, a, sen, flt,
                                                           config=config, sim=run_sim)
    host = jax.tree_util.tree_map(np.asarray, (scenarios.plant, scenarios.disturbance, scenarios.x0,
                                               scenarios.actuator, scenarios.sensors, scenarios.fault))
    fp = (_fingerprint(params, config, sim, scenarios, trajectories, decimate, reference, chunk)
          if resume_dir is not None else "")
    rdir = Path(resume_dir) if resume_dir is not None else None
    if rdir is not None:
        rdir.mkdir(parents=True, exist_ok=True)
    path = lambda c: rdir / f"chunk_{c:05d}.npz"
    parts, loaded = {}, 0
    n_chunks = int(math.ceil(n / chunk))
    mine = [c for c in range(n_chunks) if c % processes.count == processes.index]
    idle = idle_processes(n_chunks, processes.count)
    if idle and processes.index == 0:
        warnings.warn(f"sweep: {n_chunks} chunk(s) of {chunk} samples for {processes.count} processes: process(es) "
                      f"{idle} have no work; pass a smaller chunk_size (--chunk) to split the samples", stacklevel=2)
    t0 = time.perf_counter()
    for i, c in enumerate(mine):
        lo, hi = c * chunk, min((c + 1) * chunk, n)
        got = _load_chunk(path(c), fp) if rdir is not None and path(c).exists() else None
        if got is not None:
            parts[c] = got
            loaded += 1
        else:
            local = jax.tree_util.tree_map(lambda a: pad_rows(a[lo:hi], padded), host)
            m, d, k, z = fn(*sharding.shard_batch(local, mesh))
            arrays = {f"m_{f}": np.asarray(getattr(m, f))[: hi - lo] for f in m._fields}
            arrays.update(diverged=np.asarray(d)[: hi - lo], diverged_step=np.asarray(k)[: hi - lo],
                          depth=np.asarray(z)[: hi - lo])
            if rdir is not None:
                _save_chunk(path(c), arrays, fp)
            parts[c] = arrays
        if progress is not None:
            progress(i + 1, len(mine))
    if processes.distributed:  # wait for the others; a dead one is named, not waited for forever
        dist_.require_all_alive(processes, f"finishing their sweep chunks (the finished chunks are saved in "
                                           f"{rdir}; rerun the same command with --resume to continue)")
        for c in range(n_chunks):
            if c not in parts:
                got = _load_chunk(path(c), fp) if path(c).exists() else None
                if got is None:
                    raise dist_.ProcessFailure(f"{path(c)}: missing or unreadable after every process finished; is "
                                               f"{rdir} shared by all processes?")
                parts[c] = got
    parts = [parts[c] for c in range(n_chunks)]
    cat = {k: np.concatenate([p[k] for p in parts], axis=0) for k in parts[0]}
    metrics = {k[2:]: v for k, v in cat.items() if k.startswith("m_")}
    t = (np.arange(sim.n_steps // decimate + 1) * decimate * sim.dt) if trajectories else None
    return SweepResult(metrics=metrics, diverged=cat["diverged"], diverged_step=cat["diverged_step"],
                       depth=cat["depth"] if trajectories else None, t=t, devices=nd * processes.count, chunks=n_chunks,
                       chunks_loaded=loaded, wall_s=time.perf_counter() - t0, processes=processes.count)


def idle_processes(n_chunks: int, count: int) -> list:
    """The processes that get no chunk when ``n_chunks`` chunks go round-robin to ``count`` processes."""
    return list(range(min(n_chunks, count), count))


def interval_around_zero(values, ok):
    """[lo, hi]: the widest run of consecutive grid ``values`` around the one nearest 0 on which ``ok``
    holds; None if it fails there."""
    values, ok = np.asarray(values, float), np.asarray(ok, bool)
    i0 = int(np.argmin(np.abs(values)))
    if not ok[i0]:
        return None
    lo = hi = i0
    while lo - 1 >= 0 and ok[lo - 1]:
        lo -= 1
    while hi + 1 < len(ok) and ok[hi + 1]:
        hi += 1
    return [float(values[lo]), float(values[hi])]


def stable_range(cx0_rel, fractions, diverged_grid):
    """Largest interval of c_x0 (relative change) around 0 on which no disturbance level of the
    (len(cx0_rel), len(fractions)) grid diverges; None if the nominal column diverges.

    Arguments:
      cx0_rel: the grid's relative changes of c_x0 (sorted), (m,).
      fractions: the grid's disturbance levels, (k,) (not read: the columns of ``diverged_grid``
        stand for them).
      diverged_grid: (m, k) bool, whether the run at (cx0_rel[i], fractions[j]) diverged (e.g.
        ``SweepResult.diverged`` of ``Scenario.grid`` reshaped).

    Returns:
      [lo, hi] (rounded to 6 digits): the widest run of consecutive grid values around the one
      nearest 0 on which no level diverged; None when some level diverges at that one.

    Examples:
      >>> import scvjax
      >>> diverged = [[True, True], [False, True], [False, False], [False, False]]
      >>> scvjax.stable_range([-0.2, -0.1, 0.0, 0.1], [0.0, 0.1], diverged)
      [0.0, 0.1]
    """
    r = interval_around_zero(cx0_rel, ~np.asarray(diverged_grid, bool).any(axis=1))
    return None if r is None else [round(x, 6) for x in r]

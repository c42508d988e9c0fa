"""Data parallelism: the sample axis of a batch split over a 1-D device mesh named 'samples'.

Every leaf of a batch (``Samples``, metrics) has the sample as its leading axis. ``shard_batch``
places contiguous blocks of samples on the devices of the mesh (``NamedSharding``; each
device's block is cut from the host copy by ``jax.make_array_from_callback``, which is also
what several processes under ``jax.distributed`` need: each provides its own devices'
blocks, and every process holds the same host batch because the samplers are seeded);
``replicate`` puts parameters on every device. A jitted function of such inputs is
partitioned by XLA along the sample axis, and a reduction over samples (a mean loss, hence
the gradient of shared parameters) becomes a cross-device all-reduce. Nothing here assumes a
CPU: the same calls shard over GPUs.
"""
from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from scvjax import validation as cc

AXIS = "samples"


FLAG = "--xla_force_host_platform_device_count"


def host_cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def use_host_cores(divides: int | None = None) -> int | None:
    """One XLA host device per CPU core: what a command calls first, before JAX starts its backend.

    Sets ``XLA_FLAGS=--xla_force_host_platform_device_count=D`` with D the number of cores
    (``host_cores``), or the largest D <= cores that divides ``divides`` (a batch size) when it is
    given, unless XLA_FLAGS already sets a count (a user's choice, or ``scvjax.study.launch``). One XLA
    CPU device runs a batched loop on one core, so the data-parallel paths (``shard_batch``) need
    one device per core to use them all. On a GPU machine the flag changes nothing. Returns the
    D set, or None when nothing was set (a count already there, or D = 1).
    """
    if divides is not None:
        cc.check_int("use_host_cores.divides", divides)
    flags = os.environ.get("XLA_FLAGS", "")
    if FLAG in flags:
        return None
    n = host_cores()
    if divides is not None:
        n = max(d for d in range(1, n + 1) if divides % d == 0)
    if n == 1:
        return None
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}={n}".strip()
    return n


def use_host_devices(count: int) -> None:
    """Exactly ``count`` XLA host devices (``count`` >= 1), before JAX starts its backend: a command's
    ``--devices`` flag. Sets the flag of ``use_host_cores`` to ``count``; refuses an XLA_FLAGS that
    already sets another count, since the two cannot both hold."""
    cc.check_int("devices", count)
    flags = os.environ.get("XLA_FLAGS", "")
    for tok in flags.split():
        if tok.startswith(FLAG + "=") and tok != f"{FLAG}={count}":
            raise ValueError(f"devices: XLA_FLAGS already sets {tok}; unset it or pass the same count")
    if f"{FLAG}={count}" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {FLAG}={count}".strip()


def sample_mesh(devices=None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: every device of every process)."""
    devs = list(jax.devices() if devices is None else devices)
    return Mesh(np.asarray(devs), (AXIS,))


def size(mesh: Mesh) -> int:
    return int(mesh.devices.size)


def _put(a, sharding):
    a = np.asarray(a)
    return jax.make_array_from_callback(a.shape, sharding, lambda idx: a[idx])


def shard_batch(tree, mesh: Mesh):
    """Every leaf (B, ...) split along B over the mesh (B must be a multiple of its size)."""
    def one(a):
        a = np.asarray(a)
        if a.ndim == 0 or a.shape[0] % size(mesh):
            raise ValueError(f"shard_batch: the sample axis ({a.shape[0] if a.ndim else 'none'}) must be a multiple "
                             f"of the {size(mesh)} devices")
        return _put(a, NamedSharding(mesh, P(AXIS, *([None] * (a.ndim - 1)))))
    return jax.tree_util.tree_map(one, tree)


def replicate(tree, mesh: Mesh):
    """Every leaf whole on every device of the mesh."""
    return jax.tree_util.tree_map(lambda a: _put(a, NamedSharding(mesh, P())), tree)

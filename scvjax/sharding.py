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

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = "samples"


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

"""Batch layout of ``rollout_batch``: leading sample axes in, structure of arrays inside.

A leaf of an input is *batched* when it has one axis more than its one-sample (natural)
shape, and *shared* when it has exactly its natural shape. The natural ranks come from one
table per input type (``natural``; the controller's from its family's shape table,
``scvjax.control.control_law``). Inside the loop the batch is the minor (last) axis of every array
(``scvjax._linalg``); results are returned with it first, as ``jax.vmap`` gives them.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from scvjax.control import control_law
from scvjax.model.actuator import Actuator
from scvjax.model.disturbance import Disturbance
from scvjax.model.fault import Fault
from scvjax.model.sensing import Sensors
from scvjax.sim.loop import Rollout, Trajectory
from scvjax.model.plant import PlantParams
from scvjax.model.reference import Reference

ARGS = ("plant", "controller", "x0", "reference", "disturbance", "actuator", "sensors", "fault")
OPTIONAL = ("actuator", "sensors", "fault")  # None: not in the loop
_SCALARS = lambda typ: typ(*([0] * len(typ._fields)))
_FIXED = dict(
    plant=_SCALARS(PlantParams),
    x0=1,
    reference=Reference(*([0] * 6), A_d=2, B_d=2, pitch=0, V=0, U_d=2),
    disturbance=Disturbance(planing_fraction=0, sine_amplitude=1, sine_freq=0, sine_phase=0, noise_amplitude=1,
                            noise_freqs=1, noise_phases=2),
    actuator=Actuator(u_max=1, rate_max=1, tau=1, u0=1, smooth=0),
    sensors=Sensors(noise_rms=1, bias=1, drift_rms=1, latency=0, control_every=0, key=1, kf_q=1, kf_r=1,
                    model=_SCALARS(PlantParams)),
    fault=Fault(0, 0, 0, 0),
)


def natural(arg: str, tree, config=None):
    """The natural-rank table of input ``arg`` (``tree`` with ints for leaves; None parts kept None)."""
    if arg == "controller":
        return control_law.natural_ndims(config, tree)
    if arg in OPTIONAL and tree is None:
        return None
    nat = _FIXED[arg]
    if arg == "reference" and isinstance(tree, Reference) and tree.U_d is None:
        nat = nat._replace(U_d=None)
    return nat


def batch_size_of(plant, controller, x0, reference, disturbance, actuator=None, sensors=None, fault=None, *,
                  config=None) -> int:
    """The common leading batch size B of the batched leaves (1 if none is batched).

    ``config``: the controller's family (default: the sliding-mode one). Raises ValueError
    naming the leaf on any other rank or on a batch size that differs from the others'.
    """
    if config is None:
        from scvjax.control.smc import SMCConfig
        config = SMCConfig()
    control_law.check_pair(config, controller)
    sizes = {}
    for arg, tree in zip(ARGS, (plant, controller, x0, reference, disturbance, actuator, sensors, fault)):
        if arg in OPTIONAL and tree is None:
            continue
        table = natural(arg, tree, config)
        typ = type(table)
        if typ is not int and not isinstance(tree, typ):
            raise ValueError(f"{arg}: expected {typ.__name__}, got {type(tree).__name__}")
        paths = jax.tree_util.tree_flatten_with_path(tree)[0]
        nats = jax.tree_util.tree_leaves(table)
        if len(paths) != len(nats):
            raise ValueError(f"{arg}: unexpected structure (expected the fields of {typ.__name__})")
        for (path, leaf), nat in zip(paths, nats):
            name = arg + "".join(f".{getattr(k, 'name', getattr(k, 'idx', k))}" for k in path)
            nd = np.ndim(leaf)
            if nd == nat + 1:
                sizes[name] = int(np.shape(leaf)[0])
            elif nd != nat:
                raise ValueError(f"{name}: expected {nat} axes (shared by all samples) or {nat + 1} (leading batch "
                                 f"axis), got shape {np.shape(leaf)}")
    if not sizes:
        return 1
    B = next(iter(sizes.values()))
    for name, b in sizes.items():
        if b != B:
            first = next(iter(sizes))
            raise ValueError(f"{name}: batch size {b} differs from {first}'s {B} (leading axes must agree)")
    return B


def to_minor(tree, table):
    """Leading batch axis -> trailing (batched leaves); a trailing size-1 axis (shared leaves)."""
    if tree is None:
        return None

    def f(leaf, nat):
        a = jnp.asarray(leaf)
        return jnp.moveaxis(a, 0, -1) if a.ndim == nat + 1 else a[..., None]
    return jax.tree_util.tree_map(f, tree, table)


def to_major(out: Rollout, B: int) -> Rollout:
    """Batch axis last -> first (the layout ``jax.vmap`` of ``rollout`` gives); t broadcast to (B, T+1)."""
    def f(a):
        return jnp.moveaxis(jnp.broadcast_to(a, a.shape[:-1] + (B,)), -1, 0)
    tr = out.trajectory
    if tr is not None:
        t = jnp.broadcast_to(tr.t, (B,) + tr.t.shape)
        tr = Trajectory(t=t, **{k: jax.tree_util.tree_map(f, getattr(tr, k)) for k in Trajectory._fields if k != "t"})
    return Rollout(metrics=jax.tree_util.tree_map(f, out.metrics), diverged=f(out.diverged),
                   diverged_step=f(out.diverged_step), trajectory=tr)

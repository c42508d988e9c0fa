"""Small dense products on arrays whose *trailing* axes are a batch (structure of arrays).

Every quantity of the closed loop has its natural shape followed by batch axes ``...``:
a state is ``(4, ...)``, a gain ``(2, 4, ...)``, an RBF centre matrix ``(4, N, ...)``. With
batch axes last, the batch is the minor (contiguous) axis of every array, which is the axis
XLA vectorises on CPU; a single sample is the special case ``... = ()``. The products are
written out as sums of element-wise multiply-adds over the (tiny, static) contracted axis,
so XLA fuses them with their neighbours instead of emitting a dot kernel per product
(docs/BENCHMARKS.md). Batch axes broadcast: a shared quantity carries size-1 batch axes.
"""
from __future__ import annotations

import jax.numpy as jnp


def mv(A, x):
    """A x: A (m, n, ...), x (n, ...) -> (m, ...)."""
    out = A[:, 0] * x[0]
    for j in range(1, A.shape[1]):
        out = out + A[:, j] * x[j]
    return out


def mm(A, B):
    """A B: A (m, k, ...), B (k, n, ...) -> (m, n, ...)."""
    out = A[:, 0, None] * B[0][None]
    for j in range(1, A.shape[1]):
        out = out + A[:, j, None] * B[j][None]
    return out


def outer(a, b):
    """a b^T: a (m, ...), b (n, ...) -> (m, n, ...)."""
    return a[:, None] * b[None]


def transpose(A):
    """A^T: swap the two leading (matrix) axes of (m, n, ...)."""
    return jnp.swapaxes(A, 0, 1)


def inv2(M):
    """Inverse of a 2x2 matrix (2, 2, ...) by its adjugate."""
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    adj = jnp.stack([jnp.stack([M[1, 1], -M[0, 1]]), jnp.stack([-M[1, 0], M[0, 0]])])
    return adj / det


def lsum(x):
    """Sum over the leading axis, (n, ...) -> (...), as n - 1 element-wise adds.

    XLA CPU emits ``jnp.sum(x, axis=0)`` as a reduction loop that runs over the (strided)
    leading axis and is not vectorised along the batch; the unrolled sum is element-wise.
    """
    out = x[0]
    for i in range(1, x.shape[0]):
        out = out + x[i]
    return out


def lall(x):
    """Logical and over the leading axis, (n, ...) -> (...), unrolled like ``lsum``."""
    out = x[0]
    for i in range(1, x.shape[0]):
        out = out & x[i]
    return out


def sumsq(x):
    """sum_i x_i^2 over the leading axis: (n, ...) -> (...)."""
    return lsum(x * x)

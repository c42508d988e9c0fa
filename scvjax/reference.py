"""Reference manoeuvres x_d(t) with their state equation (paper eq. 15 and Section IV).

A reference is the depth profile

    z_d(t) = offset + amplitude sin(omega t) + step smoothstep((t - t_start)/duration)

with theta_d = q_d = 0 and w_d = dz_d/dt, together with the matrices (A_d, B_d) of its
state equation dx_d/dt = A_d x_d + B_d u_d(t). The input u_d(t) = [u_d1, 0] is computed so
that the equation holds exactly: u_d1 = d^2 z_d/dt^2 - (A_d x_d)_2 (B_d has a single 1 in
row 2, column 0). The paper's reference (Section IV) is z_d = 2 sin t + 20 with
A_d = [[0,0,1,0],[0,0,0,0],[-1,0,0,0],[0,0,0,0]], B_d = e_3 e_1^T, u_d = [20, 0] and
x_d(0) = [20, 0, 2, 0]. ``smooth_step_reference`` uses the double integrator
(A_d with only the z <- w entry) so u_d1 is the reference vertical acceleration.

The controller uses A_d in the sliding surface (eq. 19) and in the nominal M_1, and B_d in
M_2 and the adaptive laws (eq. 35), so A_d and B_d are part of the reference, not of the
controller.

``smoothstep`` is the quintic 10 r^3 - 15 r^4 + 6 r^5 (zero first and second derivatives at
both ends), so u_d stays continuous.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from scvjax import _validation as v


class Reference(NamedTuple):
    offset: float = 20.0      # z offset, m
    amplitude: float = 2.0    # sine amplitude, m
    omega: float = 1.0        # sine angular frequency, rad/s
    step: float = 0.0         # smooth-step height, m
    t_start: float = 0.0      # smooth-step start, s
    duration: float = 1.0     # smooth-step duration, s (> 0)
    A_d: jnp.ndarray = None   # (4, 4) reference state matrix, 1/s
    B_d: jnp.ndarray = None   # (4, 2) reference input matrix


class ReferencePoint(NamedTuple):
    x_d: jnp.ndarray      # (4,) reference state [z_d, 0, w_d, 0]
    xd_dot: jnp.ndarray   # (4,) its time derivative
    u_d: jnp.ndarray      # (2,) reference input, so that xd_dot = A_d x_d + B_d u_d


def _B_d():
    return np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])


def sine_reference(offset: float = 20.0, amplitude: float = 2.0, omega: float = 1.0) -> Reference:
    """z_d = offset + amplitude sin(omega t); A_d is the oscillator z'' = -omega^2 z + u_d1."""
    A_d = np.zeros((4, 4))
    A_d[0, 2] = 1.0
    A_d[2, 0] = -float(omega) ** 2
    return Reference(offset=offset, amplitude=amplitude, omega=omega, step=0.0,
                     A_d=jnp.asarray(A_d), B_d=jnp.asarray(_B_d()))


def paper_reference() -> Reference:
    """Section IV: z_d = 2 sin t + 20, u_d = [20, 0], x_d(0) = [20, 0, 2, 0]."""
    return sine_reference(20.0, 2.0, 1.0)


def smooth_step_reference(z_from: float = 0.0, z_to: float = 20.0, t_start: float = 0.0,
                          duration: float = 2.0) -> Reference:
    """Quintic smooth step of depth from ``z_from`` to ``z_to`` (m) over ``duration`` (s)."""
    v.check_positive("duration", duration)
    v.check_finite("z_from", z_from)
    v.check_finite("z_to", z_to)
    v.check_finite("t_start", t_start)
    A_d = np.zeros((4, 4))
    A_d[0, 2] = 1.0
    return Reference(offset=z_from, amplitude=0.0, omega=0.0, step=z_to - z_from, t_start=t_start,
                     duration=duration, A_d=jnp.asarray(A_d), B_d=jnp.asarray(_B_d()))


def reference_at(t, ref: Reference) -> ReferencePoint:
    """x_d(t), dx_d/dt and u_d(t) of the reference (pure, jit/vmap/grad compatible).

    The Reference leaves may carry trailing batch axes (A_d (4, 4, ...)); the outputs then do.
    """
    st = jnp.sin(ref.omega * t)
    ct = jnp.cos(ref.omega * t)
    r = jnp.clip((t - ref.t_start) / ref.duration, 0.0, 1.0)
    inside = ((t - ref.t_start) > 0) & ((t - ref.t_start) < ref.duration)
    s0 = r**3 * (10.0 - 15.0 * r + 6.0 * r**2)
    s1 = jnp.where(inside, 30.0 * r**2 * (1.0 - r) ** 2 / ref.duration, 0.0)
    s2 = jnp.where(inside, 60.0 * r * (1.0 - r) * (1.0 - 2.0 * r) / ref.duration**2, 0.0)
    z = ref.offset + ref.amplitude * st + ref.step * s0
    zd = ref.amplitude * ref.omega * ct + ref.step * s1
    zdd = -ref.amplitude * ref.omega**2 * st + ref.step * s2
    zero = jnp.zeros_like(z)
    x_d = jnp.stack([z, zero, zd, zero])
    xd_dot = jnp.stack([zd, zero, zdd, zero])
    ud1 = zdd - (ref.A_d[2, 0] * z + ref.A_d[2, 2] * zd)  # (A_d x_d)_2; theta_d = q_d = 0
    u_d = jnp.stack([ud1, zero])
    return ReferencePoint(x_d=x_d, xd_dot=xd_dot, u_d=u_d)


def validate_reference(ref: Reference, name: str = "reference", *, batched: bool = False) -> None:
    """``batched``: every field may also carry one leading sample axis (``rollout_batch``)."""
    if not isinstance(ref, Reference):
        raise ValueError(f"{name}: expected a Reference (see scvjax.paper_reference), got {type(ref).__name__}")
    if ref.A_d is None or ref.B_d is None:
        raise ValueError(f"{name}: A_d and B_d must be set; build references with "
                         "sine_reference/paper_reference/smooth_step_reference")
    v.check_shape(f"{name}.A_d", ref.A_d, (4, 4), batched=batched)
    v.check_shape(f"{name}.B_d", ref.B_d, (4, 2), batched=batched)
    for f in Reference._fields:
        val = getattr(ref, f)
        v.check_finite(f"{name}.{f}", val)
        if f not in ("A_d", "B_d"):
            v.check_shape(f"{name}.{f}", val, (), batched=batched)
    v.check_positive(f"{name}.duration", ref.duration)
    if v.is_concrete(ref.B_d):
        Bd = np.asarray(ref.B_d)
        if not np.all(Bd == _B_d()):
            raise ValueError(f"{name}.B_d: must be e_3 e_1^T (u_d1 drives w_d), got {Bd.tolist()}")
    if v.is_concrete(ref.A_d):
        Ad = np.asarray(ref.A_d)
        if np.any(Ad[..., 0, 2] != 1.0) or np.any(Ad[..., [1, 3], :] != 0) or Ad[..., 0, [0, 1, 3]].any():
            raise ValueError(f"{name}.A_d: rows 0, 1, 3 must encode z_d' = w_d, theta_d' = 0, q_d' = 0")

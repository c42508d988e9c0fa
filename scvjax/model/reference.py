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

import jax
import jax.numpy as jnp
import numpy as np

from scvjax import _linalg as la
from scvjax import validation as v
from scvjax.model.plant import PlantParams, plant_matrices
from scvjax.model.trim import inverse_input


PAPER_X0 = (0.0, 0.0, 2.0, 0.0)  # x(0) of Section IV: [z m, theta rad, w m/s, q rad/s]
"""The initial state of the paper's Section IV, x(0) = [0 m, 0 rad, 2 m/s, 0 rad/s]: the default
``x0`` of ``rollout`` and ``rollout_batch`` (a tuple of floats, (4,))."""


class Reference(NamedTuple):
    """A reference manoeuvre x_d(t) and its state equation dx_d/dt = A_d x_d + B_d u_d (eq. 15).

    z_d(t) = offset + amplitude sin(omega t) + step S((t - t_start)/duration), S the quintic
    smooth step; the other components of x_d follow from ``pitch`` and ``V`` (module docstring).
    Build it with a constructor (``paper_reference``, ``sine_reference``, ``smooth_step_reference``,
    ``dive``; ``scvjax.model.reference.depth_sine``), which set A_d, B_d (and U_d) consistently:
    ``rollout`` refuses a Reference without A_d / B_d, or whose x_d does not satisfy its own state
    equation (``ValueError``). Every leaf is traced (changing it does not recompile); in
    ``rollout_batch`` each may carry a leading sample axis.
    """

    offset: float = 20.0      # z offset, m
    amplitude: float = 2.0    # sine amplitude, m
    omega: float = 1.0        # sine angular frequency, rad/s
    step: float = 0.0         # smooth-step height, m
    t_start: float = 0.0      # smooth-step start, s
    duration: float = 1.0     # smooth-step duration, s (> 0)
    A_d: jnp.ndarray = None   # (4, 4) reference state matrix, 1/s
    B_d: jnp.ndarray = None   # (4, 2) reference input matrix
    pitch: float = 0.0        # fraction of dz_d/dt flown by pitching: theta_d = -pitch (dz_d/dt)/V,
                              #   w_d = (1 - pitch) dz_d/dt (0: the paper's theta_d = 0; 1: zero angle of attack)
    V: float = 75.0           # speed of the kinematics dz/dt = w - V theta, m/s
    U_d: jnp.ndarray = None   # (2, 4) u_d = U_d (dx_d/dt - A_d x_d); None: the paper's e_1 e_3^T


class ReferencePoint(NamedTuple):
    x_d: jnp.ndarray      # (4,) reference state [z_d, theta_d, w_d, q_d]
    xd_dot: jnp.ndarray   # (4,) its time derivative
    u_d: jnp.ndarray      # (2,) reference input, so that xd_dot = A_d x_d + B_d u_d


def _B_d():
    return np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])


def sine_reference(offset: float = 20.0, amplitude: float = 2.0, omega: float = 1.0) -> Reference:
    """z_d = offset + amplitude sin(omega t); A_d is the oscillator z'' = -omega^2 z + u_d1.

    theta_d = q_d = 0 and w_d = dz_d/dt (the paper's form: flown on angle of attack).

    Arguments:
      offset: mean depth, m.
      amplitude: amplitude of the sine, m.
      omega: angular frequency, rad/s.

    Returns:
      ``Reference`` with A_d (4, 4) = [[0,0,1,0],[0,0,0,0],[-omega^2,0,0,0],[0,0,0,0]] and
      B_d (4, 2) = e_3 e_1^T; u_d = [omega^2 offset, 0].

    Not validated here (``rollout`` checks the reference before it runs).
    """
    A_d = np.zeros((4, 4))
    A_d[0, 2] = 1.0
    A_d[2, 0] = -float(omega) ** 2
    return Reference(offset=offset, amplitude=amplitude, omega=omega, step=0.0,
                     A_d=jnp.asarray(A_d), B_d=jnp.asarray(_B_d()))


def paper_reference() -> Reference:
    """Section IV: z_d = 2 sin t + 20, u_d = [20, 0], x_d(0) = [20, 0, 2, 0].

    The default reference of ``rollout``: ``sine_reference(20.0, 2.0, 1.0)``.

    Returns:
      ``Reference``.
    """
    return sine_reference(20.0, 2.0, 1.0)


def smooth_step_reference(z_from: float = 0.0, z_to: float = 20.0, t_start: float = 0.0,
                          duration: float = 2.0) -> Reference:
    """Quintic smooth step of depth from ``z_from`` to ``z_to`` (m) over ``duration`` (s).

    z_d = z_from + (z_to - z_from) S((t - t_start)/duration), S(r) = 10 r^3 - 15 r^4 + 6 r^5;
    theta_d = q_d = 0, w_d = dz_d/dt (flown on angle of attack). A_d is the double integrator
    (only the z <- w entry), so u_d1 = d^2 z_d/dt^2 (the reference vertical acceleration).

    Arguments:
      z_from: depth before the step, m.
      z_to: depth after it, m.
      t_start: start of the step, s.
      duration: its duration, s (> 0).

    Returns:
      ``Reference``.

    Raises:
      ValueError: ``duration`` not > 0, or a non-finite ``z_from``, ``z_to`` or ``t_start``.
    """
    v.check_positive("duration", duration)
    v.check_finite("z_from", z_from)
    v.check_finite("z_to", z_to)
    v.check_finite("t_start", t_start)
    A_d = np.zeros((4, 4))
    A_d[0, 2] = 1.0
    return Reference(offset=z_from, amplitude=0.0, omega=0.0, step=z_to - z_from, t_start=t_start,
                     duration=duration, A_d=jnp.asarray(A_d), B_d=jnp.asarray(_B_d()))


def paper_U_d():
    """The u_d map of the paper's references: u_d = [(dx_d/dt - A_d x_d)_2, 0]."""
    U = np.zeros((2, 4))
    U[0, 2] = 1.0
    return U


def _consistent(model: PlantParams):
    """(A_d, B_d, U_d) of a reference flown on the nominal model ``model`` (``dive``, ``depth_sine``).

    A_d rows 0-1 are the kinematics dz/dt = w - V theta, dtheta/dt = q; rows 2-3 and B_d are
    the nominal A and B of eq. (13), so that u_d = B_2^-1 (d[w_d, q_d]/dt - A_2 x_d) is the
    nominal input along the path less gravity and planing (which the controller's
    feedforward option adds), and the nominal M_1 = (GB)^-1 G (A_d - A) of eq. (21) is zero.
    """
    with jax.ensure_compile_time_eval():  # numbers of the nominal model, also under a user's jit
        m = plant_matrices(model)
        A_d = np.asarray(m.A, float).copy()
        B_d = np.asarray(m.B, float).copy()
    U_d = np.zeros((2, 4))
    U_d[:, 2:4] = np.linalg.inv(B_d[2:4])
    return jnp.asarray(A_d), jnp.asarray(B_d), jnp.asarray(U_d)


def dive(height: float = 20.0, duration: float = 3.0, t_start: float = 0.0, z0: float = 0.0, *,
         model: PlantParams = PlantParams()) -> Reference:
    """Quintic dive of ``height`` m over ``duration`` s, flown by pitching at zero angle of attack.

    z_d = z0 + height S((t - t_start)/duration), w_d = 0, theta_d = -(dz_d/dt)/V,
    q_d = -(d^2 z_d/dt^2)/V: the states satisfy dz/dt = w - V theta and dtheta/dt = q
    exactly, so the manoeuvre needs neither angle of attack nor planing (docs/model.md,
    "Consistent manoeuvres"). A 20 m dive over 3 s peaks at theta_d = -0.167 rad.

    A_d rows 2-3 and B_d are the nominal A and B of eq. (13) of ``model``, and u_d is the nominal
    input along the path less gravity and planing (``U_d`` set); the manoeuvre of the
    ``admissible`` scenario (``get_scenario``).

    Arguments:
      height: depth change, m (positive: deeper).
      duration: duration T of the dive, s (> 0).
      t_start: start of the dive, s.
      z0: depth before the dive, m.
      model: the nominal plant whose kinematics (V) and matrices the reference uses.

    Returns:
      ``Reference`` (pitch = 1, V = model.V).

    Raises:
      ValueError: ``duration`` not > 0, or a non-finite ``height``, ``t_start`` or ``z0``.

    Examples:
      >>> import scvjax
      >>> ref = scvjax.dive(20.0, 3.0)
      >>> p = scvjax.reference_at(1.5, ref)   # half-way: the steepest point
      >>> round(float(p.x_d[0]), 3), round(float(p.x_d[1]), 3), float(p.x_d[2])   # z_d m, theta_d rad, w_d
      (10.0, -0.167, 0.0)
    """
    v.check_positive("duration", duration)
    for name, val in (("height", height), ("t_start", t_start), ("z0", z0)):
        v.check_finite(name, val)
    A_d, B_d, U_d = _consistent(model)
    return Reference(offset=z0, amplitude=0.0, omega=0.0, step=height, t_start=t_start, duration=duration,
                     A_d=A_d, B_d=B_d, pitch=1.0, V=float(model.V), U_d=U_d)


def depth_sine(offset: float = 20.0, amplitude: float = 2.0, omega: float = 1.0, *,
               model: PlantParams = PlantParams()) -> Reference:
    """z_d = offset + amplitude sin(omega t) flown at zero angle of attack (theta_d = -(dz_d/dt)/V)."""
    for name, val in (("offset", offset), ("amplitude", amplitude), ("omega", omega)):
        v.check_finite(name, val)
    A_d, B_d, U_d = _consistent(model)
    return Reference(offset=offset, amplitude=amplitude, omega=omega, step=0.0, t_start=0.0, duration=1.0,
                     A_d=A_d, B_d=B_d, pitch=1.0, V=float(model.V), U_d=U_d)


def depth_profile(t, ref: Reference):
    """z_d and its first three time derivatives (m, m/s, m/s^2, m/s^3)."""
    st = jnp.sin(ref.omega * t)
    ct = jnp.cos(ref.omega * t)
    r = jnp.clip((t - ref.t_start) / ref.duration, 0.0, 1.0)
    inside = ((t - ref.t_start) > 0) & ((t - ref.t_start) < ref.duration)
    s0 = r**3 * (10.0 - 15.0 * r + 6.0 * r**2)
    s1 = jnp.where(inside, 30.0 * r**2 * (1.0 - r) ** 2 / ref.duration, 0.0)
    s2 = jnp.where(inside, 60.0 * r * (1.0 - r) * (1.0 - 2.0 * r) / ref.duration**2, 0.0)
    s3 = jnp.where(inside, 60.0 * (1.0 - 6.0 * r + 6.0 * r**2) / ref.duration**3, 0.0)
    z = ref.offset + ref.amplitude * st + ref.step * s0
    zd = ref.amplitude * ref.omega * ct + ref.step * s1
    zdd = -ref.amplitude * ref.omega**2 * st + ref.step * s2
    zddd = -ref.amplitude * ref.omega**3 * ct + ref.step * s3
    return z, zd, zdd, zddd


def reference_at(t, ref: Reference) -> ReferencePoint:
    """x_d(t), dx_d/dt and u_d(t) of the reference (pure, jit/vmap/grad compatible).

    The Reference leaves may carry trailing batch axes (A_d (4, 4, ...)); the outputs then do.

    Arguments:
      t: time, s (a scalar).
      ref: the ``Reference``.

    Returns:
      ``ReferencePoint(x_d, xd_dot, u_d)``: x_d (4, ...) = [z_d m, theta_d rad, w_d m/s, q_d rad/s],
      its time derivative xd_dot (4, ...) and the reference input u_d (2, ...), which satisfy
      xd_dot = A_d x_d + B_d u_d.
    """
    z, zd, zdd, zddd = depth_profile(t, ref)
    if ref.U_d is None:  # the paper's form (theta_d = q_d = 0), kept operation for operation
        zero = jnp.zeros_like(z)
        x_d = jnp.stack([z, zero, zd, zero])
        xd_dot = jnp.stack([zd, zero, zdd, zero])
        ud1 = zdd - (ref.A_d[2, 0] * z + ref.A_d[2, 2] * zd)  # (A_d x_d)_2; theta_d = q_d = 0
        return ReferencePoint(x_d=x_d, xd_dot=xd_dot, u_d=jnp.stack([ud1, zero]))
    k = ref.pitch / ref.V
    x_d = jnp.stack([z, -k * zd, (1.0 - ref.pitch) * zd, -k * zdd])
    xd_dot = jnp.stack([zd, -k * zdd, (1.0 - ref.pitch) * zdd, -k * zddd])
    u_d = la.mv(ref.U_d, xd_dot - la.mv(ref.A_d, x_d))
    return ReferencePoint(x_d=x_d, xd_dot=xd_dot, u_d=u_d)


def feedforward(t, ref: Reference, model: PlantParams = PlantParams()):
    """The input (2,) that makes ``model`` follow the reference exactly at time t (eq. 13 inverted)."""
    rp = reference_at(t, ref)
    return inverse_input(model, rp.x_d, rp.xd_dot[2:4])


def validate_reference(ref: Reference, name: str = "reference", *, batched: bool = False) -> None:
    """``batched``: every field may also carry one leading sample axis (``rollout_batch``).

    With concrete values, the reference must satisfy its own state equation
    dx_d/dt = A_d x_d + B_d u_d (the controller relies on it, eqs. 15, 21) at 16 instants.
    """
    if not isinstance(ref, Reference):
        raise ValueError(f"{name}: expected a Reference (see scvjax.paper_reference), got {type(ref).__name__}")
    if ref.A_d is None or ref.B_d is None:
        raise ValueError(f"{name}: A_d and B_d must be set; build references with "
                         "sine_reference/paper_reference/smooth_step_reference/dive/depth_sine")
    v.check_shape(f"{name}.A_d", ref.A_d, (4, 4), batched=batched)
    v.check_shape(f"{name}.B_d", ref.B_d, (4, 2), batched=batched)
    if ref.U_d is not None:
        v.check_shape(f"{name}.U_d", ref.U_d, (2, 4), batched=batched)
    for f in Reference._fields:
        val = getattr(ref, f)
        if val is None:
            continue
        v.check_finite(f"{name}.{f}", val)
        if f not in ("A_d", "B_d", "U_d"):
            v.check_shape(f"{name}.{f}", val, (), batched=batched)
    v.check_positive(f"{name}.duration", ref.duration)
    v.check_positive(f"{name}.V", ref.V)
    v.check_interval(f"{name}.pitch", ref.pitch, 0.0, 1.0, closed="[]")
    leaves = [getattr(ref, f) for f in Reference._fields if getattr(ref, f) is not None]
    if all(v.is_concrete(a) for a in leaves):
        with jax.ensure_compile_time_eval():
            _check_state_equation(ref, name, batched)


_NATURAL_NDIM = dict(A_d=2, B_d=2, U_d=2)


def _check_state_equation(ref: Reference, name: str, batched: bool) -> None:
    r = {f: np.asarray(getattr(ref, f), float) for f in Reference._fields if getattr(ref, f) is not None}
    nb = 0
    if batched:  # batch axis last (size 1 for shared fields), as the rollout lays it out
        batched_leaf = any(a.ndim == _NATURAL_NDIM.get(f, 0) + 1 for f, a in r.items())
        if batched_leaf:
            nb = 1
            r = {f: (np.moveaxis(a, 0, -1) if a.ndim == _NATURAL_NDIM.get(f, 0) + 1 else a[..., None])
                 for f, a in r.items()}
    rr = Reference(**{f: jnp.asarray(a) for f, a in r.items()})
    # instants inside the smooth step and over one period of the sine (where the derivatives live)
    t0, t1 = float(np.min(r["t_start"])), float(np.max(r["t_start"] + r["duration"]))
    om = float(np.max(np.abs(r["omega"])))
    times = np.concatenate([np.linspace(t0, t1, 11)[1:-1] + 1e-3 * (t1 - t0),
                            np.linspace(0.0, 2 * np.pi / om if om > 0 else 1.0, 8)])
    for t in times:
        p = reference_at(jnp.asarray(t), rr)
        Ad, Bd = r["A_d"], r["B_d"]
        xd, xdot, ud = np.asarray(p.x_d), np.asarray(p.xd_dot), np.asarray(p.u_d)
        pred = np.einsum("ij...,j...->i...", Ad, xd) + np.einsum("ij...,j...->i...", Bd, ud)
        err = np.abs(pred - xdot)
        scale = 1.0 + np.abs(xdot) + np.einsum("ij...,j...->i...", np.abs(Ad), np.abs(xd))
        # 1e-9 relative in float64; in float32 (JAX without x64) the reference's own rounding is
        # about 1e-7, so the bound is 1000 ulps there. An inconsistent model is off by O(1).
        tol = max(1e-9, 1e3 * float(np.finfo(np.asarray(p.x_d).dtype).eps))
        bad = ~(err <= tol * scale)
        if np.any(bad):
            at = ""
            if nb:
                at = f" (sample {int(np.argmax(bad.reshape(4, -1).any(axis=0)))})"
            raise ValueError(
                f"{name}: x_d(t) must satisfy its state equation dx_d/dt = A_d x_d + B_d u_d (eq. 15); at t = {t:.4g} s "
                f"the residual is {np.max(err):.3g} (A_d, B_d or U_d inconsistent with theta_d, w_d, q_d){at}")

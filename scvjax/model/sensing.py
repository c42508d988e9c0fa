"""What the controller measures: sensor noise, bias, drift, latency, a slower control rate and an
estimator of the unmeasured vertical velocity (not in the paper, whose controller knows x exactly).

At each control sample j (every ``control_every`` plant steps; the command is held between
them: a zero-order hold at the control period dt_c = control_every * dt), per channel
i of x = [z, theta, w, q]:

    y_j   = x(t_j) + noise_rms_i n_j + bias_i + d_j                   (measurement)
    d_j   = d_(j-1) + drift_rms_i sqrt(dt_c) m_j,  d_0 = drift_rms_i sqrt(dt_c) m_0   (random walk)
    seen_j = y_(j - latency)  (y_0 before the first ``latency`` samples)   (transport delay)

with n_j, m_j independent standard normals drawn from a counter-based generator keyed by the
sample's key and j (``draws``): one realisation per sample key, the same whatever the batch, the
block size or the step of a tuning run it is used in (common random numbers). ``noise_rms`` is the RMS of the white noise *at the control rate*
(sensor class figures: docs/sensing.md); ``drift_rms`` is a random-walk intensity in units/sqrt(s).

Estimator (``SensingConfig.estimator``):
  'none'    the controller sees ``seen_j`` in all four channels (w "measured": an idealised sensor);
  'kalman'  w is not measured: a steady-state Kalman filter on the nominal linear model
            (``Sensors.model``) at the control period estimates it from z, theta and q:
                x_pred = Phi x_hat + Gam u_(j-1) + Gam_c (C_g + D_p F_p(w_hat))     (eq. 13, ZOH)
                x_hat  = x_pred + K (seen_j[z, theta, q] - x_pred[z, theta, q])
            with K the steady-state gain of the filter Riccati equation for the process noise
            intensity Q = diag(kf_q) (units (dx/dt)^2 s, Q_d = Q dt_c) and the measurement noise
            R = diag(kf_r) ([m^2, rad^2, (rad/s)^2]): the estimator's bandwidth, tunable like a gain.
            ``feed``: 'w' (the controller sees seen_j with w replaced by w_hat) or 'all' (x_hat).
            x_hat starts at seen_0 with w_hat = w_d(0); u_(j-1) is the input at the last control
            sample: the servo position (servos report it: potentiometer or encoder feedback, taken
            as exact), or the command where there are no servos.
The filter takes the delayed measurement as current (no delay compensation).

Static settings (``SensingConfig``, in ``SimConfig.sensing``): the estimator, what it feeds,
and the length of the delay line (``max_latency``). Everything else is a traced leaf of
``Sensors``: noise levels, biases, latency, control rate, the filter's design (changing them
does not recompile). Shapes: every field optionally followed by the same trailing batch axes
(``scvjax._linalg``).
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from scvjax import _linalg as la
from scvjax import validation as v
from scvjax.model.plant import PlantParams, plant_matrices, planing_constants, planing_force_from, validate_plant_params
from scvjax.riccati import solve_dare, zoh

CHANNELS = ("z", "theta", "w", "q")
MEASURED = (0, 1, 3)          # the channels a real vehicle measures: depth, pitch, pitch rate
ESTIMATORS = ("none", "kalman")
FEEDS = ("w", "all")
KF_R_FLOOR = 1.0e-12          # floor of the filter's assumed measurement variance (design only)


@dataclasses.dataclass(frozen=True)
class SensingConfig:
    """Static structure of the sensing (``SimConfig.sensing``; not a pytree: changing it recompiles).

    Used only by a rollout given ``sensors``. ``SensorSpec.config()`` gives the one a sensor suite
    needs. Raises ``ValueError`` (naming the field) for an unknown estimator or feed, or a
    ``max_latency`` that is not an int >= 0.
    """

    estimator: str = "none"   # 'none' (w measured) or 'kalman' (w estimated from z, theta, q)
    feed: str = "w"           # with 'kalman': 'w' (only w replaced by its estimate) or 'all'
    max_latency: int = 0      # length of the delay line: Sensors.latency <= max_latency (control samples)

    def __post_init__(self):
        v.check_option("SensingConfig.estimator", self.estimator, ESTIMATORS)
        v.check_option("SensingConfig.feed", self.feed, FEEDS)
        v.check_int("SensingConfig.max_latency", self.max_latency, 0)


class Sensors(NamedTuple):
    """The sensor suite of one sample (traced leaves; every field as in the module docstring).

    Build it with ``sensors`` (one suite) or ``SensorSpec.draw`` (a batch, leaves with a leading
    (n,)); a rollout given one validates it (``ValueError`` naming the field; the latency must not
    exceed ``SimConfig.sensing.max_latency``, and ``control_every`` must be the same for every
    sample of a batch). Changing a value does not recompile.
    """

    noise_rms: jnp.ndarray      # (4,) white noise RMS per control sample [m, rad, m/s, rad/s]
    bias: jnp.ndarray           # (4,) this sample's constant bias, units of x
    drift_rms: jnp.ndarray      # (4,) random-walk intensity, units of x per sqrt(s)
    latency: jnp.ndarray        # () int32, transport delay in control samples
    control_every: jnp.ndarray  # () int32, control period in plant steps (dt_c = control_every dt)
    key: jnp.ndarray            # (2,) uint32, PRNG key of this sample's noise realisation
    kf_q: jnp.ndarray           # (4,) filter design: process noise intensity, (units of dx/dt)^2 s
    kf_r: jnp.ndarray           # (3,) filter design: measurement noise variance [m^2, rad^2, (rad/s)^2]
    model: PlantParams          # the filter's nominal model (scalars)


# default filter design: the process noise enters through w and q (unmodelled forces and moments:
# c_x0, planing), the kinematic rows z, theta are exact up to a small floor
DEFAULT_KF_Q = (1.0e-6, 1.0e-8, 1.0e-2, 1.0e-2)


def sensors(noise_rms=0.0, bias=0.0, drift_rms=0.0, latency=0, control_every=1, key=None, kf_q=DEFAULT_KF_Q,
            kf_r=None, model: PlantParams = PlantParams()) -> Sensors:
    """A ``Sensors`` from numbers or sequences (a scalar applies to every channel).

    ``latency`` and ``control_every`` must be whole numbers (control samples, plant steps);
    ``key`` default ``PRNGKey(0)``; ``kf_r`` default the white-noise variance of z, theta, q
    (floored at 1e-12). Refuses bad values with a ValueError naming the field.

    Arguments:
      noise_rms: white-noise RMS per control sample, [m, rad, m/s, rad/s]: a number, 4 numbers or a
        mapping {channel: value} over 'z', 'theta', 'w', 'q' (missing channels 0); >= 0.
      bias: this sample's constant bias, units of x (same forms).
      drift_rms: random-walk intensity, units of x per sqrt(s) (same forms); >= 0.
      latency: transport delay, control samples (a whole number >= 0; a rollout also needs
        ``SimConfig.sensing.max_latency`` >= it).
      control_every: control period in plant steps (a whole number >= 1): dt_c = control_every dt.
      key: PRNG key of this sample's noise realisation; default ``jax.random.PRNGKey(0)``.
      kf_q: the Kalman filter's process-noise intensity (4,), (units of dx/dt)^2 s (> 0); used only
        with ``SensingConfig.estimator = 'kalman'``.
      kf_r: its measurement-noise variance (3,) of [z, theta, q], [m^2, rad^2, (rad/s)^2] (> 0, or a
        mapping over 'z', 'theta', 'q'); default max(noise_rms^2, 1e-12) of those channels.
      model: the filter's nominal model (default the nominal ``PlantParams()``).

    Returns:
      ``Sensors`` (latency and control_every int32 scalars, key uint32 (2,)).

    Raises:
      ValueError: a wrong number of values, an unknown channel, a latency or control period that
        is not a whole number, or a value outside its range (the message names the field).

    Examples:
      >>> import scvjax
      >>> s = scvjax.sensors(noise_rms={"z": 0.01, "q": 2e-3}, latency=1, control_every=2)
      >>> s.noise_rms.tolist(), int(s.latency), int(s.control_every)
      ([0.01, 0.0, 0.0, 0.002], 1, 2)
    """
    f = jnp.result_type(float)
    four = lambda name, a: _vec(name, a, 4, f)
    out_noise, out_bias, out_drift = four("noise_rms", noise_rms), four("bias", bias), four("drift_rms", drift_rms)
    for name in ("latency", "control_every"):
        val = latency if name == "latency" else control_every
        if v.is_concrete(val):
            a = np.asarray(val)
            if a.ndim != 0 or not np.isfinite(a.astype(float)) or float(a) != round(float(a)):
                raise ValueError(f"sensors.{name}: must be a whole number ("
                                 f"{'control samples' if name == 'latency' else 'plant steps per control sample'}),"
                                 f" got {val!r}")
    if kf_r is None:
        nr = np.asarray(out_noise) if v.is_concrete(out_noise) else None
        kf_r = np.maximum(nr[list(MEASURED)] ** 2, KF_R_FLOOR) if nr is not None else jnp.full(3, 1e-4, f)
    s = Sensors(noise_rms=out_noise, bias=out_bias, drift_rms=out_drift,
                latency=jnp.asarray(latency, jnp.int32) if v.is_concrete(latency) else latency.astype(jnp.int32),
                control_every=(jnp.asarray(control_every, jnp.int32) if v.is_concrete(control_every)
                               else control_every.astype(jnp.int32)),
                key=jax.random.PRNGKey(0) if key is None else jnp.asarray(key, jnp.uint32),
                kf_q=_vec("kf_q", kf_q, 4, f), kf_r=_vec("kf_r", kf_r, 3, f), model=model)
    validate_sensors(s)
    return s


def by_channel(name: str, a, channels=CHANNELS):
    """A mapping {channel: value} (missing channels 0) as a tuple in ``channels`` order; anything
    else unchanged. Unknown channels are refused, naming them."""
    if not isinstance(a, dict):
        return a
    unknown = [k for k in a if k not in channels]
    if unknown:
        raise ValueError(f"{name}: unknown sensor channel {unknown[0]!r}; expected some of {channels}")
    return tuple(float(a.get(c, 0.0)) for c in channels)


def control_every_for(rate_hz: float, dt: float) -> int:
    """Plant steps per control sample for a control rate of ``rate_hz`` on the plant step ``dt`` (s);
    refuses a rate that does not divide the plant rate 1/dt."""
    v.check_number("control_rate", rate_hz)
    ratio = 1.0 / (float(rate_hz) * float(dt))
    r = int(round(ratio))
    if r < 1 or abs(ratio - r) > 1e-9 * ratio:
        raise ValueError(f"control_rate: {rate_hz} Hz does not divide the plant rate {1.0 / dt:g} Hz (dt = {dt} s); "
                         f"the controller runs every whole number of plant steps")
    return r


def latency_samples(latency_s: float, dt_c: float) -> int:
    """A transport delay of ``latency_s`` seconds as control samples of ``dt_c`` s; refuses a delay that
    is not a whole number of samples."""
    v.check_number("latency", latency_s, strict=False)
    ratio = float(latency_s) / float(dt_c)
    d = int(round(ratio))
    if abs(ratio - d) > 1e-9 * max(ratio, 1.0):
        raise ValueError(f"latency: {latency_s} s is not a whole number of control samples of {dt_c} s")
    return d


def _vec(name, a, n, dtype):
    a = by_channel(f"sensors.{name}", a, CHANNELS if n == 4 else tuple(CHANNELS[i] for i in MEASURED))
    if v.is_concrete(a) and np.ndim(a) not in (0, 1):
        raise ValueError(f"sensors.{name}: expected a number or {n} numbers, got shape {np.shape(a)}")
    if v.is_concrete(a) and np.ndim(a) == 1 and np.shape(a)[0] != n:
        raise ValueError(f"sensors.{name}: expected {n} numbers ({', '.join(CHANNELS) if n == 4 else 'z, theta, q'}),"
                         f" got {np.shape(a)[0]}")
    return jnp.broadcast_to(jnp.asarray(a, dtype), (n,))


def validate_sensors(s: Sensors, name: str = "sensors", *, batched: bool = False, sim=None) -> None:
    """Shapes and constraints (before compilation); with ``sim`` also the latency against
    ``sim.sensing.max_latency``. ``batched``: a leading sample axis is allowed."""
    if not isinstance(s, Sensors):
        raise ValueError(f"{name}: expected Sensors (see scvjax.model.sensing.sensors), got {type(s).__name__}")
    for f, shp in (("noise_rms", (4,)), ("bias", (4,)), ("drift_rms", (4,)), ("latency", ()),
                   ("control_every", ()), ("key", (2,)), ("kf_q", (4,)), ("kf_r", (3,))):
        v.check_shape(f"{name}.{f}", getattr(s, f), shp, batched=batched)
    dtype_of = lambda a: np.dtype(a.dtype) if hasattr(a, "dtype") else np.asarray(a).dtype
    for f in ("latency", "control_every"):
        dt = dtype_of(getattr(s, f))
        if dt.kind not in "iu":
            raise ValueError(f"{name}.{f}: must be a whole number of samples (an integer array), got dtype {dt}")
    if dtype_of(s.key) != np.uint32:
        raise ValueError(f"{name}.key: must be a jax.random.PRNGKey (uint32), got dtype {dtype_of(s.key)}")
    v.check_nonnegative(f"{name}.noise_rms", s.noise_rms)
    v.check_finite(f"{name}.bias", s.bias)
    v.check_nonnegative(f"{name}.drift_rms", s.drift_rms)
    v.check_nonnegative(f"{name}.latency", s.latency)
    v.check_positive(f"{name}.control_every", s.control_every)
    v.check_positive(f"{name}.kf_q", s.kf_q)
    v.check_positive(f"{name}.kf_r", s.kf_r)
    validate_plant_params(s.model, f"{name}.model", batched=batched)
    if sim is not None and v.is_concrete(s.latency):
        L = int(np.max(np.asarray(s.latency)))
        if L > sim.sensing.max_latency:
            raise ValueError(f"{name}.latency: {L} control samples exceeds SimConfig.sensing.max_latency = "
                             f"{sim.sensing.max_latency} (the length of the delay line, static); raise it")
    if sim is not None and v.is_concrete(s.control_every):
        r = int(np.max(np.asarray(s.control_every)))
        if r > sim.n_steps:
            raise ValueError(f"{name}.control_every: {r} plant steps is longer than the run ({sim.n_steps} steps)")


class SensorState(NamedTuple):
    noise: jnp.ndarray    # (8,) the draws of the next control sample (``draws``), computed one sample ahead
    buffer: jnp.ndarray   # (L+1, 4) the last measurements, newest first
    drift: jnp.ndarray    # (4,) random-walk value d_j, units of x
    x_hat: jnp.ndarray    # (4,) the estimator's state
    u_prev: jnp.ndarray   # (2,) the input at the last control sample (estimator input), rad


class EstimatorConstants(NamedTuple):
    """The filter's discrete model and gain (once per rollout; trailing batch axes)."""

    Phi: jnp.ndarray      # (4, 4) exp(A dt_c)
    Gam: jnp.ndarray      # (4, 2) ZOH input matrix
    Gam_c: jnp.ndarray    # (4, 4) ZOH matrix of the affine terms C_g + D_p F_p
    K: jnp.ndarray        # (4, 3) steady-state gain
    Cg: jnp.ndarray       # (4,)
    Dp: jnp.ndarray       # (4,)
    planing: object       # PlaningConstants of the filter's model


def _lead(a, nm):
    """(n, m, ...) -> (..., n, m)."""
    return jnp.moveaxis(jnp.moveaxis(a, 0, -1), 0, -1) if nm else a


def _trail(a):
    """(..., n, m) -> (n, m, ...)."""
    return jnp.moveaxis(jnp.moveaxis(a, -1, 0), -1, 0)


def shared_design(s: Sensors) -> Sensors:
    """``s`` whose filter design (kf_q, kf_r, model) is that of the first sample of the batch.

    The filter is part of the controller: one design per batch (validated on concrete inputs),
    computed once rather than once per sample (a batched matrix exponential and Riccati doubling:
    53 ms at batch 256, half a 1000-step forward)."""
    first = lambda a, nat: a if jnp.ndim(a) == nat else a[..., :1]
    return s._replace(kf_q=first(s.kf_q, 1), kf_r=first(s.kf_r, 1),
                      model=jax.tree_util.tree_map(lambda a: first(a, 0), s.model))


def design(s: Sensors, dt_c) -> EstimatorConstants:
    """The steady-state Kalman filter of the nominal model at the control period ``dt_c`` (s).

    Inputs carry trailing batch axes (or none); the design runs with them leading (``riccati``)."""
    m = plant_matrices(s.model)
    A = _lead(m.A, True)                       # (..., 4, 4)
    bshape = A.shape[:-2]
    B = _lead(jnp.broadcast_to(m.B, (4, 2) + bshape), True)
    dt = jnp.broadcast_to(dt_c, jnp.broadcast_shapes(jnp.shape(dt_c), bshape))
    bshape = jnp.broadcast_shapes(bshape, jnp.shape(dt))
    A = jnp.broadcast_to(A, bshape + (4, 4))
    BI = jnp.broadcast_to(jnp.concatenate([B, jnp.broadcast_to(jnp.eye(4, dtype=A.dtype), B.shape[:-2] + (4, 4))],
                                          axis=-1), bshape + (4, 6))
    dt = jnp.broadcast_to(dt, bshape)[..., None, None]
    Phi, GI = zoh(A, BI, dt)
    Gam, Gam_c = GI[..., :2], GI[..., 2:]
    C = jnp.zeros((3, 4), A.dtype).at[jnp.arange(3), jnp.asarray(MEASURED)].set(1.0)
    q = jnp.moveaxis(jnp.broadcast_to(s.kf_q, (4,) + jnp.shape(s.kf_q)[1:]), 0, -1)   # (..., 4)
    r = jnp.moveaxis(jnp.broadcast_to(s.kf_r, (3,) + jnp.shape(s.kf_r)[1:]), 0, -1)   # (..., 3)
    Qd = jnp.broadcast_to(q[..., :, None] * jnp.eye(4, dtype=A.dtype), bshape + (4, 4)) * dt
    R = jnp.broadcast_to(r[..., :, None] * jnp.eye(3, dtype=A.dtype), bshape + (3, 3))
    CT = jnp.broadcast_to(C.T, bshape + (4, 3))
    P = solve_dare(jnp.swapaxes(Phi, -1, -2), CT, Qd, R)                # a priori covariance (duality)
    S = C @ P @ CT + R
    K = jnp.swapaxes(jnp.linalg.solve(S, C @ P), -1, -2)               # P C^T S^-1, (..., 4, 3)
    return EstimatorConstants(Phi=_trail(Phi), Gam=_trail(Gam), Gam_c=_trail(Gam_c), K=_trail(K), Cg=m.Cg, Dp=m.Dp,
                              planing=planing_constants(s.model))


def init(s: Sensors, cfg: SensingConfig, x0, batch_shape: tuple = ()) -> SensorState:
    """The draws of control sample 0, and zeros of the right shapes: the first control sample fills
    the delay line and the estimate."""
    dtype = jnp.asarray(x0).dtype
    return SensorState(noise=draws(s.key, 0, batch_shape, dtype), buffer=jnp.zeros((cfg.max_latency + 1, 4) + batch_shape, dtype),
                       drift=jnp.zeros((4,) + batch_shape, dtype), x_hat=jnp.zeros((4,) + batch_shape, dtype),
                       u_prev=jnp.zeros((2,) + batch_shape, dtype))


def _fmix32(h):
    """MurmurHash3's 32-bit finaliser (an invertible avalanche mix of a uint32)."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def draws(key, j, batch_shape: tuple, dtype):
    """(8, ...) standard normals of control sample ``j``: white noise (0:4) and drift increments (4:8).

    ``key`` (2, ...) uint32 per sample (or shared, size-1 batch axes). A counter-based generator:
    the uniform of channel c at sample j is a hash of (key, 8 j + c) (MurmurHash3's finaliser, three
    times), and the normal quantile sqrt(2) erfinv(2u - 1) turns it into a normal (as
    ``jax.random.normal`` does). Every operation is element-wise,
    so XLA fuses the draw into the loop's step. ``jax.random`` is not used here because its
    Threefry runs as rolled loops on CPU, about 30 extra kernels per step inside the scan (the
    sensed loop took 6.6x the forward with it, docs/sensing.md). Not cryptographic; its
    statistics (mean, RMS, correlation across lags and channels) are tested.
    """
    nb = len(batch_shape)
    u32 = jnp.uint32
    seed = _fmix32(key[0] ^ _fmix32(key[1] ^ u32(0x9E3779B9)))              # (...) per sample
    ctr = jnp.asarray(j).astype(u32) * u32(8) + jnp.arange(8, dtype=u32).reshape((8,) + (1,) * nb)
    h = _fmix32(_fmix32(ctr ^ seed) + seed)
    # float32 whatever the loop's dtype (a noise sample needs no more; float64 erf_inv costs 9x more),
    # so a realisation is the same in float32 and float64 runs up to the final cast
    uni = ((h >> 8).astype(jnp.float32) + 0.5) * (2.0 ** -24)                   # in (0, 1)
    out = (math.sqrt(2.0) * jax.lax.erf_inv(2.0 * uni - 1.0)).astype(dtype)     # the normal quantile
    return jnp.broadcast_to(out, (8,) + jnp.broadcast_shapes(out.shape[1:], batch_shape)) if nb else out


def select_delayed(buffer, latency):
    """buffer[latency] with a traced latency (an exact select, no arithmetic)."""
    out = buffer[0]
    for i in range(1, buffer.shape[0]):
        out = jnp.where(latency == i, buffer[i], out)
    return out


def measure(state: SensorState, x, j, first, w_hint, s: Sensors, consts: EstimatorConstants, cfg: SensingConfig,
            dt_c, batch_shape: tuple = ()):
    """One control sample: (new state, what the controller sees (4,)).

    ``j`` the control sample's index, ``first`` True at j = 0, ``w_hint`` the estimator's starting
    w (the reference's w_d(0)); ``dt_c`` the control period, s.

    The draws of sample j were made at sample j - 1 (``init`` for j = 0) and are read from the
    state: a value in the loop's carry is computed once per step, where XLA would otherwise fuse
    the generator into each consumer of the measurement and compute it there again (measured: the
    loop ran 15-50x slower). The draws of sample j + 1 are made here for the next one."""
    n = state.noise
    drift = state.drift + s.drift_rms * jnp.sqrt(dt_c) * n[4:]     # d_(-1) = 0: d_0 = drift_rms sqrt(dt_c) m_0
    y = x + s.noise_rms * n[:4] + s.bias + drift
    nxt = draws(s.key, j + 1, batch_shape, x.dtype)
    if cfg.max_latency > 0:
        prev = jnp.where(first, jnp.broadcast_to(y, state.buffer.shape[1:])[None], state.buffer)
        buffer = jnp.concatenate([y[None], prev[:-1]], axis=0)
        seen = select_delayed(buffer, s.latency)
    else:
        buffer = y[None]
        seen = y
    if cfg.estimator == "none":
        return SensorState(noise=nxt, buffer=buffer, drift=drift, x_hat=state.x_hat, u_prev=state.u_prev), seen
    w_hat = state.x_hat[2]
    F = planing_force_from(w_hat, consts.planing)
    pred = la.mv(consts.Phi, state.x_hat) + la.mv(consts.Gam, state.u_prev) + la.mv(consts.Gam_c,
                                                                                     consts.Cg + consts.Dp * F)
    start = jnp.stack([seen[0], seen[1], jnp.broadcast_to(w_hint, seen[0].shape), seen[3]])
    pred = jnp.where(first, start, pred)
    innov = jnp.stack([seen[i] - pred[i] for i in MEASURED])
    x_hat = pred + la.mv(consts.K, innov)
    out = jnp.stack([seen[0], seen[1], x_hat[2], seen[3]]) if cfg.feed == "w" else x_hat
    return SensorState(noise=nxt, buffer=buffer, drift=drift, x_hat=x_hat, u_prev=state.u_prev), out


# ---- the documented suite (docs/sensing.md): plain numbers for scenarios ------------------------

@dataclasses.dataclass(frozen=True)
class SensorSpec:
    """A sensor suite as plain numbers (JSON), from which each sample's ``Sensors`` is drawn.

    noise_rms, drift_rms as in ``Sensors``; bias_sd: standard deviation of the per-sample bias
    (normal, drawn once per sample); latency in control samples; control_every in plant steps;
    estimator / feed as in ``SensingConfig``; kf_q / kf_r the filter's design (None: defaults)."""

    noise_rms: tuple = (0.0, 0.0, 0.0, 0.0)   # [m, rad, m/s, rad/s] per control sample
    bias_sd: tuple = (0.0, 0.0, 0.0, 0.0)     # [m, rad, m/s, rad/s]
    drift_rms: tuple = (0.0, 0.0, 0.0, 0.0)   # per sqrt(s)
    latency: int = 0                          # control samples
    control_every: int = 1                    # plant steps per control sample
    estimator: str = "none"                   # 'none' (w measured) or 'kalman' (SensingConfig.estimator)
    feed: str = "w"                           # with 'kalman': 'w' or 'all' (SensingConfig.feed)
    kf_q: tuple = DEFAULT_KF_Q                # the filter's process-noise intensity, (units of dx/dt)^2 s
    kf_r: tuple | None = None                 # None: the white-noise variance of z, theta, q

    def __post_init__(self):
        for f in ("noise_rms", "bias_sd", "drift_rms", "kf_q", "kf_r"):
            chans = tuple(CHANNELS[i] for i in MEASURED) if f == "kf_r" else CHANNELS
            object.__setattr__(self, f, by_channel(f"SensorSpec.{f}", getattr(self, f), chans))
            if isinstance(getattr(self, f), list):
                object.__setattr__(self, f, tuple(getattr(self, f)))
        for f, n in (("noise_rms", 4), ("bias_sd", 4), ("drift_rms", 4)):
            v.check_numbers(f"SensorSpec.{f}", getattr(self, f), n=n, strict=False,
                             what="numbers [z, theta, w, q]")
        v.check_numbers("SensorSpec.kf_q", self.kf_q, n=4, what="numbers [z, theta, w, q]")
        if self.kf_r is not None:
            v.check_numbers("SensorSpec.kf_r", self.kf_r, n=3, what="numbers [z, theta, q]")
        v.check_int("SensorSpec.latency", self.latency, 0)
        v.check_int("SensorSpec.control_every", self.control_every, 1)
        v.check_option("SensorSpec.estimator", self.estimator, ESTIMATORS)
        v.check_option("SensorSpec.feed", self.feed, FEEDS)

    @property
    def active(self) -> bool:
        """False for the ideal suite (exact state at the plant rate): no sensing in the loop."""
        return (any(self.noise_rms) or any(self.bias_sd) or any(self.drift_rms) or self.latency > 0
                or self.control_every > 1 or self.estimator != "none")

    def config(self) -> SensingConfig:
        """The static ``SensingConfig`` of this suite (its estimator and feed; a delay line of
        ``max_latency = latency``), for ``SimConfig.sensing``."""
        return SensingConfig(estimator=self.estimator, feed=self.feed, max_latency=self.latency)

    def scaled(self, factor: float) -> "SensorSpec":
        """The suite with its noise, bias and drift multiplied by ``factor`` (the noise frontier).

        Arguments:
          factor: the multiplier (a finite number >= 0).

        Returns:
          ``SensorSpec`` (latency, control rate, estimator and filter design unchanged: a default
          ``kf_r`` is pinned to this suite's white-noise variances).

        Raises:
          ValueError: ``factor`` not a finite number >= 0.
        """
        v.check_number("factor", factor, strict=False)
        mul = lambda t: tuple(float(factor) * x for x in t)
        # the filter stays designed on this suite's noise: a kf_r left to default (None: the white-noise
        # variances) is pinned to this suite's, or the scaled noise would redesign the estimator too
        kf_r = self.kf_r if self.kf_r is not None else tuple(
            float(max(self.noise_rms[i] ** 2, KF_R_FLOOR)) for i in MEASURED)
        return dataclasses.replace(self, noise_rms=mul(self.noise_rms), bias_sd=mul(self.bias_sd),
                                   drift_rms=mul(self.drift_rms), kf_r=kf_r)

    def draw(self, key, n: int, model: PlantParams = PlantParams()) -> Sensors:
        """``n`` samples' Sensors (leaves with a leading (n,)): a noise key and a bias each.

        Arguments:
          key: a ``jax.random.PRNGKey``; split into one noise key per sample, and the biases drawn
            normal with standard deviation ``bias_sd``.
          n: the number of samples.
          model: the filter's nominal model (default ``PlantParams()``).

        Returns:
          ``Sensors`` whose leaves carry a leading (n,) (``model``'s too).
        """
        kb, kn = jax.random.split(key)
        f = jnp.result_type(float)
        bias = jnp.asarray(self.bias_sd, f) * jax.random.normal(kb, (n, 4), f)
        noise = np.asarray(self.noise_rms, float)
        kf_r = self.kf_r if self.kf_r is not None else np.maximum(noise[list(MEASURED)] ** 2, KF_R_FLOOR)
        rep = lambda a, dt=f: jnp.broadcast_to(jnp.asarray(a, dt), (n,) + jnp.shape(jnp.asarray(a)))
        return Sensors(noise_rms=rep(self.noise_rms), bias=bias, drift_rms=rep(self.drift_rms),
                       latency=rep(self.latency, jnp.int32), control_every=rep(self.control_every, jnp.int32),
                       key=jax.random.split(kn, n), kf_q=rep(self.kf_q), kf_r=rep(kf_r),
                       model=jax.tree_util.tree_map(lambda a: rep(a), model))


IDEAL = SensorSpec()

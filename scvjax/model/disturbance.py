"""External disturbances f(t, x) of eq. (14), as explicit inputs to a rollout.

    f(t, x) = planing_fraction * D_p F_p(w)                     (reading of "||f|| = 10% F_p")
            + sine_amplitude * sin(2 pi sine_freq t + sine_phase)
            + noise_amplitude * sum_j a_j sin(2 pi f_j t + phi_j)   (band-limited noise)

All three are summed; zero fields switch a term off. The noise is a sum of
``n_components`` sinusoids with frequencies drawn uniformly in (0, f_max] Hz and random
phases from a PRNG key: band-limited by construction, deterministic for a given key, smooth
in t (so RK4 stages see a continuous signal) and normalised to unit RMS per state channel.

Units per state channel: [m/s, rad/s, m/s^2, rad/s^2] (f adds to dx/dt).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from scvjax import _linalg as la
from scvjax import validation as v


class Disturbance(NamedTuple):
    """The external disturbance f(t, x) of eq. (14) of one rollout (module docstring: its three terms).

    Build it with ``no_disturbance``, ``planing_disturbance``, ``sinusoidal_disturbance`` and
    ``band_limited_noise`` (which set every array field; ``rollout`` refuses a Disturbance with a
    field left None). Every leaf is traced (changing it does not recompile; K, the number of noise
    components, is a shape and does); in ``rollout_batch`` each may carry a leading sample axis.
    Units of f per state channel: [m/s, rad/s, m/s^2, rad/s^2] (it adds to dx/dt).
    """

    planing_fraction: float = 0.0      # extra fraction of F_p acting through D_p, -
    sine_amplitude: jnp.ndarray = None  # (4,) amplitude per channel, units of dx/dt
    sine_freq: float = 0.0             # Hz
    sine_phase: float = 0.0            # rad
    noise_amplitude: jnp.ndarray = None  # (4,) RMS per channel, units of dx/dt
    noise_freqs: jnp.ndarray = None    # (K,) Hz
    noise_phases: jnp.ndarray = None   # (K, 4) rad


def no_disturbance(n_components: int = 1) -> Disturbance:
    """No disturbance: every amplitude and the planing fraction zero (the default of ``rollout``).

    Arguments:
      n_components: K, the length of the (unused) noise arrays: a base for a noise of K components.

    Returns:
      ``Disturbance`` with sine_amplitude, noise_amplitude zeros (4,), noise_freqs ones (K,) and
      noise_phases zeros (K, 4).
    """
    return Disturbance(
        planing_fraction=0.0,
        sine_amplitude=jnp.zeros(4),
        sine_freq=0.0,
        sine_phase=0.0,
        noise_amplitude=jnp.zeros(4),
        noise_freqs=jnp.ones(n_components),
        noise_phases=jnp.zeros((n_components, 4)),
    )


def planing_disturbance(fraction: float = 0.1) -> Disturbance:
    """The paper's "||f|| = 10% F_p": an extra ``fraction`` of F_p acting through D_p.

    f(t, x) = fraction D_p F_p(w) of the true plant (it changes with the state; zero below the
    immersion threshold).

    Arguments:
      fraction: the extra fraction of the planing force, - (0.1: the paper's 10 %).

    Returns:
      ``Disturbance`` (``no_disturbance()`` with ``planing_fraction`` set).

    Raises:
      ValueError: a non-finite ``fraction``.
    """
    v.check_finite("fraction", fraction)
    return no_disturbance()._replace(planing_fraction=fraction)


def sinusoidal_disturbance(amplitude, freq: float, phase: float = 0.0, base: Disturbance | None = None) -> Disturbance:
    """Add amplitude (4,) * sin(2 pi freq t + phase) to ``base`` (default: none).

    Arguments:
      amplitude: (4,) amplitude per state channel, [m/s, rad/s, m/s^2, rad/s^2].
      freq: frequency, Hz (>= 0).
      phase: phase, rad.
      base: the disturbance to add it to (its planing fraction and noise are kept; a sinusoid it
        has is replaced); default ``no_disturbance()``.

    Returns:
      ``Disturbance``.

    Raises:
      ValueError: ``amplitude`` not of shape (4,) or not finite, or ``freq`` < 0.
    """
    amplitude = jnp.asarray(amplitude, dtype=float)
    v.check_shape("amplitude", amplitude, (4,))
    v.check_finite("amplitude", amplitude)
    v.check_nonnegative("freq", freq)
    base = no_disturbance() if base is None else base
    return base._replace(sine_amplitude=amplitude, sine_freq=freq, sine_phase=phase)


def band_limited_noise(key, amplitude, f_max: float = 5.0, n_components: int = 16,
                       base: Disturbance | None = None) -> Disturbance:
    """Band-limited noise up to ``f_max`` Hz with RMS ``amplitude`` (4,) per channel.

    A sum of ``n_components`` sinusoids per channel, frequencies uniform in (0, f_max] and phases
    uniform in [0, 2 pi) drawn from ``key`` (deterministic for a key), normalised to RMS
    ``amplitude``: smooth in t, so the RK4 stages see a continuous signal.

    Arguments:
      key: a ``jax.random.PRNGKey``.
      amplitude: (4,) RMS per state channel, [m/s, rad/s, m/s^2, rad/s^2] (>= 0).
      f_max: bandwidth, Hz (> 0).
      n_components: K, the number of sinusoids (an int >= 1).
      base: the disturbance to add it to (its planing fraction and sinusoid are kept; noise it has
        is replaced); default ``no_disturbance(n_components)``.

    Returns:
      ``Disturbance`` with noise_freqs (K,) and noise_phases (K, 4).

    Raises:
      ValueError: ``amplitude`` not (4,) or negative, ``f_max`` not > 0, or ``n_components`` not an
        int >= 1.
    """
    amplitude = jnp.asarray(amplitude, dtype=float)
    v.check_shape("amplitude", amplitude, (4,))
    v.check_nonnegative("amplitude", amplitude)
    v.check_positive("f_max", f_max)
    if not isinstance(n_components, int) or n_components < 1:
        raise ValueError(f"n_components: must be an int >= 1, got {n_components!r}")
    k1, k2 = jax.random.split(key)
    freqs = f_max * (1.0 - jax.random.uniform(k1, (n_components,)))  # in (0, f_max]
    phases = 2.0 * jnp.pi * jax.random.uniform(k2, (n_components, 4))
    base = no_disturbance(n_components) if base is None else base
    if base.noise_freqs.shape != (n_components,):
        base = base._replace(noise_phases=jnp.zeros((n_components, 4)), noise_freqs=jnp.ones(n_components))
    return base._replace(noise_amplitude=amplitude, noise_freqs=freqs, noise_phases=phases)


class TimeSignal(NamedTuple):
    """The state-independent part of f(t, x), precomputed once per rollout (``time_constants``)."""

    sine_amplitude: jnp.ndarray  # (4, ...) units of dx/dt
    sine_omega: jnp.ndarray      # (...) rad/s, 2 pi sine_freq
    sine_phase: jnp.ndarray      # (...) rad
    noise_gain: jnp.ndarray      # (4, ...) noise_amplitude sqrt(2/K)
    noise_omega: jnp.ndarray     # (K, ...) rad/s
    cos_phase: jnp.ndarray       # (K, 4, ...) cos of the noise phases
    sin_phase: jnp.ndarray       # (K, 4, ...) sin of the noise phases
    active: jnp.ndarray          # () bool: any non-zero amplitude (else the signal is 0)


def time_constants(dist: Disturbance) -> TimeSignal:
    """Constants of the time signal; leaves may carry trailing batch axes."""
    K = dist.noise_freqs.shape[0]
    two_pi = 2.0 * jnp.pi
    return TimeSignal(
        sine_amplitude=jnp.asarray(dist.sine_amplitude),
        sine_omega=two_pi * jnp.asarray(dist.sine_freq),
        sine_phase=jnp.asarray(dist.sine_phase),
        noise_gain=dist.noise_amplitude * jnp.sqrt(2.0 / K),
        noise_omega=two_pi * dist.noise_freqs,
        cos_phase=jnp.cos(dist.noise_phases),
        sin_phase=jnp.sin(dist.noise_phases),
        active=jnp.any(dist.sine_amplitude != 0) | jnp.any(dist.noise_amplitude != 0),
    )


def _signal(t, c: TimeSignal):
    f = c.sine_amplitude * jnp.sin(c.sine_omega * t + c.sine_phase)
    # sin(w_j t + phi_jc) = sin(w_j t) cos(phi_jc) + cos(w_j t) sin(phi_jc): 2K transcendentals
    # per time instead of 4K (sin is a scalar library call on CPU, the dominant cost otherwise).
    st = jnp.sin(c.noise_omega * t)[:, None]
    ct = jnp.cos(c.noise_omega * t)[:, None]
    waves = la.lsum(st * c.cos_phase + ct * c.sin_phase)  # (4, ...)
    return f + c.noise_gain * waves


def time_signal(t, c: TimeSignal):
    """sine + band-limited noise at time t (4, ...); skipped (zeros) when no amplitude is set.

    The skip is a ``lax.cond`` on one flag for the whole batch (under ``jax.vmap`` of a single
    rollout it becomes a select and both sides are computed, with the same result).
    """
    shape = jax.eval_shape(_signal, t, c)
    return jax.lax.cond(c.active, _signal, lambda t_, c_: jnp.zeros(shape.shape, shape.dtype), t, c)


def disturbance_at(t, F_p, dist: Disturbance, Dp):
    """f(t, x) (4,) given the planing force F_p (N) at x and the coupling D_p (4,)."""
    return dist.planing_fraction * Dp * F_p + time_signal(t, time_constants(dist))


def validate_disturbance(d: Disturbance, name: str = "disturbance", *, batched: bool = False) -> None:
    """``batched``: every field may also carry one leading sample axis (``rollout_batch``)."""
    if not isinstance(d, Disturbance):
        raise ValueError(f"{name}: expected a Disturbance (see scvjax.no_disturbance), got {type(d).__name__}")
    for f in ("sine_amplitude", "noise_amplitude", "noise_freqs", "noise_phases"):
        if getattr(d, f) is None:
            raise ValueError(f"{name}.{f}: must be set; build disturbances with the constructors in scvjax.model.disturbance")
    for f in ("planing_fraction", "sine_freq", "sine_phase"):
        v.check_shape(f"{name}.{f}", getattr(d, f), (), batched=batched)
    v.check_shape(f"{name}.sine_amplitude", d.sine_amplitude, (4,), batched=batched)
    v.check_shape(f"{name}.noise_amplitude", d.noise_amplitude, (4,), batched=batched)
    K = np.shape(d.noise_freqs)
    if not (len(K) == 1 or (batched and len(K) == 2)):
        raise ValueError(f"{name}.noise_freqs: expected shape (K,){' or (B, K)' if batched else ''}, got {K}")
    v.check_shape(f"{name}.noise_phases", d.noise_phases, (K[-1], 4), batched=batched)
    for f in Disturbance._fields:
        v.check_finite(f"{name}.{f}", getattr(d, f))
    v.check_nonnegative(f"{name}.noise_amplitude", d.noise_amplitude)

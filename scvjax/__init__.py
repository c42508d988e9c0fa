"""scvjax: differentiable closed-loop simulator of a supercavitating vehicle under an RBF
adaptive sliding-mode controller (JAX).

Architecture (one concept per module; the public entry points are ``rollout`` and ``rollout_batch``):
  plant        eqs. 1-13: PlantParams, plant_matrices, planing_force, dynamics
  trim         constant flight-path trim, the inverse of eq. 13's input rows, the gravity/planing feedforward
  reference    eq. 15 / Section IV, and consistent manoeuvres flown at zero angle of attack (dive, depth_sine)
  disturbance  f(t, x) of eq. 14: planing fraction, sinusoid, band-limited noise
  actuator     servos: amplitude saturation, rate limit, first-order lag (exact per interval), softclip
  rbf          eqs. 28-30, 37: the Gaussian RBF network and its updates
  controller   eqs. 17-37: the adaptive sliding-mode controller (pure init/step), family 'smc'
  lqr          LQR with integral action on depth, family 'lqr' (riccati: ZOH + DARE by doubling, in JAX)
  pid          cascade PID depth -> pitch -> fins with anti-windup, family 'pid'
  control_law  the interface every controller family implements, and the table of families
  integrators  RK4 / Euler over a zero-order-hold interval
  metrics      IAE/ISE/ITAE, reach time, effort, chattering, peak rate, validity, planing time
  simconfig    SimConfig: the static settings of a rollout
  loop         the closed loop in one lax.scan (any family; divergence freeze): Rollout, Trajectory
  layout       the batch layout of rollout_batch (leading axes in, batch as the minor axis inside)
  closed_loop  the validated entry points ``rollout`` (one sample) and ``rollout_batch`` (many)
  scenario     the study setting (manoeuvre, start, actuators, uncertainty, horizon): 'paper', 'admissible'
  uncertainty  seeded samplers of uncertainty sets (Samples)
  sweep        chunked, sharded, resumable robustness sweeps
  presets      named (config, params) pairs: 'paper', 'paper_no_rbf', 'recommended', 'recommended_no_rbf',
               'lqr', 'pid'
  gains_io     checked JSON gains files (any family)
  outputs      checked output folders, JSON, figure writes, array digests (for the CLIs)
  _linalg, _validation, _io   private helpers
"""
from scvjax.controller import ControllerConfig, ControllerParams, ControllerState, ControlOutput
from scvjax.disturbance import (Disturbance, band_limited_noise, no_disturbance, planing_disturbance,
                                sinusoidal_disturbance)
from scvjax.metrics import MetricConfig, Metrics
from scvjax.plant import (CavityGeometry, PlantMatrices, PlantParams, cavity_geometry, dynamics, plant_matrices,
                          planing_force)
from scvjax.presets import PRESETS, Preset, get_preset, without_rbf
from scvjax.reference import Reference, paper_reference, reference_at, sine_reference, smooth_step_reference
from scvjax.closed_loop import PAPER_X0, Rollout, SimConfig, Trajectory, cast_floats, rollout, rollout_batch
from scvjax.control_law import FAMILIES
from scvjax.lqr import LQRConfig, LQRParams
from scvjax.pid import PIDConfig, PIDParams

__all__ = [
    "PlantParams", "PlantMatrices", "CavityGeometry", "plant_matrices", "planing_force", "cavity_geometry",
    "dynamics", "Reference", "paper_reference", "sine_reference", "smooth_step_reference", "reference_at",
    "Disturbance", "no_disturbance", "planing_disturbance", "sinusoidal_disturbance", "band_limited_noise",
    "ControllerConfig", "ControllerParams", "ControllerState", "ControlOutput", "Metrics",
    "Preset", "PRESETS", "get_preset", "without_rbf", "SimConfig", "MetricConfig", "Rollout", "rollout", "rollout_batch", "PAPER_X0", "cast_floats",
    "Trajectory", "FAMILIES", "LQRConfig", "LQRParams", "PIDConfig", "PIDParams",
]
__version__ = "0.1.0"

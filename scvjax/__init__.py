"""scvjax: differentiable closed-loop simulator of a supercavitating vehicle under an RBF
adaptive sliding-mode controller (JAX).

Architecture: four subpackages, each importing only those above it in this list, and shared
numerics at the top. Everything public is re-exported here (``__all__``); the entry points are
``rollout`` (one sample) and ``rollout_batch`` (many).

  model/     the vehicle and what acts on it
    plant        eqs. 1-13: PlantParams, plant_matrices, planing_force, dynamics
    trim         constant flight-path trim, the inverse of eq. 13's input rows, the gravity/planing feedforward
    reference    eq. 15 / Section IV, and consistent manoeuvres flown at zero angle of attack (dive, depth_sine)
    disturbance  f(t, x) of eq. 14: planing fraction, sinusoid, band-limited noise
    actuator     servos: amplitude saturation, rate limit, first-order lag (exact per interval), softclip
    sensing      what the controller measures: noise, bias, drift, latency, control rate, Kalman estimate of w
    fault        changes of the plant at t_fault: fin-effectiveness loss, steps in V and sigma
  control/   controller families behind one interface
    control_law  the interface every family implements (ControlLaw) and the table of families
    smc, rbf     eqs. 17-37: the adaptive sliding-mode controller (family 'smc') and its RBF network (28-30, 37)
    lqr          LQR with integral action on depth, family 'lqr'
    pid          cascade PID depth -> pitch -> fins with anti-windup, family 'pid'
    presets      named (config, params) pairs ('paper', 'recommended', ..., 'lqr', 'pid') and the robust laws
    gains_io     checked JSON gains files (any family)
  sim/       the closed loop
    simconfig    SimConfig: the static settings of a rollout
    integrators  RK4 / Euler over a zero-order-hold interval
    loop         the closed loop in one lax.scan (any family; divergence freeze): Rollout, Trajectory
    layout       the batch layout of rollout_batch (batch as the minor axis inside)
    closed_loop  the validated entry points ``rollout`` and ``rollout_batch``
    metrics      IAE/ISE/ITAE, reach time, effort, chattering, servo rate, validity, planing time
  study/     settings and batches of studies
    scenario     the study setting (manoeuvre, start, servos, sensors, uncertainty, faults, horizon)
    uncertainty  seeded samplers of uncertainty sets (Samples)
    sweep        chunked, sharded, resumable robustness sweeps
    sharding, distributed, launch   the sample axis over devices and over processes (jax.distributed)
  riccati      ZOH discretisation and the DARE by doubling, in JAX (LQR and the Kalman filter)
  outputs      checked output folders, JSON, figure writes (for the CLIs); compile_cache: JAX's cache
  validation   every input check (ValueError naming the parameter) and from_dict; _linalg, _io: private helpers
"""
from scvjax.model.plant import (CavityGeometry, PlantMatrices, PlantParams, cavity_geometry, dynamics, plant_matrices,
                                planing_force)
from scvjax.model.reference import Reference, dive, paper_reference, reference_at, sine_reference, smooth_step_reference
from scvjax.model.disturbance import (Disturbance, band_limited_noise, no_disturbance, planing_disturbance,
                                      sinusoidal_disturbance)
from scvjax.model.actuator import Actuator, actuator
from scvjax.model.sensing import SensingConfig, Sensors, SensorSpec, sensors
from scvjax.model.fault import Fault, FaultSpec, fault
from scvjax.control.smc import (ControllerConfig, ControllerParams, ControllerState, ControlOutput, SMCConfig,
                                SMCParams)
from scvjax.control.lqr import LQRConfig, LQRParams
from scvjax.control.pid import PIDConfig, PIDParams
from scvjax.control.control_law import FAMILIES
from scvjax.control.presets import ADAPTIVE_LAWS, PRESETS, Preset, get_preset, with_adaptive_law, without_rbf
from scvjax.control.gains_io import load_gains, save_gains
from scvjax.sim.metrics import MetricConfig, Metrics
from scvjax.sim.closed_loop import PAPER_X0, Rollout, SimConfig, Trajectory, cast_floats, rollout, rollout_batch
from scvjax.study.uncertainty import Samples, UncertaintySpec, sample_scenarios
from scvjax.study.feasibility import Authority, Feasibility
from scvjax.study.scenario import SCENARIOS, Scenario, get_scenario
from scvjax.study.sweep import SweepResult, stable_range, sweep

__all__ = [
    # model
    "PlantParams", "PlantMatrices", "CavityGeometry", "plant_matrices", "planing_force", "cavity_geometry",
    "dynamics", "Reference", "paper_reference", "sine_reference", "smooth_step_reference", "dive", "reference_at",
    "Disturbance", "no_disturbance", "planing_disturbance", "sinusoidal_disturbance", "band_limited_noise",
    "Actuator", "actuator", "SensingConfig", "Sensors", "SensorSpec", "sensors", "Fault", "FaultSpec", "fault",
    # control
    "SMCConfig", "SMCParams", "ControllerConfig", "ControllerParams", "ControllerState", "ControlOutput",
    "LQRConfig", "LQRParams", "PIDConfig", "PIDParams", "FAMILIES",
    "Preset", "PRESETS", "get_preset", "without_rbf", "with_adaptive_law", "ADAPTIVE_LAWS", "load_gains", "save_gains",
    # sim
    "SimConfig", "MetricConfig", "Metrics", "Rollout", "Trajectory", "rollout", "rollout_batch", "PAPER_X0",
    "cast_floats",
    # study
    "Scenario", "SCENARIOS", "get_scenario", "Feasibility", "Authority", "Samples", "UncertaintySpec",
    "sample_scenarios", "sweep", "SweepResult", "stable_range",
]
__version__ = "0.1.0"

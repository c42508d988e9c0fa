"""Scenarios: the whole setting of a study in one object (manoeuvre, start, actuators, uncertainty, time).

A ``Scenario`` is a frozen, validated dataclass of plain numbers that flows unchanged through
``rollout`` (``scenario.reference()``, ``.sim()``, ``.actuator(u0)``), the tuner
(``python -m tuning --scenario``), its report, the sweeps (``python -m experiments.robustness
--scenario``), the frontier and the main job. It is saved and loaded as JSON
(``to_dict``/``from_dict``/``load``) with errors naming the field.

Named scenarios (``SCENARIOS``):

  paper       Section IV, unchanged (the reproduction): z_d = 2 sin t + 20 flown with
              theta_d = 0 (on angle of attack), x0 = [0, 0, 2, 0], no actuator model,
              c_x0 +-10 %, planing disturbance 0-10 %, 10 s, settling window from 2 s.
  admissible  a 20 m quintic dive over 3 s flown by pitching at zero angle of attack
              (``scvjax.model.reference.dive``), starting in level trim at the true plant's trim
              inputs, through the ``admissible`` servos (|delta| <= 0.35 rad, 10 rad/s,
              20 ms lag; ``scvjax.model.actuator``), same uncertainty set, 6 s, RMS window from
              the end of the dive.

The values that change per run (reference numbers, limits, initial positions) reach the
compiled rollout as traced leaves: changing them does not recompile.

``feasibility()`` and ``authority()`` check whether the manoeuvre can be flown at all
(``scvjax.study.feasibility``); ``samples()`` draws a batch (``scvjax.study.sampling``).
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from scvjax import validation as v
from scvjax.model import actuator as act
from scvjax.sim.closed_loop import SimConfig
from scvjax.sim.metrics import MetricConfig
from scvjax.model.plant import PlantParams
from scvjax.model.reference import PAPER_X0, Reference, depth_sine, dive, paper_reference, reference_at
from scvjax.model.trim import trim
from scvjax.model.fault import NO_FAULTS, FaultSpec
from scvjax.model.sensing import IDEAL, SensorSpec
from scvjax.study.feasibility import Authority, Feasibility, authority_of, feasibility_of
from scvjax.study.sampling import draw
from scvjax.study.uncertainty import Samples, UncertaintySpec, check_draw, grid_scenarios

MANOEUVRES = ("paper", "dive", "depth_sine")
INPUTS = ("fin", "cavitator")


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One study setting (every field a plain number, string or tuple; JSON round-trips).

    The named ones are ``SCENARIOS`` (``get_scenario``); ``Scenario(name=..., ...)`` or a JSON file
    of fields (``from_dict``, ``get_scenario(path)``) makes another. Every field is checked on
    construction (``ValueError`` naming the field; ``uncertainty``, ``sensing`` and ``faults`` may be
    given as dicts of their fields). The methods give what a rollout needs: ``reference()``,
    ``sim()``, ``samples(key, n)`` (true plants, disturbances, starts, servos, sensors, faults) and
    ``actuator(u0)``.
    """

    name: str = "custom"             # a label (outputs, reports, run fingerprints); non-empty
    manoeuvre: str = "dive"          # 'paper' (z_d = 2 sin t + 20, theta_d = 0), 'dive', 'depth_sine'
    height: float = 20.0             # dive: depth change, m
    duration: float = 3.0            # dive: duration T, s
    t_start: float = 0.0             # dive: start, s
    offset: float = 20.0             # depth_sine: mean depth, m
    amplitude: float = 2.0           # depth_sine: amplitude, m
    omega: float = 1.0               # depth_sine: angular frequency, rad/s
    x0: object = "trim"              # 'trim' (level trim of the true plant at z_d(0)) or 4 numbers
    actuators: bool = True           # False: the command acts directly (the paper)
    u_max: tuple = (act.ADMISSIBLE_U_MAX, act.ADMISSIBLE_U_MAX)           # rad (inf: none)
    rate_max: tuple = (act.ADMISSIBLE_RATE_MAX, act.ADMISSIBLE_RATE_MAX)  # rad/s (inf: none)
    tau: tuple = (act.ADMISSIBLE_TAU, act.ADMISSIBLE_TAU)                 # s, servo lag (0: none)
    uncertainty: UncertaintySpec = UncertaintySpec()  # the set the samples are drawn from (or a dict of its fields)
    horizon: float = 6.0             # s
    dt: float = 1.0e-3               # s
    settle_time: Optional[float] = None  # s, start of the RMS window; None: end of the dive (2 s for paper)
    tol: float = 0.01                # m, success: RMS e_z in the window <= tol
    sensing: SensorSpec = IDEAL      # what the controller measures (IDEAL: the true state at the plant rate)
    faults: FaultSpec = NO_FAULTS    # one fault per sample (NO_FAULTS: none)

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Scenario.name: must be a non-empty string, got {self.name!r}")
        if self.manoeuvre not in MANOEUVRES:
            raise ValueError(f"Scenario.manoeuvre: unknown option {self.manoeuvre!r}; expected one of {MANOEUVRES}")
        for f in ("height", "t_start", "offset", "amplitude", "omega"):
            v.check_scalar(f"Scenario.{f}", getattr(self, f))
        v.check_scalar("Scenario.t_start", self.t_start, lo=0.0)
        v.check_scalar("Scenario.duration", self.duration, lo=0.0, lo_open=True)
        if isinstance(self.x0, list):
            object.__setattr__(self, "x0", tuple(self.x0))
        if self.x0 != "trim":
            if not (isinstance(self.x0, tuple) and len(self.x0) == 4):
                raise ValueError(f"Scenario.x0: must be 'trim' or 4 numbers [z, theta, w, q], got {self.x0!r}")
            for i, x in enumerate(self.x0):
                v.check_scalar(f"Scenario.x0[{i}]", x)
        if not isinstance(self.actuators, bool):
            raise ValueError(f"Scenario.actuators: must be a bool, got {self.actuators!r}")
        for f in ("u_max", "rate_max", "tau"):
            if isinstance(getattr(self, f), list):
                object.__setattr__(self, f, tuple(getattr(self, f)))
        v.check_pair("Scenario.u_max", self.u_max, lo=0.0, lo_open=True, allow_inf=True)
        v.check_pair("Scenario.rate_max", self.rate_max, lo=0.0, lo_open=True, allow_inf=True)
        v.check_pair("Scenario.tau", self.tau, lo=0.0)
        if isinstance(self.uncertainty, dict):
            try:
                object.__setattr__(self, "uncertainty", UncertaintySpec(
                    **{k: tuple(v) if isinstance(v, list) else v for k, v in self.uncertainty.items()}))
            except TypeError as e:
                raise ValueError(f"Scenario.uncertainty: {e}") from None
        if not isinstance(self.uncertainty, UncertaintySpec):
            raise ValueError(f"Scenario.uncertainty: expected UncertaintySpec fields, got {self.uncertainty!r}")
        for f, typ in (("sensing", SensorSpec), ("faults", FaultSpec)):
            val = getattr(self, f)
            if isinstance(val, dict):
                try:
                    object.__setattr__(self, f, typ(**val))
                except (TypeError, ValueError) as e:
                    raise ValueError(f"Scenario.{f}: {e}") from None
            elif not isinstance(val, typ):
                raise ValueError(f"Scenario.{f}: expected {typ.__name__} fields, got {val!r}")
        v.check_scalar("Scenario.horizon", self.horizon, lo=0.0, lo_open=True)
        try:
            self.faults.check_horizon(self.horizon)
        except ValueError as e:
            raise ValueError(f"Scenario.faults: {e}") from None
        v.check_scalar("Scenario.dt", self.dt, lo=0.0, lo_open=True)
        if self.settle_time is not None:
            v.check_scalar("Scenario.settle_time", self.settle_time, lo=0.0)
        v.check_scalar("Scenario.tol", self.tol, lo=0.0, lo_open=True)
        try:
            self.sim()
        except ValueError as e:
            raise ValueError(f"Scenario: {e}") from None

    # ---- derived settings -------------------------------------------------------------------
    @property
    def window_start(self) -> float:
        """Start of the RMS window (s): ``settle_time``, else the end of the dive (2 s otherwise)."""
        if self.settle_time is not None:
            return float(self.settle_time)
        return float(self.t_start + self.duration) if self.manoeuvre == "dive" else 2.0

    @property
    def window_empty(self) -> bool:
        """True when the horizon ends before the RMS window starts: RMS and success are undefined (NaN)."""
        return self.window_start >= self.horizon

    def reference(self, model: PlantParams = PlantParams()) -> Reference:
        """The scenario's path: ``paper_reference()`` for 'paper', else ``dive`` (from z0 = 0) or
        ``depth_sine`` flown at zero angle of attack on the nominal ``model``.

        Arguments:
          model: the nominal plant of the consistent manoeuvres (default ``PlantParams()``).

        Returns:
          ``Reference`` (the ``reference`` of ``rollout`` / ``sweep``).
        """
        if self.manoeuvre == "paper":
            return paper_reference()
        if self.manoeuvre == "dive":
            return dive(self.height, self.duration, self.t_start, self.z0, model=model)
        return depth_sine(self.offset, self.amplitude, self.omega, model=model)

    @property
    def z0(self) -> float:
        """The path's depth at t = 0, m: 0 (a dive), 20 (paper), ``offset`` (depth_sine)."""
        return 0.0 if self.manoeuvre == "dive" else (20.0 if self.manoeuvre == "paper" else self.offset)

    def sim(self, **overrides) -> SimConfig:
        """The scenario's SimConfig (its dt, horizon and RMS window), with SimConfig ``overrides``.

        Arguments:
          **overrides: ``SimConfig`` fields, e.g. ``record=False`` or a shorter ``horizon``.

        Returns:
          ``SimConfig`` with the scenario's dt and horizon, ``metric_config.settle_time =
          window_start`` and, when its sensing is active, ``sensing = self.sensing.config()``.

        Raises:
          ValueError: a value ``SimConfig`` refuses; TypeError: an unknown field.
        """
        kw = dict(dt=self.dt, horizon=self.horizon, metric_config=MetricConfig(settle_time=self.window_start))
        if self.sensing.active:
            kw["sensing"] = self.sensing.config()
        kw.update(overrides)
        return SimConfig(**kw)

    def initial_state(self, plant: PlantParams = PlantParams()):
        """(x0, u0) for a (possibly batched) true plant: the trim of that plant, or the given x0.

        Arguments:
          plant: the true plant (``PlantParams``; leaves may be (n,)).

        Returns:
          (x0, u0): with ``x0 = 'trim'`` the level trim of ``plant`` at the path's starting depth,
          x0 (4,) or (4, n) [z m, theta rad, w m/s, q rad/s] and u0 (2,) or (2, n) rad (batch axis
          last); else the scenario's x0 (4,) and the trim inputs u0 of ``plant``.
        """
        if self.x0 == "trim":
            with jax.ensure_compile_time_eval():  # a constant of the scenario, also under jit
                z_start = float(reference_at(jnp.asarray(0.0), self.reference()).x_d[0])
            tr = trim(plant, z=z_start)
            return tr.x, tr.u
        x0 = jnp.asarray(self.x0, dtype=jnp.result_type(float))
        tr = trim(plant)
        return x0, tr.u

    def actuator(self, u0=(0.0, 0.0)) -> Optional[act.Actuator]:
        """The scenario's servos (``u_max``, ``rate_max``, ``tau``) starting at ``u0``.

        Arguments:
          u0: initial servo positions (2,), rad (e.g. the trim inputs of ``initial_state``).

        Returns:
          ``Actuator``, or None when the scenario has no actuators (``actuators=False``).
        """
        if not self.actuators:
            return None
        return act.actuator(self.u_max, self.rate_max, self.tau, u0)

    def start(self, s: Samples, key=None) -> Samples:
        """A batch of samples (plant leaves (n,)) started as this scenario starts: with x0 = 'trim'
        each at its own plant's trim (plus the spread of ``s.x0`` around the nominal x0), and the
        servos, if any, at that plant's trim inputs; with ``key``, each sample's sensors and fault
        drawn from ``self.sensing`` and ``self.faults`` (when they are active).

        Arguments:
          s: a batch of ``Samples`` (e.g. ``sample_scenarios``; x0 (n, 4)).
          key: the PRNG key of the sensors and faults; default ``jax.random.PRNGKey(0)``.

        Returns:
          ``Samples`` with x0 (n, 4), actuator leaves (n, 2) (or None), sensors and fault (leaves
          (n, ...)) or None when inactive.
        """
        n = int(s.x0.shape[0])
        x0, u0 = self.initial_state(s.plant)
        if self.x0 == "trim":  # trim of each true plant (batch axis last -> first), plus the x0 spread
            x0 = jnp.moveaxis(x0, -1, 0) + (s.x0 - jnp.asarray(PAPER_X0, float))
        else:
            x0 = s.x0  # the given x0 with the spread of the uncertainty set
        u0 = jnp.moveaxis(jnp.broadcast_to(u0, (2, n)), -1, 0)
        a = self.actuator()
        if a is not None:
            a = jax.tree_util.tree_map(lambda l: jnp.broadcast_to(l, (n,) + l.shape), a)._replace(u0=u0)
        key = jax.random.PRNGKey(0) if key is None else key
        sensors = self.sensing.draw(jax.random.fold_in(key, 101), n) if self.sensing.active else None
        fault = self.faults.draw(jax.random.fold_in(key, 102), n) if self.faults.active else None
        return s._replace(x0=x0, actuator=a, sensors=sensors, fault=fault)

    def samples(self, key, n: int, spec: Optional[UncertaintySpec] = None) -> Samples:
        """``n`` samples of the uncertainty set; each starts at its own plant's trim (x0 = 'trim').

        ``sample_scenarios(key, n, spec)`` followed by ``start(..., key)``: one compiled program per
        (scenario, n, spec). Reproducible: the same key gives the same batch.

        Arguments:
          key: a ``jax.random.PRNGKey``.
          n: the number of samples (an int >= 1).
          spec: the uncertainty set; default the scenario's ``uncertainty``.

        Returns:
          ``Samples`` of n: plant leaves (n,), disturbance leaves (n, ...), x0 (n, 4) [z m, theta
          rad, w m/s, q rad/s], actuator leaves (n, 2) (None without actuators), sensors and fault
          (None when the scenario has none).

        Raises:
          ValueError: ``n`` not an int >= 1 or ``spec`` not an ``UncertaintySpec``.

        Examples:
          >>> import jax, scvjax
          >>> sc = scvjax.get_scenario("admissible")
          >>> s = sc.samples(jax.random.PRNGKey(0), 2)
          >>> s.x0.shape, s.plant.cx0.shape, s.actuator.u0.shape, s.sensors is None, s.fault is None
          ((2, 4), (2,), (2, 2), True, True)
        """
        spec = self.uncertainty if spec is None else spec
        check_draw(n, spec)  # before the static arguments of the compiled draw are hashed
        # one compiled program per (scenario, n, spec): drawn eagerly, the ~100 small operations of
        # a draw each compiled on first use (about 4 s before a tuning run's first step)
        return draw(self, key, int(n), spec)

    def grid(self, cx0_rel, planing_fraction=(0.1,)) -> Samples:
        """The grid c_x0 change x planing fraction (``uncertainty.grid_scenarios``), started as ``samples``.

        Arguments:
          cx0_rel: relative changes of c_x0 (a 1-D sequence, each > -1).
          planing_fraction: planing-disturbance fractions (a 1-D sequence).

        Returns:
          ``Samples`` of len(cx0_rel) * len(planing_fraction), c_x0 varying slowest; no noise, the
          nominal x0 (no spread); sensors and faults drawn from key 0 when active.

        Raises:
          ValueError: empty or non-1-D sequences, or non-finite values (cx0_rel <= -1).
        """
        return self.start(grid_scenarios(cx0_rel, planing_fraction, x0=PAPER_X0 if self.x0 == "trim" else self.x0),
                          jax.random.PRNGKey(0))

    def nominal(self) -> Samples:
        """The nominal plant, no disturbance and no fault, one sample (batched with n = 1); the
        sensors, if any, are those of the first sample of key 0.

        Returns:
          ``Samples`` with n = 1 (leaves with a leading (1,)).
        """
        nom = dataclasses.replace(self.uncertainty, cx0_rel=(0.0, 0.0), planing_fraction=(0.0, 0.0),
                                  V_rel=(0.0, 0.0), sigma_rel=(0.0, 0.0), n_rel=(0.0, 0.0), k_rel=(0.0, 0.0),
                                  x0_halfwidth=(0.0, 0.0, 0.0, 0.0), noise_rms=(0.0, 0.0, 0.0, 0.0))
        return dataclasses.replace(self, faults=NO_FAULTS).samples(jax.random.PRNGKey(0), 1, nom)

    # ---- feasibility --------------------------------------------------------------------------
    def feasibility(self, model: PlantParams = PlantParams(), n: int = 2001) -> "Feasibility":
        """The nominal feedforward along the path against the limits, and what the path needs.

        Arguments:
          model: the nominal plant (default ``PlantParams()``).
          n: the number of instants on [0, horizon] at which the path is evaluated.

        Returns:
          ``Feasibility``.
        """
        return feasibility_of(self, model, n)

    def authority(self, samples: Samples, n: int = 601) -> "Authority":
        """Whether each sample's true plant can fly the path within the servo limits at all.

        The feedforward that tracks the scenario's path exactly (eq. 13 inverted,
        ``scvjax.model.trim``, on the sample's true plant, and on its faulted plant from ``t_fault``
        on) is evaluated at ``n`` times over the horizon; a sample whose peak |feedforward| exceeds
        ``u_max`` on some input lies beyond the servos' authority: no controller can track that path
        on that plant. Its rate is checked against ``rate_max`` away from the fault instant (where
        the feedforward jumps). Sensors, the disturbance and the start offset are not part of the
        check.

        Arguments:
          samples: ``Samples`` (a batch of m, or one sample).
          n: the number of instants on [0, horizon] (an int >= 3).

        Returns:
          ``Authority`` of m samples (m = 1 for one sample).

        Raises:
          ValueError: ``n`` not an int >= 3.
        """
        return authority_of(self, samples, n)

    # ---- JSON ---------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """The scenario as a JSON-ready dict (tuples as lists, infinite servo limits as "inf").

        Fields at their defaults that older files lack (``uncertainty.k_rel``, ``sensing``,
        ``faults``) are left out, so older scenarios keep their dict and run fingerprints.

        Returns:
          dict of the fields (``from_dict`` reads it back).
        """
        d = dataclasses.asdict(self)
        d["uncertainty"] = dataclasses.asdict(self.uncertainty)
        # fields at their defaults that older files lack are left out, so that a scenario written
        # before they existed has the same dict (and run fingerprints) as before
        if self.uncertainty.k_rel == (0.0, 0.0):
            d["uncertainty"].pop("k_rel")
        for f, default in (("sensing", IDEAL), ("faults", NO_FAULTS)):
            if getattr(self, f) == default:
                d.pop(f)
            else:
                d[f] = dataclasses.asdict(getattr(self, f))
        for k in ("u_max", "rate_max"):
            d[k] = ["inf" if math.isinf(x) else x for x in d[k]]
        return json.loads(json.dumps(d))  # tuples -> lists

    @classmethod
    def from_dict(cls, d, *, source: str = "scenario") -> "Scenario":
        """A Scenario from a dict of its fields (``to_dict``, a JSON file).

        Arguments:
          d: {field: value}; lists for tuples, "inf" allowed in u_max and rate_max, dicts for
            uncertainty, sensing and faults; absent fields take their defaults.
          source: the name errors start with (e.g. the file's path).

        Returns:
          ``Scenario``.

        Raises:
          ValueError: not a dict, an unknown field (with the closest known name) or a value the
            Scenario refuses; the message starts with ``source``.
        """
        if isinstance(d, dict):
            d = dict(d)
            for k in ("u_max", "rate_max"):  # JSON has no inf: written as "inf"
                if isinstance(d.get(k), list):
                    d[k] = [math.inf if x == "inf" else x for x in d[k]]
        return v.from_dict(cls, d, source=source)

    def save(self, path) -> None:
        """Write ``to_dict()`` as JSON to ``path`` atomically (parent folders created); read it back
        with ``get_scenario(path)``.

        Arguments:
          path: the file (str or Path), e.g. ``my_scenario.json``.
        """
        from scvjax._io import write_atomic
        write_atomic(path, json.dumps(self.to_dict(), indent=2) + "\n")


PAPER = Scenario(name="paper", manoeuvre="paper", x0=tuple(PAPER_X0), actuators=False,
                 u_max=(math.inf, math.inf), rate_max=(math.inf, math.inf), tau=(0.0, 0.0),
                 uncertainty=UncertaintySpec(), horizon=10.0, dt=1.0e-3, settle_time=2.0, tol=0.1)
ADMISSIBLE = Scenario(name="admissible")
# The documented sensor suite (docs/sensing.md: which real sensor class each figure stands for),
# at a 500 Hz control rate on the 1 kHz plant step, one control sample (2 ms) of latency, w estimated.
SENSOR_SUITE = SensorSpec(
    noise_rms=(0.01, 1.0e-3, 0.0, 2.0e-3),   # pressure depth sensor 1 cm; AHRS pitch 1 mrad; gyro 2 mrad/s
    bias_sd=(0.01, 1.0e-3, 0.0, 1.0e-3),     # calibration / turn-on bias per run
    drift_rms=(0.0, 4.4e-5, 0.0, 0.0),       # pitch: the gyro's angle random walk 0.15 deg/sqrt(h)
    latency=1, control_every=2, estimator="kalman", feed="w")
# Broadened uncertainty (docs/sensing.md gives each range and whether it has a source or is assumed),
# with a start disturbed in w (a launch transient of up to 0.5 m/s, 0.4 deg of angle of attack).
SENSED_UNCERTAINTY = UncertaintySpec(cx0_rel=(-0.1, 0.1), planing_fraction=(0.0, 0.3), V_rel=(-0.05, 0.05),
                                     sigma_rel=(-0.1, 0.1), n_rel=(-0.1, 0.1), k_rel=(-0.05, 0.05),
                                     x0_halfwidth=(0.0, 0.0, 0.5, 0.0))
SENSED_TOL = 0.05  # m: 3 bias_sd + 2 noise RMS of the depth sensor (docs/sensing.md)
SENSED = Scenario(name="sensed", uncertainty=SENSED_UNCERTAINTY, sensing=SENSOR_SUITE, tol=SENSED_TOL)
SENSED_FAULTS = dataclasses.replace(SENSED, name="sensed_faults", faults=FaultSpec(
    t_range=(1.0, 4.0), fin_loss=(0.0, 0.3), V_step=(-0.05, 0.0), sigma_step=(0.0, 0.1)))
SCENARIOS = {"paper": PAPER, "admissible": ADMISSIBLE, "sensed": SENSED, "sensed_faults": SENSED_FAULTS}
"""The named scenarios {name: Scenario}: 'paper' (Section IV), 'admissible' (a 20 m dive through the
admissible servos), 'sensed' (the same with the documented sensor suite, a Kalman estimate of w and a
broadened uncertainty set; tol 5 cm) and 'sensed_faults' ('sensed' with one fault per sample between
1 and 4 s); the module docstring of ``scvjax.study.scenario`` and docs/sensing.md."""


def get_scenario(name_or_path) -> Scenario:
    """A named scenario (``SCENARIOS``) or one loaded from a JSON file of Scenario fields.

    Arguments:
      name_or_path: a ``Scenario`` (returned as it is), a key of ``SCENARIOS`` ('paper',
        'admissible', 'sensed', 'sensed_faults'), or the path of a JSON file of Scenario fields
        (``Scenario.save``; a name ending in .json or an existing file).

    Returns:
      ``Scenario``.

    Raises:
      ValueError: an unknown name, a file that cannot be read or is not JSON, or fields the
        Scenario refuses (the message names the file and the field).

    Examples:
      >>> import scvjax
      >>> sc = scvjax.get_scenario("admissible")
      >>> sc.manoeuvre, sc.height, sc.horizon, sc.u_max, sc.window_start
      ('dive', 20.0, 6.0, (0.35, 0.35), 3.0)
      >>> sorted(scvjax.SCENARIOS)
      ['admissible', 'paper', 'sensed', 'sensed_faults']
    """
    if isinstance(name_or_path, Scenario):
        return name_or_path
    key = str(name_or_path)
    if key in SCENARIOS:
        return SCENARIOS[key]
    path = Path(key)
    if path.suffix == ".json" or path.exists():
        try:
            d = json.loads(path.read_text())
        except OSError as e:
            raise ValueError(f"scenario file {path}: cannot be read ({e.strerror})") from None
        except json.JSONDecodeError as e:
            raise ValueError(f"scenario file {path}: not valid JSON ({e.msg} at line {e.lineno})") from None
        return Scenario.from_dict(d, source=str(path))
    raise ValueError(f"scenario: unknown scenario {key!r}; expected one of {tuple(SCENARIOS)} or a JSON file")


def with_limits(s: Scenario, *, u_max=None, rate_max=None, duration=None, name=None) -> Scenario:
    """A copy with other limits or dive duration (scalars apply to both inputs); for the frontier."""
    kw = {}
    if u_max is not None:
        kw["u_max"] = (float(u_max), float(u_max)) if np.ndim(u_max) == 0 else tuple(u_max)
    if rate_max is not None:
        kw["rate_max"] = (float(rate_max), float(rate_max)) if np.ndim(rate_max) == 0 else tuple(rate_max)
    if duration is not None:
        kw["duration"] = float(duration)
        kw["horizon"] = max(s.horizon, float(duration) + s.t_start + 3.0)
    if name is not None:
        kw["name"] = name
    return dataclasses.replace(s, **kw)

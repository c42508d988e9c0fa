"""Gradient-based tuning of the controller's gains through the whole closed loop (optax).

``tune(cfg, out_dir)`` optimises the raw parameters of ``tuning.parameterization`` on the
robust objective of ``tuning.objective`` over batches of uncertainty samples of the
scenario ``cfg.scenario`` (``scvjax.study.scenario``: manoeuvre, start, actuators, uncertainty,
horizon), from a preset or a gains file (``cfg.gains``, warm start), with

  * the smooth switching surrogate ``cfg.surrogate`` ('tanh' or 'sat') whose width is the
    tuned boundary layer times a factor annealed linearly from ``anneal[0]`` to ``anneal[1]``;
    every evaluation (the report) uses the preset's exact law;
  * ``jax.checkpoint`` on blocks of the scan (memory ~ sqrt(T)), gradient clipping by global
    norm, ``optax.apply_if_finite`` (a non-finite step is skipped and counted; ``max_nonfinite``
    in a row stop the run, which returns its best validated gains, its last good ones without
    keep-best), a warm-up + cosine schedule;
  * training samples redrawn every ``resample_every`` steps from fold_in(seed, step // k), so a
    resumed run sees exactly the samples an uninterrupted one would; after the r-th skipped
    (non-finite) step of a block the rest of the block uses a fresh batch, from
    fold_in(fold_in(seed, step // k), r) (``redraws_in_block``): a batch whose gradient is not
    finite is not retried until ``max_nonfinite`` stops the run, and a run without a skip sees
    the same samples as before;
  * an atomic, checksummed checkpoint every ``checkpoint_every`` steps (``tuning.checkpoint``);
  * under actuator limits: the smooth saturation surrogate (``scvjax.model.actuator.softclip``) of
    width annealed geometrically from ``smooth_width[0]`` to ``smooth_width[1]`` rad, and a
    continuation over the limits: u_max and rate_max multiplied by the factors of
    ``limit_schedule`` over equal segments of the run (loose -> the scenario's; 1 last);
  * keep-best: every ``val_every`` steps the gains are evaluated under the exact laws and
    the scenario's limits on a fixed validation batch (seed ``val_seed``, never a training
    or held-out seed); the run returns the best validation gains, not the last;
  * a cliff safeguard (``backtrack``): in the last continuation segment, a validation
    that diverges on more samples than the best one so far restores the best gains and
    optimiser state and halves the step size;
  * stop on convergence (``plateau_patience`` > 0, ``Plateau``): when the best validation cost has
    not improved by a relative ``plateau_rtol`` for ``plateau_patience`` validations, the step size
    is multiplied by ``plateau_factor``; after ``plateau_reductions`` such reductions without an
    improvement the run is declared converged and stops; ``steps`` stays the maximum budget;
  * never worse than the start: the start is validated first (step 0) and the returned gains are
    the best validated ones, the start itself when no later validation beat it
    (``TuneResult.returned_start``), also when the run stopped early;
  * no dead starts (``homotopy``): a start that diverges on every validation sample is moved out
    of the dead region before the first gradient step (``fixed_gain_twin``: the RBF family starts
    as its fixed-gain twin, ``fixed_gain_twin_start``);
  * ``tune_with_restarts``: a run that never leaves the diverged region its start may sit in
    (``never_escaped``) is run again from the same start with the next training seed;
  * ``tune_population``: K runs (training seeds seed + k) advanced by one jitted step (one flat batch),
    each with the rules above; the best member by validation is kept.

The pieces of a run: its state ``TrainState``, one optimiser step ``train_step``, one validation
``validate`` and its rules ``apply_validation`` (keep-best, backtrack, plateau; per member in
``tune_population``), the checkpoint's tree ``checkpoint_tree``.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import time
import warnings
from pathlib import Path
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

import scvjax
from scvjax import validation as cc
from scvjax.study import distributed as dist_
from scvjax.study import sharding
from scvjax.study.scenario import Scenario, get_scenario
from scvjax.study.uncertainty import TUNING_SPEC, Samples, UncertaintySpec, take
from tuning import checkpoint as ckpt
from tuning.objective import ObjectiveConfig, population_loss, robust_loss
from tuning.optimizer import FIELDS as OPTIMIZER_FIELDS
from tuning.optimizer import OptimizerConfig
from tuning.parameterization import (DEFAULT_MASK, RAW_CLIP, TUNABLE, from_raw, to_raw, tunable_fields,
                                     validate_mask)

SURROGATES = ("tanh", "sat")
# TuneConfig.precision: the dtype of the training rollouts and their gradient (mixed precision:
# the raw parameters, the optimiser and every validation and evaluation stay in float64)
PRECISIONS = ("float64", "float32")
# TuneConfig.homotopy: how a start that diverges on every validation sample is moved before the first
# gradient step ('none': not moved; 'fixed_gain_twin': fixed_gain_twin_start)
HOMOTOPIES = ("none", "fixed_gain_twin")
# the paper scenario's former tuning set (c_x0 +-10 %, 0-10 % planing, a perturbed start): one definition,
# scvjax.study.uncertainty.TUNING_SPEC, as a dict of its fields (JSON configs)
DEFAULT_TUNE_SPEC = dataclasses.asdict(TUNING_SPEC)
# Objective weights per scenario when TuneConfig.objective gives none (ObjectiveConfig fields).
# admissible: depth errors are cm and deflections ~0.13 rad of trim, so the tracking weight is
# raised to make 1 cm of RMS error cost about as much as the trim effort; the soft limit on the
# command sits at the actuator limit (the excess is measured before the clip).
# The admissible objective also weighs the settled error, the ISE of e_z in the RMS window (3-6 s) that
# success is judged on: w_ise_z_settled = 1e5 makes 0.1 mm of settled RMS cost 0.003 (1e5 x 1e-8 m^2 x 3 s),
# under 2 % of a converged run's robust cost, so it does not move the trade between tracking and effort, but
# enough to separate, at validation, gains that settle to 0.02 mm from gains that settle to 0.16 mm (without
# it the robust cost is blind to the difference, and 16 training seeds settled 0.030-0.16 mm apart:
# docs/figures/tuning_seeds).
# sensed, sensed_faults: the admissible weights without the settled term, plus the servo activity: w_rate
# makes a servo rate of 1 rad/s RMS on both inputs over the 6 s cost about as much as 1 cm of RMS depth
# error (1e3 x 1e-4 m^2 x 6 s = 0.6). (Their settled error is the sensor noise's; the term is not measured there.)
_ADMISSIBLE_BASE = dict(w_ise_z=1.0e3, w_effort=1.0, w_tv=0.0, w_excess=1.0e2, w_state=10.0,
                        x_soft_limit=(math.inf, 0.3, 10.0, 2.0))
SCENARIO_OBJECTIVES = {
    "admissible": dict(_ADMISSIBLE_BASE, w_ise_z_settled=1.0e5),
}
SCENARIO_OBJECTIVES["sensed"] = dict(_ADMISSIBLE_BASE, w_rate=0.05)
SCENARIO_OBJECTIVES["sensed_faults"] = SCENARIO_OBJECTIVES["sensed"]
# Validation samples per scenario when TuneConfig.val_batch gives none (DEFAULT_VAL_BATCH otherwise).
# admissible: 128. Its tuned gains sit at a stability cliff at the top of the c_x0 range (+9 to +10 %): with
# 32 samples, one training seed of 16 (seed 2) kept gains that validated clean and diverged on 15 of 256
# held-out samples, all at c_x0 0.897-0.902; with 128 (or 256) the same seed keeps gains that diverge on none
# (docs/results.md). A validation is a forward batch of that size, every 5 steps.
DEFAULT_VAL_BATCH = 32
SCENARIO_VAL_BATCH = {"admissible": 128}


def _tuplify(d):
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """Every setting of a tuning run (``tune``; ``python -m tuning`` builds one from its flags).

    Plain values (JSON: ``to_dict`` / ``from_dict``); ``spec``, ``objective`` and ``optimizer`` may
    be given as dicts of their fields. The module docstring of ``tuning.train`` describes what each
    rule does. Checked on construction, the scenario included (``ValueError`` naming the field:
    ints >= 1, seeds >= 0, known options and presets, ``limit_schedule`` ending in 1, a plateau
    criterion only with keep_best and within the budget, an adaptive law only for a sliding-mode
    start, ``tune_estimator`` only for a scenario with a Kalman estimator). ``settings()`` and
    ``fingerprint()`` identify a run's result (its checkpoint).
    """

    scenario: object = "admissible"   # scenario name, JSON file, or dict of Scenario fields
    preset: str = "recommended"       # starting gains (and structure), unless ``gains`` is given
    gains: Optional[str] = None       # warm start: a gains file (python -m tuning writes one)
    steps: int = 60                   # the budget of optimiser steps (the most, with plateau_patience)
    batch: int = 16                   # training samples per step
    horizon: Optional[float] = None   # s; None: the scenario's
    dt: Optional[float] = None        # s; None: the scenario's
    seed: int = 0                     # training seed: batch k is drawn from fold_in(PRNGKey(seed), k)
    optimizer: OptimizerConfig = OptimizerConfig()  # (or a dict of its fields) the optax chain and its schedule
    surrogate: str = "tanh"           # smooth switching law trained with: 'tanh' or 'sat' (SURROGATES)
    anneal: tuple = (2.0, 1.0)        # factor on the surrogate's width, linear from anneal[0] to anneal[1]
    resample_every: int = 10          # steps between redraws of the training batch (k = step // resample_every)
    checkpoint_every: int = 5         # steps between checkpoints (out_dir/checkpoint.npz)
    fields: tuple = ()                # tuned fields; () = the default of the preset (default_tuned_fields)
    spec: Optional[UncertaintySpec] = None     # (or a dict of its fields) None: the scenario's uncertainty set
    objective: Optional[ObjectiveConfig] = None  # (or a dict of its fields) None: SCENARIO_OBJECTIVES or defaults
    holdout: int = 256                # held-out samples of the report (tuning.report.compare)
    holdout_seed: int = 1_000_003     # their seed is holdout_seed + seed (never a training or validation one)
    remat: bool = True            # jax.checkpoint on blocks of the scan (block_size: sqrt(T) steps, fewer at large batches)
    limit_schedule: tuple = (1.0,)        # continuation factors on u_max, rate_max (>= 1, last 1)
    smooth_width: tuple = (0.05, 0.002)   # rad, saturation surrogate width, start -> end
    val_batch: Optional[int] = None   # validation samples (exact laws, the scenario's limits), drawn once; None:
    #                                   the scenario's (SCENARIO_VAL_BATCH, else 32), resolved on construction
    val_every: int = 5                # steps between validations (and after the last step)
    val_seed: int = 2_000_003         # the validation batch's seed is val_seed + seed
    keep_best: bool = True            # return the best validated gains (the start is validated too), not the last
    backtrack: bool = True            # the cliff safeguard: more divergences than the best -> back to it, step / 2
    data_parallel: bool = True    # split every batch over all devices when there are several (scvjax.study.sharding)
    precision: str = "float64"    # dtype of the training rollouts and their gradient (PRECISIONS); the
    #                               parameters, optimiser state, validation and evaluation stay float64
    adaptive_law: Optional[str] = None  # a robust adaptive law switched on in the start (scvjax.control.presets.ADAPTIVE_LAWS)
    tune_estimator: bool = False  # tune the Kalman filter's process noise kf_q (log space) with the gains
    #                               (the scenario's sensing must use estimator 'kalman')
    # stop on convergence (Plateau; needs keep_best): 0 = off, the run uses its whole budget of ``steps``
    plateau_patience: int = 0     # validations without a relative improvement of plateau_rtol before a reduction
    plateau_rtol: float = 1e-3    # relative improvement of the best validation cost that counts as one
    plateau_reductions: int = 2   # step-size reductions without an improvement before the run is converged
    plateau_factor: float = 0.5   # multiplier of the step size at each reduction, in (0, 1)
    homotopy: str = "fixed_gain_twin"  # a start diverging on every validation sample is moved (HOMOTOPIES)
    start_jitter: float = 0.0     # std of a Gaussian perturbation of every tuned raw parameter of the start
    #                               (raw units: log-gains, ...), drawn from the seed; 0: the start as given
    within_authority: bool = False  # train and validate on samples whose true plant can fly the path within
    #                                 the servo limits (Scenario.authority); the held-out report covers all

    def __post_init__(self):
        if self.val_batch is None:  # the scenario's validation batch (an unknown scenario is refused below)
            try:
                name = self.resolved_scenario.name
            except (ValueError, TypeError, OSError):
                name = None
            object.__setattr__(self, "val_batch", SCENARIO_VAL_BATCH.get(name, DEFAULT_VAL_BATCH))
        for f in ("steps", "batch", "resample_every", "checkpoint_every", "holdout", "val_batch", "val_every"):
            cc.check_int(f"TuneConfig.{f}", getattr(self, f), 1)
        for f in ("val_seed", "seed", "holdout_seed"):
            cc.check_int(f"TuneConfig.{f}", getattr(self, f), 0)
        for f in ("horizon", "dt"):
            cc.check_number(f"TuneConfig.{f}", getattr(self, f), allow_none=True)
        for f in ("keep_best", "backtrack", "remat", "data_parallel", "tune_estimator", "within_authority"):
            cc.check_bool(f"TuneConfig.{f}", getattr(self, f))
        cc.check_numbers("TuneConfig.limit_schedule", self.limit_schedule, lo=1.0, strict=False,
                         what="factors (loose -> the scenario's limits)")
        if self.limit_schedule[-1] != 1:
            raise ValueError(f"TuneConfig.limit_schedule: must end in 1 (the scenario's limits), got "
                             f"{self.limit_schedule!r}")
        cc.check_numbers("TuneConfig.smooth_width", self.smooth_width, n=2, what="widths (start, end), rad,")
        cc.check_numbers("TuneConfig.anneal", self.anneal, n=2, what="factors (start, end)")
        if self.gains is not None and not isinstance(self.gains, str):
            raise ValueError(f"TuneConfig.gains: must be a path (string) or None, got {self.gains!r}")
        if self.preset not in scvjax.PRESETS:
            raise ValueError(f"TuneConfig.preset: unknown preset {self.preset!r}; expected one of {tuple(scvjax.PRESETS)}")
        cc.check_option("TuneConfig.surrogate", self.surrogate, SURROGATES)
        cc.check_option("TuneConfig.precision", self.precision, PRECISIONS)
        cc.check_option("TuneConfig.homotopy", self.homotopy, HOMOTOPIES)
        cc.check_number("TuneConfig.start_jitter", self.start_jitter, lo=0.0, strict=False)
        cc.check_int("TuneConfig.plateau_patience", self.plateau_patience, 0)
        cc.check_int("TuneConfig.plateau_reductions", self.plateau_reductions, 0)
        cc.check_number("TuneConfig.plateau_rtol", self.plateau_rtol, lo=0.0, strict=False)
        cc.check_number("TuneConfig.plateau_factor", self.plateau_factor)
        if not self.plateau_factor < 1:
            raise ValueError(f"TuneConfig.plateau_factor: must be in (0, 1) (a reduction of the step size), "
                             f"got {self.plateau_factor!r}")
        if self.plateau_patience:
            if not self.keep_best:
                raise ValueError("TuneConfig.plateau_patience (--patience): the convergence test watches the "
                                 "validation cost, so it needs keep_best=True")
            if self.plateau_patience * self.val_every > self.steps:
                raise ValueError(f"TuneConfig.plateau_patience (--patience): {self.plateau_patience} validations "
                                 f"every {self.val_every} steps ({self.plateau_patience * self.val_every} steps) "
                                 f"is longer than the budget of steps={self.steps} (--steps)")
        if not isinstance(self.fields, tuple):
            raise ValueError(f"TuneConfig.fields: must be a tuple of field names (empty: the preset's default), "
                             f"got {self.fields!r}")
        if self.fields and self.gains is None:  # a gains file's family is known once it is read (make_problem)
            validate_mask({f: True for f in self.fields}, type(scvjax.get_preset(self.preset).params))
        # nested, typed: a dict of fields (a JSON config) becomes the config object, once
        for f, typ in (("spec", UncertaintySpec), ("objective", ObjectiveConfig), ("optimizer", OptimizerConfig)):
            val = getattr(self, f)
            if (val is None and f != "optimizer") or isinstance(val, typ):
                continue
            if not isinstance(val, dict):
                raise ValueError(f"TuneConfig.{f}: must be a {typ.__name__} or a mapping of its fields")
            try:
                object.__setattr__(self, f, typ(**_tuplify(val)))
            except TypeError as e:
                raise ValueError(f"TuneConfig.{f}: {e}") from None
        self.resolved_scenario  # validates the scenario and the horizon / dt overrides
        if self.adaptive_law is not None:
            from scvjax.control.presets import ADAPTIVE_LAWS
            cc.check_option("TuneConfig.adaptive_law", self.adaptive_law, tuple(ADAPTIVE_LAWS))
            if self.gains is None and not isinstance(scvjax.get_preset(self.preset).config, scvjax.SMCConfig):
                raise ValueError(f"TuneConfig.adaptive_law: the preset {self.preset!r} is not a sliding-mode "
                                 f"controller (robust adaptive laws are options of the RBF SMC)")
        if self.tune_estimator and not (self.resolved_scenario.sensing.active
                                        and self.resolved_scenario.sensing.estimator == "kalman"):
            raise ValueError(f"TuneConfig.tune_estimator: the scenario {self.resolved_scenario.name!r} has no Kalman "
                             f"estimator to tune (its sensing.estimator is "
                             f"{self.resolved_scenario.sensing.estimator!r}; e.g. --scenario sensed)")

    @functools.cached_property
    def resolved_scenario(self) -> Scenario:
        """The scenario with the horizon / dt overrides applied (validated)."""
        sc = self.scenario
        try:
            if isinstance(sc, dict):
                base = Scenario.from_dict(sc, source="TuneConfig.scenario")
            elif isinstance(sc, (str, Scenario)):
                base = get_scenario(sc)
            else:
                raise ValueError(f"TuneConfig.scenario: expected a name, a JSON file or a dict, got {sc!r}")
            kw = {k: getattr(self, k) for k in ("horizon", "dt") if getattr(self, k) is not None}
            return dataclasses.replace(base, **kw) if kw else base
        except ValueError as e:
            msg = str(e)
            raise ValueError(msg if msg.startswith("TuneConfig") else f"TuneConfig.scenario: {msg}") from None

    @property
    def uncertainty(self) -> UncertaintySpec:
        """The uncertainty set of training, validation and the report: ``spec``, else the scenario's."""
        return self.resolved_scenario.uncertainty if self.spec is None else self.spec

    @property
    def objective_config(self) -> ObjectiveConfig:
        """The objective: ``objective``, else the scenario's weights (``SCENARIO_OBJECTIVES``), else
        ``ObjectiveConfig()``'s defaults."""
        if self.objective is not None:
            return self.objective
        name = self.resolved_scenario.name
        return ObjectiveConfig(**_tuplify(SCENARIO_OBJECTIVES.get(name, {})))

    def to_dict(self) -> dict:
        """The config as a JSON-ready dict: the resolved scenario's fields in place of its name,
        nested configs as dicts, tuples as lists (``within_authority`` left out when False).

        Returns:
          dict (``from_dict`` reads it back).
        """
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["scenario"] = self.resolved_scenario.to_dict()
        for k in ("spec", "optimizer"):
            if d[k] is not None:
                d[k] = dataclasses.asdict(d[k])
        if d["objective"] is not None:
            d["objective"] = d["objective"].to_dict()
        for k in ("fields", "anneal", "limit_schedule", "smooth_width"):
            d[k] = list(getattr(self, k))
        if not d["within_authority"]:  # the default: the dict (and fingerprint) of runs before the field existed
            d.pop("within_authority")
        return json.loads(json.dumps(d, default=str))

    @classmethod
    def from_dict(cls, d: dict, *, source: str = "config") -> "TuneConfig":
        """A TuneConfig from a dict of its fields (``to_dict``, a JSON config).

        Older names are read too: ``tune`` for ``fields``, and the optimiser's fields at the top level.

        Arguments:
          d: {field: value} (lists for tuples).
          source: the name unknown-key errors start with.

        Returns:
          ``TuneConfig``.

        Raises:
          ValueError: not a dict, an unknown key, or a value TuneConfig refuses.
        """
        if not isinstance(d, dict):
            raise ValueError(f"{source}: expected a JSON object")
        names = {f.name for f in dataclasses.fields(cls)}
        for k in d:
            if k == "tune" or k in OPTIMIZER_FIELDS:  # names before version 0.3 (``fields``; a flat optimiser)
                continue
            if k not in names:
                raise ValueError(f"{source}.{k}: unknown key (expected some of {sorted(names)})")
        d = dict(d)
        if "tune" in d and "fields" not in d:  # the name of ``fields`` before version 0.2
            d["fields"] = d.pop("tune")
        flat = {k: d.pop(k) for k in OPTIMIZER_FIELDS if k in d}
        if flat:
            if isinstance(d.get("optimizer"), dict):
                flat.update(d["optimizer"])
            elif d.get("optimizer") is not None:
                raise ValueError(f"{source}.optimizer: expected a JSON object of OptimizerConfig fields")
            d["optimizer"] = flat
        for k in ("fields", "anneal", "limit_schedule", "smooth_width"):
            if k in d and isinstance(d[k], list):
                d[k] = tuple(d[k])
        return cls(**d)

    def settings(self) -> dict:
        """The settings that change the result of the run (the checkpoint's fingerprint).

        ``to_dict()`` less what does not change the result (holdout, holdout_seed, checkpoint_every,
        steps, data_parallel) and less the fields at the defaults that runs before them had; a gains
        file by the hash of its content, not its path.

        Returns:
          dict.
        """
        d = self.to_dict()
        if d["objective"] is None:  # the scenario's default objective, resolved: a checkpoint written under
            # another default (SCENARIO_OBJECTIVES changed) is refused rather than resumed under this one
            d["objective"] = json.loads(json.dumps(self.objective_config.to_dict()))
        # steps is left out so that --resume with a larger --steps extends a finished run (the
        # learning-rate schedule and the continuation then follow the new total from there on)
        # data_parallel changes where the samples run, not the result (up to the summation order)
        for k in ("holdout", "holdout_seed", "checkpoint_every", "steps", "data_parallel"):
            d.pop(k)
        if d["precision"] == "float64":  # the default, which runs before the field existed had too
            d.pop("precision")
        if not d["tune_estimator"]:
            d.pop("tune_estimator")
        if d["adaptive_law"] is None:
            d.pop("adaptive_law")
        if not d["plateau_patience"]:  # off (the default): as before the fields existed
            for k in ("plateau_patience", "plateau_rtol", "plateau_reductions", "plateau_factor"):
                d.pop(k)
        if not d["start_jitter"]:
            d.pop("start_jitter")
        if d["homotopy"] == "fixed_gain_twin":  # the default; it acts at step 0 only, never on a resumed run
            d.pop("homotopy")
        if self.gains is not None:  # the file's content, not its name
            try:
                d["gains"] = hashlib.sha256(Path(self.gains).read_bytes()).hexdigest()[:16]
            except OSError:
                pass
        return d

    def fingerprint(self) -> str:
        """16 hex digits of the SHA-256 of ``settings()``: a checkpoint resumes only under the same one."""
        return hashlib.sha256(json.dumps(self.settings(), sort_keys=True).encode()).hexdigest()[:16]


# Above SHORT_BLOCKS_ABOVE training samples per device the block is the divisor closest to SHORT_BLOCK
# steps instead (when sqrt(T) is longer). Measured on the admissible defaults (6000 steps), 2 devices
# (docs/BENCHMARKS.md, "The checkpoint block"): at 64 samples per device, a population of 8 x 16 takes
# a median 1.88 s a step with blocks of 30 steps and 2.45 s with the sqrt(T) block of 75 (3 rounds
# alternating in one process; 150 steps: 1.85 s); at 8 and 32 samples per device 30 steps is within
# 12 % of 75 either way. At or below the threshold the block stays sqrt(T), so the runs of that size
# keep their rounding to the bit.
SHORT_BLOCKS_ABOVE = 32
SHORT_BLOCK = 30


def block_size(n_steps: int, samples_per_device: int | None = None) -> int:
    """The block of the training scan's checkpoint (``SimConfig.record_every``): the divisor of
    ``n_steps`` closest to sqrt(n_steps), where memory ~ T/b + b is smallest; with more than
    ``SHORT_BLOCKS_ABOVE`` samples per device, the divisor closest to min(sqrt(n_steps),
    ``SHORT_BLOCK``) (faster there; T/b carries are stored instead of sqrt(T))."""
    if n_steps < 1 or (samples_per_device is not None and samples_per_device < 1):
        raise ValueError(f"block_size: n_steps and samples_per_device must be >= 1, got {n_steps}, "
                         f"{samples_per_device}")
    r = math.sqrt(n_steps)
    if samples_per_device is not None and samples_per_device > SHORT_BLOCKS_ABOVE:
        r = min(r, SHORT_BLOCK)
    divs = [d for d in range(1, int(math.sqrt(n_steps)) + 2) if n_steps % d == 0]
    divs += [n_steps // d for d in divs]
    return min(divs, key=lambda d: abs(d - r))


class TuneResult(NamedTuple):
    """What ``tune`` returns (``python -m tuning`` writes its gains, history and report).

    ``params`` with ``config`` flies the tuned controller (``scvjax.rollout``); ``validation`` has
    one entry per validation (step 0: the start; with the homotopy a second step-0 entry).
    """

    params: object                   # tuned gains of the preset's family (the best validation gains with keep_best)
    start: object                    # starting gains
    config: object                   # the starting preset's exact structure (SMCConfig, LQRConfig, PIDConfig)
    history: list                    # one dict per step: loss, its terms, diverged, grad_norm, skipped, ...
    stopped: Optional[str]           # reason if the run stopped early, else None
    best_step: Optional[int] = None  # step whose gains are returned (keep_best), None: the last
    validation: Optional[list] = None  # [{step, cost, diverged, accepted}] of every validation
    estimator: Optional[dict] = None   # {'kf_q': [4 floats]}: the tuned filter design (tune_estimator), else None
    converged: bool = False            # the plateau criterion stopped the run (plateau_patience > 0)
    converged_step: Optional[int] = None  # the step at which it was declared, None: not converged
    returned_start: Optional[bool] = None  # the returned gains are the start (no validation beat it); None: no
    #                                        validation (keep_best off)
    homotopy: Optional[dict] = None    # what the homotopy did to a dead start (None: the start was not dead)


class PlateauState(NamedTuple):
    """State of the plateau criterion (``Plateau``) after a sequence of validation costs."""

    best: float       # the reference cost: the best validation cost at the last improvement (inf: none yet)
    count: int        # validations since the last improvement
    reductions: int   # step-size reductions since the last improvement
    reduce: bool      # the last update asks for a reduction of the step size
    converged: bool   # the criterion is met (then it stays met)


@dataclasses.dataclass(frozen=True)
class Plateau:
    """Stop on convergence: a plateau criterion on the validation cost, with step-size reductions.

    A validation cost c *improves* when c < best - rtol |best| (best: the reference cost, inf at
    first; any finite cost improves on it); the reference then becomes c and both counters reset.
    After ``patience`` validations in a row without an improvement the step size is reduced
    (``reduce``, by ``TuneConfig.plateau_factor``) and the count starts again; once ``max_reductions``
    reductions have passed without an improvement, the next plateau is *converged*.

    Why not ``optax.contrib.reduce_on_plateau``: it watches the value passed to the optax update,
    here the training loss (a surrogate law, a batch redrawn every ``resample_every`` steps, an
    annealed width), and keeps its scale inside the optimiser state; the criterion must watch the
    validation cost under the exact laws, taken every ``val_every`` steps, compose with the
    backtrack's halving of the same step size (``lr_scale``), and leave the checkpoint's tree as it
    was (old checkpoints stay resumable: the state is a pure function of the validation costs, which
    the checkpoint records, so a resumed run rebuilds it with ``replay``).
    """

    patience: int                # validations in a row without an improvement before a reduction (>= 1)
    rtol: float = 1e-3           # relative improvement of the reference cost that counts as one (>= 0)
    max_reductions: int = 2      # reductions without an improvement before the next plateau converges

    def __post_init__(self):
        cc.check_int("Plateau.patience", self.patience, 1)
        cc.check_int("Plateau.max_reductions", self.max_reductions, 0)
        cc.check_number("Plateau.rtol", self.rtol, lo=0.0, strict=False)

    def init(self) -> PlateauState:
        """The state before any validation (reference cost inf, counters 0)."""
        return PlateauState(best=math.inf, count=0, reductions=0, reduce=False, converged=False)

    def update(self, state: PlateauState, cost: float) -> PlateauState:
        """The state after one more validation cost (the rule of the class docstring).

        Arguments:
          state: the state so far (``init``, or a previous ``update``).
          cost: the validation cost (inf or NaN never improves once a finite cost was seen).

        Returns:
          ``PlateauState``; ``reduce`` True asks for one step-size reduction now, ``converged``
          True stays True.
        """
        if state.converged:
            return state._replace(reduce=False)
        cost = float(cost)
        improved = (cost < state.best - self.rtol * abs(state.best)) if math.isfinite(state.best) else \
            math.isfinite(cost)
        if improved:
            return PlateauState(best=cost, count=0, reductions=0, reduce=False, converged=False)
        count = state.count + 1
        if count < self.patience:
            return state._replace(count=count, reduce=False)
        if state.reductions < self.max_reductions:
            return state._replace(count=0, reductions=state.reductions + 1, reduce=True)
        return state._replace(count=count, reduce=False, converged=True)

    def replay(self, costs) -> PlateauState:
        """The state after the validation costs ``costs`` in order (a resumed run's).

        Arguments:
          costs: an iterable of validation costs.

        Returns:
          ``PlateauState``.

        Examples:
          >>> from tuning.train import Plateau
          >>> st = Plateau(patience=2, max_reductions=1).replay([5.0, 4.0, 4.0, 4.0, 4.0, 4.0])
          >>> st.best, st.reductions, st.converged
          (4.0, 1, True)
        """
        st = self.init()
        for c in costs:
            st = self.update(st, c)
        return st


def plateau_of(cfg: "TuneConfig") -> Optional[Plateau]:
    """The run's plateau criterion, None when ``plateau_patience`` is 0 (off)."""
    if not cfg.plateau_patience:
        return None
    return Plateau(cfg.plateau_patience, cfg.plateau_rtol, cfg.plateau_reductions)


def jittered(raw: dict, std: float, seed: int) -> dict:
    """``raw`` + std N(0, 1) on every leaf (``TuneConfig.start_jitter``), from fold_in(PRNGKey(seed),
    2**31 - 1): the training batches use fold_in(PRNGKey(seed), step // resample_every), which never
    reaches that index."""
    leaves, tree = jax.tree_util.tree_flatten(raw)
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 2**31 - 1), len(leaves))
    return jax.tree_util.tree_unflatten(tree, [x + std * jax.random.normal(k, jnp.shape(x), jnp.result_type(x))
                                               for x, k in zip(leaves, keys)])


def fixed_gain_twin_start(raw: dict, base: scvjax.Preset, x0, reference) -> Optional[dict]:
    """The homotopy ``fixed_gain_twin``: the RBF sliding-mode start raised to its fixed-gain twin.

    The twin (``scvjax.control.presets.without_rbf``: same gains, gamma = ``fixed_gamma``) flies where the
    RBF start may not: ``recommended`` starts with w0 = 0, so its adapted switching gain
    gamma_hat = w^T phi(v) (eq. 28) stays at 0.02-0.17 where the twin's 5 holds the dive. Here
    every initial weight is set to one value c so that gamma_hat at the start input v0 equals the
    twin's gamma:

        w0_i = fixed_gamma / sum_j phi_j(v0),   v0 = input_scale * (x0 or x0 - x_d(0), ``rbf_input``)

    (x0: the mean start of the validation samples), after which the adaptation (eqs. 30, 37) runs
    from there as usual. Measured on ``admissible``, validation batch 32: ``recommended`` diverges
    on 32/32 (cost 2688); this start on 0/32 (cost 0.177). Returns None when it does not apply (not
    the RBF family, or w0 not among the tuned fields).
    """
    if not (isinstance(base.params, scvjax.SMCParams) and base.config.use_rbf and "w0" in raw):
        return None
    p = from_raw(split_estimator(raw)[0], base.params)
    from scvjax.control import rbf
    from scvjax.model.reference import reference_at
    x0 = jnp.asarray(x0, jnp.result_type(float))
    v0 = x0 if base.config.rbf_input == "state" else x0 - reference_at(0.0, reference).x_d
    phi = rbf.features(v0 * p.input_scale, p.centres, p.widths)
    c = p.fixed_gamma / jnp.sum(phi)
    return dict(raw, w0=jnp.full_like(raw["w0"], c))


class Problem(NamedTuple):
    """Everything a tuning run needs, built once from a TuneConfig (``make_problem``)."""

    base: scvjax.Preset          # starting preset (or the warm-start gains)
    raw0: dict                   # raw parameters of the start
    loss_fn: Callable            # (raw, samples, scale, limit_factor, width) -> (loss, CostTerms)
    opt: optax.GradientTransformation  # the optimiser (OptimizerConfig.build(steps))
    sampler: Callable            # (step, redraw=0) -> training Samples (redraw r: the block's r-th fresh batch)
    scenario: Scenario           # the resolved scenario (cfg.resolved_scenario)
    reference: scvjax.Reference  # its path (scenario.reference())
    val_samples: object          # fixed validation Samples (exact laws, target limits)
    val_fn: Callable             # raw -> (robust cost, number diverged) under the exact laws
    train_config: object = None  # the structure trained (smooth surrogates), static
    train_sim: object = None     # the training SimConfig (no record, remat, smooth saturation)
    objective: object = None     # the ObjectiveConfig
    eval_sim: object = None      # the SimConfig of validation and evaluation (exact laws)
    mesh: object = None          # the device mesh the batches are split over (None: one device)
    precision: object = None     # dtype name the training loss casts to (None: the inputs' own, float64)


def data_devices(cfg: TuneConfig, batch: int | None = None) -> int:
    """The devices ``data_mesh`` splits ``batch`` (default ``cfg.batch``) over: every device when
    ``cfg.data_parallel``, there are several and the batch is a multiple of their count, else 1."""
    n = len(jax.devices())
    batch = cfg.batch if batch is None else batch
    return n if cfg.data_parallel and n > 1 and batch % n == 0 else 1


def data_mesh(cfg: TuneConfig, batch: int | None = None, name: str = "batch"):
    """The mesh of every device when ``cfg.data_parallel`` and there are several, else None. A
    batch that is not a multiple of the device count runs on one device (with a warning)."""
    batch = cfg.batch if batch is None else batch
    if data_devices(cfg, batch) > 1:
        return sharding.sample_mesh()
    n = len(jax.devices())
    if cfg.data_parallel and n > 1:
        warnings.warn(f"TuneConfig.{name} {batch} is not a multiple of the {n} devices: it runs on one device",
                      stacklevel=2)
    return None


def training_sim(cfg: TuneConfig, samples_per_device: int | None = None) -> scvjax.SimConfig:
    """The training SimConfig of ``cfg`` (no record, the block checkpoint when ``cfg.remat``, the
    smooth saturation where there are actuators); ``samples_per_device``: the training rollouts each
    device runs a step (default: ``cfg.batch`` over ``data_devices(cfg)``), which sets the block
    (``block_size``)."""
    sc = cfg.resolved_scenario
    n = sc.sim().n_steps
    if samples_per_device is None:
        samples_per_device = cfg.batch // data_devices(cfg)
    return sc.sim(record=False, checkpoint=cfg.remat, record_every=block_size(n, samples_per_device),
                  saturation="smooth" if sc.actuators else "exact")


def starting_preset(cfg: TuneConfig) -> scvjax.Preset:
    """The start: a preset or a gains file, its leaves as strongly typed float arrays (so that a
    preset and a file with the same shapes share one compiled program)."""
    if cfg.gains is None:
        pre = scvjax.get_preset(cfg.preset)
    else:
        from scvjax.control.gains_io import load_gains
        pre = load_gains(cfg.gains)
    if cfg.adaptive_law is not None:
        from scvjax.control.presets import with_adaptive_law
        try:
            pre = with_adaptive_law(pre, cfg.adaptive_law)
        except ValueError as e:
            raise ValueError(f"TuneConfig.adaptive_law: {e}") from None
    f = jnp.result_type(float)
    params = pre.params._replace(**{k: jnp.asarray(np.asarray(getattr(pre.params, k)), dtype=f)
                                    for k in pre.params._fields if k != "model"})
    return pre._replace(params=params)


def default_tuned_fields(preset: scvjax.Preset) -> tuple:
    """The fields tuned by default: the RBF controller's (with the rate of its leakage and the width
    of its dead zone when those robust laws are on), the fixed-gain baseline's, or every tunable
    field of the LQR and PID families."""
    if not isinstance(preset.params, scvjax.SMCParams):
        return tunable_fields(type(preset.params))
    if preset.config.use_rbf:
        robust = (("leak",) if preset.config.leakage != "none" else ()) + (
            ("dead_zone_width",) if preset.config.dead_zone else ())
        return tuple(f for f in TUNABLE if DEFAULT_MASK[f]) + robust
    return ("G", "Gamma", "boundary_layer", "fixed_gamma")


def _with_limits(samples, limit_factor, width):
    a = samples.actuator
    if a is None:
        return samples
    return samples._replace(actuator=a._replace(u_max=a.u_max * limit_factor, rate_max=a.rate_max * limit_factor,
                                                smooth=jnp.broadcast_to(width, a.smooth.shape)))


ESTIMATOR = "estimator"  # the key of the filter's raw parameters in the raw dict (tune_estimator)


def split_estimator(raw):
    """(the controller's raw parameters, the estimator's or None)."""
    if ESTIMATOR not in raw:
        return raw, None
    return {k: v for k, v in raw.items() if k != ESTIMATOR}, raw[ESTIMATOR]


def estimator_from_raw(est) -> jnp.ndarray:
    """kf_q (4,) from its raw value (log space, clipped like every positive tunable)."""
    return jnp.exp(jnp.clip(est["log_kf_q"], -RAW_CLIP, RAW_CLIP))


def with_estimator(samples, est):
    """``samples`` whose sensors use the filter design of the raw ``est`` (None: unchanged)."""
    if est is None or samples.sensors is None:
        return samples
    q = estimator_from_raw(est)
    return samples._replace(sensors=samples.sensors._replace(kf_q=jnp.broadcast_to(q, samples.sensors.kf_q.shape)))


def _annealed(p, scale):
    """``p`` with the switching surrogate's width x ``scale`` (SMC families; others unchanged)."""
    return p._replace(boundary_layer=p.boundary_layer * scale) if isinstance(p, scvjax.SMCParams) else p


def _members_params(raws, base_params, name: str):
    """The controller parameters of K members (leaves (K, ...)) from their raw parameters; a tuned
    estimator is refused (one flat batch flies one filter design)."""
    if ESTIMATOR in raws:
        raise ValueError(f"{name}: a tuned estimator (tune_estimator) cannot be flown as one flat batch; vmap "
                         "training_loss over the members instead")
    return jax.vmap(from_raw, in_axes=(0, None))(raws, base_params)


def training_loss(raw, base_params, samples, reference, scale, limit_factor, width, effort_scale=None, *, config, sim,
                  obj, mesh=None, precision=None):
    """Training loss: surrogate switching width x ``scale``, limits x ``limit_factor``, surrogate clip
    ``width``; ``effort_scale`` (optional, traced) multiplies the effort weight (``tuning.pareto``);
    ``mesh``: the samples are split over its devices (``robust_loss``); ``precision`` (static, a
    name of ``PRECISIONS`` or None: the inputs' own): every input is cast to it first, so that the
    rollout and its gradient run in that dtype while the gradient comes back in ``raw``'s."""
    if precision is not None:
        (raw, base_params, samples, reference, scale, limit_factor, width, effort_scale) = scvjax.cast_floats(
            (raw, base_params, samples, reference, scale, limit_factor, width, effort_scale), jnp.dtype(precision))
    raw, est = split_estimator(raw)
    samples = with_estimator(samples, est)
    p = _annealed(from_raw(raw, base_params), scale)
    return robust_loss(p, _with_limits(samples, limit_factor, width), config=config, sim=sim, obj=obj,
                       reference=reference, effort_scale=effort_scale, mesh=mesh)


def population_training_loss(raws, base_params, samples, reference, scale, limit_factor, width, effort_scales=None, *,
                             members, config, sim, obj, mesh=None, precision=None):
    """``training_loss`` of K members at once: (losses (K,), CostTerms (K B,)). ``raws``: the members'
    raw parameters (leaves (K, ...)); ``samples``: their training batches, member after member (K B);
    member k's loss is ``training_loss(raws[k], ..., samples of block k)`` to rounding, and the gradient
    of ``sum(losses)`` is every member's own gradient. One flat batch of K B closed loops
    (``tuning.objective.population_loss``). Not with a tuned estimator (its filter design differs
    between members, and one batch flies one design: ``tune_population`` then vmaps over members).

    Arguments:
      raws: the members' raw parameters, every leaf (K, ...).
      base_params: the start's parameters (the fields not tuned), shared.
      samples: ``Samples`` of K B, member after member.
      reference, scale, limit_factor, width: as ``training_loss`` (shared by the members).
      effort_scales: (K,) or None: member k's ``effort_scale`` of ``training_loss`` (``tuning.pareto``'s
        weightings); None: 1 for every member.
      members: K (static).
      config, sim, obj, mesh, precision: as ``training_loss`` (static); ``mesh`` splits the K B samples.

    Returns:
      (losses (K,), ``CostTerms`` of (K B,)).

    Raises:
      ValueError: ``raws`` holds a tuned estimator.
    """
    if precision is not None:
        (raws, base_params, samples, reference, scale, limit_factor, width, effort_scales) = scvjax.cast_floats(
            (raws, base_params, samples, reference, scale, limit_factor, width, effort_scales), jnp.dtype(precision))
    p = _annealed(_members_params(raws, base_params, "population_training_loss"), scale)
    return population_loss(p, _with_limits(samples, limit_factor, width), members=members, config=config, sim=sim,
                           obj=obj, reference=reference, effort_scales=effort_scales, mesh=mesh)


def population_validation_cost(raws, base_params, samples, reference, effort_scales=None, *, members, config, sim, obj,
                               mesh=None):
    """``validation_cost`` of K members at once, member k on block k of ``samples``: (costs (K,),
    numbers diverged (K,)), under the exact laws, as one flat batch (``population_training_loss``).

    Arguments:
      raws: the members' raw parameters, every leaf (K, ...) (no tuned estimator).
      base_params: the start's parameters, shared.
      samples: ``Samples`` of K B, member after member.
      reference: the reference, shared.
      effort_scales: (K,) or None: member k's ``effort_scale`` of ``validation_cost``; None: 1.
      members: K (static).
      config, sim, obj, mesh: as ``validation_cost`` (static).

    Returns:
      (costs (K,), diverged (K,) ints).

    Raises:
      ValueError: ``raws`` holds a tuned estimator.
    """
    p = _members_params(raws, base_params, "population_validation_cost")
    costs, terms = population_loss(p, samples, members=members, config=config, sim=sim, obj=obj,
                                   reference=reference, effort_scales=effort_scales, mesh=mesh)
    return costs, jnp.sum(terms.diverged.reshape(members, -1), axis=1)


_loss_vg = jax.jit(jax.value_and_grad(training_loss, has_aux=True),
                   static_argnames=("config", "sim", "obj", "mesh", "precision"))


@functools.partial(jax.jit, static_argnames=("config", "sim", "obj", "mesh"))
def validation_cost(raw, base_params, samples, reference, effort_scale=None, *, config, sim, obj, mesh=None):
    """(robust cost, number diverged) under the exact laws (``config`` and ``sim`` as given)."""
    raw, est = split_estimator(raw)
    samples = with_estimator(samples, est)
    robust, terms = robust_loss(from_raw(raw, base_params), samples, config=config, sim=sim, obj=obj,
                                reference=reference, effort_scale=effort_scale, mesh=mesh)
    return robust, jnp.sum(terms.diverged)


AUTHORITY_OVERDRAW = 4  # candidates drawn per sample kept by within_authority_samples


def within_authority_samples(sc: Scenario, key, n: int, spec: UncertaintySpec) -> Samples:
    """``n`` samples of ``spec`` conditioned on lying within the servos' authority (``Scenario.authority``):
    of ``AUTHORITY_OVERDRAW * n`` candidates drawn from ``key``, the first ``n`` within, in draw order
    (reproducible).

    Arguments:
      sc: the scenario (its ``authority`` check and its ``samples``).
      key: a ``jax.random.PRNGKey``.
      n: the number of samples wanted.
      spec: the uncertainty set to draw from.

    Returns:
      ``Samples`` of ``n``.

    Raises:
      ValueError: fewer than ``n`` candidates within (the set lies mostly beyond what the servos can
        fly: narrow it, or train on all samples).
    """
    cand = sc.samples(key, AUTHORITY_OVERDRAW * n, spec)
    ok = sc.authority(cand).within
    if int(ok.sum()) < n:
        raise ValueError(f"TuneConfig.within_authority: only {int(ok.sum())} of {ok.size} samples drawn from the "
                         f"uncertainty set of scenario {sc.name!r} lie within the servos' authority, fewer than the "
                         f"{n} needed; narrow the set or train on all samples")
    return take(cand, np.flatnonzero(ok)[:n])


def make_problem(cfg: TuneConfig) -> Problem:
    """Build what a run of ``cfg`` needs, once: its start, loss, optimiser, sampler and validation.

    The start is the preset or gains file (with ``adaptive_law`` on), its float leaves as arrays;
    its tuned fields (``fields``, else ``default_tuned_fields``) become raw parameters
    (``tuning.parameterization.to_raw``, the filter's log kf_q with ``tune_estimator``, jittered by
    ``start_jitter``). The fixed validation batch is drawn here (one compiled draw).

    Arguments:
      cfg: the run's settings.

    Returns:
      ``Problem``.

    Raises:
      ValueError: a gains file that cannot be loaded, tuned fields the family does not have, a
        start the parameterisation cannot represent (e.g. det(G B) <= 0), or too few samples within
        the servos' authority (``within_authority``).
    """
    base = starting_preset(cfg)
    tuned = cfg.fields or default_tuned_fields(base)
    allowed = tunable_fields(type(base.params))
    validate_mask({f: True for f in tuned}, type(base.params))
    mask = {f: f in tuned for f in allowed}
    raw0 = to_raw(base.params, mask)
    if cfg.tune_estimator:
        raw0[ESTIMATOR] = {"log_kf_q": jnp.log(jnp.asarray(cfg.resolved_scenario.sensing.kf_q, float))}
    if cfg.start_jitter:
        raw0 = jittered(raw0, cfg.start_jitter, cfg.seed)
    train_cfg = base.config.for_training(cfg.surrogate)
    sc = cfg.resolved_scenario
    ref = sc.reference()
    sim = training_sim(cfg)
    obj = cfg.objective_config

    mesh = data_mesh(cfg)  # None: one device
    # the cast only where it changes something: float32 under x64 (float64 is the inputs' own, and
    # without x64 everything is float32 already)
    precision = "float32" if cfg.precision == "float32" and jnp.result_type(float) != jnp.float32 else None
    statics = dict(config=train_cfg, sim=sim, obj=obj, mesh=mesh, precision=precision)

    def loss_fn(raw, samples, scale, limit_factor=1.0, width=0.01):
        return training_loss(raw, base.params, samples, ref, scale, limit_factor, width, **statics)

    # the compiled value-and-grad is shared by every run with the same static settings (one
    # compilation per process, not per run: the frontier tunes dozens of cells)
    loss_fn.value_and_grad = lambda raw, samples, scale, limit_factor, width: _loss_vg(
        raw, base.params, samples, ref, scale, limit_factor, width, **statics)

    opt = cfg.optimizer.build(cfg.steps)
    key = jax.random.PRNGKey(cfg.seed)
    spec = cfg.uncertainty
    # every process draws the same batch (seeded); with a mesh each device gets its block of samples
    place = (lambda s: s) if mesh is None else (lambda s: sharding.shard_batch(s, mesh))

    drawn = {}  # the batch of the current resampling block, drawn and placed once for its steps

    draw = (lambda k, n: within_authority_samples(sc, k, n, spec)) if cfg.within_authority else \
        (lambda k, n: sc.samples(k, n, spec))

    def sampler(step, redraw=0):
        block = step // cfg.resample_every
        if (block, redraw) not in drawn:
            drawn.clear()
            k = jax.random.fold_in(key, block)
            drawn[(block, redraw)] = place(draw(k if redraw == 0 else jax.random.fold_in(k, redraw), cfg.batch))
        return drawn[(block, redraw)]

    val_samples = draw(jax.random.PRNGKey(cfg.val_seed + cfg.seed), cfg.val_batch)
    val_mesh = data_mesh(cfg, cfg.val_batch, "val_batch")
    if val_mesh is not None:
        val_samples = sharding.shard_batch(val_samples, val_mesh)
    eval_sim = sc.sim(record=False)

    def val_fn(raw):
        return validation_cost(raw, base.params, val_samples, ref, config=base.config, sim=eval_sim, obj=obj,
                               mesh=val_mesh)

    return Problem(base=base, raw0=raw0, loss_fn=loss_fn, opt=opt, sampler=sampler, scenario=sc, reference=ref,
                   val_samples=val_samples, val_fn=val_fn, train_config=train_cfg, train_sim=sim, objective=obj,
                   eval_sim=eval_sim, mesh=mesh, precision=precision)


def anneal_scale(cfg: TuneConfig, step: int) -> float:
    a0, a1 = cfg.anneal
    frac = step / max(cfg.steps - 1, 1)
    return a0 + (a1 - a0) * frac


def limit_factor(cfg: TuneConfig, step: int) -> float:
    """Continuation: the factor on the actuator limits at ``step`` (equal segments of the run)."""
    n = len(cfg.limit_schedule)
    return float(cfg.limit_schedule[min(n - 1, step * n // max(cfg.steps, 1))])


def smooth_width(cfg: TuneConfig, step: int) -> float:
    """Width of the saturation surrogate at ``step``: geometric from smooth_width[0] to [1]."""
    w0, w1 = cfg.smooth_width
    frac = step / max(cfg.steps - 1, 1)
    return float(w0 * (w1 / w0) ** frac)


class TrainState(NamedTuple):
    """One tuning run between two steps: what ``train_step`` and ``validate`` read and return (a new
    state each time; the input is left as it was). ``tune`` runs one; ``tune_population`` one per member.

    The keep-best record (``best_*``, ``lr_scale``) and the parameters are what a checkpoint stores
    (``checkpoint_tree``); the plateau state is rebuilt from the validations on a resume
    (``Plateau.replay``), the history and the validations go to the checkpoint's meta.
    """

    raw: dict                 # the raw parameters (tuning.parameterization; the filter's with tune_estimator)
    opt_state: object         # the optimiser state (optax; counts the non-finite steps)
    best_raw: dict            # keep-best: the raw parameters of the best validation so far (the start before any)
    best_opt: object          # ... and their optimiser state (the backtrack restores both)
    best_cost: float          # its validation cost (inf: no validation yet)
    best_div: int             # its number of diverged validation samples (int32 max: no validation yet)
    best_step: int            # the step it was validated at (-1: no validation yet)
    lr_scale: float           # the step-size scale: x 0.5 at each backtrack, x plateau_factor at each reduction
    plateau: Optional[PlateauState]  # the plateau criterion's state (None: plateau_patience 0)
    validation: tuple = ()    # one dict per validation, in order (TuneResult.validation)
    history: tuple = ()       # one dict per step, in order (TuneResult.history)
    step: int = 0             # steps done


def initial_state(raw, opt_state, cfg: TuneConfig) -> TrainState:
    """The state before any step or validation: ``raw`` with ``opt_state``, no best yet (cost inf,
    step -1), step-size scale 1, the plateau criterion's initial state (None when it is off).

    Arguments:
      raw: the raw parameters (``tuning.parameterization.to_raw``; ``Problem.raw0``).
      opt_state: their optimiser state (``Problem.opt.init(raw)``).
      cfg: the run's ``TuneConfig`` (its plateau settings).

    Returns:
      ``TrainState``.
    """
    plateau = plateau_of(cfg)
    return TrainState(raw=raw, opt_state=opt_state, best_raw=raw, best_opt=opt_state, best_cost=math.inf,
                      best_div=int(np.iinfo(np.int32).max), best_step=-1, lr_scale=1.0,
                      plateau=None if plateau is None else plateau.init(), validation=(), history=(), step=0)


def checkpoint_tree(state: TrainState) -> dict:
    """The tree a checkpoint stores (``tuning.checkpoint``): {'raw', 'opt', 'best': {'raw', 'opt', 'cost',
    'div', 'step', 'lr_scale'}}, the record's scalars as 0-d float64 / int64 arrays (the format of every
    checkpoint so far: old ones resume)."""
    return {"raw": state.raw, "opt": state.opt_state,
            "best": dict(raw=state.best_raw, opt=state.best_opt, cost=np.asarray(state.best_cost),
                         div=np.asarray(state.best_div), step=np.asarray(state.best_step),
                         lr_scale=np.asarray(state.lr_scale))}


def _from_checkpoint_tree(tree: dict, state: TrainState) -> TrainState:
    """``state`` with the parameters and the keep-best record of a loaded ``checkpoint_tree``."""
    arrays = functools.partial(jax.tree_util.tree_map, jnp.asarray)
    b = tree["best"]
    return state._replace(raw=arrays(tree["raw"]), opt_state=arrays(tree["opt"]), best_raw=arrays(b["raw"]),
                          best_opt=arrays(b["opt"]), best_cost=float(b["cost"]), best_div=int(b["div"]),
                          best_step=int(b["step"]), lr_scale=float(b["lr_scale"]))


@functools.lru_cache(maxsize=4)
def _jit_value_and_grad(loss_fn):
    return jax.jit(jax.value_and_grad(loss_fn, has_aux=True))


def _value_and_grad_of(loss_fn):
    """The compiled value-and-grad of a Problem's loss: its own (make_problem's, shared), else one
    compiled for it (once per loss function)."""
    return getattr(loss_fn, "value_and_grad", None) or _jit_value_and_grad(loss_fn)


@functools.lru_cache(maxsize=4)
def _update_of(opt):
    """The compiled optimiser update of ``opt`` (once per optimiser: one per run)."""
    @jax.jit
    def update(g, opt_state, raw, lr_scale):
        updates, opt_state = opt.update(g, opt_state, raw)
        updates = jax.tree_util.tree_map(lambda u: u * lr_scale, updates)
        gnorm = optax.tree.norm(g) if hasattr(optax, "tree") and hasattr(optax.tree, "norm") else optax.global_norm(g)
        return optax.apply_updates(raw, updates), opt_state, gnorm
    return update


def redraws_in_block(history, step: int, resample_every: int) -> int:
    """How many steps of ``step``'s resampling block were skipped (non-finite) so far: the batch
    ``step`` trains on is the block's batch after that many redraws (``make_problem``'s sampler).

    Arguments:
      history: the run's per-step entries so far (``TrainState.history``: dicts with step, skipped).
      step: the step about to run.
      resample_every: the block length (``TuneConfig.resample_every``).

    Returns:
      int >= 0 (0 in a run without a skip in this block).
    """
    block, r = step // resample_every, 0
    for e in reversed(history):
        if e["step"] // resample_every != block:
            break
        r += bool(e.get("skipped"))
    return r


def _batch(problem: Problem, state: TrainState, cfg: TuneConfig, step: int):
    """The training batch of ``step`` for a run in ``state`` (a fresh one after a skipped step of its block)."""
    r = redraws_in_block(state.history, step, cfg.resample_every)
    return problem.sampler(step) if r == 0 else problem.sampler(step, r)


def train_step(state: TrainState, problem: Problem, cfg: TuneConfig, step: int) -> TrainState:
    """One optimiser step (step index ``step``, from 0): the training batch of the step
    (``problem.sampler``; after a skipped step of the block, a fresh batch: ``redraws_in_block``),
    the surrogate loss and its gradient under the step's annealed width,
    continuation factor and saturation width, the optax update scaled by ``state.lr_scale`` (a
    non-finite step is skipped and counted by the optimiser).

    Arguments:
      state: the run before the step.
      problem: what ``make_problem`` built for ``cfg``.
      cfg: the run's ``TuneConfig``.
      step: the step's index.

    Returns:
      The ``TrainState`` after it, with the step's history entry appended and ``step + 1`` steps
      done; ``state`` is left as it was.
    """
    t0 = time.perf_counter()
    scen = _batch(problem, state, cfg, step)
    lf, width = limit_factor(cfg, step), smooth_width(cfg, step)
    (loss, terms), g = _value_and_grad_of(problem.loss_fn)(state.raw, scen, jnp.asarray(anneal_scale(cfg, step)),
                                                           jnp.asarray(lf), jnp.asarray(width))
    raw, opt_state, gnorm = _update_of(problem.opt)(g, state.opt_state, state.raw, jnp.asarray(float(state.lr_scale)))
    jax.block_until_ready(raw)
    skipped = not bool(jnp.isfinite(gnorm)) or not bool(jnp.isfinite(loss))
    entry = dict(step=step, loss=float(loss) if np.isfinite(float(loss)) else None,
                 tracking=float(jnp.mean(terms.tracking)), effort=float(jnp.mean(terms.effort)),
                 chattering=float(jnp.mean(terms.chattering)), excess=float(jnp.mean(terms.excess)),
                 state=float(jnp.mean(terms.state)), diverged=int(jnp.sum(terms.diverged)),
                 grad_norm=float(gnorm) if np.isfinite(float(gnorm)) else None,
                 skipped=skipped, total_skipped=int(opt_state.total_notfinite),
                 limit_factor=lf, smooth_width=width, step_time_s=time.perf_counter() - t0)
    return state._replace(raw=raw, opt_state=opt_state, history=state.history + (entry,), step=step + 1)


def apply_validation(state: TrainState, cfg: TuneConfig, step_done: int, cost, diverged, **tags) -> TrainState:
    """The validation rules on one run's record, given the validation of ``state.raw`` after
    ``step_done`` steps (``cost``: its robust cost, non-finite counted as inf; ``diverged``: its number
    of diverged samples):

      * the cliff (``backtrack``, in the last continuation segment or at step 0): more divergences
        than the best so far restore the best raw parameters and optimiser state and halve the step
        size (the entry is not ``accepted``);
      * else keep-best: a lower cost than the best (or the first validation) becomes the best (``best``);
      * the plateau criterion (``plateau_patience`` > 0; not for a tagged validation, e.g. the
        homotopy's moved start): a reduction multiplies the step size by ``plateau_factor``
        (``plateau`` 'reduce'), or the run is 'converged'.

    ``tune`` (``validate``) and ``tune_population`` (per member) both apply it.

    Arguments:
      state: the run whose ``raw`` was validated.
      cfg: the run's ``TuneConfig``.
      step_done: the steps done so far.
      cost: the validation's robust cost.
      diverged: its number of diverged samples.
      **tags: extra fields of the validation entry.

    Returns:
      The new state, its validation entry {step, cost, diverged, accepted, best, **tags[, plateau]}
      appended (``state.validation[-1]``); ``state`` is left as it was.
    """
    cost = float(cost)
    cost = cost if math.isfinite(cost) else math.inf
    ndiv = int(diverged)
    entry = dict(step=step_done, cost=cost, diverged=ndiv, accepted=True, best=False, **tags)
    final_segment = step_done == 0 or limit_factor(cfg, step_done - 1) == 1.0
    new = {}
    lr_scale = state.lr_scale
    if cfg.backtrack and final_segment and state.best_step >= 0 and ndiv > state.best_div:
        entry["accepted"] = False  # the cliff: back to the best gains, half the step size
        new.update(raw=state.best_raw, opt_state=state.best_opt)
        lr_scale = float(lr_scale) * 0.5
    elif cost < state.best_cost or state.best_step < 0:
        new.update(best_raw=state.raw, best_opt=state.opt_state, best_cost=cost, best_div=ndiv, best_step=step_done)
        entry["best"] = True
    plateau, pstate = plateau_of(cfg), state.plateau
    if plateau is not None and not tags:
        pstate = plateau.update(pstate, cost)
        if pstate.reduce:
            lr_scale = float(lr_scale) * cfg.plateau_factor
            entry["plateau"] = "reduce"
        elif pstate.converged:
            entry["plateau"] = "converged"
    return state._replace(lr_scale=lr_scale, plateau=pstate, validation=state.validation + (entry,), **new)


def validate(state: TrainState, problem: Problem, cfg: TuneConfig, step_done: int, **tags) -> TrainState:
    """Validate ``state.raw`` (exact laws, the scenario's limits, the fixed validation batch:
    ``problem.val_fn``) after ``step_done`` steps and apply the rules (``apply_validation``: keep the
    best, back off a cliff, watch for a plateau).

    Arguments:
      state: the run to validate.
      problem: what ``make_problem`` built for ``cfg`` (its ``val_fn``).
      cfg: the run's ``TuneConfig``.
      step_done: the steps done so far.
      **tags: extra fields of the validation entry (e.g. the homotopy's ``homotopy=True``).

    Returns:
      The new ``TrainState``; ``state`` is left as it was.
    """
    cost, ndiv = (float(x) for x in problem.val_fn(state.raw))
    return apply_validation(state, cfg, step_done, cost, ndiv, **tags)


def _with_validation(entry: dict, v: dict) -> dict:
    """A step's history entry with its validation ``v`` (val_cost, val_diverged, val_accepted[, plateau])."""
    extra = dict(val_cost=v["cost"], val_diverged=v["diverged"], val_accepted=v["accepted"])
    if "plateau" in v:
        extra["plateau"] = v["plateau"]
    return dict(entry, **extra)


def tune(cfg: TuneConfig, out_dir: Path, *, resume: bool = False, progress: bool = False,
         on_step: Callable[[int], None] | None = None, on_progress: Callable[[dict], None] | None = None,
         processes: dist_.ProcessGroup = dist_.SINGLE) -> TuneResult:
    """Run (or resume) a tuning run; checkpoints go to ``out_dir / 'checkpoint.npz'``.

    ``processes``: a run of several processes (``scvjax.study.distributed``): every process calls
    ``tune`` with the same config; the batches are split over every device of every process
    (``data_parallel``), and only process 0 writes the checkpoint (``out_dir`` must be shared
    for a resume). Every process returns the same result.

    ``on_progress``: called with each history entry (e.g. ``tuning.progress.ProgressBar``, which
    ``python -m tuning`` uses); ``on_step``: called with the number of finished steps.
    ``progress=True`` is a shorthand for a ``ProgressBar`` on stderr.

    Arguments:
      cfg: the run's settings (``TuneConfig``).
      out_dir: the run's folder (str or Path; created): its checkpoint is ``out_dir/checkpoint.npz``.
        ``tune`` writes no gains file and no report (``python -m tuning`` does).
      resume: continue from the checkpoint in ``out_dir`` (written under the same
        ``cfg.fingerprint()``; ``steps`` may be larger than the checkpoint's run).
      progress: show a ``ProgressBar`` on stderr.
      on_step: ``on_step(steps_done)``, after each step (and its checkpoint).
      on_progress: ``on_progress(entry)`` with each step's history entry.
      processes: the ``scvjax.study.distributed.ProcessGroup`` of a multi-process run (default one).

    Returns:
      ``TuneResult``: the returned gains (``params``, the best validated ones with ``keep_best``, the
      start itself when no validation beat it), the start, the exact structure, the history and the
      validations, why and where it stopped or converged.

    Raises:
      ValueError: ``resume`` without a checkpoint, a checkpoint in ``out_dir`` without ``resume``,
        a checkpoint that is unreadable, of other settings or beyond ``steps``, or a problem
        ``make_problem`` refuses.
    """
    # the run is a TrainState passed through validate (the start at step 0, and the homotopy's moved start),
    # then train_step for each step and validate every val_every steps and after the last; here: the
    # checkpoints, the resume, the progress and the stopping rules
    out_dir = Path(out_dir)
    ck_path = out_dir / "checkpoint.npz"
    prob = make_problem(cfg)
    base, opt = prob.base, prob.opt
    state = initial_state(prob.raw0, opt.init(prob.raw0), cfg)
    start = 0
    fp = cfg.fingerprint()
    settings = cfg.settings()
    if resume:
        if not ck_path.exists():
            raise ValueError(f"--resume: no checkpoint at {ck_path}")
        tree, start, meta_hist = ckpt.load(ck_path, checkpoint_tree(state), fingerprint=fp, settings=settings)
        state = _from_checkpoint_tree(tree, state)
        if start > cfg.steps:
            raise ValueError(f"--resume: the checkpoint is at step {start}, beyond --steps {cfg.steps}; "
                             f"pass --steps {start} or more")
        validation = tuple(h["validation"] for h in meta_hist if "validation" in h)
        plateau = plateau_of(cfg)
        # the homotopy's validation of its moved start is no step of the run: the plateau criterion skips it
        state = state._replace(
            history=tuple(h for h in meta_hist if "validation" not in h), validation=validation, step=start,
            plateau=None if plateau is None else plateau.replay(v["cost"] for v in validation if not v.get("homotopy")))
    elif ck_path.exists():
        raise ValueError(f"{ck_path} exists: pass --resume to continue that run, or choose another --out")
    if prob.mesh is not None:  # parameters and optimiser state whole on every device: one compiled step
        put = lambda t: sharding.replicate(t, prob.mesh)
        state = state._replace(raw=put(state.raw), opt_state=put(state.opt_state), best_raw=put(state.best_raw),
                               best_opt=put(state.best_opt))

    bar = None
    if progress:
        from tuning.progress import ProgressBar
        bar = ProgressBar(cfg.steps, initial=start)

    if cfg.keep_best and start == 0:
        state = validate(state, prob, cfg, 0)  # the starting gains are a candidate too
        if cfg.homotopy != "none" and state.validation[-1]["diverged"] >= cfg.val_batch:  # a dead start: move it out
            moved = fixed_gain_twin_start(state.raw, base, np.asarray(prob.val_samples.x0).mean(axis=0), prob.reference)
            if moved is not None:
                raw = moved if prob.mesh is None else sharding.replicate(moved, prob.mesh)
                opt_state = opt.init(raw) if prob.mesh is None else sharding.replicate(opt.init(moved), prob.mesh)
                state = validate(state._replace(raw=raw, opt_state=opt_state), prob, cfg, 0, homotopy=cfg.homotopy)
                state = state._replace(raw=state.best_raw, opt_state=state.best_opt)  # the better of the two starts

    stopped = None
    converged_step = next((v["step"] for v in state.validation if v.get("plateau") == "converged"), None)
    for step in range(start, cfg.steps if converged_step is None else start):
        state = train_step(state, prob, cfg, step)
        done = step + 1
        if cfg.keep_best and (done % cfg.val_every == 0 or done == cfg.steps):
            state = validate(state, prob, cfg, done)
            v = state.validation[-1]
            state = state._replace(history=state.history[:-1] + (_with_validation(state.history[-1], v),))
            if v.get("plateau") == "converged":
                converged_step = done
        entry = state.history[-1]
        if bar is not None:
            bar(entry)
        if on_progress is not None:
            on_progress(entry)
        if int(state.opt_state.notfinite_count) >= cfg.optimizer.max_nonfinite:
            stopped = (f"stopped at step {done}: {cfg.optimizer.max_nonfinite} consecutive non-finite gradients; "
                       + ("the best validated gains are kept" if cfg.keep_best else "the last good gains are kept"))
        finished = stopped or converged_step is not None
        if (done % cfg.checkpoint_every == 0 or done == cfg.steps or finished) and processes.is_writer:
            ckpt.save(ck_path, checkpoint_tree(state), step=done, fingerprint=fp,
                      history=list(state.history) + [dict(validation=v) for v in state.validation], settings=settings)
        if on_step is not None:
            on_step(done)
        if finished:
            break
    if bar is not None:
        bar.close()
    history, validation = list(state.history), list(state.validation)
    # never worse than the start: with keep-best the returned gains are the best validated ones (the
    # start, validated at step 0, when nothing beat it), also after an early stop
    use_best = cfg.keep_best and state.best_step >= 0
    final = state.best_raw if use_best else state.raw
    if prob.mesh is not None:  # host values (replicated on every device, so each process can read them)
        final = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)), final)
    final, est = split_estimator(final)
    back_to_start = returned_start(validation) if use_best else None
    # the start itself, bit for bit (from_raw(to_raw(p)) rounds in the last ulps)
    params = base.params if back_to_start and not cfg.start_jitter else from_raw(final, base.params)
    return TuneResult(params=params, start=base.params, config=base.config,
                      history=history, stopped=stopped, best_step=state.best_step if use_best else None,
                      validation=validation,
                      estimator=None if est is None else dict(kf_q=[float(x) for x in np.asarray(
                          estimator_from_raw(est))]),
                      converged=converged_step is not None, converged_step=converged_step,
                      returned_start=back_to_start,
                      homotopy=homotopy_record(validation, cfg))


def returned_start(validation: list) -> bool:
    """True when the best validation is the start's (the first; no later one, nor the homotopy's
    moved start, beat it). Entries of checkpoints before the ``best`` flag: judged by the step."""
    if not validation:
        return False
    if any("best" in v for v in validation):
        return not any(v.get("best") for v in validation[1:])
    return min(range(len(validation)), key=lambda i: (validation[i]["cost"], i)) == 0


def homotopy_record(validation: list, cfg: TuneConfig) -> Optional[dict]:
    """What the homotopy did (None: the start did not diverge on every validation sample, or no
    validation ran): the method, and the start's and the moved start's validation."""
    if not validation or validation[0]["diverged"] < cfg.val_batch:
        return None
    moved = next((v for v in validation[1:] if v.get("homotopy")), None)
    rec = dict(method=cfg.homotopy, start_cost=validation[0]["cost"], start_diverged=validation[0]["diverged"],
               val_batch=cfg.val_batch)
    if cfg.homotopy == "none":
        return dict(rec, applied=False, note="the start diverges on every validation sample; homotopy 'none'")
    if moved is None:
        return dict(rec, applied=False, note=f"{cfg.homotopy!r} does not apply to this start (the RBF "
                                             "sliding-mode family with w0 tuned only)")
    return dict(rec, applied=True, moved_cost=moved["cost"], moved_diverged=moved["diverged"],
                kept="moved" if moved["best"] else "start")


def never_escaped(res: TuneResult, cfg: TuneConfig) -> bool:
    """True when every validation of the run diverged on every validation sample: the run never
    left the diverged region its start may sit in (the admissible scenario's ``recommended`` does).
    Runs without validations (``keep_best=False``) are never judged so.

    Arguments:
      res: a run's ``TuneResult``.
      cfg: its ``TuneConfig`` (``val_batch``).

    Returns:
      bool.
    """
    return bool(res.validation) and all(v["diverged"] >= cfg.val_batch for v in res.validation)


def tune_with_restarts(cfg: TuneConfig, out_dir: Path, *, restarts: int = 0, resume: bool = False,
                       on_restart: Callable[[int, int], None] | None = None, **kw):
    """``tune``, then while the last run ``never_escaped``, up to ``restarts`` more runs from the same
    start with training seeds ``cfg.seed + k`` (k = 1, 2, ...), run ``k`` in ``out_dir/restart_k``.

    Whether a run escapes depends on its path, not on a setting (docs/results.md: about 1 run in 8
    fails, a different seed for each setting), so a restart is the remedy. With ``resume``, the
    first run resumes from ``out_dir``'s checkpoint and a restart from its own when it has one.
    ``on_restart(k, seed)`` is called before restart ``k``; ``kw`` goes to ``tune``. Returns
    ``(result, config)`` of the last run.

    Arguments:
      cfg: the first run's settings.
      out_dir: the first run's folder; restart k runs in ``out_dir/restart_k``.
      restarts: the most restarts (an int >= 0).
      resume: resume the first run (and every restart that has a checkpoint).
      on_restart: ``on_restart(k, seed)``, before restart k.
      **kw: passed to ``tune`` (progress, on_step, on_progress, processes).

    Returns:
      (``TuneResult``, ``TuneConfig``) of the last run made (the first that escaped, or the last
      restart).

    Raises:
      ValueError: ``restarts`` not an int >= 0, or what ``tune`` raises.
    """
    cc.check_int("restarts", restarts, 0)
    out_dir = Path(out_dir)
    run_cfg = cfg
    for k in range(restarts + 1):
        where = out_dir
        if k:
            run_cfg = dataclasses.replace(cfg, seed=cfg.seed + k)
            where = out_dir / f"restart_{k}"
            if on_restart is not None:
                on_restart(k, run_cfg.seed)
        again = resume if k == 0 else (where / "checkpoint.npz").exists()
        res = tune(run_cfg, where, resume=again, **kw)
        if not never_escaped(res, run_cfg):
            break
    return res, run_cfg


class PopulationResult(NamedTuple):
    """A population run (``tune_population``): every member's result, the best member and the spread."""

    members: list      # TuneResult of each member (member k: training seed cfg.seed + k)
    configs: list      # the TuneConfig of each member
    best: int          # index of the best member: the lowest selection cost (ties: the first)
    spread: Optional[dict]  # {'best', 'median', 'worst'} of the selection costs (None without keep_best)
    selection_costs: Optional[list] = None  # (K,) each member's returned gains validated on one common batch
    #                                         (the first member's), exact laws
    start_cost: Optional[float] = None  # the start on that batch; when no member beats it, the best member's
    #                                     result is the start (returned_start)


def member_configs(cfg: TuneConfig, population: int, start_jitter: float = 0.0) -> list:
    """The members of a population of ``population``: ``cfg`` with training seeds cfg.seed + k; members
    k >= 1 start jittered by ``start_jitter`` (``TuneConfig.start_jitter``, drawn from their seed) when
    it is > 0, member 0 from ``cfg``'s own start.

    Arguments:
      cfg: the population's settings.
      population: K, the number of members (an int >= 1).
      start_jitter: the std of the raw-parameter perturbation of members 1..K-1 (>= 0).

    Returns:
      list of K ``TuneConfig``.

    Raises:
      ValueError: ``population`` < 1 or ``start_jitter`` not a finite number >= 0.
    """
    cc.check_int("population (--population)", population, 1)
    cc.check_number("start_jitter (--start-jitter)", start_jitter, lo=0.0, strict=False)
    return [dataclasses.replace(cfg, seed=cfg.seed + k, **({"start_jitter": start_jitter} if k and start_jitter else {}))
            for k in range(population)]


def member_mesh(population: int):
    """A 1-D mesh over the local devices for a population's member axis: the largest device count that
    divides ``population``; None when that is one device (the members then run on the default device).

    Arguments:
      population: the number of members K.

    Returns:
      a ``jax.sharding.Mesh`` or None.
    """
    return mesh_dividing(population)


def mesh_dividing(n: int):
    """A 1-D mesh over the largest number of local devices that divides ``n`` (a flat batch of ``n``
    samples); None for one device."""
    devs = jax.local_devices()
    d = max(d for d in range(1, len(devs) + 1) if n % d == 0)
    return None if d == 1 else sharding.sample_mesh(devs[:d])


def flat_batch(trees, mesh=None):
    """K batches of ``Samples`` (or any pytrees of arrays with a leading batch axis) as one flat batch,
    member after member (``population_training_loss``), split over ``mesh``'s devices (None: on the host)."""
    cat = jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *trees)
    return cat if mesh is None else sharding.shard_batch(cat, mesh)


# The members' parameters and optimiser states cross the step as host (NumPy) arrays, stacked and
# unstacked on the host: the step's outputs are arrays committed to the device mesh, and fed back as they
# are they would change the step's input shardings after the first step, so that jit compiled the step
# (and the validation) a second time, at step 2 (about 25 s on the admissible defaults). Host arrays
# give every call the same, unspecified, input shardings, and the values are the same to the bit.
def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def _unstack(tree, n):
    host = jax.tree_util.tree_map(np.asarray, tree)
    return [jax.tree_util.tree_map(lambda x: x[k], host) for k in range(n)]


def tune_population(cfg: TuneConfig, population: int, *, start_jitter: float = 0.0,
                    on_progress: Callable[[int, dict], None] | None = None) -> PopulationResult:
    """K = ``population`` members (training seeds cfg.seed + k, their own training and validation
    batches) advanced together: one jitted program per step computes every member's loss, gradient
    and optimiser update, and one program validates them all. The members' closed loops run as one
    flat batch of K x batch samples with per-sample controller parameters, split over the local
    devices (``population_training_loss``; with ``tune_estimator``, whose filter design differs per
    member, a vmap over the members, split over the devices by ``member_mesh``). Each member
    keeps its own keep-best, backtrack, plateau and homotopy bookkeeping exactly as ``tune`` does,
    so member k's result equals ``tune(member_configs(cfg, K)[k], ...)`` up to rounding; a member
    that converged or stopped is frozen while the others go on. The members' validation batches
    differ, so their returned gains are compared on one batch, the first member's (``selection_costs``),
    and so is the start: never worse than the start, when no member beats it there the best member's
    result is the start. Returns every member, the best and the spread of the selection costs.
    ``data_parallel`` is not used (the samples are always split over the devices that divide them),
    and a population writes no checkpoint (it is not resumable).

    Arguments:
      cfg: the population's settings (member k: ``member_configs(cfg, population, start_jitter)[k]``).
      population: K, the number of members (an int >= 1).
      start_jitter: std of the start's raw-parameter perturbation of members k >= 1 (>= 0).
      on_progress: ``on_progress(k, entry)`` with member k's history entry of each step.

    Returns:
      ``PopulationResult``.

    Raises:
      ValueError: as ``member_configs`` and ``make_problem``.
    """
    cfgs = member_configs(cfg, population, start_jitter)
    K = len(cfgs)
    probs = [make_problem(dataclasses.replace(c, data_parallel=False)) for c in cfgs]
    p0 = probs[0]
    base, opt = p0.base, p0.opt

    def update(g, opt_state, raw, lr_scale):
        updates, opt_state = opt.update(g, opt_state, raw)
        updates = jax.tree_util.tree_map(lambda u: u * lr_scale, updates)
        gnorm = optax.tree.norm(g) if hasattr(optax, "tree") and hasattr(optax.tree, "norm") else optax.global_norm(g)
        return optax.apply_updates(raw, updates), opt_state, gnorm

    if ESTIMATOR not in p0.raw0:
        # one flat batch of K x batch closed loops, the samples split over the devices (population_training_loss)
        t_mesh, v_mesh = mesh_dividing(K * cfg.batch), mesh_dividing(K * cfg.val_batch)
        # the flat batch's block: K x batch rollouts over t_mesh's devices (block_size)
        train_sim = training_sim(cfgs[0], K * cfg.batch // (1 if t_mesh is None else sharding.size(t_mesh)))
        statics = dict(config=p0.train_config, sim=train_sim, obj=p0.objective, precision=p0.precision)

        def step_fn(raws, samples, opt_states, lr_scales, scale, lf, width):
            def total(raws):
                losses, terms = population_training_loss(raws, base.params, samples, p0.reference, scale, lf, width,
                                                          members=K, mesh=t_mesh, **statics)
                return jnp.sum(losses), (losses, terms)
            (_, (losses, terms)), g = jax.value_and_grad(total, has_aux=True)(raws)
            new_raw, new_opt, gnorm = jax.vmap(update)(g, opt_states, raws, lr_scales)
            return new_raw, new_opt, gnorm, losses, jax.tree_util.tree_map(
                lambda a: a.reshape((K, -1) + a.shape[1:]), terms)

        step_all = jax.jit(step_fn)
        val_all = jax.jit(lambda raws, samples: population_validation_cost(
            raws, base.params, samples, p0.reference, members=K, config=base.config, sim=p0.eval_sim,
            obj=p0.objective, mesh=v_mesh))
        stack_params, stack_batches, stack_val = (_stack, (lambda t: flat_batch(t, t_mesh)),
                                                   (lambda t: flat_batch(t, v_mesh)))
    else:  # a tuned estimator: one filter design per member, so a vmap over members (split over the devices)
        mesh = member_mesh(K)
        stack = _stack if mesh is None else (lambda trees: sharding.shard_batch(
            jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees), mesh))
        statics = dict(config=p0.train_config, sim=p0.train_sim, obj=p0.objective, mesh=None, precision=p0.precision)

        def member_step(raw, samples, opt_state, lr_scale, scale, lf, width):
            (loss, terms), g = jax.value_and_grad(training_loss, has_aux=True)(
                raw, base.params, samples, p0.reference, scale, lf, width, **statics)
            return update(g, opt_state, raw, lr_scale) + (loss, terms)

        step_all = jax.jit(jax.vmap(member_step, in_axes=(0, 0, 0, 0, None, None, None)))
        val_all = jax.jit(jax.vmap(lambda raw, samples: validation_cost(
            raw, base.params, samples, p0.reference, config=base.config, sim=p0.eval_sim, obj=p0.objective)))
        stack_params = stack_batches = stack_val = stack
    val_samples = stack_val([p.val_samples for p in probs])

    states = [initial_state(p.raw0, opt.init(p.raw0), c) for p, c in zip(probs, cfgs)]  # one TrainState per member
    active = [True] * K
    stopped = [None] * K
    conv_step = [None] * K

    def validate_members(members, step_done, **tags):
        out = val_all(stack_params([s.raw for s in states]), val_samples)
        costs, divs = np.asarray(out[0]), np.asarray(out[1])
        for k in members:  # tune's validation rules, per member
            states[k] = apply_validation(states[k], cfgs[k], step_done, costs[k], divs[k], **tags)

    if cfg.keep_best:
        validate_members(range(K), 0)
        dead = [k for k in range(K) if cfg.homotopy != "none" and states[k].validation[0]["diverged"] >= cfg.val_batch]
        moved = {k: fixed_gain_twin_start(states[k].raw, base, np.asarray(probs[k].val_samples.x0).mean(axis=0),
                                          p0.reference) for k in dead}
        moved = {k: m for k, m in moved.items() if m is not None}
        if moved:
            for k, m in moved.items():
                states[k] = states[k]._replace(raw=m, opt_state=opt.init(m))
            validate_members(sorted(moved), 0, homotopy=cfg.homotopy)
            for k in moved:
                states[k] = states[k]._replace(raw=states[k].best_raw, opt_state=states[k].best_opt)
        for k in range(K):  # converged at the start already (a plateau of patience 1 on an infinite cost)
            if any(v.get("plateau") == "converged" for v in states[k].validation):
                conv_step[k], active[k] = 0, False

    for step in range(cfg.steps):
        if not any(active):
            break
        t0 = time.perf_counter()
        lf, width = limit_factor(cfg, step), smooth_width(cfg, step)
        new_raw, new_opt, gnorm, loss, terms = step_all(
            stack_params([s.raw for s in states]), stack_batches([_batch(p, s, cfg, step) for p, s in zip(probs, states)]),
            stack_params([s.opt_state for s in states]), jnp.asarray([s.lr_scale for s in states]),
            jnp.asarray(anneal_scale(cfg, step)), jnp.asarray(lf), jnp.asarray(width))
        jax.block_until_ready(new_raw)
        dt = time.perf_counter() - t0
        new_raw, new_opt = _unstack(new_raw, K), _unstack(new_opt, K)
        gnorm, loss = np.asarray(gnorm), np.asarray(loss)
        done = step + 1
        members = [k for k in range(K) if active[k]]
        for k in members:
            g, l_ = float(gnorm[k]), float(loss[k])
            t = jax.tree_util.tree_map(lambda x: x[k], terms)
            entry = dict(step=step, loss=l_ if np.isfinite(l_) else None,
                         tracking=float(jnp.mean(t.tracking)), effort=float(jnp.mean(t.effort)),
                         chattering=float(jnp.mean(t.chattering)), excess=float(jnp.mean(t.excess)),
                         state=float(jnp.mean(t.state)), diverged=int(jnp.sum(t.diverged)),
                         grad_norm=g if np.isfinite(g) else None,
                         skipped=not (np.isfinite(g) and np.isfinite(l_)),
                         total_skipped=int(new_opt[k].total_notfinite), limit_factor=lf, smooth_width=width,
                         step_time_s=dt)
            states[k] = states[k]._replace(raw=new_raw[k], opt_state=new_opt[k], history=states[k].history + (entry,),
                                           step=done)
        if cfg.keep_best and (done % cfg.val_every == 0 or done == cfg.steps):
            validate_members(members, done)
            for k in members:
                v = states[k].validation[-1]
                states[k] = states[k]._replace(history=states[k].history[:-1] + (
                    _with_validation(states[k].history[-1], v),))
                if v.get("plateau") == "converged":
                    conv_step[k], active[k] = done, False
        for k in members:
            if int(states[k].opt_state.notfinite_count) >= cfg.optimizer.max_nonfinite:
                stopped[k] = (f"stopped at step {done}: {cfg.optimizer.max_nonfinite} consecutive non-finite "
                              f"gradients; " + ("the best validated gains are kept" if cfg.keep_best
                                                else "the last good gains are kept"))
                active[k] = False
            if on_progress is not None:
                on_progress(k, states[k].history[-1])

    results = []
    for k, s in enumerate(states):
        use_best = cfg.keep_best and s.best_step >= 0
        final, est = split_estimator(s.best_raw if use_best else s.raw)
        validation = list(s.validation)
        back = returned_start(validation) if use_best else None
        results.append(TuneResult(
            params=base.params if back and not cfgs[k].start_jitter else from_raw(final, base.params),
            start=base.params, config=base.config,
            history=list(s.history), stopped=stopped[k], best_step=s.best_step if use_best else None,
            validation=validation,
            estimator=None if est is None else dict(kf_q=[float(x) for x in np.asarray(estimator_from_raw(est))]),
            converged=conv_step[k] is not None, converged_step=conv_step[k], returned_start=back,
            homotopy=homotopy_record(validation, cfgs[k])))
    if not cfg.keep_best:
        return PopulationResult(members=results, configs=cfgs, best=0, spread=None, selection_costs=None,
                                start_cost=None)
    # the members' validation batches differ (val_seed + their seed): they are compared, and the start with
    # them, on one batch, the first member's (the base seed's), under the exact laws
    common = stack_val([p0.val_samples] * K)
    costs = np.asarray(val_all(stack_params([s.best_raw for s in states]), common)[0])
    score = [float(c) if math.isfinite(float(c)) else math.inf for c in costs]
    best = int(np.argmin(score))
    start_cost = results[0].validation[0]["cost"]  # the start on that batch: the first member's step-0 validation
    if not score[best] < start_cost:  # never worse than the start: no member beat it
        r = results[best]
        first = base.params if not cfgs[0].start_jitter else from_raw(split_estimator(probs[0].raw0)[0], base.params)
        results[best] = r._replace(params=first, returned_start=True, best_step=0)
    return PopulationResult(members=results, configs=cfgs, best=best,
                            spread=dict(best=float(np.min(score)), median=float(np.median(score)),
                                        worst=float(np.max(score))),
                            selection_costs=score, start_cost=start_cost)

"""The tuner's optimiser: an optax chain built from one typed, static config (``OptimizerConfig``).

  clip_by_global_norm(clip_norm) -> adam(schedule), wrapped in ``optax.apply_if_finite`` so a
  non-finite gradient skips its step (counted in the state); ``max_nonfinite`` in a row stop the
  run (``tuning.train``). The schedule is a linear warm-up over ``warmup`` steps and a cosine
  decay to 0.1 x ``learning_rate`` at the last step, or a constant rate.
"""
from __future__ import annotations

import dataclasses

import optax

from scvjax import validation as cc

SCHEDULES = ("cosine", "constant")
FIELDS = ("learning_rate", "schedule", "warmup", "clip_norm", "max_nonfinite")


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """The tuner's optimiser (module docstring): adam with gradient clipping and a schedule,
    skipping non-finite steps.

    Static settings of ``TuneConfig.optimizer``; checked on construction (``ValueError`` naming the
    field: learning_rate and clip_norm finite and > 0, warmup >= 0, max_nonfinite >= 1, a known
    schedule).
    """

    learning_rate: float = 0.03   # peak step size of adam (in raw-parameter units: log-gains, ...)
    schedule: str = "cosine"      # 'cosine' (warm-up then cosine decay) or 'constant'
    warmup: int = 5               # steps of linear warm-up from 0 (cosine only)
    clip_norm: float = 1.0        # clip the gradient to this global norm
    max_nonfinite: int = 10       # consecutive non-finite gradients that stop the run

    def __post_init__(self):
        cc.check_number("OptimizerConfig.learning_rate", self.learning_rate)
        cc.check_number("OptimizerConfig.clip_norm", self.clip_norm)
        cc.check_int("OptimizerConfig.warmup", self.warmup, 0)
        cc.check_int("OptimizerConfig.max_nonfinite", self.max_nonfinite, 1)
        cc.check_option("OptimizerConfig.schedule", self.schedule, SCHEDULES)

    def learning_rate_schedule(self, steps: int) -> optax.Schedule:
        """The step size per step of a run of ``steps`` steps.

        Arguments:
          steps: the run's budget (the cosine decay ends at max(steps, warmup + 1)).

        Returns:
          ``optax.Schedule``: 'cosine': linear warm-up from 0 over ``warmup`` steps to
          ``learning_rate``, then cosine decay to 0.1 ``learning_rate``; 'constant': ``learning_rate``.
        """
        if self.schedule == "cosine":
            return optax.warmup_cosine_decay_schedule(0.0, self.learning_rate, self.warmup,
                                                      max(steps, self.warmup + 1), end_value=0.1 * self.learning_rate)
        return optax.constant_schedule(self.learning_rate)

    def build(self, steps: int) -> optax.GradientTransformation:
        """The optax transformation of a run of ``steps`` steps.

        Arguments:
          steps: the run's budget (the schedule's length).

        Returns:
          ``optax.apply_if_finite(chain(clip_by_global_norm(clip_norm), adam(schedule)))``; its state
          counts the non-finite steps (``notfinite_count``, ``total_notfinite``).
        """
        return optax.apply_if_finite(
            optax.chain(optax.clip_by_global_norm(self.clip_norm), optax.adam(self.learning_rate_schedule(steps))),
            max_consecutive_errors=self.max_nonfinite + 1)

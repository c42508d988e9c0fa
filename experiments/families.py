"""The controller families the comparison studies tune, each with its documented start.

  rbf    the RBF adaptive sliding-mode controller (eqs. 17-37), from the ``recommended`` preset
  fixed  the same sliding-mode controller with a fixed gamma (Fig. 11), from ``recommended_no_rbf``
  lqr    LQR with integral action on depth (``scvjax.control.lqr``), from Bryson's rule (preset ``lqr``)
  pid    cascade PID with anti-windup (``scvjax.control.pid``), from loop separation (preset ``pid``)
  rbf_<law>  the RBF SMC with a robust adaptive law (``scvjax.control.presets.with_adaptive_law``: sigma, e,
         dead_zone, projection, freeze), from ``recommended_<law>``

Used by ``experiments.compare_controllers`` and ``experiments.pareto``; the budget modes and the
convergence record below by them and ``experiments.frontier`` too.

Budget modes (``--budget-mode``) of the three studies:

  converged  (the default) every family (every weighting, every cell) is tuned until the tuner's
             plateau criterion declares it converged (``tuning.train.Plateau``, ``--patience P``:
             P validations, every 5 steps, without a 0.1 % improvement of the validation cost halve
             the step size; after 2 halvings without one the run is converged), with a step budget
             ``--max-steps`` (default ``CONVERGED_MAX_STEPS``) as a guard. A run that reaches the
             guard unconverged is reported as "budget, not converged", never silently.
  equal      the former mode: the same budget for every family (compare_controllers: the same
             wall-clock seconds of tuning steps; pareto and frontier: the same number of steps),
             the convergence test off, so that the whole budget is used.

The step budget is not neutral: the tuner's learning-rate schedule (warm-up, cosine decay), the
annealing of the switching surrogate and of the saturation surrogate span the whole budget
(``TuneConfig.steps``), so a run converged at step 100 of a 300-step guard stopped with those
schedules a third of the way along.
"""
from __future__ import annotations

LAWS = ("sigma", "e", "dead_zone", "projection", "freeze")
FAMILY_STARTS = {"rbf": "recommended", "fixed": "recommended_no_rbf", "lqr": "lqr", "pid": "pid",
                 **{f"rbf_{law}": f"recommended_{law}" for law in LAWS}}
LABELS = {"rbf": "RBF adaptive SMC", "fixed": "fixed-gain SMC", "lqr": "LQR + integral", "pid": "cascade PID",
          **{f"rbf_{law}": f"RBF SMC + {law.replace('_', ' ')}" for law in LAWS}}
COLORS = {"rbf": "C0", "fixed": "C1", "lqr": "C2", "pid": "C3",
          **{f"rbf_{law}": f"C{4 + i}" for i, law in enumerate(LAWS)}}


BUDGET_MODES = ("converged", "equal")
# the guard of the converged mode: the committed converged runs of python -m tuning (budget 200) needed
# 60-145 steps (docs/figures/sensed/*/report.json: converged_step); the plateau criterion replayed on the
# validation costs of the equal-budget runs (docs/figures/controllers/*/*/history.json; a replay only, those
# runs had no step-size reductions) converges at 75-125 steps where it does at all, and the admissible LQR and
# PID still improved at their last steps (137 and 118): 300 is twice the largest committed converged step
CONVERGED_MAX_STEPS = 300


def default_patience() -> int:
    """The patience of ``python -m tuning`` (validations without a 0.1 % improvement before the step size
    is halved), so that a study's converged run is what that command would call converged."""
    from tuning.__main__ import DEFAULT_PATIENCE
    return DEFAULT_PATIENCE


def add_budget_arguments(ap, *, equal_budget: str) -> None:
    """--budget-mode, --max-steps and --patience (``equal_budget``: how the equal mode budgets, a phrase of
    the help, e.g. 'the same --budget-s seconds of tuning steps for every family')."""
    ap.add_argument("--budget-mode", choices=BUDGET_MODES, default="converged",
                    help=f"converged (the default): tune until the tuner's plateau criterion declares convergence "
                         f"(--patience), with --max-steps as a guard; a run that reaches the guard unconverged is "
                         f"reported as 'budget, not converged'. equal: {equal_budget}, the convergence test off "
                         "(the former mode)")
    ap.add_argument("--max-steps", type=int, default=None, metavar="N",
                    help=f"converged mode: the guard, the most tuning steps of a run (default {CONVERGED_MAX_STEPS})")
    ap.add_argument("--patience", type=int, default=None, metavar="P",
                    help="converged mode: P validations (every 5 steps) without a 0.1 %% improvement of the best "
                         "validation cost halve the step size; after 2 halvings without one the run is converged "
                         "(default 3, as python -m tuning)")


def check_budget_arguments(args, ap, equal_flags, val_every: int = 5) -> None:
    """Flags of the other mode are refused (never ignored silently); the converged mode's defaults filled in.
    ``equal_flags``: {attribute: flag} of the equal mode's own flags (None when not given); ``val_every``:
    the steps between validations of the converged runs (the patience must fit the guard)."""
    if args.budget_mode == "converged":
        for attr, flag in equal_flags.items():
            if getattr(args, attr) is not None:
                ap.error(f"{flag}: a setting of the equal-budget mode; pass --budget-mode equal with it (the default "
                         f"mode tunes to convergence, with --max-steps as its guard)")
        if args.max_steps is None:
            args.max_steps = CONVERGED_MAX_STEPS
        if args.patience is None:
            args.patience = default_patience()
        if args.max_steps < 1:
            ap.error(f"--max-steps: must be >= 1, got {args.max_steps}")
        if args.patience < 1:
            ap.error(f"--patience: must be >= 1 in the converged mode (0 switches the convergence test off: use "
                     f"--budget-mode equal), got {args.patience}")
        if args.patience * val_every > args.max_steps:
            ap.error(f"--patience: {args.patience} validations every {val_every} steps is longer than the guard of "
                     f"--max-steps {args.max_steps}")
    else:
        for attr, flag in (("max_steps", "--max-steps"), ("patience", "--patience")):
            if getattr(args, attr) is not None:
                ap.error(f"{flag}: a setting of the converged mode; the equal-budget mode runs its whole budget with "
                         f"the convergence test off (drop {flag}, or drop --budget-mode equal)")


def convergence_record(res, cfg, wall_s: float) -> dict:
    """What a tuning run (``tuning.train.TuneResult`` of ``cfg``) says about its convergence: converged,
    the step, the steps it ran, its guard, its wall time, and ``status``, one plain phrase for tables."""
    used = len(res.history)
    rec = dict(converged=bool(res.converged), converged_step=res.converged_step, steps_used=used,
               max_steps=cfg.steps, plateau_patience=cfg.plateau_patience, tune_wall_s=wall_s,
               stopped=res.stopped)
    rec["status"] = status_text(rec)
    return rec


def status_text(rec) -> str:
    """'converged at step N', 'budget, not converged', 'stopped early, not converged' or, with the convergence
    test off (the equal-budget mode), 'not tested (equal budget)'."""
    if rec.get("converged"):
        return f"converged at step {rec['converged_step']}"
    if rec.get("stopped"):
        return "stopped early (non-finite gradients), not converged"
    if not rec.get("plateau_patience"):
        return "not tested (equal budget)"
    return "budget, not converged"


def unconverged(records: dict) -> list:
    """The names whose record (``convergence_record``) had the convergence test on and did not converge."""
    return [k for k, r in records.items() if r.get("plateau_patience") and not r.get("converged")]


def start_preset(family: str, sc):
    """The documented start of a family; LQR / PID get the scenario's amplitude limits for anti-windup."""
    import jax.numpy as jnp
    import scvjax
    pre = scvjax.get_preset(FAMILY_STARTS[family])
    if family in ("lqr", "pid") and sc.actuators:
        pre = pre._replace(params=pre.params._replace(u_max=jnp.asarray(sc.u_max, float)))
    return pre


def parse_families(text: str, parser) -> list:
    """The families named in a comma-separated ``--families`` value (a parser error otherwise)."""
    fams = [f.strip() for f in text.split(",") if f.strip()]
    bad = [f for f in fams if f not in FAMILY_STARTS]
    if bad or not fams:
        parser.error(f"--families: unknown {bad}; expected some of {','.join(FAMILY_STARTS)}")
    return fams

"""Gradient-based tuning of the controller's gains through the whole closed loop (optax).

``tune(cfg, out_dir)`` optimises the raw parameters of ``tuning.parameterization`` on the
robust objective of ``tuning.objective`` over batches of uncertainty samples, with

  * the smooth switching surrogate ``cfg.surrogate`` ('tanh' or 'sat') whose width is the
    tuned boundary layer times a factor annealed linearly from ``anneal[0]`` to ``anneal[1]``;
    every evaluation (the report) uses the preset's exact law;
  * ``jax.checkpoint`` on blocks of the scan (memory ~ sqrt(T)), gradient clipping by global
    norm, ``optax.apply_if_finite`` (a non-finite step is skipped and counted; ``max_nonfinite``
    in a row stop the run with its last good gains saved), a warm-up + cosine schedule;
  * training samples redrawn every ``resample_every`` steps from fold_in(seed, step // k), so a
    resumed run sees exactly the samples an uninterrupted one would;
  * an atomic, checksummed checkpoint every ``checkpoint_every`` steps (``tuning.checkpoint``).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from pathlib import Path
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

import scvjax
from scvjax.uncertainty import UncertaintySpec, sample_scenarios
from tuning import checkpoint as ckpt
from tuning.objective import ObjectiveConfig, robust_loss
from tuning.parameterization import DEFAULT_MASK, TUNABLE, from_raw, to_raw, validate_mask

SCHEDULES = ("cosine", "constant")
SURROGATES = ("tanh", "sat")
DEFAULT_TUNE_SPEC = dict(cx0_rel=(-0.1, 0.1), planing_fraction=(0.0, 0.1), x0_halfwidth=(1.0, 0.0, 0.5, 0.0))


def _tuplify(d):
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    preset: str = "recommended"
    steps: int = 60
    batch: int = 16
    horizon: float = 10.0
    dt: float = 1.0e-3
    seed: int = 0
    learning_rate: float = 0.03
    schedule: str = "cosine"
    warmup: int = 5
    clip_norm: float = 1.0
    surrogate: str = "tanh"
    anneal: tuple = (2.0, 1.0)
    resample_every: int = 10
    checkpoint_every: int = 5
    tune: tuple = tuple(f for f in TUNABLE if DEFAULT_MASK[f])
    spec: dict = dataclasses.field(default_factory=lambda: dict(DEFAULT_TUNE_SPEC))
    objective: dict = dataclasses.field(default_factory=dict)
    holdout: int = 256
    holdout_seed: int = 1_000_003
    max_nonfinite: int = 10
    remat: bool = True            # jax.checkpoint on sqrt(T)-step blocks (memory ~ sqrt(T))

    def __post_init__(self):
        def posint(f, lo=1):
            val = getattr(self, f)
            if isinstance(val, bool) or not isinstance(val, int) or val < lo:
                raise ValueError(f"TuneConfig.{f}: must be an int >= {lo}, got {val!r}")
        for f in ("steps", "batch", "resample_every", "checkpoint_every", "holdout", "max_nonfinite"):
            posint(f)
        posint("warmup", 0)
        posint("seed", 0)
        posint("holdout_seed", 0)
        for f in ("horizon", "dt", "learning_rate", "clip_norm"):
            val = getattr(self, f)
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val) or val <= 0:
                raise ValueError(f"TuneConfig.{f}: must be a finite number > 0, got {val!r}")
        if self.preset not in scvjax.PRESETS:
            raise ValueError(f"TuneConfig.preset: unknown preset {self.preset!r}; expected one of {tuple(scvjax.PRESETS)}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"TuneConfig.schedule: unknown option {self.schedule!r}; expected one of {SCHEDULES}")
        if not isinstance(self.remat, bool):
            raise ValueError(f"TuneConfig.remat: must be a bool, got {self.remat!r}")
        if self.surrogate not in SURROGATES:
            raise ValueError(f"TuneConfig.surrogate: unknown option {self.surrogate!r}; expected one of {SURROGATES}")
        a = self.anneal
        if not (isinstance(a, tuple) and len(a) == 2 and all(isinstance(x, (int, float)) and math.isfinite(x) and x > 0
                                                            for x in a)):
            raise ValueError(f"TuneConfig.anneal: must be a (start, end) tuple of numbers > 0, got {a!r}")
        if not isinstance(self.tune, tuple) or not self.tune:
            raise ValueError(f"TuneConfig.tune: must be a non-empty tuple of field names, got {self.tune!r}")
        validate_mask({f: True for f in self.tune})
        if not isinstance(self.spec, dict):
            raise ValueError("TuneConfig.spec: must be a mapping of UncertaintySpec fields")
        try:
            UncertaintySpec(**_tuplify(self.spec))
        except TypeError as e:
            raise ValueError(f"TuneConfig.spec: {e}") from None
        if not isinstance(self.objective, dict):
            raise ValueError("TuneConfig.objective: must be a mapping of ObjectiveConfig fields")
        try:
            ObjectiveConfig(**_tuplify(self.objective))
        except TypeError as e:
            raise ValueError(f"TuneConfig.objective: {e}") from None
        scvjax.SimConfig(dt=self.dt, horizon=self.horizon)  # validates dt/horizon

    @property
    def uncertainty(self) -> UncertaintySpec:
        return UncertaintySpec(**_tuplify(self.spec))

    @property
    def objective_config(self) -> ObjectiveConfig:
        return ObjectiveConfig(**_tuplify(self.objective))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["tune"] = list(self.tune)
        d["anneal"] = list(self.anneal)
        return d

    @classmethod
    def from_dict(cls, d: dict, *, source: str = "config") -> "TuneConfig":
        if not isinstance(d, dict):
            raise ValueError(f"{source}: expected a JSON object")
        names = {f.name for f in dataclasses.fields(cls)}
        for k in d:
            if k not in names:
                raise ValueError(f"{source}.{k}: unknown key (expected some of {sorted(names)})")
        d = dict(d)
        for k in ("tune", "anneal"):
            if k in d and isinstance(d[k], list):
                d[k] = tuple(d[k])
        return cls(**d)

    def fingerprint(self) -> str:
        d = self.to_dict()
        d.pop("holdout")
        d.pop("holdout_seed")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def block_size(n_steps: int) -> int:
    """The divisor of n_steps closest to sqrt(n_steps): memory ~ T/b + b is smallest there."""
    r = math.sqrt(n_steps)
    divs = [d for d in range(1, int(r) + 2) if n_steps % d == 0]
    divs += [n_steps // d for d in divs]
    return min(divs, key=lambda d: abs(d - r))


class TuneResult(NamedTuple):
    params: scvjax.ControllerParams  # tuned gains
    start: scvjax.ControllerParams   # starting gains
    config: scvjax.ControllerConfig  # the preset's exact structure
    history: list
    stopped: Optional[str]           # reason if the run stopped early, else None


def training_sim(cfg: TuneConfig) -> scvjax.SimConfig:
    n = scvjax.SimConfig(dt=cfg.dt, horizon=cfg.horizon).n_steps
    return scvjax.SimConfig(dt=cfg.dt, horizon=cfg.horizon, record=False, checkpoint=cfg.remat,
                            record_every=block_size(n))


def make_problem(cfg: TuneConfig):
    """(base preset, raw0, loss_fn(raw, scenarios, scale), optimiser, sampler)."""
    base = scvjax.get_preset(cfg.preset)
    mask = {f: f in cfg.tune for f in TUNABLE}
    raw0 = to_raw(base.params, mask)
    train_cfg = dataclasses.replace(base.config, switching=cfg.surrogate)
    sim = training_sim(cfg)
    obj = cfg.objective_config

    def loss_fn(raw, scenarios, scale):
        p = from_raw(raw, base.params)
        p = p._replace(boundary_layer=p.boundary_layer * scale)
        return robust_loss(p, scenarios, config=train_cfg, sim=sim, obj=obj)

    if cfg.schedule == "cosine":
        lr = optax.warmup_cosine_decay_schedule(0.0, cfg.learning_rate, cfg.warmup, max(cfg.steps, cfg.warmup + 1),
                                                end_value=0.1 * cfg.learning_rate)
    else:
        lr = optax.constant_schedule(cfg.learning_rate)
    opt = optax.apply_if_finite(optax.chain(optax.clip_by_global_norm(cfg.clip_norm), optax.adam(lr)),
                                max_consecutive_errors=cfg.max_nonfinite + 1)
    key = jax.random.PRNGKey(cfg.seed)
    spec = cfg.uncertainty

    def sampler(step):
        return sample_scenarios(jax.random.fold_in(key, step // cfg.resample_every), cfg.batch, spec)
    return base, raw0, loss_fn, opt, sampler


def anneal_scale(cfg: TuneConfig, step: int) -> float:
    a0, a1 = cfg.anneal
    frac = step / max(cfg.steps - 1, 1)
    return a0 + (a1 - a0) * frac


def tune(cfg: TuneConfig, out_dir: Path, *, resume: bool = False, progress: bool = True,
         on_step: Callable[[int], None] | None = None) -> TuneResult:
    """Run (or resume) a tuning run; checkpoints go to ``out_dir / 'checkpoint.npz'``."""
    out_dir = Path(out_dir)
    ck_path = out_dir / "checkpoint.npz"
    base, raw0, loss_fn, opt, sampler = make_problem(cfg)
    raw = raw0
    opt_state = opt.init(raw0)
    history: list = []
    start = 0
    fp = cfg.fingerprint()
    if resume:
        if not ck_path.exists():
            raise ValueError(f"--resume: no checkpoint at {ck_path}")
        tree, start, history = ckpt.load(ck_path, {"raw": raw, "opt": opt_state}, fingerprint=fp)
        raw = jax.tree_util.tree_map(jnp.asarray, tree["raw"])
        opt_state = jax.tree_util.tree_map(jnp.asarray, tree["opt"])
    elif ck_path.exists():
        raise ValueError(f"{ck_path} exists: pass --resume to continue that run, or choose another --out")

    vg = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))

    @jax.jit
    def update(g, opt_state, raw):
        updates, opt_state = opt.update(g, opt_state, raw)
        return optax.apply_updates(raw, updates), opt_state

    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=cfg.steps, initial=start, desc="tuning", unit="step", dynamic_ncols=True)
    stopped = None
    for step in range(start, cfg.steps):
        t0 = time.perf_counter()
        scen = sampler(step)
        (loss, terms), g = vg(raw, scen, jnp.asarray(anneal_scale(cfg, step)))
        gnorm = optax.tree.norm(g) if hasattr(optax, "tree") and hasattr(optax.tree, "norm") else optax.global_norm(g)
        raw, opt_state = update(g, opt_state, raw)
        jax.block_until_ready(raw)
        skipped = not bool(jnp.isfinite(gnorm)) or not bool(jnp.isfinite(loss))
        history.append(dict(step=step, loss=float(loss) if np.isfinite(float(loss)) else None,
                            tracking=float(jnp.mean(terms.tracking)), effort=float(jnp.mean(terms.effort)),
                            chattering=float(jnp.mean(terms.chattering)), excess=float(jnp.mean(terms.excess)),
                            state=float(jnp.mean(terms.state)), diverged=int(jnp.sum(terms.diverged)),
                            grad_norm=float(gnorm) if np.isfinite(float(gnorm)) else None,
                            skipped=skipped, total_skipped=int(opt_state.total_notfinite),
                            step_time_s=time.perf_counter() - t0))
        if bar is not None:
            bar.set_postfix(loss=f"{float(loss):.4g}", gnorm=f"{float(gnorm):.3g}", div=int(jnp.sum(terms.diverged)))
            bar.update(1)
        done = step + 1
        if int(opt_state.notfinite_count) >= cfg.max_nonfinite:
            stopped = (f"stopped at step {done}: {cfg.max_nonfinite} consecutive non-finite gradients; "
                       f"the last good gains are kept")
        if done % cfg.checkpoint_every == 0 or done == cfg.steps or stopped:
            ckpt.save(ck_path, {"raw": raw, "opt": opt_state}, step=done, fingerprint=fp, history=history)
        if on_step is not None:
            on_step(done)
        if stopped:
            break
    if bar is not None:
        bar.close()
    return TuneResult(params=from_raw(raw, base.params), start=base.params, config=base.config,
                      history=history, stopped=stopped)

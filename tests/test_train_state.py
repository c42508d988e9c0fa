"""The pieces of ``tuning.train.tune``: ``TrainState``, one optimiser step (``train_step``), one
validation (``validate``) and its rules (``apply_validation``), on a synthetic problem (a quadratic
loss, scripted validation costs: no rollout) and on hand-made states."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tuning import checkpoint as ckpt
from tuning.objective import CostTerms
from tuning.optimizer import OptimizerConfig
from tuning.train import (PlateauState, Problem, TrainState, TuneConfig, apply_validation, checkpoint_tree,
                          initial_state, train_step, validate)

CFG = TuneConfig(scenario="admissible", steps=12, batch=2, val_every=3, holdout=2)


def _problem(cfg=CFG, val=(1.0, 0)):
    """A Problem with the loss 0.1 |raw - 1|^2 (no rollout) and the validation ``val`` (cost, diverged)."""
    @jax.jit
    def vg(raw, samples, scale, lf, width):
        def f(r):
            loss = 0.1 * sum(jnp.sum((x - 1.0) ** 2) for x in jax.tree_util.tree_leaves(r))
            z = jnp.zeros(cfg.batch)
            return loss, CostTerms(z, z, z, z, z, z, z > 0)
        return jax.value_and_grad(f, has_aux=True)(raw)

    def loss_fn(*a):
        return vg(*a)[0]
    loss_fn.value_and_grad = vg
    return Problem(base=None, raw0={"a": jnp.zeros(3), "b": jnp.asarray(2.0)}, loss_fn=loss_fn,
                   opt=OptimizerConfig(learning_rate=0.1, schedule="constant").build(cfg.steps), sampler=lambda step: None,
                   scenario=None, reference=None, val_samples=None,
                   val_fn=lambda raw: (jnp.asarray(val[0]), jnp.asarray(val[1])))


def _leaves(tree):
    return [np.array(x) for x in jax.tree_util.tree_leaves(tree)]


def test_train_step_and_validate_return_a_new_state_and_leave_the_input_unchanged():
    prob = _problem()
    s0 = initial_state(prob.raw0, prob.opt.init(prob.raw0), CFG)
    assert isinstance(s0, TrainState) and s0.step == 0 and s0.history == () and s0.validation == ()
    assert s0.best_step == -1 and s0.best_cost == math.inf and s0.lr_scale == 1.0 and s0.plateau is None
    before = [_leaves(x) for x in (s0.raw, s0.opt_state, s0.best_raw, s0.best_opt)]

    s1 = train_step(s0, prob, CFG, 0)
    assert isinstance(s1, TrainState) and s1 is not s0
    assert s1.step == 1 and len(s1.history) == 1 and s1.history[0]["step"] == 0
    assert {"loss", "grad_norm", "skipped", "total_skipped", "limit_factor", "smooth_width",
            "step_time_s"} <= set(s1.history[0])
    assert not np.array_equal(np.asarray(s1.raw["b"]), np.asarray(s0.raw["b"]))  # it moved
    assert s1.best_raw is s0.best_raw and s1.validation == ()  # a step validates nothing

    s2 = validate(s1, prob, CFG, 1)
    assert isinstance(s2, TrainState) and s2 is not s1
    assert len(s2.validation) == 1 and s2.validation[0] == dict(step=1, cost=1.0, diverged=0, accepted=True,
                                                                 best=True)
    assert s2.best_raw is s1.raw and s2.best_opt is s1.opt_state and (s2.best_cost, s2.best_step) == (1.0, 1)
    assert s2.history == s1.history and s2.step == s1.step

    # the inputs are as they were
    assert s0.step == 0 and s0.history == () and s0.validation == () and s0.best_step == -1
    assert s1.step == 1 and len(s1.history) == 1 and s1.validation == () and s1.best_step == -1
    for a, b in zip(before, [_leaves(x) for x in (s0.raw, s0.opt_state, s0.best_raw, s0.best_opt)]):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)


def _state(cfg=CFG, **kw):
    """A hand-made state: raw {'a': 5}, best {'a': 1} at step 3 (cost 2, no divergence)."""
    d = dict(raw={"a": 5.0}, opt_state="opt", best_raw={"a": 1.0}, best_opt="best_opt", best_cost=2.0, best_div=0,
             best_step=3, lr_scale=1.0, plateau=None, validation=(dict(step=3, cost=2.0),), history=(), step=6)
    d.update(kw)
    return TrainState(**d)


def test_a_better_cost_is_kept_a_worse_one_is_not():
    s = _state()
    better = apply_validation(s, CFG, 6, 1.5, 0)
    assert better.validation[-1] == dict(step=6, cost=1.5, diverged=0, accepted=True, best=True)
    assert better.best_raw is s.raw and better.best_opt is s.opt_state
    assert (better.best_cost, better.best_div, better.best_step, better.lr_scale) == (1.5, 0, 6, 1.0)
    worse = apply_validation(s, CFG, 6, 3.0, 0)
    assert worse.validation[-1] == dict(step=6, cost=3.0, diverged=0, accepted=True, best=False)
    assert worse._replace(validation=s.validation) == s  # nothing else changed
    nan = apply_validation(s, CFG, 6, float("nan"), 0)  # a non-finite cost counts as inf
    assert nan.validation[-1]["cost"] == math.inf and not nan.validation[-1]["best"]
    first = apply_validation(initial_state({"a": 5.0}, "opt", CFG), CFG, 0, math.inf, 2)  # the first is the best
    assert first.best_step == 0 and first.best_cost == math.inf and first.validation[-1]["best"]
    assert len(s.validation) == 1 and s.best_cost == 2.0  # the input is as it was


def test_more_divergences_in_the_final_segment_back_track_with_the_step_size_halved():
    cfg = TuneConfig(scenario="admissible", steps=12, batch=2, val_every=3, holdout=2, limit_schedule=(2.0, 1.0))
    s = _state(cfg, lr_scale=0.5)
    # steps 6..11 are the final segment (factor 1): a validation after 9 steps with a divergence
    back = apply_validation(s, cfg, 9, 1.0, 1)
    assert back.validation[-1] == dict(step=9, cost=1.0, diverged=1, accepted=False, best=False)
    assert back.raw is s.best_raw and back.opt_state is s.best_opt and back.lr_scale == 0.25
    assert (back.best_raw, back.best_cost, back.best_div, back.best_step) == (s.best_raw, 2.0, 0, 3)
    # in the loose first segment (step 3 ran at factor 2): no cliff safeguard, a lower cost is kept
    loose = apply_validation(s, cfg, 3, 1.0, 1)
    assert loose.validation[-1]["accepted"] and loose.validation[-1]["best"] and loose.lr_scale == 0.5
    assert loose.raw is s.raw and loose.best_div == 1
    # without backtrack the rule is off
    off = apply_validation(s, dataclasses.replace(cfg, backtrack=False), 9, 1.0, 1)
    assert off.validation[-1]["accepted"] and off.raw is s.raw and off.lr_scale == 0.5
    assert s.raw == {"a": 5.0} and s.lr_scale == 0.5  # the input is as it was


def test_a_plateau_reduces_the_step_size_then_converges():
    cfg = TuneConfig(scenario="admissible", steps=12, batch=2, val_every=3, holdout=2, plateau_patience=1,
                     plateau_reductions=1, plateau_factor=0.25)
    s = _state(cfg, plateau=PlateauState(best=2.0, count=0, reductions=0, reduce=False, converged=False))
    red = apply_validation(s, cfg, 6, 2.0, 0)  # no improvement, patience 1: a reduction
    assert red.validation[-1]["plateau"] == "reduce" and red.lr_scale == 0.25
    assert red.plateau.reductions == 1 and s.plateau.reductions == 0
    conv = apply_validation(red, cfg, 9, 2.0, 0)  # the one reduction allowed is spent: converged
    assert conv.validation[-1]["plateau"] == "converged" and conv.plateau.converged and conv.lr_scale == 0.25
    better = apply_validation(s, cfg, 6, 1.0, 0)  # an improvement resets the criterion
    assert "plateau" not in better.validation[-1] and better.plateau.best == 1.0 and better.lr_scale == 1.0
    # a tagged validation (the homotopy's moved start) is no step of the run: the criterion skips it
    tagged = apply_validation(s, cfg, 0, 2.0, 0, homotopy="fixed_gain_twin")
    assert tagged.plateau == s.plateau and tagged.validation[-1]["homotopy"] == "fixed_gain_twin"
    assert "plateau" not in tagged.validation[-1]


def test_the_checkpoint_tree_keeps_its_format(tmp_path):
    prob = _problem()
    s = initial_state(prob.raw0, prob.opt.init(prob.raw0), CFG)
    tree = checkpoint_tree(s)
    assert set(tree) == {"raw", "opt", "best"}
    assert set(tree["best"]) == {"raw", "opt", "cost", "div", "step", "lr_scale"}
    assert [tree["best"][k].dtype for k in ("cost", "div", "step", "lr_scale")] == [
        np.float64, np.int64, np.int64, np.float64]
    assert (float(tree["best"]["cost"]), int(tree["best"]["div"]), int(tree["best"]["step"])) == (
        math.inf, np.iinfo(np.int32).max, -1)
    ckpt.save(tmp_path / "c.npz", tree, step=0, fingerprint="f", history=[])
    back, step, hist = ckpt.load(tmp_path / "c.npz", tree, fingerprint="f")
    for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(tree)):
        assert np.asarray(a).dtype == np.asarray(b).dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="parameter structure does not match"):
        ckpt.load(tmp_path / "c.npz", checkpoint_tree(s._replace(raw={"a": jnp.zeros(4), "b": jnp.asarray(2.0)})),
                  fingerprint="f")


def test_a_skipped_step_redraws_the_batch_for_the_rest_of_its_block():
    """Batch 0 of the block has a non-finite loss: the step is skipped, and the next steps train on
    the block's first fresh batch (not on batch 0 again until max_nonfinite stops the run)."""
    from tuning.train import redraws_in_block
    calls = []

    @jax.jit
    def vg(raw, samples, scale, lf, width):
        def f(r):
            loss = 0.1 * sum(jnp.sum((x - 1.0) ** 2) for x in jax.tree_util.tree_leaves(r))
            z = jnp.zeros(CFG.batch)
            return loss + jnp.where(samples == 0, jnp.nan, 0.0), CostTerms(z, z, z, z, z, z, z > 0)
        return jax.value_and_grad(f, has_aux=True)(raw)

    def sampler(step, redraw=0):
        calls.append((step, redraw))
        return jnp.asarray(float(redraw))
    prob = _problem()._replace(sampler=sampler)
    prob.loss_fn.value_and_grad = vg
    s = initial_state(prob.raw0, prob.opt.init(prob.raw0), CFG)
    for k in range(3):
        s = train_step(s, prob, CFG, k)
    assert calls == [(0, 0), (1, 1), (2, 1)]
    assert [e["skipped"] for e in s.history] == [True, False, False]
    assert redraws_in_block(s.history, 3, CFG.resample_every) == 1
    assert redraws_in_block(s.history, CFG.resample_every, CFG.resample_every) == 0  # a new block: its own batch
    assert redraws_in_block((), 0, CFG.resample_every) == 0

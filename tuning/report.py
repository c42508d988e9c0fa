"""Held-out comparison of starting and tuned gains under the exact switching law."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import scvjax
from scvjax.uncertainty import sample_scenarios, take
from tuning.objective import aggregate, batch_rollout, sample_costs, sim_for

CHUNK = 64


def evaluate(params, config, scenarios, sim, obj, *, chunk: int = CHUNK):
    """Per-sample metrics, costs and the robust cost (exact law: ``config`` as given)."""
    sim = sim_for(obj, sim)
    n = int(scenarios.x0.shape[0])
    # batch_rollout is a module-level jit with static (config, sim): the start and the tuned gains
    # (same shapes) share one compiled program, and so do repeated evaluations in one process
    f = lambda sc: batch_rollout(params, sc, config=config, sim=sim)
    outs = []
    for i in range(0, n, chunk):
        idx = np.arange(i, min(i + chunk, n))
        pad = np.concatenate([idx, np.full(chunk - len(idx), idx[-1])]) if len(idx) < chunk and n > chunk else idx
        o = f(take(scenarios, pad))
        outs.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[: len(idx)], o))
    out = jax.tree_util.tree_map(lambda *a: np.concatenate(a, axis=0), *outs)
    terms = sample_costs(jax.tree_util.tree_map(jnp.asarray, out), obj, sim.n_steps)
    return out, terms, float(aggregate(terms.cost, obj))


def summarize(out, terms, robust):
    m = out.metrics
    d = dict(robust_cost=robust, mean_cost=float(np.mean(terms.cost)), diverged=int(np.sum(out.diverged)),
             samples=int(out.diverged.shape[0]))
    ok = ~np.asarray(out.diverged)
    for f in m._fields:
        a = np.asarray(getattr(m, f), float)
        a = a.sum(axis=-1) if a.ndim == 2 else a  # per-input metrics summed over the two inputs
        v = a[ok] if ok.any() else a
        d[f] = dict(mean=float(np.mean(v)), median=float(np.median(v)), p95=float(np.percentile(v, 95)),
                    max=float(np.max(v)))
    d["control_effort_mean"] = d["u_sq_int"]["mean"]
    return d


def compare(start, tuned, config, cfg, obj):
    """report dict: before/after on ``cfg.holdout`` held-out samples (seed ``cfg.holdout_seed``)."""
    sim = scvjax.SimConfig(dt=cfg.dt, horizon=cfg.horizon, record=False)
    scen = sample_scenarios(jax.random.PRNGKey(cfg.holdout_seed + cfg.seed), cfg.holdout, cfg.uncertainty)
    before = summarize(*evaluate(start, config, scen, sim, obj))
    after = summarize(*evaluate(tuned, config, scen, sim, obj))
    improvement = before["robust_cost"] / after["robust_cost"] if after["robust_cost"] > 0 else float("inf")
    return dict(holdout_samples=cfg.holdout, holdout_seed=cfg.holdout_seed + cfg.seed, switching=config.switching,
                aggregation=obj.aggregation, before=before, after=after, improvement=improvement,
                effort_ratio=after["control_effort_mean"] / max(before["control_effort_mean"], 1e-300))


def report_markdown(rep, command):
    b, a = rep["before"], rep["after"]
    lines = ["# Tuning report\n", f"Command: `{command}`\n",
             f"Held-out: {rep['holdout_samples']} samples (seed {rep['holdout_seed']}), exact switching law "
             f"'{rep['switching']}', robust aggregation '{rep['aggregation']}'.\n",
             f"**improvement** (robust cost before / after) = **{rep['improvement']:.3g}**; divergences "
             f"{b['diverged']} -> {a['diverged']}; control effort (mean int u^2) ratio after/before = "
             f"{rep['effort_ratio']:.3g}.\n",
             "| metric (non-diverged samples) | before mean | before p95 | after mean | after p95 |",
             "|---|---|---|---|---|"]
    for k, v in b.items():
        if isinstance(v, dict):
            lines.append(f"| {k} | {v['mean']:.4g} | {v['p95']:.4g} | {a[k]['mean']:.4g} | {a[k]['p95']:.4g} |")
    lines += ["", "| | before | after |", "|---|---|---|",
              f"| robust cost | {b['robust_cost']:.4g} | {a['robust_cost']:.4g} |",
              f"| mean cost | {b['mean_cost']:.4g} | {a['mean_cost']:.4g} |",
              f"| diverged | {b['diverged']} / {b['samples']} | {a['diverged']} / {a['samples']} |"]
    return "\n".join(lines) + "\n"

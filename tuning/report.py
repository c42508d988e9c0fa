"""Held-out comparison of starting and tuned gains on the scenario they were tuned on.

Everything is evaluated under the exact laws (the preset's switching law, the exact
actuator clip) on ``cfg.holdout`` samples drawn from a seed that training and validation
never use, with the scenario's manoeuvre, start, actuators, horizon and RMS window.

Per sample: *stable* = not diverged; *success* = stable and RMS e_z in the window <=
scenario.tol; *in validity* = |theta| and |w|/V stayed inside the small-angle range
(``scvjax.sim.metrics.THETA_VALID``, ``W_OVER_V_VALID``). Undefined metrics (the RMS of a
diverged sample) are NaN in the per-sample arrays and left out of the statistics, which
state how many samples they cover.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from scvjax.study import sharding
from scvjax.study.sweep import pad_rows
from scvjax.study.uncertainty import take
from tuning.objective import WEIGHTS, aggregate, batch_rollout, sample_costs, sim_for

CHUNK = 64


def evaluate(params, config, scenarios, sim, obj, *, reference=None, chunk: int = CHUNK, mesh=None):
    """Per-sample rollouts (metrics only), costs and the robust cost (exact laws: ``config`` as given);
    with a device ``mesh`` (``scvjax.study.sharding``) each chunk is split over its devices.

    Arguments:
      params: the controller's parameters (any family).
      config: its structure, used as given (pass the exact one, not the training surrogate).
      scenarios: a batch of ``Samples`` (n samples).
      sim: ``SimConfig`` (the objective's soft limits are added; use ``record=False``).
      obj: the ``ObjectiveConfig`` of the costs.
      reference: default ``paper_reference()``; ``Scenario.reference()`` for a scenario's samples.
      chunk: samples per compiled call (the last chunk padded).
      mesh: a device mesh to split each chunk over (used when the chunk divides over it), or None.

    Returns:
      (out, terms, robust): the batched ``Rollout`` as NumPy arrays (n leading), its
      ``CostTerms`` (n,) and the aggregate cost (a float).
    """
    sim = sim_for(obj, sim)
    n = int(scenarios.x0.shape[0])
    # batch_rollout is a module-level jit with static (config, sim): the start and the tuned gains
    # (same shapes) share one compiled program, and so do repeated evaluations in one process
    f = lambda sc: batch_rollout(params, sc, config=config, sim=sim, reference=reference)
    outs = []
    for i in range(0, n, chunk):
        idx = np.arange(i, min(i + chunk, n))
        pad = pad_rows(idx, chunk) if n > chunk else idx
        part = take(scenarios, pad)
        if mesh is not None and len(pad) % sharding.size(mesh) == 0:
            part = sharding.shard_batch(part, mesh)
        o = f(part)
        outs.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[: len(idx)], o))
    out = jax.tree_util.tree_map(lambda *a: np.concatenate(a, axis=0), *outs)
    terms = sample_costs(jax.tree_util.tree_map(jnp.asarray, out), obj, sim.n_steps)
    return out, terms, float(aggregate(terms.cost, obj))


def _stats(a):
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return dict(mean=None, median=None, p95=None, max=None, n=0)
    return dict(mean=float(np.mean(a)), median=float(np.median(a)), p95=float(np.percentile(a, 95)),
                max=float(np.max(a)), n=int(a.size))


def summarize(out, terms, robust, tol=None, within=None):
    """Rates and statistics of one evaluation (metrics over the stable samples); ``within`` ((n,) bool,
    ``Scenario.authority``): when some sample lies beyond the servos' authority, the share within and
    the stable, success and validity rates over the samples within (left out when every sample is).

    Arguments:
      out, terms, robust: what ``evaluate`` returns.
      tol: the success threshold on RMS e_z in the window, m (None: no success rate).
      within: (n,) bool, each sample within the servos' authority, or None.

    Returns:
      dict: robust_cost, mean_cost, diverged, samples, stable_rate, validity_rate, (tolerance_m,
      success_rate: None when no sample has an RMS window), the authority rates, and for every
      ``Metrics`` field {mean, median, p95, max, n} over the stable, finite samples (per-input
      metrics summed over the two inputs; ``per_input`` gives each input's), u_max_abs_per_input,
      rate_max_abs_per_input and control_effort_mean.
    """
    m = out.metrics
    div = np.asarray(out.diverged, bool)
    ok = ~div
    n = int(div.shape[0])
    d = dict(robust_cost=robust, mean_cost=float(np.mean(terms.cost)), diverged=int(div.sum()), samples=n,
             stable_rate=float(ok.mean()))
    rms = np.asarray(m.rms_z_settled, float)
    valid = np.asarray(m.in_validity, bool) & ok
    d["validity_rate"] = float(valid.mean())
    if tol is not None:
        d["tolerance_m"] = tol
        # undefined (None) when no sample has an RMS window (the horizon ends before it)
        d["success_rate"] = float((ok & np.isfinite(rms) & (rms <= tol)).mean()) if (ok & np.isfinite(rms)).any() \
            or div.all() else None
    within = None if within is None else np.asarray(within, bool)
    if within is not None and not within.all():
        d["authority_rate"] = float(within.mean())
        inside = lambda mask: float(mask[within].mean()) if within.any() else None  # undefined: none within
        d["stable_rate_within_authority"] = inside(ok)
        d["validity_rate_within_authority"] = inside(valid)
        if tol is not None:
            d["success_rate_within_authority"] = inside(ok & np.isfinite(rms) & (rms <= tol))
    per_input = {}
    for f in m._fields:
        a = np.asarray(getattr(m, f), float)
        if f in ("u_max_abs", "rate_max_abs") and a.ndim == 2:  # per input: peak over the samples
            d[f + "_per_input"] = [_stats(a[ok, j])["max"] if ok.any() else None for j in range(a.shape[1])]
        if a.ndim == 2:
            per_input[f] = [_stats(a[ok, j]) for j in range(a.shape[1])]
        a = a.sum(axis=-1) if a.ndim == 2 else a  # per-input metrics summed over the two inputs
        d[f] = _stats(a[ok])
    d["per_input"] = per_input  # {metric: [fin stats, cavitator stats]}; d[metric] is their sum over the inputs
    d["control_effort_mean"] = d["u_sq_int"]["mean"]
    return d


def compare(start, tuned, config, cfg, obj, estimator=None):
    """report dict: before/after on ``cfg.holdout`` held-out samples of the tuning scenario;
    ``estimator`` ({'kf_q': ...}, from a run with ``tune_estimator``): the tuned gains fly with
    that filter design, the start with the scenario's.

    Arguments:
      start: the starting parameters.
      tuned: the tuned parameters (same family).
      config: the exact structure both fly with (``TuneResult.config``).
      cfg: the run's ``TuneConfig`` (scenario, holdout, holdout_seed + seed, uncertainty).
      obj: the ``ObjectiveConfig`` of the costs (``cfg.objective_config``).
      estimator: {'kf_q': 4 floats} of a run with ``tune_estimator``, else None.

    Returns:
      dict: scenario (its dict), holdout_samples, holdout_seed, switching, saturation, horizon_s, dt_s,
      rms_window_start_s, aggregation, objective (the ``ObjectiveConfig``'s dict), before and after (``summarize``), improvement (robust cost
      before / after), estimator, effort_ratio (mean effort after / before). ``report_markdown``
      formats it.
    """
    sc = cfg.resolved_scenario
    sim = sc.sim(record=False)
    ref = sc.reference()
    seed = cfg.holdout_seed + cfg.seed
    scen = sc.samples(jax.random.PRNGKey(seed), cfg.holdout, cfg.uncertainty)
    # one process's devices: the report runs on process 0 alone in a multi-process run
    mesh = sharding.sample_mesh(jax.local_devices()) if cfg.data_parallel and len(jax.local_devices()) > 1 else None
    within = sc.authority(scen).within  # whether each sample's plant can fly the path in the servo limits
    before = summarize(*evaluate(start, config, scen, sim, obj, reference=ref, mesh=mesh), tol=sc.tol, within=within)
    scen_after = scen
    if estimator is not None and scen.sensors is not None:
        q = jnp.broadcast_to(jnp.asarray(estimator["kf_q"], scen.sensors.kf_q.dtype), scen.sensors.kf_q.shape)
        scen_after = scen._replace(sensors=scen.sensors._replace(kf_q=q))
    after = summarize(*evaluate(tuned, config, scen_after, sim, obj, reference=ref, mesh=mesh), tol=sc.tol,
                      within=within)
    improvement = before["robust_cost"] / after["robust_cost"] if after["robust_cost"] > 0 else float("inf")
    eff_b, eff_a = before["control_effort_mean"], after["control_effort_mean"]
    return dict(scenario=sc.to_dict(), holdout_samples=cfg.holdout, holdout_seed=seed, switching=getattr(config, "switching", "none"),
                saturation="exact", horizon_s=sc.horizon, dt_s=sc.dt, rms_window_start_s=sc.window_start,
                aggregation=obj.aggregation, objective=obj.to_dict(), before=before, after=after, improvement=improvement, estimator=estimator,
                effort_ratio=(eff_a / eff_b) if (eff_a is not None and eff_b) else None)


INPUTS = ("fin", "cavitator")
# the per-input metrics (summed over the two inputs in ``summarize``'s flat entries); for reports without "per_input"
SUMMED = ("u_max_abs", "u_abs_int", "u_sq_int", "u_tv", "u_excess_sq", "rate_max_abs", "u_dev_sq_int", "u_rate_sq_int",
          "rate_rms_settled")


def _pct(x):
    return "undefined (empty RMS window)" if x is None else f"{x:.1%}"


def _fmt(x, spec=".4g"):
    return "n/a" if x is None else format(x, spec)


def _cell(text) -> str:
    """A Markdown table cell: a bare '|' (as in |theta|) would end the cell on GitHub."""
    return str(text).replace("|", "\\|")


def _row(*cells) -> str:
    return "| " + " | ".join(_cell(c) for c in cells) + " |"


# the term each weight of the per-sample cost multiplies (tuning.objective.WEIGHTS), in the report's text
TERM_LABELS = dict(w_ise_z="ISE_z", w_ise_theta="ISE_theta", w_iae_z="IAE_z", w_ise_z_settled="ISE_z in the RMS window",
                   w_effort="int u^2", w_tv="TV(u)", w_rate="int rate^2", w_excess="excess over the soft limit",
                   w_state="state barrier")


def _objective_lines(obj):
    """The robust cost's terms with their weights (nonzero only), or nothing for a report without them."""
    if not obj:
        return []
    terms = " + ".join(f"{obj[w]:.3g} {TERM_LABELS.get(w, w)}" for w in WEIGHTS if obj.get(w))
    above = " (effort above the starting input)" if obj.get("effort_about_start") else ""
    return [f"Per-sample cost: {terms or '0'}{above}; a diverged sample costs "
            f"{obj['divergence_penalty']:.4g} (1 + the remaining fraction of the run).\n"]


def _per_input_text(v):
    if v is None or all(x is None for x in v):
        return None
    return ", ".join(f"{n} {_fmt(x)}" for n, x in zip(INPUTS, v))


def worse_than_start(rep) -> bool:
    """The tuned gains are worse than the start on the held-out set: a higher robust cost or more divergences.

    Arguments:
      rep: a report dict (``compare``; a ``worse_than_start`` key set True also counts).

    Returns:
      bool.
    """
    b, a = rep["before"], rep["after"]
    return bool(rep.get("worse_than_start") or a["robust_cost"] > b["robust_cost"] or a["diverged"] > b["diverged"])


def _authority_lines(b, a) -> list:
    """The rates over the samples within the servos' authority, when some held-out sample lies beyond it."""
    if "authority_rate" not in a:
        return []
    return [f"**{1 - a['authority_rate']:.1%} of the held-out samples lie beyond the servos' authority** (their true "
            f"plant needs more than the servo limits to fly the path exactly: `Scenario.authority`); over the "
            f"{a['authority_rate']:.1%} within it: stable {_pct(b['stable_rate_within_authority'])} -> "
            f"{_pct(a['stable_rate_within_authority'])}, success {_pct(b.get('success_rate_within_authority'))} -> "
            f"{_pct(a.get('success_rate_within_authority'))}, in validity "
            f"{_pct(b['validity_rate_within_authority'])} -> {_pct(a['validity_rate_within_authority'])}.\n"]


def report_markdown(rep, command):
    """The report as Markdown: the verdict first (worse than the start, if so), then the held-out table
    (3-4 significant digits; the per-input metrics one row per input; no rows of undefined values).

    Arguments:
      rep: a report dict (``compare``; older reports without ``per_input`` are read too).
      command: the command line that made it (printed in the report).

    Returns:
      str, Markdown (``report.md`` of ``python -m tuning``).
    """
    b, a = rep["before"], rep["after"]
    sc = rep["scenario"]
    lim = lambda v: "[" + ", ".join(_fmt(x if x != "inf" else float("inf")) for x in v) + "]"
    act = (f"actuators |delta| <= {lim(sc['u_max'])} rad, |rate| <= {lim(sc['rate_max'])} rad/s, lag "
           f"{lim(sc['tau'])} s" if sc["actuators"] else "no actuator model")
    lines = ["# Tuning report\n"]
    if worse_than_start(rep):
        lines.append(f"**The tuned gains are worse than the start** on the {rep['holdout_samples']} held-out samples: "
                     f"robust cost {_fmt(b['robust_cost'])} -> {_fmt(a['robust_cost'])}, divergences {b['diverged']} -> "
                     f"{a['diverged']}.\n")
    if rep.get("returned_start"):
        lines.append("No validation beat the start: the returned gains are the start's.\n")
    lines += [f"Command: `{command}`\n",
              f"Scenario **{sc['name']}** ({sc['manoeuvre']}; {act}); horizon {rep['horizon_s']:.4g} s, dt "
              f"{rep['dt_s']:.4g} s, RMS window from {rep['rms_window_start_s']:.4g} s, success = stable and RMS e_z <= "
              f"{sc['tol']:.4g} m.\n",
              f"Held-out: {rep['holdout_samples']} samples (seed {rep['holdout_seed']}), exact switching law "
              f"'{rep['switching']}', exact actuator clip, robust aggregation '{rep['aggregation']}'.\n",
              *_objective_lines(rep.get("objective")),
              f"**improvement** (robust cost before / after) = **{rep['improvement']:.3g}**; divergences "
              f"{b['diverged']} -> {a['diverged']}; success {_pct(b.get('success_rate'))} -> "
              f"{_pct(a.get('success_rate'))}; in validity {b['validity_rate']:.1%} -> {a['validity_rate']:.1%}; "
              f"control effort (mean int u^2, both inputs) ratio after/before = {_fmt(rep['effort_ratio'], '.3g')}.\n",
              *_authority_lines(b, a),
              _row("metric (stable samples)", "before median", "before p95", "after median", "after p95"),
              "|---|---|---|---|---|"]
    per_b, per_a = b.get("per_input"), a.get("per_input")
    for k, v in b.items():
        if not (isinstance(v, dict) and "median" in v) or k not in a:
            continue
        if per_b is not None and per_a is not None and k in per_b and k in per_a:
            rows = [(f"{k} ({n})", vb, va) for n, vb, va in zip(INPUTS, per_b[k], per_a[k])]
        elif k in SUMMED:  # an older report: say that the row sums the inputs
            rows = [(f"{k} (sum of fin and cavitator)", v, a[k])]
        else:
            rows = [(k, v, a[k])]
        for name, vb, va in rows:
            if all(x.get(q) is None for x in (vb, va) for q in ("median", "p95")):
                continue  # undefined on both sides (no stable sample, or an empty window)
            lines.append(_row(name, _fmt(vb["median"]), _fmt(vb["p95"]), _fmt(va["median"]), _fmt(va["p95"])))
    lines += ["", _row("", "before", "after"), "|---|---|---|",
              _row("robust cost", _fmt(b["robust_cost"]), _fmt(a["robust_cost"])),
              _row("mean cost", _fmt(b["mean_cost"]), _fmt(a["mean_cost"])),
              _row("diverged", f"{b['diverged']} / {b['samples']}", f"{a['diverged']} / {a['samples']}")]
    for key, label in (("u_max_abs_per_input", "peak |u| over the stable samples, rad"),
                       ("rate_max_abs_per_input", "peak |rate| over the stable samples, rad/s")):
        tb, ta = _per_input_text(b.get(key)), _per_input_text(a.get(key))
        if tb is not None or ta is not None:
            lines.append(_row(label, tb or "n/a (no stable sample)", ta or "n/a (no stable sample)"))
    return "\n".join(lines) + "\n"

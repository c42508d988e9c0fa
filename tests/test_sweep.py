"""Robustness sweeps: chunking, sharding, resume, determinism, isolation of diverging samples."""
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import scvjax
from scvjax.study.sweep import sweep
from scvjax.study.uncertainty import UncertaintySpec, grid_scenarios, sample_scenarios, take

PRE = scvjax.get_preset("recommended")
SIM = scvjax.SimConfig(horizon=0.3)


def _same(a, b, rtol=0.0):
    """Equal results; rtol > 0 where batch shapes differ (XLA's vectorised loops may round the
    last bit differently for a different batch size)."""
    for k in a.metrics:
        np.testing.assert_allclose(a.metrics[k].astype(float), b.metrics[k].astype(float), rtol=rtol, atol=0,
                                   err_msg=k)
    np.testing.assert_array_equal(a.diverged, b.diverged)
    np.testing.assert_array_equal(a.diverged_step, b.diverged_step)


def test_chunked_equals_unchunked_and_seed_is_deterministic():
    sc = sample_scenarios(jax.random.PRNGKey(5), 7, UncertaintySpec(x0_halfwidth=(1.0, 0, 0.5, 0)))
    whole = sweep(PRE.params, sc, config=PRE.config, sim=SIM, chunk_size=64)
    parts = sweep(PRE.params, sc, config=PRE.config, sim=SIM, chunk_size=3)
    assert parts.chunks == 3 and whole.chunks == 1
    _same(whole, parts, rtol=1e-12)
    again = sweep(PRE.params, sample_scenarios(jax.random.PRNGKey(5), 7, UncertaintySpec(x0_halfwidth=(1.0, 0, 0.5, 0))),
                  config=PRE.config, sim=SIM, chunk_size=3)
    _same(parts, again)
    # equal to the single rollouts
    for i in (0, 6):
        s = take(sc, i)
        one = scvjax.rollout(s.plant, PRE.params, s.x0, config=PRE.config, sim=SIM, disturbance=s.disturbance)
        assert float(one.metrics.ise_z) == pytest.approx(float(whole.metrics["ise_z"][i]), rel=1e-12)


def test_diverging_sample_does_not_disturb_the_others():
    sc = grid_scenarios([0.0, 0.1], [0.1])
    # make the second sample diverge: a huge initial pitch rate
    x0 = np.asarray(sc.x0).copy()
    x0[1, 3] = 900.0
    bad = sc._replace(x0=jnp.asarray(x0))
    res = sweep(PRE.params, bad, config=PRE.config, sim=SIM)
    good = sweep(PRE.params, sc, config=PRE.config, sim=SIM)  # same batch shape, both samples fine
    alone = sweep(PRE.params, take(sc, np.array([0])), config=PRE.config, sim=SIM)
    assert res.diverged.tolist() == [False, True] and good.diverged.tolist() == [False, False]
    for k in res.metrics:
        np.testing.assert_array_equal(res.metrics[k][0], good.metrics[k][0], err_msg=k)  # bitwise
        np.testing.assert_allclose(res.metrics[k][0].astype(float), alone.metrics[k][0].astype(float), rtol=1e-12)
        if k in ("rms_z_settled", "rate_rms_settled"):  # undefined (NaN) when diverged or the window after settle_time is empty
            undefined = res.diverged | (SIM.horizon <= SIM.metric_config.settle_time)
            nan = np.isnan(res.metrics[k])
            np.testing.assert_array_equal(nan, undefined.reshape((-1,) + (1,) * (nan.ndim - 1)) & np.ones_like(nan))
        else:
            assert np.all(np.isfinite(res.metrics[k].astype(float))), k


def test_trajectories_decimated():
    sc = grid_scenarios([-0.1, 0.0, 0.1], [0.1])
    res = sweep(PRE.params, sc, config=PRE.config, sim=SIM, trajectories=True, decimate=30)
    assert res.depth.shape == (3, 11) and res.t.shape == (11,)
    one = scvjax.rollout(scvjax.PlantParams(), PRE.params, config=PRE.config, sim=SIM,
                         disturbance=scvjax.planing_disturbance(0.1))
    np.testing.assert_allclose(res.depth[1], np.asarray(one.x[::30, 0]), rtol=1e-12)
    with pytest.raises(ValueError, match="decimate"):
        sweep(PRE.params, sc, config=PRE.config, sim=SIM, trajectories=True, decimate=7)


def test_resume_skips_finished_chunks(tmp_path):
    sc = sample_scenarios(jax.random.PRNGKey(1), 6)
    a = sweep(PRE.params, sc, config=PRE.config, sim=SIM, chunk_size=2, resume_dir=tmp_path)
    assert a.chunks_loaded == 0 and len(list(tmp_path.glob("chunk_*.npz"))) == 3
    (tmp_path / "chunk_00001.npz").unlink()  # as if the run had been killed during chunk 1
    b = sweep(PRE.params, sc, config=PRE.config, sim=SIM, chunk_size=2, resume_dir=tmp_path)
    assert b.chunks_loaded == 2
    _same(a, b)
    with pytest.raises(ValueError, match="different sweep"):
        sweep(PRE.params._replace(xi=jnp.asarray(0.2)), sc, config=PRE.config, sim=SIM, chunk_size=2,
              resume_dir=tmp_path)


SHARDED = textwrap.dedent("""
    import os, sys, json
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np, scvjax
    from scvjax.study.sweep import sweep
    from scvjax.study.uncertainty import sample_scenarios
    assert len(jax.devices()) == 2
    pre = scvjax.get_preset("recommended")
    sc = sample_scenarios(jax.random.PRNGKey(2), 5)   # 5 samples on 2 devices
    sim = scvjax.SimConfig(horizon=0.3)
    two = sweep(pre.params, sc, config=pre.config, sim=sim, chunk_size=4)
    one = sweep(pre.params, sc, config=pre.config, sim=sim, chunk_size=4, devices=jax.devices()[:1])
    assert two.devices == 2 and one.devices == 1
    out = {k: [two.metrics[k].tolist(), one.metrics[k].tolist()] for k in two.metrics}
    out["diverged"] = [two.diverged.tolist(), one.diverged.tolist()]
    print(json.dumps(out))
""")


@pytest.mark.slow  # 12 s (a subprocess with two forced host devices)
def test_sharded_equals_unsharded_in_subprocess(tmp_path):
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    r = subprocess.run([sys.executable, "-c", SHARDED], capture_output=True, text=True, env=env, timeout=600,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for k, (two, one) in out.items():
        np.testing.assert_allclose(np.asarray(two, float), np.asarray(one, float), rtol=1e-12, err_msg=k)
        assert len(two) == 5


def test_robustness_cli(tmp_path):
    from experiments.robustness import main
    out = tmp_path / "r"
    argv = ["--scenario", "paper", "--out", str(out), "--samples", "6", "--horizon", "2.5", "--chunk", "4", "--grid",
            "-0.2", "0.2", "3", "0", "0.1", "2"]
    assert main(argv) == 0
    s = json.loads((out / "sweep.json").read_text())
    assert set(s) >= {"samples", "devices", "success_rate", "diverged", "tracked_poorly", "percentiles", "worst",
                      "wall_s", "grid", "stable_cx0_rel_range", "max_abs_u", "max_abs_rate", "validity_rate",
                      "planing_fraction", "stable_rate", "scenario", "horizon_s", "rms_window_start_s"}
    assert set(s["planing_fraction"]) == {"median", "p95"} and len(s["max_abs_u"]["max"]) == 2
    assert s["samples"] == 6 and s["devices"] >= 1 and 0 <= s["success_rate"] <= 1
    assert s["diverged"] + s["tracked_poorly"] <= 6
    assert set(s["percentiles"]["ise_z"]) == {"p1", "p5", "p25", "p50", "p75", "p95", "p99"}
    for f in ("envelope.png", "histograms.png", "heatmap.png"):
        assert (out / f).stat().st_size > 5000
    # resume: nothing recomputed, same numbers
    assert main(argv + ["--resume"]) == 0
    s2 = json.loads((out / "sweep.json").read_text())
    assert s2["chunks_loaded"] == 2 and s2["percentiles"] == s["percentiles"]
    with pytest.raises(SystemExit):
        main(["--out", str(out), "--samples", "0"])
    # --no-grid removes the old heat map; the manifest lists what this run wrote
    assert main(argv + ["--no-grid"]) == 0
    assert not (out / "heatmap.png").exists()
    assert "heatmap.png" not in json.loads((out / "manifest.json").read_text())["files"]


@pytest.mark.slow  # 12 s; test_robustness_cli runs the CLI in the default suite
def test_robustness_cli_admissible_scenario_file(tmp_path):
    """A scenario from a JSON file flows through the CLI: actuators, trim start, dive reference."""
    import dataclasses
    from experiments.robustness import main
    from scvjax.study.scenario import ADMISSIBLE
    sc = dataclasses.replace(ADMISSIBLE, name="short", duration=0.2, horizon=0.4)
    f = tmp_path / "short.json"
    sc.save(f)
    out = tmp_path / "r"
    assert main(["--scenario", str(f), "--preset", "recommended", "--out", str(out), "--samples", "4", "--chunk",
                 "4", "--no-grid"]) == 0
    s = json.loads((out / "sweep.json").read_text())
    assert s["scenario"]["name"] == "short" and s["rms_window_start_s"] == 0.2 and s["tolerance_m"] == 0.01
    assert s["max_abs_u"] is None or max(s["max_abs_u"]["max"]) <= 0.35 + 1e-12
    assert s["max_abs_rate"] is None or max(s["max_abs_rate"]["max"]) <= 10.0 + 1e-9


def test_cli_out_that_is_a_file_is_refused_before_any_work(tmp_path, capsys):
    from experiments.robustness import main
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SystemExit):
        main(["--out", str(f), "--samples", "2"])
    assert "exists and is not a folder" in capsys.readouterr().err


def test_numpy_baseline_matches_jax_rollout():
    """The benchmark's NumPy and SciPy loops implement the same closed loop as scvjax.rollout."""
    from experiments._numpy_loop import numpy_rollout, scipy_rollout
    sim = scvjax.SimConfig(horizon=0.2)
    for cx, fr in ((0.82, 0.1), (0.9, 0.0)):
        ref = scvjax.rollout(scvjax.PlantParams(cx0=cx), PRE.params, config=PRE.config, sim=sim,
                             disturbance=scvjax.planing_disturbance(fr))
        xn = numpy_rollout(PRE.params, PRE.config, [cx], fr, sim.n_steps)[0]
        np.testing.assert_allclose(xn, np.asarray(ref.x[-1]), rtol=1e-9, atol=1e-9)
    xs = scipy_rollout(PRE.params, PRE.config, 0.82, 0.1, 50)
    ref = scvjax.rollout(scvjax.PlantParams(), PRE.params, config=PRE.config, sim=scvjax.SimConfig(horizon=0.05),
                         disturbance=scvjax.planing_disturbance(0.1))
    np.testing.assert_allclose(xs, np.asarray(ref.x[-1]), rtol=1e-4, atol=1e-5)


def test_processes_without_a_chunk_are_named():
    from scvjax.study.sweep import idle_processes
    assert idle_processes(1, 2) == [1] and idle_processes(5, 2) == [] and idle_processes(2, 4) == [2, 3]

"""Defects a hostile user finds: each test failed before its fix."""
import json

import jax.numpy as jnp
import numpy as np
import pytest

import scvjax

PRE = scvjax.get_preset("recommended")
SIM = scvjax.SimConfig(horizon=0.01)


@pytest.mark.parametrize("dtype", [jnp.float16, jnp.bfloat16])
def test_float16_is_refused_naming_the_supported_precisions(dtype):
    with pytest.raises(ValueError, match=r"x0: .*16 is not supported.*float32 or float64"):
        scvjax.rollout(scvjax.PlantParams(), PRE.params, jnp.zeros(4, dtype), config=PRE.config, sim=SIM)


def test_complex_and_string_inputs_are_refused():
    with pytest.raises(ValueError, match=r"x0: must be real, got complex"):
        scvjax.rollout(scvjax.PlantParams(), PRE.params, np.zeros(4, complex), config=PRE.config, sim=SIM)
    with pytest.raises(ValueError, match=r"plant.cx0: must be a number, got the string '0.8'"):
        scvjax.rollout(scvjax.PlantParams(cx0="0.8"), PRE.params, config=PRE.config, sim=SIM)
    with pytest.raises(ValueError, match=r"controller.G: must be real"):
        scvjax.rollout(scvjax.PlantParams(), PRE.params._replace(G=PRE.params.G.astype(complex)), config=PRE.config,
                       sim=SIM)


def test_dt_is_bounded_by_the_dynamics_and_the_horizon():
    with pytest.raises(ValueError, match=r"SimConfig.dt: must be <= 0.005 s to resolve the planing dynamics"):
        scvjax.SimConfig(dt=1.0, horizon=5.0)
    with pytest.raises(ValueError, match=r"SimConfig.dt: must not exceed the horizon"):
        scvjax.SimConfig(dt=2e-3, horizon=1e-3)
    with pytest.raises(ValueError, match=r"more than max_steps = 2000000; raise SimConfig.max_steps"):
        scvjax.SimConfig(dt=1e-9, horizon=100.0)
    assert scvjax.SimConfig(dt=1e-5, horizon=30.0, max_steps=3_000_000).n_steps == 3_000_000


def test_numpy_and_jax_scalars_are_numbers():
    s = scvjax.SimConfig(dt=jnp.float32(1e-3), horizon=np.float64(0.5))
    assert isinstance(s.dt, float) and s.n_steps == 500


def test_tuning_config_that_is_not_an_object(tmp_path, capsys):
    from tuning.__main__ import main
    f = tmp_path / "c.json"
    f.write_text(json.dumps([1, 2]))
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "o"), "--config", str(f)])
    assert "must hold a JSON object of TuneConfig fields, got a list" in capsys.readouterr().err


def test_nan_soft_limit_is_refused_naming_the_objective_field():
    from tuning.train import TuneConfig
    with pytest.raises(ValueError, match=r"ObjectiveConfig.u_soft_limit"):
        TuneConfig(scenario="paper", objective={"u_soft_limit": [float("nan"), float("nan")]})


def test_out_that_is_a_file_is_refused_before_tuning(tmp_path, capsys):
    from tuning.__main__ import main
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SystemExit):
        main(["--out", str(f), "--steps", "1"])
    assert "exists and is not a folder" in capsys.readouterr().err


def test_ctrl_c_prints_one_line_on_how_to_resume(tmp_path, capsys, monkeypatch):
    import tuning.train
    from tuning.__main__ import main

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(tuning.train, "tune", interrupted)
    assert main(["--out", str(tmp_path / "o"), "--scenario", "paper", "--horizon", "0.1", "--no-progress",
                 "--population", "1"]) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "--resume" in err and "Traceback" not in err


@pytest.mark.slow  # 25 s; test_tuning.py::test_bad_checkpoints_are_refused_and_kept checks the mismatch refusal in the default suite
def test_resume_mismatch_names_the_setting(tmp_path):
    from tuning.train import TuneConfig, tune
    base = dict(scenario="paper", keep_best=False, steps=1, batch=1, horizon=0.05, holdout=1, remat=False, optimizer=dict(warmup=0))
    tune(TuneConfig(**base), tmp_path, progress=False)
    with pytest.raises(ValueError, match=r"settings that differ: batch \(checkpoint 1, now 2\)"):
        tune(TuneConfig(**dict(base, batch=2)), tmp_path, resume=True, progress=False)
    # a finished run is extended by resuming with more steps
    res = tune(TuneConfig(**dict(base, steps=2)), tmp_path, resume=True, progress=False)
    assert [h["step"] for h in res.history] == [0, 1]


def test_compile_cache_flag(tmp_path, monkeypatch, capsys):
    import argparse
    import jax
    from scvjax import compile_cache
    ap = argparse.ArgumentParser()
    compile_cache.add_argument(ap)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setattr(jax.config, "update", lambda *a: None)  # configure only; leave this process's cache alone
    assert compile_cache.configure(ap.parse_args(["--compile-cache", "none"]).compile_cache) is None
    assert compile_cache.configure(str(tmp_path / "c")) == tmp_path / "c" and (tmp_path / "c").is_dir()
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(SystemExit):
        compile_cache.configure(str(blocker / "sub"), ap)
    assert "--compile-cache: cannot create" in capsys.readouterr().err
    monkeypatch.setattr(compile_cache, "DEFAULT", blocker / "sub")  # the default folder: a warning, no cache
    assert compile_cache.configure(ap.parse_args([]).compile_cache, ap) is None
    assert "running without the compilation cache" in capsys.readouterr().err
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "env"))  # the environment wins (the tests)
    assert compile_cache.configure(str(tmp_path / "c")) == tmp_path / "env"

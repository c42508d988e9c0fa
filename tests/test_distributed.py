"""Several processes on jax.distributed: real processes on 127.0.0.1 (python -m scvjax.study.launch).

The sweep of two processes (one CPU device each) equals the one-process sweep; a process killed
with SIGKILL is named by the survivor within its heartbeat timeout, and the rerun resumes from
the saved chunks with the same result; the launcher and ``distributed.initialize`` refuse bad
arguments before starting anything.
"""
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import scvjax
from scvjax.study import distributed
from scvjax.study.sweep import sweep
from scvjax.study.uncertainty import sample_scenarios

ROOT = Path(__file__).resolve().parents[1]
WORKER = [sys.executable, "tests/mp_sweep_worker.py"]
HEARTBEAT = 3.0  # s


def _launch(n, out, *extra, heartbeat=HEARTBEAT, timeout=300):
    cmd = [sys.executable, "-m", "scvjax.study.launch", str(n), "--heartbeat-timeout", str(heartbeat), "--",
           *WORKER, "--out", str(out), *extra]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def _one_process_reference():
    pre = scvjax.get_preset("recommended")
    sc = sample_scenarios(jax.random.PRNGKey(3), 48)  # as in tests/mp_sweep_worker.py
    return sweep(pre.params, sc, config=pre.config, sim=scvjax.SimConfig(horizon=0.1, record=False), chunk_size=8)


def _same_as_reference(out_dir, ref):
    got = np.load(out_dir / "result.npz")
    np.testing.assert_array_equal(got["diverged"], ref.diverged)
    np.testing.assert_array_equal(got["diverged_step"], ref.diverged_step)
    for k, v in ref.metrics.items():
        np.testing.assert_allclose(got[f"m_{k}"].astype(float), v.astype(float), rtol=1e-12, atol=0, err_msg=k)


@pytest.mark.slow  # 34 s (two processes); test_one_process_killed_mid_sweep_resumes_to_the_same_result covers resume in the default suite
def test_two_process_sweep_equals_one_process_then_a_killed_process_is_named_and_the_rerun_resumes(tmp_path):
    ref = _one_process_reference()
    r = _launch(2, tmp_path / "a")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    info = json.loads((tmp_path / "a" / "info.json").read_text())
    assert info == dict(processes=2, devices=2, chunks=6, chunks_loaded=0)
    _same_as_reference(tmp_path / "a", ref)
    # each process wrote only its own chunks: 0, 2, 4 by process 0 and 1, 3, 5 by process 1 (all 6 exist)
    assert sorted(p.name for p in (tmp_path / "a" / "chunks").glob("chunk_*.npz")) == [
        f"chunk_{c:05d}.npz" for c in range(6)]

    # process 1 dies (SIGKILL) after its first chunk: process 0 names it within the heartbeat timeout
    r = _launch(2, tmp_path / "b", "--die", "1", "1")
    text = r.stdout + r.stderr
    assert r.returncode == 128 + 9, text[-3000:]  # the launcher returns the first failure's code
    assert "launch: process 0 exited with code 3, process 1 was killed by SIGKILL" in text
    m = re.search(r"error \(process 0\) at t=([\d.]+): process\(es\) \[1\] of 2 stopped before finishing their "
                  r"sweep chunks \(the finished chunks are saved in .*rerun the same command", text)
    assert m, text[-3000:]
    t_kill = float(re.search(r"dying at t=([\d.]+)", text).group(1))
    waited = float(m.group(1)) - t_kill
    print(f"process 0 reported the death {waited:.1f} s after the kill (heartbeat {HEARTBEAT} s)")
    assert waited <= HEARTBEAT + 20.0  # the heartbeat timeout plus process 0's own chunk (loaded machine)
    assert not (tmp_path / "b" / "result.npz").exists()
    saved = sorted(int(p.stem[6:]) for p in (tmp_path / "b" / "chunks").glob("chunk_*.npz"))
    assert 1 <= len(saved) < 6 and 1 in saved  # process 1 saved its first chunk before it died
    # the rerun loads the finished chunks and gives the uninterrupted result
    r = _launch(2, tmp_path / "b")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    # (chunks_loaded counts process 0's own chunks read back instead of recomputed)
    assert json.loads((tmp_path / "b" / "info.json").read_text())["chunks_loaded"] == sum(c % 2 == 0 for c in saved)
    _same_as_reference(tmp_path / "b", ref)


def test_one_process_killed_mid_sweep_resumes_to_the_same_result(tmp_path):
    ref = _one_process_reference()
    env = dict(os.environ)
    r = subprocess.run([*WORKER, "--out", str(tmp_path), "--die", "0", "2"], cwd=ROOT, capture_output=True,
                       text=True, timeout=300, env=env)
    assert r.returncode == -9, r.stderr[-3000:]  # SIGKILL
    assert len(list((tmp_path / "chunks").glob("chunk_*.npz"))) == 2
    r = subprocess.run([*WORKER, "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=300,
                       env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads((tmp_path / "info.json").read_text())["chunks_loaded"] == 2
    _same_as_reference(tmp_path, ref)


@pytest.mark.parametrize("kw,match", [
    (dict(coordinator="127.0.0.1:1234"), r"give all three"),
    (dict(coordinator="localhost", num_processes=2, process_id=0), r"coordinator: must be HOST:PORT"),
    (dict(coordinator="127.0.0.1:70000", num_processes=2, process_id=0), r"port in 1..65535"),
    (dict(coordinator="127.0.0.1:1234", num_processes=0, process_id=0), r"num_processes: must be an int >= 1"),
    (dict(coordinator="127.0.0.1:1234", num_processes=2, process_id=2), r"process_id: must be an int in 0..1"),
    (dict(coordinator="127.0.0.1:1234", num_processes=2, process_id=0, heartbeat_timeout_s=0.1),
     r"heartbeat_timeout_s: must be a number of seconds >= 1"),
])
def test_initialize_refuses_bad_arguments_before_starting(kw, match):
    with pytest.raises(ValueError, match=match):
        distributed.initialize(**kw)
    assert distributed.initialize() == distributed.SINGLE  # nothing asked: one process, nothing started


def test_launcher_and_sweep_refuse_bad_arguments():
    for args, match in ((["2"], "give the command after --"), (["0", "--", "true"], "processes: must be >= 1"),
                        (["2", "--devices-per-process", "0", "--", "true"], "--devices-per-process: must be >= 1")):
        r = subprocess.run([sys.executable, "-m", "scvjax.study.launch", *args], cwd=ROOT, capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 2 and match in r.stderr, r.stderr
    pre = scvjax.get_preset("recommended")
    sc = sample_scenarios(jax.random.PRNGKey(3), 2)
    with pytest.raises(ValueError, match="resume_dir: a multi-process sweep needs a folder"):
        sweep(pre.params, sc, config=pre.config, processes=distributed.ProcessGroup(index=0, count=2))
    with pytest.raises(ValueError, match="processes: expected a scvjax.study.distributed.ProcessGroup"):
        sweep(pre.params, sc, config=pre.config, processes=2)


DATA_PARALLEL = """
import os, sys, json, tempfile, warnings
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from tuning.train import DEFAULT_TUNE_SPEC, TuneConfig, make_problem, tune
assert len(jax.devices()) == 2
base = dict(scenario="paper", spec=dict(DEFAULT_TUNE_SPEC), keep_best=True, steps=3, batch=4, horizon=0.05,
            holdout=4, resample_every=2, remat=False, val_batch=2, val_every=1, checkpoint_every=100)
out = {}
for dp in (True, False):
    cfg = TuneConfig(**base, data_parallel=dp)
    prob = make_problem(cfg)
    leaf = jax.tree_util.tree_leaves(prob.sampler(0))[0]
    res = tune(cfg, tempfile.mkdtemp())
    out[str(dp)] = dict(devices=len(leaf.sharding.device_set), loss=[h["loss"] for h in res.history],
                        params={k: np.asarray(v, float).tolist() for k, v in res.params._asdict().items() if k != "model"},
                        step_s=[h["step_time_s"] for h in res.history])
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("always")
    assert make_problem(TuneConfig(**dict(base, batch=3))).mesh is None  # not a multiple of 2: one device
out["warning"] = str(w[0].message) if w else None
print(json.dumps(out))
"""


@pytest.mark.slow  # 100 s (two 3-step tuning runs); test_sharded_training_gradient_equals_one_device is its short counterpart
def test_data_parallel_tuning_on_two_devices_equals_one_device(tmp_path):
    r = subprocess.run([sys.executable, "-c", DATA_PARALLEL], cwd=ROOT, capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    two, one = out["True"], out["False"]
    assert two["devices"] == 2 and one["devices"] == 1  # the training batch is split over both devices
    np.testing.assert_allclose(two["loss"], one["loss"], rtol=1e-12)
    for k in one["params"]:
        a, b = np.asarray(two["params"][k], float), np.asarray(one["params"][k], float)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=0, err_msg=k)
    # no recompilation after the first step: later steps take a fraction of the first
    assert max(two["step_s"][1:]) < 0.5 * two["step_s"][0]
    assert "batch 3 is not a multiple of the 2 devices" in out["warning"]


GRADIENT = """
import os, json
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
import jax
jax.config.update("jax_enable_x64", True)
import dataclasses
import numpy as np
from tuning.train import DEFAULT_TUNE_SPEC, TuneConfig, make_problem
# the fixed-gain family (its gains shared, the plant's batched): the same data-parallel mechanics as
# the RBF family in a third less compile time (the slow test above runs the RBF family)
cfg = TuneConfig(scenario="paper", preset="paper_no_rbf", spec=dict(DEFAULT_TUNE_SPEC), batch=4, horizon=0.05,
                 remat=False)
out = {}
for dp in (True, False):
    prob = make_problem(dataclasses.replace(cfg, data_parallel=dp))
    s = prob.sampler(0)
    (loss, _), g = prob.loss_fn.value_and_grad(prob.raw0, s, 1.0, 1.0, 0.01)
    out[str(dp)] = dict(devices=len(jax.tree_util.tree_leaves(s)[0].sharding.device_set), loss=float(loss),
                        grad=[np.asarray(x, float).ravel().tolist() for x in jax.tree_util.tree_leaves(g)])
print(json.dumps(out))
"""


@pytest.mark.slow  # 30 s; test_data_parallel_tuning_on_two_devices_equals_one_device (slow) checks the sharded path end to end
def test_sharded_training_gradient_equals_one_device():
    r = subprocess.run([sys.executable, "-c", GRADIENT], cwd=ROOT, capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    two, one = out["True"], out["False"]
    assert two["devices"] == 2 and one["devices"] == 1
    assert two["loss"] == pytest.approx(one["loss"], rel=1e-12)
    for a, b in zip(two["grad"], one["grad"]):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-300)


@pytest.mark.slow  # 90 s (a two-process and a one-process tuning run); the sharded gradient test above is its short counterpart
def test_two_process_data_parallel_tuning_equals_one_process(tmp_path):
    cfg = dict(scenario="paper", spec=dict(cx0_rel=[-0.1, 0.1], planing_fraction=[0.0, 0.1]), keep_best=True, steps=3,
               batch=4, horizon=0.05, holdout=4, resample_every=2, remat=False, val_batch=2, val_every=1,
               checkpoint_every=2)
    (tmp_path / "c.json").write_text(json.dumps(cfg))
    tune_cmd = [sys.executable, "-m", "tuning", "--config", str(tmp_path / "c.json"), "--no-progress", "--out"]
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=1"
    r = subprocess.run(tune_cmd + [str(tmp_path / "one")], cwd=ROOT, capture_output=True, text=True, timeout=600,
                       env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    r = subprocess.run([sys.executable, "-m", "scvjax.study.launch", "2", "--", *tune_cmd, str(tmp_path / "two")], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    one, two = (json.loads((tmp_path / d / "gains.json").read_text())["params"] for d in ("one", "two"))
    for k, v in one.items():
        if isinstance(v, (int, float, list)):
            np.testing.assert_allclose(np.asarray(two[k], float), np.asarray(v, float), rtol=1e-12, err_msg=k)
    h1, h2 = (json.loads((tmp_path / d / "history.json").read_text())["history"] for d in ("one", "two"))
    np.testing.assert_allclose([h["loss"] for h in h2], [h["loss"] for h in h1], rtol=1e-12)


def test_use_host_devices_sets_the_count_and_refuses_a_conflicting_one(monkeypatch):
    from scvjax.study import sharding
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    sharding.use_host_devices(1)
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false --xla_force_host_platform_device_count=1"
    sharding.use_host_devices(1)  # the same count again: nothing to change
    assert os.environ["XLA_FLAGS"].count("device_count") == 1
    with pytest.raises(ValueError, match="devices: XLA_FLAGS already sets"):
        sharding.use_host_devices(2)
    for bad in (0, 1.0, True):
        with pytest.raises(ValueError, match="devices: must be an int >= 1"):
            sharding.use_host_devices(bad)


def test_use_host_cores_sets_one_device_per_core_unless_a_count_is_set(monkeypatch):
    from scvjax.study import sharding
    monkeypatch.setattr(sharding, "host_cores", lambda: 8)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    assert sharding.use_host_cores(divides=12) == 6  # the largest count <= 8 that divides the batch
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false --xla_force_host_platform_device_count=6"
    assert sharding.use_host_cores() is None  # a count is set now: left as it is
    monkeypatch.delenv("XLA_FLAGS")
    assert sharding.use_host_cores(divides=7) == 7
    monkeypatch.delenv("XLA_FLAGS")
    assert sharding.use_host_cores(divides=11) is None and "XLA_FLAGS" not in os.environ  # 1 device: nothing set
    monkeypatch.setattr(sharding, "host_cores", lambda: 2)
    with pytest.raises(ValueError, match="use_host_cores.divides: must be an int >= 1"):
        sharding.use_host_cores(divides=0)
    assert sharding.use_host_cores() == 2
    monkeypatch.undo()
    assert sharding.host_cores() >= 1


POPULATION = """
import os, json
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
import jax
jax.config.update("jax_enable_x64", True)
import dataclasses
import jax.numpy as jnp
import numpy as np
from scvjax.study import sharding
from tuning.train import (DEFAULT_TUNE_SPEC, TuneConfig, jittered, make_problem, population_training_loss,
                          training_loss)
cfg = TuneConfig(scenario="paper", preset="paper_no_rbf", spec=dict(DEFAULT_TUNE_SPEC), batch=2, horizon=0.05,
                 remat=False, data_parallel=False)
probs = [make_problem(dataclasses.replace(cfg, seed=k)) for k in range(2)]
p0 = probs[0]
raws = [p0.raw0, jittered(p0.raw0, 0.1, 1)]
batches = [p.sampler(0) for p in probs]
kw = dict(config=p0.train_config, sim=p0.train_sim, obj=p0.objective)
args = (p0.base.params, jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *batches), p0.reference, 1.0, 1.0, 0.01)
stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *raws)
out = {}
for name, mesh in (("two", sharding.sample_mesh()), ("one", None)):
    s = args[1] if mesh is None else sharding.shard_batch(args[1], mesh)
    f = lambda r: jnp.sum(population_training_loss(r, args[0], s, *args[2:], members=2, mesh=mesh, **kw)[0])
    losses = population_training_loss(stacked, args[0], s, *args[2:], members=2, mesh=mesh, **kw)[0]
    g = jax.grad(f)(stacked)
    out[name] = dict(loss=np.asarray(losses).tolist(), grad=[np.asarray(x).ravel().tolist() for x in jax.tree_util.tree_leaves(g)])
sep = [jax.value_and_grad(lambda r: training_loss(r, args[0], b, *args[2:], **kw)[0])(r) for r, b in zip(raws, batches)]
out["separate"] = dict(loss=[float(v) for v, _ in sep],
                       grad=[np.stack([np.asarray(a) for a in xs]).ravel().tolist()
                             for xs in zip(*[jax.tree_util.tree_leaves(g) for _, g in sep])])
print(json.dumps(out))
"""


@pytest.mark.slow  # 30 s; tests/test_convergence.py checks a population against separate runs on one device
def test_a_population_batch_on_two_devices_equals_one_device_and_separate_members():
    r = subprocess.run([sys.executable, "-c", POPULATION], cwd=ROOT, capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for name in ("two", "separate"):
        np.testing.assert_allclose(out[name]["loss"], out["one"]["loss"], rtol=1e-12)
        for a, b in zip(out[name]["grad"], out["one"]["grad"]):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-300)
    assert out["one"]["loss"][0] != out["one"]["loss"][1]  # two members, two different losses


POPULATION_COMPILES = """
import os, logging
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_log_compiles", True)
from tuning.train import DEFAULT_TUNE_SPEC, TuneConfig, tune_population
compiled = []
class Log(logging.Handler):
    def emit(self, record):
        compiled.append(record.getMessage().split(" with ")[0])
logging.getLogger("jax").addHandler(Log())
cfg = TuneConfig(scenario="paper", preset="paper_no_rbf", spec=dict(DEFAULT_TUNE_SPEC), batch=2, horizon=0.05,
                 remat=False, data_parallel=True, steps=3, val_batch=2, val_every=1, holdout=2,
                 plateau_patience=3, optimizer=dict(learning_rate=0.01, warmup=1))
pop = tune_population(cfg, 2)
assert len(jax.devices()) == 2 and len(pop.members[0].history) == 3
from tuning.pareto import pareto_front
front = pareto_front(cfg, [0.5, 2.0])
assert front.steps_used == 3
print(compiled.count("Compiling jit(step_fn)"), compiled.count("Compiling jit(step_all)"))
"""


@pytest.mark.slow  # 15 s (a subprocess with two devices, as every multi-device tuning test here)
def test_a_population_on_two_devices_compiles_its_step_once():
    """The members' parameters (and ``tuning.pareto``'s weightings') go back into the step as host arrays:
    fed back as the step's outputs, committed to the mesh, they changed its input shardings and jit
    compiled the step a second time at step 2 (about 25 s on the admissible defaults)."""
    r = subprocess.run([sys.executable, "-c", POPULATION_COMPILES], cwd=ROOT, capture_output=True, text=True,
                       timeout=600, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr[-3000:]
    step, front = (int(n) for n in r.stdout.strip().splitlines()[-1].split())
    assert step == 1, f"the population step compiled {step} times in 3 steps"
    assert front == 1, f"the Pareto step compiled {front} times in 3 steps"

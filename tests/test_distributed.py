"""Several processes on jax.distributed: real processes on 127.0.0.1 (python -m scvjax.launch).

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
from scvjax import distributed
from scvjax.sweep import sweep
from scvjax.uncertainty import sample_scenarios

ROOT = Path(__file__).resolve().parents[1]
WORKER = [sys.executable, "tests/mp_sweep_worker.py"]
HEARTBEAT = 3.0  # s


def _launch(n, out, *extra, heartbeat=HEARTBEAT, timeout=300):
    cmd = [sys.executable, "-m", "scvjax.launch", str(n), "--heartbeat-timeout", str(heartbeat), "--",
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
        r = subprocess.run([sys.executable, "-m", "scvjax.launch", *args], cwd=ROOT, capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 2 and match in r.stderr, r.stderr
    pre = scvjax.get_preset("recommended")
    sc = sample_scenarios(jax.random.PRNGKey(3), 2)
    with pytest.raises(ValueError, match="resume_dir: a multi-process sweep needs a folder"):
        sweep(pre.params, sc, config=pre.config, processes=distributed.ProcessGroup(index=0, count=2))
    with pytest.raises(ValueError, match="processes: expected a scvjax.distributed.ProcessGroup"):
        sweep(pre.params, sc, config=pre.config, processes=2)

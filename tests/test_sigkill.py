"""A tuning run killed with SIGKILL at a random point and resumed ends with the same gains as an
uninterrupted run (bitwise, same machine and seed)."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CFG = dict(scenario="paper", spec=dict(x0_halfwidth=[1.0, 0.0, 0.5, 0.0]), steps=24, batch=2, horizon=0.2,
           checkpoint_every=2, holdout=4, resample_every=2, optimizer=dict(warmup=1, learning_rate=0.02), remat=False,
           val_batch=2, val_every=3)  # remat off: half the compile time, irrelevant to the resume; keep-best on


def _ckpt_step(path):
    try:
        with np.load(path) as z:
            return json.loads(str(z["meta"]))["step"]
    except Exception:
        return -1


def _run(out, cfg_file, *extra, kill_at=None):
    cmd = [sys.executable, "-m", "tuning", "--out", str(out), "--config", str(cfg_file), "--no-progress", *extra]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    if kill_at is None:
        out_, err = p.communicate(timeout=600)
        assert p.returncode == 0, err.decode()[-2000:]
        return
    # kill at a random moment once the checkpoint of step kill_at[0] exists (+ kill_at[1] seconds)
    ck = out / "checkpoint.npz"
    t0 = time.time()
    while _ckpt_step(ck) < kill_at[0]:
        assert p.poll() is None, p.stderr.read().decode()[-2000:]
        assert time.time() - t0 < 300
        time.sleep(0.005)
    time.sleep(kill_at[1])
    p.send_signal(signal.SIGKILL)
    p.wait()


@pytest.mark.slow  # 100 s (real processes); the default suite checks the checkpoint's load path, checksum and refusal in test_tuning.py::test_bad_checkpoints_are_refused_and_kept and a sweep's resume in test_sweep.py::test_resume_skips_finished_chunks
def test_sigkill_then_resume_equals_uninterrupted(tmp_path):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(CFG))
    _run(tmp_path / "a", cfg)
    rng = np.random.default_rng(int(time.time()))
    target = int(rng.integers(1, CFG["steps"] // CFG["checkpoint_every"])) * CFG["checkpoint_every"]
    delay = float(rng.uniform(0.0, 0.05))
    _run(tmp_path / "b", cfg, kill_at=(target, delay))
    killed_at = _ckpt_step(tmp_path / "b" / "checkpoint.npz")
    print(f"killed {delay:.3f} s after the checkpoint of step {target}; last checkpoint: step {killed_at}/{CFG['steps']}")
    if not (tmp_path / "b" / "report.json").exists():  # killed before the end (usually): resume finishes it
        _run(tmp_path / "b", cfg, "--resume")
    a = json.loads((tmp_path / "a" / "gains.json").read_text())
    b = json.loads((tmp_path / "b" / "gains.json").read_text())
    assert a["params"] == b["params"], f"killed {delay:.3f} s after the checkpoint of step {target}"
    ha = json.loads((tmp_path / "a" / "history.json").read_text())["history"]
    hb = json.loads((tmp_path / "b" / "history.json").read_text())["history"]
    assert [h["loss"] for h in ha] == [h["loss"] for h in hb]

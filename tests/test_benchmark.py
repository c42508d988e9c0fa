"""The benchmark harness runs (--quick) and writes the promised JSON keys. No timing is asserted."""
import json

import pytest

from experiments.benchmark import main


@pytest.mark.slow  # 75 s; the benchmark is a measuring tool, its numbers are checked by running it
def test_quick_benchmark_schema(tmp_path):
    out = tmp_path / "b.json"
    assert main(["--quick", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    for k in ("forward_sample_steps_per_s", "grad_over_forward", "grad_peak_bytes", "compile_s", "speedup_vs_numpy",
              "speedup_vs_scipy", "flops_per_sample_step", "peak_flops", "roofline_fraction"):
        assert k in d, k
    for dt in ("float32", "float64"):
        assert set(d["forward_sample_steps_per_s"][dt]) == {"1", "16", "256", "4096"}
        assert all(v > 0 for v in d["forward_sample_steps_per_s"][dt].values())
    for h, v in d["grad_peak_bytes"].items():
        assert set(v) == {"checkpoint", "no_checkpoint"} and all(x > 0 for x in v.values())
    assert set(d["compile_s"]) == set(d["grad_peak_bytes"])
    assert d["flops_per_sample_step"] > 0 and 0 < d["roofline_fraction"] < 1
    assert d["batched_over_vmap_float32"] > 0
    assert all(v > 0 for v in d["forward_float32_two_devices"].values())


@pytest.mark.slow
def test_profile_harness_runs(tmp_path):
    from experiments.benchmark_profile import main as profile_main
    out = tmp_path / "p.json"
    assert profile_main(["--batch", "8", "--steps", "4", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    for k in ("forward", "value_and_grad"):
        assert d[k]["while_body_fusions"] > 0 and d[k]["bytes_accessed_per_sample_step"] > 0

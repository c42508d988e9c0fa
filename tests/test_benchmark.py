"""The benchmark harness runs (--quick) and writes the promised JSON keys. No timing is asserted."""
import json

import pytest

from experiments.benchmarks.benchmark import main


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
    from experiments.benchmarks.benchmark_profile import main as profile_main
    out = tmp_path / "p.json"
    assert profile_main(["--batch", "8", "--steps", "4", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    for k in ("forward", "value_and_grad"):
        assert d[k]["while_body_fusions"] > 0 and d[k]["bytes_accessed_per_sample_step"] > 0


def test_loop_kernels_names_every_loop_of_a_nested_scan_and_its_gradient():
    import jax
    import jax.numpy as jnp

    from experiments.benchmarks.benchmark_tuning_step import loop_kernels

    def f(w, x):
        def inner(c, _):
            return jnp.sin(c * w) + jnp.exp(-c), None

        def outer(c, _):
            return jax.lax.scan(inner, c, None, length=5)[0], None

        return jnp.sum(jax.lax.scan(outer, x, None, length=3)[0])

    x = jnp.linspace(0.1, 1.0, 8)
    fwd = loop_kernels(jax.jit(f).lower(1.0, x).compile().as_text())
    assert [lp["path"] for lp in fwd] == ["while 1", "while 1/while 1"]  # one loop per scan, nested
    grad = loop_kernels(jax.jit(jax.grad(f)).lower(1.0, x).compile().as_text())
    paths = [lp["path"] for lp in grad]
    assert len([p for p in paths if "/" not in p]) == 2  # the forward pass and the backward pass
    assert any("/" in p for p in paths)
    assert all(lp["kernels"] == sum(lp["by_kind"].values()) > 0 for lp in grad)
    # the forward pass of a gradient stores its residuals into loop buffers, in place
    assert any("in-place store fusion" in lp["by_kind"] for lp in grad)


@pytest.mark.parametrize("argv,match", [
    (["--batches", "0"], "--batches: every batch must be >= 1"),
    (["--calls", "0"], "--calls: must be >= 1"),
    (["--horizon", "-1"], "--horizon: must be > 0"),
    (["--devices", "0"], "--devices: must be an int >= 1"),
    (["--blocks", "0"], "--blocks: every block must be >= 1"),
    (["--blocks", "7", "--horizon", "0.05"], "--blocks: every block must divide the 50 control steps, got [7]"),
])
def test_tuning_step_benchmark_refuses_bad_arguments(argv, match, capsys):
    from experiments.benchmarks.benchmark_tuning_step import main as step_main
    with pytest.raises(SystemExit):
        step_main(argv)
    assert match in capsys.readouterr().err


@pytest.mark.slow  # 40 s: compiles the tuner's forward and value-and-grad
def test_tuning_step_benchmark_writes_times_and_kernel_counts(tmp_path):
    from experiments.benchmarks.benchmark_tuning_step import main as step_main
    out = tmp_path / "t.json"
    step_main(["--batches", "2", "--calls", "1", "--horizon", "0.05", "--blocks", "10", "--json", str(out)])
    d = json.loads(out.read_text())
    row, other = d["rows"]
    assert row["tuner_block"] and not other["tuner_block"] and other["block"] == 10 and other["value_and_grad_s"] > 0
    assert row["batch"] == 2 and row["control_steps"] == 50 and row["forward_s"] > 0 and row["value_and_grad_s"] > 0
    assert d["kernels"]["batch"] == 2 and len(d["kernels"]["loops"]) >= 3
    assert any(lp["by_kind"].get("in-place store fusion") for lp in d["kernels"]["loops"])

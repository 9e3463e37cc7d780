"""benchmarks/gpu.sh, the prepared GPU check, run on the CPU at a small size: it measures
both dtypes and the sweep, writes its report row by row, skips a size estimated past its
time budget, and on a GPU gives the ratio to the CPU rows of the same size and dtype."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import jslug


ROOT = Path(__file__).parent.parent


def test_gpu_script_runs_on_the_cpu_at_a_small_size(tmp_path):
    # 100k particles would take minutes here: the 1 s budget must skip them (after the first
    # size of each dtype, which always runs)
    # (the sweep part is measured in-process below, on a compiled program the sweep tests share)
    out = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu.sh"), "--sizes", "300", "100000", "--members", "0",
                          "--steps", "2", "--repeats", "1", "--budget-s", "1", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=900, env=dict(os.environ))
    assert out.returncode == 0, out.stderr[-3000:]
    rep = json.loads((tmp_path / "gpu_cpu.json").read_text())
    rows = rep["rows"]
    assert [r["dtype"] for r in rows] == ["float64", "float32"]
    for r in rows:
        assert "error" not in r, r
        assert 250 <= r["particles"] <= 350 and r["particle_steps_per_s"] > 0 and r["cg_iters_per_step"] > 0
    assert rep["meta"]["skipped"] == ["100000 float64", "100000 float32"]
    assert rep["sweep"] is None
    md = (tmp_path / "gpu_cpu.md").read_text()
    assert md.count("| float64 |") == 1 and md.count("| float32 |") == 1
    assert "Skipped (estimated past the time budget): 100000 float64, 100000 float32" in md


def _gpu_module():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import gpu
    finally:
        sys.path.pop(0)
    return gpu


# the sweep tests' farm scene in one batch of two: the program they compile (same xdist group)
@pytest.mark.xdist_group("farm")
def test_gpu_script_sweep_part_times_a_cold_and_a_warm_batch(tmp_path):
    gpu = _gpu_module()
    sc = jslug.scenes.horizontal_slug("coarse", L0=0.1, P=2e3, f=0.02, dt=2.5e-4, t_end=0.01, output_interval=0.0025,
                                      solver=jslug.Solver())
    r = gpu.measure_sweep(2, scene=sc)
    assert r["members"] == 2 and r["completed"] == 2 and r["same_as_cold"] is True
    assert r["steps_per_member"] == 40 and r["member_steps_per_s"] == pytest.approx(80 / r["warm_s"])
    assert r["warm_s"] > 0 and r["cold_s"] > 0  # (cold is warm too where the program is cached)
    meta = {"device": "cpu: cpu", "jax": "x", "cpus": 2, "steps": 1, "repeats": 1, "date": "d", "skipped": []}
    text = gpu.report(meta, [], r, tmp_path, "gpu_cpu")
    assert "Sweep: 2 members of a 434-particle slug, 40 steps each, one batch" in text and "2 completed" in text


def test_gpu_report_gives_the_ratio_to_the_cpu_rows(tmp_path):
    gpu = _gpu_module()
    row = {"particles": 10000, "dtype": "float64", "compile_s": 30.0, "step_s": 0.001, "particle_steps_per_s": 1e7,
           "cg_iters_per_step": 80.0, "rebuild_fraction": 0.1, "state_bytes": 5e6, "peak_device_bytes": 2e9}
    cpu = dict(row, particle_steps_per_s=2e5)
    (tmp_path / "gpu_cpu.json").write_text(json.dumps({"rows": [cpu]}))
    meta = {"device": "gpu: H100", "jax": "x", "cpus": 16, "steps": 10, "repeats": 3, "date": "d", "skipped": []}
    failed = {"target": 1000000, "dtype": "float32", "error": "XlaRuntimeError: RESOURCE_EXHAUSTED"}
    text = gpu.report(meta, [row, dict(row, dtype="float32"), failed], None, tmp_path, "gpu")
    assert "| 10000 | float64 | 30.0 | 1.00 | 1e+07 | 50.0 | 80.0 | 0.10 | 5.0 | 2000 |" in text
    assert "| 10000 | float32 | 30.0 | 1.00 | 1e+07 | - |" in text  # no CPU row for float32
    assert "| 1000000 | float32 | | | | | | | | XlaRuntimeError: RESOURCE_EXHAUSTED |" in text
    assert json.loads((tmp_path / "gpu.json").read_text())["rows"][2] == failed
    assert (tmp_path / "gpu.md").read_text() == text + "\n"

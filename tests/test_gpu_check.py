"""benchmarks/gpu_check.py in its CPU mode at toy sizes: every figure is produced by the code the GPU runs, and
the bookkeeping (MFU, the 200k-iteration projection) is checked; its timings are not asserted."""

from __future__ import annotations

import json

import pytest

from benchmarks import gpu_check


def test_vendor_peaks_follow_the_device_name():
    assert gpu_check.vendor_peak("NVIDIA H100 80GB HBM3") == 989.0  # SXM
    assert gpu_check.vendor_peak("NVIDIA H100 PCIe") == 756.0
    assert gpu_check.vendor_peak("NVIDIA H200") == 989.0
    assert gpu_check.vendor_peak("cpu") is None


def test_the_cpu_mode_gives_every_figure(tmp_path, capsys):
    sizes = gpu_check.QUICK | {"views": 4, "view_batch": 4, "iterations": 1, "eval_episodes": 2}
    result = gpu_check.run("cpu", tmp_path / "check.json", sizes)
    assert json.loads((tmp_path / "check.json").read_text()) == json.loads(json.dumps(result))
    e, t = result["extract"], result["train"]
    assert e["architecture"] == "tiny-random" and e["attention"] == "sdpa" and e["latent_shape"] == [4, 32, 128]
    assert e["achieved_tflops"] == pytest.approx(e["views_per_s"] * e["gflops_per_view"] / 1e3)
    assert e["mfu_measured_peak"] == pytest.approx(e["achieved_tflops"] / result["peak"]["gemm_tflops"])
    assert t["projected_hours_200k"] == pytest.approx(200_000 * 2 * t["step_ms"] / 3.6e6)
    assert t["speedup_vs_official"] == pytest.approx(86.9 / t["projected_hours_200k"])
    assert t["eval_episodes"] == 2 and t["eval_episodes_per_s"] > 0
    out = capsys.readouterr().out
    assert "views/s" in out and "200k iterations in" in out and "episodes/s" in out

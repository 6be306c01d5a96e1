"""The training benchmark runs the real train step of a tiny model and writes its rows."""

import json
import math

import pytest

from train import bench

NUMBERS = ("train_samples_per_s", "train_flops_per_step", "train_tflops", "peak_fraction")


@pytest.mark.slow
def test_bench_writes_finite_positive_rows(tmp_path):
    out = tmp_path / "bench.json"
    # Batch 8: a multiple of the fake CPU devices the test session sets up.
    bench.main(
        [
            "--config",
            "tiny",
            "--models",
            "goal_policy",
            "--steps",
            "2",
            "--repeats",
            "1",
            "--batch",
            "8",
            "--out",
            str(out),
        ]
    )
    (row,) = json.loads(out.read_text())
    assert row["model"] == "goal_policy" and row["config"] == "tiny" and row["batch"] == 8
    assert "cpu" in row["device"]
    for key in NUMBERS:
        assert math.isfinite(row[key]) and row[key] > 0, (key, row[key])
    assert "sampler_unit" not in row  # goal_policy has no sampler

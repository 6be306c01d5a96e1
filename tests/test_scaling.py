"""The scaling benchmark trains and plans on 1 and 2 of the fake CPU devices and writes its rows."""

import json
import math

import pytest

from train import scaling


@pytest.mark.slow
def test_scaling_writes_train_and_plan_rows(tmp_path):
    out = tmp_path / "scaling.json"
    # goal_policy: the tiny model whose train step compiles fastest (the video model's takes ~30 s
    # per device count on CPU); the stand-in planner at one step of one DDIM step.
    argv = ["--model", "goal_policy", "--config", "tiny", "--counts", "1,2"]
    argv += ["--per-device-batch", "1", "--steps", "1", "--repeats", "1"]
    argv += ["--horizon", "1", "--ddim-steps", "1", "--width", "8", "--clip-len", "4"]
    returned = scaling.main(argv + ["--out", str(out)])
    rows = json.loads(out.read_text())
    assert rows == json.loads(json.dumps(returned))
    assert [(r["kind"], r["devices"]) for r in rows] == [
        ("train", 1),
        ("plan", 1),
        ("train", 2),
        ("plan", 2),
    ]
    for row in rows:
        assert row["device"] == "cpu"
        rate = "samples_per_s" if row["kind"] == "train" else "plans_per_s"
        keys = (rate, "efficiency") + (("clips_per_s",) if row["kind"] == "plan" else ())
        for key in keys:
            assert math.isfinite(row[key]) and row[key] > 0, (row["kind"], key, row[key])
        if row["devices"] == 1:
            assert row["efficiency"] == 1.0
    train2, plan2 = rows[2], rows[3]
    assert train2["batch"] == 2 and train2["model"] == "goal_policy" and not train2["fsdp"]
    assert plan2["problems"] == 2
    # H * B * A * D = 1 * 2 * 2 * 2 clips a plan
    assert plan2["clips_per_s"] == pytest.approx(plan2["plans_per_s"] * 8)

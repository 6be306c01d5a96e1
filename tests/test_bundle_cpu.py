"""The shipped `cpu` bundle (bundles/cpu): every model loads with the shapes the code builds, a
missing model is named, and the demo plans and acts with it at a tiny budget."""

from __future__ import annotations

import json
import os
import shutil

import pytest

from envs.tabletop import tasks as T
from eval import demo, runner
from vlp_jax import bundle as bundle_module
from vlp_jax import registry
from vlp_jax.checkpoint import CheckpointNotFoundError

BUNDLE = os.path.join(os.path.dirname(__file__), "..", "bundles", "cpu")


@pytest.mark.slow
def test_every_model_loads_at_the_cpu_size():
    for name in registry.MODEL_NAMES:
        model = bundle_module.load_model(BUNDLE, name)  # checks params against the code's shapes
        assert model.config.name == "cpu", name
        assert model.step > 0, name
    b = bundle_module.load(BUNDLE)
    assert b.image_shape == (24, 40)
    assert b.clip_len == b.configs["video"].frames


@pytest.mark.parametrize("missing", ["video", "goal_policy"])
def test_a_missing_model_is_named(tmp_path, missing):
    copy = tmp_path / "bundle"
    shutil.copytree(BUNDLE, copy)
    shutil.rmtree(copy / missing)
    with pytest.raises(CheckpointNotFoundError, match=missing):
        bundle_module.load_model(str(copy), missing)
    if missing == "video":
        with pytest.raises(CheckpointNotFoundError, match="video"):
            bundle_module.load(str(copy))


@pytest.mark.slow
def test_demo_plans_and_acts_at_a_tiny_budget(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = demo.main([
        "--bundle", BUNDLE, "--out", str(out), "--tasks", "make_line", "--ddim-steps", "2",
        "--beams", "1", "--text-branch", "2", "--video-branch", "1", "--horizon", "2",
        "--replan-horizon", "1", "--frames-per-plan", "1", "--max-steps", "8",
    ])
    assert rc == 0
    for name in ("vlp_make_line.gif", "vlp_make_line_plan.gif", "vlp_make_line_tree.png"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    (row,) = summary["rows"]
    clip_len = bundle_module.load(BUNDLE).clip_len
    assert row["first_plan_video_shape"] == [1 + 2 * clip_len, 24, 40, 3]
    assert len(row["first_plan_text"]) == 2
    assert 1 <= row["execution_steps"] <= 8
    assert row["plans"] >= 1
    assert "make_line" in capsys.readouterr().out
    # The evaluation's held-out boards and phrasings, never a dataset's.
    assert summary["board_reset_seeds"] == [runner.reset_seed(0, 0)] >= [runner.EVAL_SEED_BASE]
    assert row["goal"] in T.HELD_OUT_GOAL_TEMPLATES["make_line"]

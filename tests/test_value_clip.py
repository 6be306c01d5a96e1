"""The planner's value clip is in clips of progress: its threshold in steps to go scales with the
bundle's clip span (S frames x frame stride), a bundle carries the clip it was exported with, and
every description prints both units."""

import dataclasses
import os

import jax
import numpy as np
import pytest

from plan import stand_in
from plan.config import (
    PAPER_VALUE_CLIP,
    PlanConfig,
    describe,
    differences,
    for_bundle,
    setting,
    value_clip_in_clips,
    value_clip_in_steps,
)
from plan.search import plan
from vlp_jax import bundle as bundle_lib
from vlp_jax import checkpoint

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BUNDLE = stand_in.line_bundle(clip_len=3, noise=0.1)  # frame_stride 1: a clip spans 3 steps
CONFIG = PlanConfig(beams=2, text_branch=2, video_branch=2, horizon=3, replace_every=2)
GOALS = [stand_in.goal_text(8), stand_in.goal_text(1)]
IMAGES = np.asarray(stand_in.render(np.array([0.2, 0.9])) * 255 + 0.5).astype(np.uint8)
KEYS = jax.random.split(jax.random.key(0), 2)


def test_the_papers_clip_is_50_steps_of_a_16_frame_stride_4_clip():
    assert PAPER_VALUE_CLIP == 50 / 64 == 0.78125
    paper = dataclasses.replace(BUNDLE, clip_len=16, frame_stride=4)
    assert value_clip_in_steps(setting("video_plans"), paper) == 50.0


@pytest.mark.parametrize("stride", [1, 2, 5])
def test_the_threshold_in_steps_scales_with_the_clip_span(stride):
    bundle = dataclasses.replace(BUNDLE, frame_stride=stride)
    assert bundle.clip_span == 3 * stride
    config = dataclasses.replace(CONFIG, value_clip=1.25)
    assert value_clip_in_steps(config, bundle) == 1.25 * 3 * stride


@pytest.mark.slow
def test_one_clip_at_stride_4_plans_as_four_clips_at_stride_1():
    # Both are 12 steps to go: the same filter, so the same plan; and a jump the filter passes
    # at stride 4 (12 steps) is one it discards at stride 1 (3 steps).
    wide = plan(dataclasses.replace(BUNDLE, frame_stride=4), IMAGES, GOALS,
                dataclasses.replace(CONFIG, value_clip=1.0), KEYS)
    narrow = plan(BUNDLE, IMAGES, GOALS, dataclasses.replace(CONFIG, value_clip=4.0), KEYS)
    np.testing.assert_array_equal(wide.tree_discarded, narrow.tree_discarded)
    np.testing.assert_array_equal(wide.video, narrow.video)
    tight = plan(BUNDLE, IMAGES, GOALS, dataclasses.replace(CONFIG, value_clip=1.0), KEYS)
    assert tight.tree_discarded.sum() > wide.tree_discarded.sum()


def test_the_config_s_clip_wins_then_the_bundle_s_then_the_paper_s():
    shipped = dataclasses.replace(BUNDLE, value_clip=1.5)
    assert value_clip_in_clips(CONFIG, shipped) == 1.5
    assert value_clip_in_clips(dataclasses.replace(CONFIG, value_clip=0.5), shipped) == 0.5
    assert value_clip_in_clips(CONFIG, BUNDLE) == PAPER_VALUE_CLIP  # a bundle recording none
    assert value_clip_in_clips(CONFIG) == PAPER_VALUE_CLIP
    assert for_bundle(CONFIG, shipped).value_clip == 1.5


def test_describe_prints_the_clip_in_clips_and_steps():
    cpu_like = dataclasses.replace(BUNDLE, clip_len=4, frame_stride=5)  # 20-step clips
    line = describe("execution", setting("execution"), cpu_like)
    assert "value clip 0.78 clips (15.6 steps)" in line
    assert line.startswith("execution (the paper's: ")  # the paper's clip, in clips
    kitchen = dataclasses.replace(BUNDLE, clip_len=4, frame_stride=3)  # 12-step clips
    config = setting("execution", value_clip=1.25)
    line = describe("execution", config, kitchen)
    assert "value_clip 1.25 (paper 0.78125)" in line
    assert "value clip 1.25 clips (15.0 steps)" in line
    assert differences("execution", config, kitchen) == {"value_clip": (1.25, PAPER_VALUE_CLIP)}
    assert "value clip 0.78 clips," in describe("video_plans", setting("video_plans"))


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), 50.0, True, "1"])
def test_a_bad_value_clip_is_one_clear_error(bad):
    with pytest.raises(ValueError, match=r"PlanConfig.value_clip must be") as error:
        setting("execution", value_clip=bad)
    assert "\n" not in str(error.value)


def test_a_bundle_refuses_a_bad_clip_or_stride():
    with pytest.raises(ValueError, match="bundle.value_clip must be None or a finite"):
        dataclasses.replace(BUNDLE, value_clip=float("nan")).validate()
    with pytest.raises(ValueError, match="bundle.frame_stride must be a positive int"):
        dataclasses.replace(BUNDLE, frame_stride=0).validate()


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """The shipped cpu planner (VLM and video model) as a training workdir, which records no
    value clip (as a bundle exported before bundles recorded one)."""
    work = tmp_path_factory.mktemp("work")
    for name in ("vlm", "video"):
        source = checkpoint.checkpoint_dir(os.path.join(ROOT, "bundles", "cpu", name))
        restored = checkpoint.restore_params(source, items=(bundle_lib.INFERENCE_PARAMS,))
        manager = checkpoint.make_manager(checkpoint.checkpoint_dir(work / name))
        extras = {k: v for k, v in restored.extras.items() if k != bundle_lib.VALUE_CLIP_KEY}
        checkpoint.save(manager, restored.step, restored.state, config=restored.config,
                        extras=extras)
        checkpoint.wait(manager)
        manager.close()
    return work


def test_a_bundle_without_a_clip_loads_with_its_span(workdir):
    loaded = bundle_lib.load(str(workdir))
    assert loaded.value_clip is None and (loaded.clip_len, loaded.frame_stride) == (4, 5)
    assert value_clip_in_steps(setting("execution"), loaded) == PAPER_VALUE_CLIP * 20


def _recorded(out):
    """The extras a bundle's VLM records (what export wrote beside its params)."""
    ckpt = checkpoint.checkpoint_dir(os.path.join(out, "vlm"))
    return checkpoint.restore_params(ckpt, items=()).extras


def test_an_exported_bundle_carries_its_clip(workdir, tmp_path):
    from train import export

    export.main(["--workdir", str(workdir), "--out", str(tmp_path / "b"), "--value-clip", "1.25"])
    assert _recorded(tmp_path / "b")[bundle_lib.VALUE_CLIP_KEY] == 1.25
    loaded = bundle_lib.load(str(tmp_path / "b"))
    assert loaded.value_clip == 1.25 and loaded.clip_span == 20
    assert value_clip_in_steps(CONFIG, loaded) == 25.0  # the bundle's clip, over its span
    # By default the clip of the experiment the VLM was trained in (cpu: none set, the paper's).
    export.export(str(workdir), str(tmp_path / "c"))
    assert _recorded(tmp_path / "c")[bundle_lib.VALUE_CLIP_KEY] == PAPER_VALUE_CLIP
    assert export.experiment_value_clip("aloha_cpu") == 1.25


def test_export_refuses_a_bad_clip_and_an_unknown_experiment(workdir, tmp_path):
    from train import export

    with pytest.raises(ValueError, match=r"--value-clip must be in \(0, 10\] clips"):
        export.export(str(workdir), str(tmp_path / "b"), value_clip=50.0)
    with pytest.raises(ValueError, match="not one of configs/.*pass --value-clip"):
        export.experiment_value_clip("no_such_experiment")
    assert not os.path.exists(tmp_path / "b")

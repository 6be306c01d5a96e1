"""Training entry points on a very small generated dataset, `vlp_jax.bundle.load`, and planning
with what they trained; configs and loaders reject bad input clearly.

Every model trains for two steps only: these tests check the wiring (data -> batches -> loop ->
checkpoint -> loader -> planner) and that held-out metrics come out finite; that each model can
learn is the model tests' job.
"""

import dataclasses
import json
import math
import os
import shutil

import jax
import numpy as np
import pytest

import configs as experiments
from envs import generate
from envs.tabletop import tasks
from plan.config import PlanConfig
from plan.search import plan
from train import __main__ as train_main
from train import common, configs, export, video, vlm
from train import policy as policy_train
from vlp_jax import bundle, checkpoint, data, registry, text
from vlp_jax.models import policy
from vlp_jax.models import vlm as vlm_model

STEPS = 2


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    c = experiments.load("tiny").data  # the CPU route
    c.train_episodes, c.validation_episodes, c.batch_size, c.max_steps = 6, 2, 8, 600
    path = str(tmp_path_factory.mktemp("data") / "tiny")
    generate.generate(c, path)
    return path


def tiny(model, dataset):
    c = configs.get_config(model, "tiny")
    c.data.path = dataset
    c.num_steps, c.log_every = STEPS, 1
    return c


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return str(tmp_path_factory.mktemp("workdirs") / "tiny")


@pytest.fixture(scope="module")
def video_metrics(dataset, workdir):
    return video.train_and_evaluate(tiny("video", dataset), os.path.join(workdir, "video"))


@pytest.fixture(scope="module")
def vlm_metrics(dataset, workdir):
    return vlm.train_and_evaluate(tiny("vlm", dataset), os.path.join(workdir, "vlm"))


def assert_finite(metrics, keys):
    for key in keys:
        assert key in metrics, f"{key} missing from {sorted(metrics)}"
        assert math.isfinite(metrics[key]), f"{key} = {metrics[key]}"


def test_every_registered_model_has_a_trainer_a_group_and_a_make_target():
    makefile = open(os.path.join(os.path.dirname(__file__), "..", "Makefile")).read()
    assert set(registry.names(group="baselines")) == {"unipi", "lang_policy", "lang_policy_short"}
    for spec in registry.MODELS.values():
        trainer = train_main.entry_point(spec.name)
        assert trainer.__name__ == spec.trainer and callable(trainer.train_and_evaluate)
        assert spec.name in train_main.GROUPS[spec.group] and spec.name in train_main.GROUPS["all"]
        assert spec.make_target in makefile, spec.make_target
    with pytest.raises(ValueError, match="unknown model 'diffusion'.*lang_policy_short"):
        registry.get("diffusion")


def test_configs_cover_every_model_and_size():
    for model in registry.MODEL_NAMES:
        for name in configs.config_names():
            c = configs.get_config(model, name)
            assert c.model_name == model and c.data.path == f"data/{name}"
            assert c.batch_size % 8 == 0  # the fake-device count of the test session
    assert configs.get_config("unipi", "small").model.text_source == "goal"
    assert configs.get_config("lang_policy", "small").data.text == "goal"
    assert configs.get_config("lang_policy_short", "small").data.text == "instruction"
    small = configs.get_config("video", "small")
    assert small.model.frames * small.data.frame_stride == 32  # 3.2 s clips at 10 Hz
    with pytest.raises(ValueError, match="cpu, paper, small, tiny"):
        configs.get_config("video", "huge")
    with pytest.raises(ValueError, match="goal_policy"):
        configs.get_config("diffusion", "tiny")


@pytest.mark.slow
def test_tokenizer_knows_every_world_text(dataset):
    config = tiny("vlm", dataset)
    config2, train, val, tokenizer = common.prepare(config)
    assert config2.model.vocab_size == tokenizer.vocab_size
    assert config.model.vocab_size != tokenizer.vocab_size  # the input config is not changed
    texts = tasks.all_instruction_texts() + tasks.all_goal_texts()
    tokens = tokenizer.encode(texts, 16)
    assert not np.any(tokens == text.UNK)
    assert train.num_episodes == 6 and val.num_episodes == 2


@pytest.mark.slow
def test_video_entry_point(video_metrics, workdir):
    assert_finite(video_metrics, ["eval/psnr", "eval/ssim", "eval/loss", "train/loss"])
    assert video_metrics["step"] == STEPS
    assert 0.0 < video_metrics["eval/psnr"] < 100.0
    assert os.path.getsize(os.path.join(workdir, "video", "samples.gif")) > 0


@pytest.mark.slow
def test_vlm_entry_point(vlm_metrics):
    assert_finite(vlm_metrics, ["eval/exact_match", "eval/token_accuracy",
                                "eval/value_mae_steps", "eval/loss"])
    assert 0.0 <= vlm_metrics["eval/exact_match"] <= vlm_metrics["eval/token_accuracy"] <= 1.0
    assert vlm_metrics["eval/value_mae_steps"] > 0.0


@pytest.mark.slow
def test_main_trains_a_baseline_policy_and_writes_the_summary(dataset, workdir):
    # main -> the registry's trainer, train.policy, the language-conditioned sampler.
    train_main.main(["--model", "lang_policy_short", "--config", "tiny", "--workdir", workdir,
                     "--data", dataset, f"--config.num_steps={STEPS}"])
    with open(os.path.join(workdir, train_main.SUMMARY)) as f:
        summary = json.load(f)
    entry = summary["lang_policy_short"]
    assert_finite(entry["held_out"], ["action_mse", "action_mae_m"])
    assert entry["steps"] == STEPS and entry["device"].startswith(f"{jax.device_count()}x")
    policies = bundle.load_policies(workdir)
    assert list(policies) == ["lang_policy_short"]
    model = policies["lang_policy_short"]
    assert model.config.kind == "language" and model.step == STEPS
    # The tabletop's policies train without the auxiliary head (configs/common.py says why).
    assert policy.aux_dim(model.config) == 0 and not {"aux_hidden", "aux_out"} & set(model.params)
    images = np.zeros((2, 24, 40, 3), np.float32)
    tokens = model.tokenizer.encode(tasks.all_instruction_texts()[:2], model.config.text_len)
    state = np.zeros((2, policy.state_dim(model.config)), np.float32)  # pusher, setpoint
    action = policy.act(model.params, model.config, images, tokens, state)
    assert action.shape == (2, 2) and np.all(np.abs(action) <= model.config.action_scale)
    with pytest.raises(ValueError, match="unipi"):
        video.train_and_evaluate(tiny("vlm", dataset), os.path.join(workdir, "x"))


@pytest.mark.slow
def test_inverse_dynamics_is_trained_and_applied_on_the_plan_frame_spacing(dataset, workdir):
    from eval.closed_loop import LoopConfig, video_chunk
    from eval.models import load_models

    config = tiny("inverse", dataset)
    policy_train.train_and_evaluate(config, os.path.join(workdir, "inverse"))
    stride = config.data.frame_stride
    trained = bundle.load_model(workdir, "inverse")
    assert trained.data["inverse_spacing"] == stride == 4
    models = load_models(workdir)
    assert models.inverse.spacing == stride
    video = np.zeros((2, 5, 24, 40, 3), np.uint8)
    loop = LoopConfig(frames_per_plan=2, calls_per_frame=stride, extraction="inverse_dynamics")
    chunk = video_chunk(video, None, models.inverse, loop)
    assert chunk.num_steps == 2 * stride
    # The world's observation: the effector state the policy reads with the plan frames.
    obs = {"image": video[:, 0], "effector_translation": np.full((2, 2), 0.3, np.float32),
           "effector_target": np.full((2, 2), 0.3, np.float32)}
    assert chunk.act(0, obs).shape == (2, 2)
    np.testing.assert_array_equal(chunk.act(0, obs), chunk.act(stride - 1, obs))
    with pytest.raises(ValueError, match="4 control steps apart"):
        video_chunk(video, None, models.inverse, dataclasses.replace(loop, calls_per_frame=1))


@pytest.mark.slow
def test_a_read_then_act_goal_policy_trains_its_reader_first_and_keeps_it_frozen(
    dataset, tmp_path
):
    """arch="reader": the reader's own run in workdir/reader (held-out position errors), then
    the head on its readings with the reader frozen: the trained policy carries exactly the
    reader's params, reads the steps left to its goal frame, and runs in the closed loop."""
    from envs.tabletop import constants
    from eval.closed_loop import LoopConfig, video_chunk
    from eval.models import load_models

    workdir = str(tmp_path / "w")
    config = tiny("goal_policy", dataset)
    config.model.update(
        arch="reader", reader_extent=tuple(constants.IMAGE_EXTENT), reader_steps=STEPS,
        state_keys=("effector_translation", "effector_target", "goal_steps"), state_dim=5,
        goal_steps=True,
    )
    final = policy_train.train_and_evaluate(config, os.path.join(workdir, "goal_policy"))
    assert final["step"] == STEPS and np.isfinite(final["eval/action_mae_m"])
    reader_dir = os.path.join(workdir, "goal_policy", policy_train.READER_DIR)
    with open(os.path.join(reader_dir, "final_metrics.json")) as f:
        reader_metrics = json.load(f)
    assert_finite(reader_metrics, ["eval/position_error_first_m", "eval/position_error_last_m"])
    reader = checkpoint.restore_params(checkpoint.checkpoint_dir(reader_dir),
                                       items=("ema_params",)).state["ema_params"]
    model = bundle.load_model(workdir, "goal_policy")
    for a, b in zip(jax.tree.leaves(reader), jax.tree.leaves(model.params["reader"]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    models = load_models(workdir)
    rng = np.random.default_rng(0)
    video = rng.integers(0, 255, (2, 3, 24, 40, 3), dtype=np.uint8)
    chunk = video_chunk(video, models.goal_policy, None,
                        LoopConfig(frames_per_plan=2, calls_per_frame=4))
    obs = {"image": video[:, 0], "effector_translation": np.full((2, 2), 0.3, np.float32),
           "effector_target": np.full((2, 2), 0.3, np.float32)}
    first, last = chunk.act(0, obs), chunk.act(3, obs)  # 4 steps left, then 1
    assert first.shape == (2, 2) and not np.allclose(first, last)
    with_steps = dict(obs, goal_steps=np.full(2, 4.0, np.float32))
    np.testing.assert_allclose(
        first, models.goal_policy.act_images(video[:, 0], video[:, 1], with_steps), rtol=1e-6
    )
    # Its reader's report: every object's error, the pusher's split by where it is.
    from eval import reader_report
    from vlp_jax import data as data_module

    report = reader_report.measure(
        models.goal_policy, data_module.load_flat(dataset, "validation", progress=False), 64, 0)
    assert len(report["objects"]) == 9 and report["frames"] <= 64
    assert all(np.isfinite(r["error_cm"]) for r in report["objects"].values())
    split = report["pusher_by_place"]
    assert split["on a block"]["frames"] + split["clear"]["frames"] == report["frames"]
    # A new head (the head's keys changed: its horizon, its effector-relative readings) in a
    # workdir that holds the reader's run trains on that reader instead of retraining it.
    other = str(tmp_path / "other")
    shutil.copytree(reader_dir, os.path.join(other, "goal_policy", policy_train.READER_DIR))
    config.data.max_horizon = 2
    config.model.reader_relative = True
    policy_train.train_and_evaluate(config, os.path.join(other, "goal_policy"))
    head = bundle.load_model(other, "goal_policy")
    for a, b in zip(jax.tree.leaves(reader), jax.tree.leaves(head.params["reader"]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # A reader key is not the head's: changing it is refused rather than mixed.
    config.model.reader_width = 8
    with pytest.raises(checkpoint.ConfigMismatchError, match="model.reader_width"):
        policy_train.train_and_evaluate(config, os.path.join(other, "goal_policy"))


@pytest.mark.slow
def test_an_inverse_chunk_is_trained_on_the_actions_between_frames_and_run_in_order(
    dataset, tmp_path
):
    """model.chunk = the spacing: the inverse model regresses the spacing's actions themselves;
    the closed loop asks once per plan frame and executes them one after another; eval.follow
    compares each with the expert's. A chunk of another length, or on the goal policy, is refused
    before training."""
    from eval import follow
    from eval.closed_loop import LoopConfig, video_chunk
    from eval.models import load_models

    workdir = str(tmp_path / "w")
    config = tiny("inverse", dataset)
    config.model.chunk = stride = config.data.frame_stride
    final = policy_train.train_and_evaluate(config, os.path.join(workdir, "inverse"))
    assert final["step"] == STEPS and np.isfinite(final["eval/action_mae_m"])
    models = load_models(workdir)
    assert models.inverse.chunk == models.inverse.spacing == stride
    rng = np.random.default_rng(0)
    video = rng.integers(0, 255, (2, 3, 24, 40, 3), dtype=np.uint8)
    loop = LoopConfig(frames_per_plan=2, calls_per_frame=stride, extraction="inverse_dynamics")
    chunk = video_chunk(video, None, models.inverse, loop)
    obs = {"image": video[:, 0], "effector_translation": np.full((2, 2), 0.3, np.float32),
           "effector_target": np.full((2, 2), 0.3, np.float32)}
    expected = models.inverse.act_chunk_images(video[:, 0], video[:, 1], obs)  # [2, stride, 2]
    assert expected.shape == (2, stride, 2)
    for i in range(stride):
        np.testing.assert_allclose(chunk.act(i, obs), expected[:, i], rtol=1e-6)
    second = models.inverse.act_chunk_images(video[:, 1], video[:, 2], obs)
    np.testing.assert_allclose(chunk.act(stride, obs), second[:, 0], rtol=1e-6)
    ds = data.load_flat(dataset, "validation", progress=False)
    rows = follow.measure(models, ds, stride, num_pairs=16, seed=0)
    (name,) = rows
    assert "chunk of the 4 actions" in name and rows[name]["pairs"] == 16 * stride
    wrong = tiny("inverse", dataset)
    wrong.model.chunk = 3
    with pytest.raises(ValueError, match="chunk must be 1 .* or inverse_spacing=4, got 3"):
        policy_train.train_and_evaluate(wrong, str(tmp_path / "wrong"))
    goal = tiny("goal_policy", dataset)
    goal.model.chunk = 2
    with pytest.raises(ValueError, match="chunk > 1 is for the inverse kind"):
        policy_train.train_and_evaluate(goal, str(tmp_path / "goal"))


@pytest.mark.slow
def test_load_gives_a_bundle_the_planner_plans_with(video_metrics, vlm_metrics, workdir):
    b = bundle.load(workdir)
    assert b.image_shape == (24, 40)
    assert b.clip_len == configs.get_config("video", "tiny").model.frames
    assert b.configs["vlm"].vocab_size == b.tokenizer.vocab_size
    saved = checkpoint.restore_params(
        checkpoint.checkpoint_dir(os.path.join(workdir, "vlm")), items=("ema_params",)
    )
    leaves = lambda t: jax.tree.leaves(t)
    for a, c in zip(leaves(b.params["vlm"]), leaves(saved.state["ema_params"]), strict=True):
        np.testing.assert_array_equal(a, c)  # the EMA params, as trained
    config = PlanConfig(beams=1, text_branch=1, video_branch=1, horizon=1, replace_every=1,
                        ddim_steps=2, guidance=2.0)
    images = np.zeros((1, 24, 40, 3), np.uint8)
    out = plan(b, images, ["group the blocks by color"], config, jax.random.key(0))
    assert out.video.shape == (1, 1 + b.clip_len, 24, 40, 3)
    assert len(out.text) == 1 and len(out.text[0]) == 1
    assert np.all(np.isfinite(out.values))
    # An exported bundle (bfloat16 EMA params) loads back as float32.
    exported = os.path.join(os.path.dirname(workdir), "exported")
    export.export(workdir, exported, "bfloat16")
    video_params = bundle.load_model(exported, "video").params
    assert {x.dtype for x in jax.tree.leaves(video_params)} == {np.dtype("float32")}
    # value_fn is -(predicted steps to go)
    goal = b.tokenizer.encode(["group the blocks by color"], b.goal_len)
    steps = vlm_model.predict_steps_to_go(b.params["vlm"], b.configs["vlm"], images / 255.0, goal)
    np.testing.assert_allclose(b.value_fn(b.params, images / 255.0, goal), -steps, rtol=1e-6)


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no training workdir"):
        bundle.load(tmp_path / "absent")
    with pytest.raises(checkpoint.CheckpointNotFoundError, match="make train-vlm"):
        bundle.load(tmp_path)
    with pytest.raises(checkpoint.CheckpointNotFoundError, match="make train-policy"):
        bundle.load_policies(tmp_path)
    with pytest.raises(ValueError, match="unknown model"):
        bundle.load_model(tmp_path, "superres")


def _fake_checkpoint(model_dir, model_config, params, model_name="vlm"):
    manager = checkpoint.make_manager(checkpoint.checkpoint_dir(model_dir))
    tokenizer = text.Tokenizer.build(["push the block"])
    state = {"params": params, "ema_params": params}
    config = {"model_name": model_name, "model": model_config}
    checkpoint.save(manager, 1, state, config=config, extras=common.extras(tokenizer))
    manager.wait_until_finished()
    manager.close()


def test_load_rejects_checkpoints_that_do_not_match_the_code(tmp_path):
    params = {"w": np.zeros((2, 3), np.float32)}
    code = experiments.load("tiny").models.vlm.model.to_dict()
    stale = {k: v for k, v in code.items() if k != "value_scale"} | {"old_knob": 1}
    _fake_checkpoint(tmp_path / "stale" / "vlm", stale, params)
    stale_keys = r"model\.value_scale.*model\.old_knob"
    with pytest.raises(checkpoint.ConfigMismatchError, match=stale_keys):
        bundle.load_model(tmp_path / "stale", "vlm")
    _fake_checkpoint(tmp_path / "shapes" / "vlm", code, params)
    with pytest.raises(checkpoint.ConfigMismatchError, match=r"unexpected \['w'\]"):
        bundle.load_model(tmp_path / "shapes", "vlm")
    _fake_checkpoint(tmp_path / "other" / "vlm", code, params, model_name="video")
    with pytest.raises(checkpoint.ConfigMismatchError, match="model_name 'video'"):
        bundle.load_model(tmp_path / "other", "vlm")


def test_a_saved_config_loads_with_or_without_its_channels(tmp_path):
    """`channels` is optional: a model saved without it (every one trained before it existed,
    bundles/cpu among them) loads as the 3-channel model it was; one saved with it loads too,
    and its params must fit its channels."""
    import ml_collections

    from vlp_jax.models import layers

    for m in registry.MODEL_NAMES:
        optional = registry.get(m).optional_keys
        assert optional["channels"] == 3, m
        if registry.get(m).family == "policy":  # the first policies: images only, conv_pool
            assert optional["arch"] == "conv_pool" and optional["state_keys"] == (), m
        elif m in ("video", "unipi"):  # residual models sample without a threshold unless told
            assert optional == {"channels": 3, "residual_threshold": 0.0, "moving_weight": 0.0}, m
        else:
            assert optional == {"channels": 3}, m

    def zeros(config):
        shapes = jax.eval_shape(lambda: vlm_model.init(config, jax.random.key(0)))
        return jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)

    rgb = experiments.load("tiny").models.vlm.model
    views = ml_collections.ConfigDict(rgb.to_dict() | {"channels": 6})
    assert "channels" not in rgb
    for name, config, params in [("rgb", rgb, zeros(rgb)), ("views", views, zeros(views))]:
        _fake_checkpoint(tmp_path / name / "vlm", config.to_dict(), params)
        loaded = bundle.load_model(tmp_path / name, "vlm")
        assert loaded.config.to_dict() == config.to_dict(), name
        assert layers.channels(loaded.config) == layers.channels(config), name
    _fake_checkpoint(tmp_path / "mismatch" / "vlm", views.to_dict(), zeros(rgb))
    with pytest.raises(checkpoint.ConfigMismatchError, match=r"reshaped \['image_encoder"):
        bundle.load_model(tmp_path / "mismatch", "vlm")


def _four_view_dataset(path):
    """A flat dataset of a 4-view scene with 14-dim actions (random frames, two sub-steps per
    episode): the layout the bimanual kitchen's generator writes."""
    joints = {"joints": (("observation", "joints"), np.float32, (14,))}
    domain = data.Domain("four_views", 4, joints, 14)
    rng = np.random.default_rng(0)

    def episode(seed, length=24):
        half = length // 2
        return {
            "image": rng.integers(0, 256, (length, 4, 24, 40, 3), dtype=np.uint8),
            "joints": rng.normal(size=(length, 14)).astype(np.float32),
            "action": rng.uniform(-1, 1, (length, 14)).astype(np.float32),
            "reward": np.zeros(length, np.float32),
            "instruction": ["put the green cup in the red bowl"] * half
            + ["put the spoon in the green cup"] * (length - half),
            "goal": "stack the bowls, then put the cups in the bowls and the utensils in the cups",
            "segment_index": np.r_[np.zeros(half), np.ones(length - half)].astype(np.int32),
            "steps_to_go_segment": np.r_[np.arange(half)[::-1], np.arange(length - half)[::-1]]
            .astype(np.int32),
            "steps_to_go_episode": np.arange(length)[::-1].astype(np.int32),
            "is_terminal": np.arange(length) == length - 1,
            "task": "stack_kitchen",
            "seed": seed,
            "success": True,
        }

    splits = {"train": [episode(i) for i in range(3)], "validation": [episode(9)]}
    data.write_flat(path, splits, image_shape=(24, 40), domain=domain)
    return path


@pytest.mark.slow
def test_every_family_trains_on_four_view_frames(tmp_path):
    """The views come concatenated on channels (12); the VLM reads the first two views (6), the
    video model and the policies all four; the policies regress 14-dim actions. One model of each
    trainer: the language policies share the goal policy's (tests/test_policy.py runs a four-view
    language policy)."""
    path = _four_view_dataset(str(tmp_path / "kitchen"))
    train, _ = common.load_splits(tiny("video", path))
    assert train.image.shape[1:] == (24, 40, 12)
    np.testing.assert_array_equal(
        train.image[..., 3:6], data.load_flat(path, progress=False).image[:, 1]
    )
    for model, trainer, channels in (("video", video, 12), ("vlm", vlm, 6),
                                     ("goal_policy", policy_train, 12)):
        c = tiny(model, path)
        c.model.channels = channels
        if "action_dim" in c.model:  # the kitchen's policies: 14 joint targets from the joints
            c.model.action_dim, c.model.action_scale = 14, 1.0
            c.model.state_keys, c.model.state_dim, c.model.action_relative = ("joints",), 14, True
            c.model.aux_keys = ("joints",)  # the trainer measures the target's statistics
        final = trainer.train_and_evaluate(c, str(tmp_path / "w" / model))
        assert final["step"] == STEPS and all(np.isfinite(v) for v in final.values()), model
        if "action_dim" in c.model:  # the head read the joints off the views, beside a baseline
            frames = ("state", "goal_state") if model == "goal_policy" else ("state",)
            for frame in frames:
                assert f"eval/aux_mae_{frame}_joints" in final, final
                assert f"eval/aux_baseline_mae_{frame}_joints" in final, final
            saved = bundle.load_model(str(tmp_path / "w"), model)
            assert policy.aux_dim(saved.config) == 14 * len(frames)
    wrong = tiny("goal_policy", path)
    with pytest.raises(ValueError, match="12-channel frames .* reads 3"):
        policy_train.train_and_evaluate(wrong, str(tmp_path / "w" / "wrong"))


def test_train_report_of_a_kitchen_workdir_compares_without_the_block_probe(tmp_path, capsys):
    """The state probe reads tabletop blocks: a kitchen workdir's report skips it (no probe is
    trained), still compares every model with its baseline, and names the workdir's experiment."""
    from eval import train_report

    path = _four_view_dataset(str(tmp_path / "kitchen"))
    assert data.dataset_domain(path).name == "four_views"
    held_out = {
        "video": {"psnr": 19.0, "ssim": 0.5, "copy_first_psnr": 21.4, "copy_first_ssim": 0.77},
        "goal_policy": {"action_mae_m": 0.29, "zero_action_mae_m": 0.57},
    }
    summary = {
        name: {"held_out": h, "steps": 5, "wall_s": 1.0, "config": "aloha_cpu", "data": path}
        for name, h in held_out.items()
    }
    workdir = tmp_path / "w"
    workdir.mkdir()
    (workdir / "train_summary.json").write_text(json.dumps(summary))
    out = tmp_path / "report.json"
    train_report.main(["--workdir", str(workdir), "--out", str(out)])
    assert "no state probe" in capsys.readouterr().out
    report = json.loads(out.read_text())
    assert report["command"].startswith("make train CONFIG=aloha_cpu;")
    assert report["domain"] == ["four_views"]
    assert "state_probe" not in report["models"]["video"]
    models = report["models"]
    beats = {m: [c["beats_baseline"] for c in r["comparisons"]] for m, r in models.items()}
    # The four-view data's joints are random draws, its actions others: holding the joints errs by
    # about E|x - y| for independent N(0, 1) and U(-1, 1) draws, far above the policy's 0.29.
    hold = models["goal_policy"]["held_out"]["hold_joints_mae"]
    ds = data.load_flat(path, data.EVAL_SPLIT, progress=False)
    assert hold == pytest.approx(np.abs(ds.action - ds.state["joints"]).mean())
    assert hold > 0.5
    # Keeping the targets in force (the previous action, also a random draw) errs as much.
    targets = models["goal_policy"]["held_out"]["hold_targets_mae"]
    assert targets == pytest.approx(np.abs(ds.action - ds.state["joint_targets"]).mean())
    assert beats == {"video": [False, False], "goal_policy": [True, True, True]}

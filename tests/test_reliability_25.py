"""Issue 25: damage is detected, reruns are safe, and no command hangs or writes a bad file with
exit 0. Each test is one case of the issue, on tiny files in a temporary directory."""

import glob
import json
import os
import re
import shutil
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from vlp_jax import checkpoint

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def cli(*argv, cwd=ROOT, env=None, timeout=120):
    """(returncode, stdout, stderr) of `python -m ...argv` on this checkout."""
    proc = subprocess.run(
        [sys.executable, "-m", *argv], capture_output=True, text=True, cwd=cwd, timeout=timeout,
        env={**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": ROOT, **(env or {})},
    )
    return proc.returncode, proc.stdout, proc.stderr


def save_toy(ckpt_dir, step=3, scale=1.0, extras=None):
    """A finished checkpoint of one `ema_params` item at `step` in `ckpt_dir`."""
    manager = checkpoint.make_manager(ckpt_dir)
    params = {"w": scale * jnp.arange(4096, dtype=jnp.float32), "b": {"x": jnp.ones(3)}}
    checkpoint.save(manager, step, {"ema_params": params}, config={"model_name": "toy"},
                    extras=extras or {"tokenizer": {}})
    manager.wait_until_finished()
    manager.close()
    return params


def flip_bytes(item_dir, count=16):
    """Inverts `count` bytes of the largest array file under `item_dir` (a disk or copy fault)."""
    paths = [p for p in glob.glob(os.path.join(item_dir, "**", "d", "*"), recursive=True)
             if os.path.isfile(p)]
    path = max(paths, key=os.path.getsize)
    data = bytearray(open(path, "rb").read())
    for i in range(len(data) // 2, len(data) // 2 + count):
        data[i] ^= 0xFF
    open(path, "wb").write(data)
    return path


# 1. A damaged bundle is refused; the planner refuses non-finite output.

def test_flipped_bytes_in_a_checkpoint_are_a_corrupt_checkpoint(tmp_path):
    ckpt = str(tmp_path / "checkpoints")
    params = save_toy(ckpt)
    restored = checkpoint.restore_params(ckpt, items=("ema_params",))
    np.testing.assert_array_equal(restored.state["ema_params"]["w"], params["w"])
    assert restored.extras == {"tokenizer": {}}  # the digests are the library's, not the caller's
    flip_bytes(os.path.join(ckpt, "3", "ema_params"))
    with pytest.raises(checkpoint.CorruptCheckpointError,
                       match=r"3/ema_params differ from the sha256 .*ema_params\['w'\]"):
        checkpoint.restore_params(ckpt, items=("ema_params",))


def test_a_checkpoint_without_digests_still_loads(tmp_path):
    ckpt = str(tmp_path / "checkpoints")
    save_toy(ckpt)
    extras_file = os.path.join(ckpt, "3", "extras", "metadata")
    extras = json.load(open(extras_file))
    assert set(extras[checkpoint.DIGESTS_KEY]) == {"ema_params"}
    assert set(extras[checkpoint.JSON_DIGESTS_KEY]) == {"config", "extras"}
    del extras[checkpoint.DIGESTS_KEY], extras[checkpoint.JSON_DIGESTS_KEY]
    json.dump(extras, open(extras_file, "w"))
    restored = checkpoint.restore_params(ckpt, items=("ema_params",))
    assert restored.step == 3 and restored.extras == {"tokenizer": {}}


@pytest.mark.parametrize("item, edit", [
    ("config", lambda c: {**c, "model_name": "toz"}),  # one letter: still valid JSON
    ("extras", lambda e: {**e, "tokenizer": {"words": ["push"]}}),
])
def test_a_changed_config_or_extras_is_a_corrupt_checkpoint(tmp_path, item, edit):
    ckpt = str(tmp_path / "checkpoints")
    save_toy(ckpt)
    item_file = os.path.join(ckpt, "3", item, "metadata")
    json.dump(edit(json.load(open(item_file))), open(item_file, "w"))
    with pytest.raises(checkpoint.CorruptCheckpointError,
                       match=rf"3 is corrupt: its {item} \(.*3/{item}\) differs from the sha256"):
        checkpoint.restore_params(ckpt, items=())


def test_the_shipped_bundles_carry_digests_that_match():
    for bundle in ("bundles/cpu", "bundles/aloha_cpu"):
        for extras_file in glob.glob(os.path.join(ROOT, bundle, "*", "checkpoints", "*",
                                                  "extras", "metadata")):
            assert checkpoint.DIGESTS_KEY in json.load(open(extras_file)), extras_file
    checkpoint.restore_params(os.path.join(ROOT, "bundles/cpu/video/checkpoints"),
                              items=("ema_params",))  # verifies them


def test_a_damaged_shipped_bundle_names_the_model(tmp_path):
    from vlp_jax import bundle

    copy = shutil.copytree(os.path.join(ROOT, "bundles", "cpu", "video"), tmp_path / "video")
    flip_bytes(glob.glob(str(copy / "checkpoints" / "*" / "ema_params"))[0])
    with pytest.raises(checkpoint.CorruptCheckpointError, match="the video model is damaged"):
        bundle.load_model(str(tmp_path), "video")


# 2. train.export: rerunnable, atomic, one workdir per bundle, one-line errors.

def test_export_reruns_replace_the_bundle_whole(tmp_path):
    from train import export

    first, second, out = tmp_path / "first", tmp_path / "second", tmp_path / "bundle"
    for name in ("video", "vlm"):
        save_toy(checkpoint.checkpoint_dir(first / name))
    save_toy(checkpoint.checkpoint_dir(second / "video"), step=5, scale=2.0)
    assert export.export(str(first), str(out)) == ["video", "vlm"]
    assert export.export(str(first), str(out)) == ["video", "vlm"]  # a rerun: no StepAlreadyExists
    assert export.export(str(second), str(out), dtype="float32") == ["video"]
    assert sorted(os.listdir(out)) == ["video"]  # nothing of the first workdir is left
    restored = checkpoint.restore_params(checkpoint.checkpoint_dir(out / "video"),
                                         items=("ema_params",))
    assert restored.step == 5 and float(restored.state["ema_params"]["w"][1]) == 2.0
    assert not [p for p in os.listdir(tmp_path) if ".incomplete-" in p or ".old-" in p]


def test_export_says_which_models_the_replaced_bundle_loses(tmp_path, capsys):
    from train import export

    first, second, out = tmp_path / "first", tmp_path / "second", tmp_path / "bundle"
    for name in ("video", "vlm", "inverse"):
        save_toy(checkpoint.checkpoint_dir(first / name))
    save_toy(checkpoint.checkpoint_dir(second / "video"))
    export.main(["--workdir", str(first), "--out", str(out)])
    assert "no longer holds" not in capsys.readouterr().err
    export.main(["--workdir", str(second), "--out", str(out)])
    assert capsys.readouterr().err.splitlines() == [
        f"note: {out} no longer holds vlm, inverse (the bundle it replaced did; {second} has "
        f"not trained them)"]


def test_export_keeps_the_named_models_in_float32(tmp_path):
    from train import export

    work, out = tmp_path / "work", tmp_path / "bundle"
    for name in ("video", "goal_policy"):
        save_toy(checkpoint.checkpoint_dir(work / name))
    export.export(str(work), str(out), keep_float32=("goal_policy",))
    dtypes = {name: checkpoint.restore_params(checkpoint.checkpoint_dir(out / name),
                                              items=("ema_params",)).state["ema_params"]["w"].dtype
              for name in ("video", "goal_policy")}
    assert str(dtypes["video"]) == "bfloat16" and str(dtypes["goal_policy"]) == "float32"
    with pytest.raises(ValueError, match="unknown models \\['goal'\\]"):
        export.export(str(work), str(out), keep_float32=("goal",))


def test_export_refuses_what_is_not_a_bundle_and_keeps_it(tmp_path):
    from train import export

    save_toy(checkpoint.checkpoint_dir(tmp_path / "work" / "video"))
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not a bundle"):
        export.export(str(tmp_path / "work"), str(tmp_path / "notes"))
    assert (tmp_path / "notes" / "todo.txt").read_text() == "mine"
    with pytest.raises(ValueError, match="must not contain each other"):
        export.export(str(tmp_path / "work"), str(tmp_path / "work" / "bundle"))


def test_export_of_a_missing_workdir_is_one_line(tmp_path):
    code, _, err = cli("train.export", "--workdir", str(tmp_path / "absent"),
                       "--out", str(tmp_path / "b"))
    assert code == 1 and err.strip().splitlines() == [
        f"python -m train.export: error: no training workdir at {tmp_path / 'absent'}: train "
        f"the models first"]


def _line_plan(bundle, images=None, rng=None, goals=None):
    import jax

    from plan import stand_in
    from plan.search import PlanConfig, plan

    images = np.full((1, 24, 40, 3), 128, np.uint8) if images is None else images
    goals = [stand_in.goal_text(7)] * len(images) if goals is None else goals
    config = PlanConfig(beams=1, text_branch=1, video_branch=1, horizon=1, replace_every=1,
                        ddim_steps=1, guidance=1.0)
    return plan(bundle, images, goals, config, jax.random.key(0) if rng is None else rng)


@pytest.mark.parametrize("part, name", [("video_fn", "video model"), ("value_fn", "VLM value")])
def test_the_planner_refuses_nonfinite_model_output(part, name):
    import dataclasses

    from plan import stand_in

    line = stand_in.line_bundle()
    poisoned = lambda *args: getattr(line, part)(*args) * jnp.nan
    assert np.all(np.isfinite(_line_plan(line).values))
    with pytest.raises(FloatingPointError, match=f"the {name}'s .* went non-finite"):
        _line_plan(dataclasses.replace(line, **{part: poisoned}))


def test_plan_of_no_problems_or_an_int_rng_says_what_it_needs():
    from plan import stand_in

    line = stand_in.line_bundle()
    with pytest.raises(ValueError, match=r"N >= 1 problems .*got \(0, 24, 40, 3\)"):
        _line_plan(line, images=np.zeros((0, 24, 40, 3), np.uint8), goals=[])
    with pytest.raises(ValueError, match=r"rng must be a key \(jax.random.key\(seed\)\).*got int"):
        _line_plan(line, rng=0)


# 4. No endless generation; 6. seeds out of range and misshapen poses are refused.

def test_generation_gives_up_when_no_rollout_gives_an_episode(monkeypatch):
    import configs
    from envs import generate

    calls = []

    def unsolved(task, batch_size, max_steps, seed, **kwargs):
        calls.append(seed)
        return {"first_success": np.full(batch_size, -1), "task_id": np.zeros(batch_size, int)}

    monkeypatch.setattr(generate, "rollout_expert", unsolved)
    config = configs.load("tiny").data
    split = generate._Split(config, 3, 0, progress=type("Bar", (), {"update": print})())
    with pytest.raises(ValueError, match=r"gave up: 10 batches in a row .*data.max_steps=600"):
        list(split)
    assert len(calls) == generate.MAX_FRUITLESS_BATCHES


@pytest.mark.parametrize("override, message", [
    ("--config.batch_size=0", "data.batch_size must be an int >= 1, got 0"),
    ("--config.max_steps=-2", "data.max_steps must be an int >= 1, got -2"),
    ("--config.seed=5000", r"data.seed must be in \[0, 2146\]"),
])
def test_generation_refuses_numbers_it_cannot_use(tmp_path, override, message):
    from envs import generate

    with pytest.raises(ValueError, match=message):
        generate.main(["--config", "tiny", override, "--out", str(tmp_path / "d")])
    assert not os.path.exists(tmp_path / "d")


def test_seeds_out_of_range_are_refused_not_wrapped():
    from envs.tabletop.env import BatchEnv
    from vlp_jax import checks

    assert checks.check_seed(2**32 - 1) == 2**32 - 1
    for bad in (2**40, -1, 1.5, True):
        with pytest.raises(ValueError, match="must be"):
            checks.check_seed(bad)
    env = BatchEnv("make_line", 1)
    with pytest.raises(ValueError, match=r"seed must be in \[0, 4294967295\].*got 1099511627776"):
        env.reset(seed=2**40)


def test_score_with_misshapen_poses_says_what_it_expects():
    from envs.tabletop import tasks

    with pytest.raises(ValueError, match=r"block poses \[..., 8, 3\] .*got \(8, 2\)"):
        tasks.score(0, 0, jnp.zeros((8, 2)))
    reward, success = tasks.score(0, 0, jnp.zeros((2, 8, 3)))
    assert reward.shape == success.shape == (2,)


# 3. Numbers are checked at the door; no default writes over a shipped artifact.

def test_judge_refuses_negative_steps_and_defaults_away_from_the_shipped_judge(tmp_path):
    shipped = open(os.path.join(ROOT, "results", "judge.npz"), "rb").read()
    code, _, err = cli("eval.judge", "--steps", "-5", "--out", str(tmp_path / "j.npz"))
    assert code == 2 and "argument --steps: must be >= 1, got -5" in err
    assert not os.path.exists(tmp_path / "j.npz")
    code, out, _ = cli("eval.judge", "--help")
    assert code == 0 and "default workdirs/judge/judge.npz" in " ".join(out.split())
    assert open(os.path.join(ROOT, "results", "judge.npz"), "rb").read() == shipped


def test_the_evaluation_defaults_away_from_the_shipped_tables():
    from eval.tabletop import parse_args

    assert parse_args(["--random-models"]).out == "workdirs/results"
    code, out, _ = cli("eval", "--help")
    assert code == 0 and "never the shipped results/" in " ".join(out.split())


@pytest.mark.parametrize("module, argv, message", [
    ("eval.waypoints", ["--seed", str(2**40)], r"--seed: seed must be in \[0, 4294967295\]"),
    ("eval.follow", ["--workdir", "w", "--data", "d", "--seed", "-1"], "--seed: seed must be in"),
    ("eval.reader_report", ["--workdir", "w", "--data", "d", "--seed", "1.5"],
     "--seed: expected an int, got '1.5'"),
    ("eval.state_oracle", ["--data", "d", "--seed", str(2**32)], "--seed: seed must be in"),
    ("envs.aloha.measure_expert", ["--episodes", "0"], "--episodes: must be >= 1, got 0"),
    ("envs.aloha.measure_expert", ["--attempts", "-1"], "--attempts: must be >= 1, got -1"),
    ("envs.aloha.views", ["--moments", "0"], "--moments: must be >= 1, got 0"),
    ("envs.aloha.views", ["--episode", "-1"], "--episode: must be >= 0, got -1"),
    ("plan.bench", ["--repeats", "0"], "--repeats: must be >= 1, got 0"),
    ("plan.bench", ["--problems", "-2"], "--problems: must be >= 1, got -2"),
    ("envs.tabletop.bench", ["--batches", "1,0"], "--batches: must be >= 1, got 0"),
    ("envs.tabletop.bench", ["--steps", "-1"], "--steps: must be >= 1, got -1"),
    ("eval.tabletop", ["--random-models", "--budgets", "2x0x4"],
     "--budgets: a budget's B, A and D must be >= 1, got '2x0x4'"),
    ("eval.tabletop", ["--random-models", "--horizons", "1", "0"],
     "--horizons: must be >= 1, got 0"),
])
def test_research_commands_and_benchmarks_refuse_bad_numbers_at_the_door(module, argv, message,
                                                                         capsys):
    import importlib

    command = importlib.import_module(module)
    with pytest.raises(SystemExit) as exit_info:
        getattr(command, "parse_args", command.main)(argv)
    assert exit_info.value.code == 2 and re.search(message, capsys.readouterr().err)


def test_the_last_seed_of_a_kitchen_expert_measurement_must_be_a_seed():
    from envs.aloha import measure_expert

    with pytest.raises(ValueError, match=r"--seed \+ --episodes - 1 \(the last seed\) must be in"):
        measure_expert.main(["--seed", str(2**32 - 2), "--episodes", "3"])


def test_the_kitchen_views_figure_defaults_away_from_the_shipped_one():
    from envs.aloha import views

    assert views.parse_args([]).out == "workdirs/results/aloha_views.png"


@pytest.mark.parametrize("override, message", [
    ("--config.lr=-0.001", "config.lr must be a finite number > 0, got -0.001"),
    ("--config.seed=-1", r"config.seed must be in \[0, 4294967295\]"),
    ("--config.warmup_steps=-3", "config.warmup_steps must be an int >= 0, got -3"),
])
def test_training_refuses_bad_loop_numbers_before_the_dataset(tmp_path, override, message):
    import train.__main__ as train_main

    with pytest.raises(ValueError, match=message):
        train_main.main(["--model", "vlm", "--config", "tiny", "--workdir", str(tmp_path / "w"),
                         "--data", str(tmp_path / "absent"), override])
    assert not os.path.exists(tmp_path / "absent") and not os.path.exists(tmp_path / "w")


def test_a_config_value_of_the_wrong_kind_names_the_file_and_key(tmp_path):
    from train import configs as train_configs

    text = open(os.path.join(ROOT, "configs", "tiny.py")).read()
    bad = tmp_path / "bad.py"
    bad.write_text(text + "\n\n_get = get_config\n\n\ndef get_config():\n    c = _get()\n"
                   "    with c.models.video.model.ignore_type():\n"
                   "        c.models.video.model.frames = 'four'\n    return c\n")
    with pytest.raises(ValueError, match=rf"{bad}: models.video.model.frames is 'four', "
                                         r"expected a number like \d+"):
        train_configs.get_config("video", str(bad))
    train_configs.get_config("video", "cpu")  # the shipped files pass


def test_demo_of_a_file_instead_of_a_dataset_is_one_line(tmp_path):
    (tmp_path / "file").write_text("x")
    out = str(tmp_path / "o")
    code, _, err = cli("envs.tabletop.demo", "--data", str(tmp_path / "file"), "--out", out)
    assert code == 1 and err.strip().splitlines() == [
        f"python -m envs.tabletop.demo: error: dataset at {tmp_path / 'file'} is incomplete "
        "(half-written?) "
        f"or not a dataset: no COMPLETE.json"]


# 5. A finished run whose every checkpoint is unreadable is set aside, not retrained over.

def _toy_run(workdir):
    import jax
    import ml_collections

    from train import loop

    config = ml_collections.ConfigDict(dict(
        num_steps=4, batch_size=8, lr=1e-2, warmup_steps=1, weight_decay=0.0, grad_clip=1.0,
        ema_decay=0.9, log_every=2, eval_every=4, ckpt_every=2, keep_checkpoints=2, seed=0))
    return loop.train_and_evaluate(
        config, str(workdir),
        init_fn=lambda rng: {"w": jax.random.normal(rng, (4,))},
        loss_fn=lambda p, b, rng: (jnp.mean((b["x"] @ p["w"] - 1.0) ** 2), {}),
        batch_fn=lambda rng, n: {"x": rng.normal(size=(n, 4)).astype(np.float32)},
    )


def test_a_run_whose_every_checkpoint_is_damaged_is_kept_not_retrained(tmp_path, capfd):
    from train import loop

    workdir = tmp_path / "run"
    _toy_run(workdir)
    for step in os.listdir(workdir / "checkpoints"):
        flip_bytes(workdir / "checkpoints" / step / "params")
    metrics = (workdir / "metrics.jsonl").read_bytes()
    events = sorted(os.listdir(workdir / "tensorboard"))
    for _ in range(2):  # and again, once they are set aside
        with pytest.raises(checkpoint.CorruptCheckpointError,
                           match="no checkpoint of the run .* reads back.*--retrain"):
            _toy_run(workdir)
        assert (workdir / "metrics.jsonl").read_bytes() == metrics
        assert sorted(os.listdir(workdir / "tensorboard")) == events
        assert sorted(os.listdir(workdir / "checkpoints-set-aside")) == ["2", "4"]
    with loop.retrain_damaged():
        final = _toy_run(workdir)
    assert final["step"] == 4 and checkpoint.latest_step(str(workdir / "checkpoints")) == 4
    kept = workdir / loop.DAMAGED_RUN
    assert (kept / "metrics.jsonl").read_bytes() == metrics
    assert sorted(os.listdir(kept / "checkpoints-set-aside")) == ["2", "4"]


# 1 and 6. Flat datasets record a digest per array; a damaged archive is one ValueError.

@pytest.fixture
def flat_dataset(tmp_path):
    from test_data import H, W, make_episode

    from vlp_jax import data

    rng = np.random.default_rng(0)
    path = str(tmp_path / "flat")
    data.write_flat(path, {"train": [make_episode(rng, 6, i) for i in range(2)],
                           "validation": [make_episode(rng, 3, 9)]}, image_shape=(H, W))
    return path


def test_a_flat_dataset_with_flipped_bytes_is_one_value_error(flat_dataset):
    from vlp_jax import data

    file = os.path.join(flat_dataset, "flat-train.npz")
    original = data.load_flat(flat_dataset, progress=False)
    raw = bytearray(open(file, "rb").read())
    at = raw.find(original.image.tobytes()[:64]) + 100  # inside the image array
    raw[at:at + 16] = bytes(255 - b for b in raw[at:at + 16])
    open(file, "wb").write(raw)
    with pytest.raises(ValueError, match="flat-train.npz is corrupt or unreadable: Bad CRC-32"):
        data.load_flat(flat_dataset, progress=False)
    data.load_flat(flat_dataset, "validation", progress=False)  # the other split is whole


def test_a_flat_split_rewritten_with_other_numbers_fails_its_digests(flat_dataset):
    from vlp_jax import data

    file = os.path.join(flat_dataset, "flat-train.npz")
    with np.load(file) as z:
        arrays = dict(z)
    arrays["reward"] = arrays["reward"] + 1.0  # a whole, readable archive of other numbers
    with open(file, "wb") as f:
        np.savez(f, **arrays)
    with pytest.raises(ValueError, match=r"flat-train.npz is corrupt: its arrays \['reward'\] "
                                         r"differ from the sha256"):
        data.load_flat(flat_dataset, progress=False)


def test_a_flat_dataset_without_digests_still_loads(flat_dataset):
    from vlp_jax import data

    marker_file = os.path.join(flat_dataset, data.MARKER)
    marker = json.load(open(marker_file))
    assert set(marker.pop("digests")) == {"train", "validation"}
    json.dump(marker, open(marker_file, "w"))
    assert data.load_flat(flat_dataset, progress=False).num_episodes == 2


def test_a_flat_archive_damaged_at_its_end_is_one_value_error(flat_dataset):
    from vlp_jax import data

    file = os.path.join(flat_dataset, "flat-train.npz")
    raw = bytearray(open(file, "rb").read())
    raw[-40:] = b"\0" * 40  # the zip's directory: numpy raises BadZipFile
    open(file, "wb").write(raw)
    with pytest.raises(ValueError, match="flat-train.npz is corrupt or unreadable"):
        data.load_flat(flat_dataset, progress=False)


def test_a_policy_whose_actions_go_nonfinite_is_refused_by_name():
    import jax

    import configs
    from eval.models import Part
    from vlp_jax.models import policy

    config = configs.network("tiny", "goal_policy")
    params = policy.init(config, jax.random.PRNGKey(0))
    images = np.zeros((2, 24, 40, 3), np.uint8)
    obs = {"effector_translation": np.zeros((2, 2), np.float32),
           "effector_target": np.zeros((2, 2), np.float32)}
    good = Part(params, config, name="goal_policy")
    assert np.all(np.isfinite(good.act_images(images, images, obs)))
    damaged = Part(jax.tree.map(lambda x: x * jnp.nan, params), config, name="goal_policy")
    with pytest.raises(FloatingPointError, match="the goal_policy model's actions went non-finite"):
        damaged.act_images(images, images, obs)


def test_a_stored_episode_without_its_reward_runs_again(tmp_path, capsys):
    from eval import tables

    path = str(tmp_path / "episodes.jsonl")
    store = tables.ResultStore(path)
    key = lambda e: tables.episode_key("execution", "vlp", "make_line", 0, e, {})
    store.add(key(0), {"reward": 50.0, "success": False})
    with open(path, "a") as f:
        f.write(json.dumps({"key": key(1), "success": True}) + "\n")  # no reward
    store = tables.ResultStore(path)
    assert "1 stored episode(s) lack their results (execution); they run again" in (
        capsys.readouterr().err)
    assert store.has(key(0)) and not store.has(key(1))
    store.add(key(1), {"reward": 100.0, "success": True})
    summary = tables.summarize_execution(store.get(key(e)) for e in range(2))
    assert summary["reward"] == 75.0 and tables.ResultStore(path).has(key(1))


@pytest.mark.parametrize("where", ["middle", "end"])
def test_a_damaged_judge_is_one_value_error(tmp_path, where):
    from eval.judge import StateProbe

    raw = bytearray(open(os.path.join(ROOT, "results", "judge.npz"), "rb").read())
    at = len(raw) // 2 if where == "middle" else len(raw) - 40  # an array; the zip's directory
    raw[at:at + 16] = bytes(255 - b for b in raw[at:at + 16])
    (tmp_path / "judge.npz").write_bytes(raw)
    with pytest.raises(ValueError, match=r"judge.npz is corrupt or unreadable \(BadZipFile: .*\); "
                                         r"retrain it with python -m eval.judge"):
        StateProbe.load(str(tmp_path / "judge.npz"))


# 6. A full disk while writing a dataset is one line naming the dataset.

def test_a_full_disk_writing_a_flat_dataset_names_the_dataset(tmp_path, monkeypatch):
    import errno

    from test_data import H, W, make_episode

    from vlp_jax import data

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez", full)
    episodes = [make_episode(np.random.default_rng(0), 3, 0)]
    with pytest.raises(OSError, match=rf"writing the dataset {tmp_path / 'd'} failed "
                                      r"\(\[Errno 28\] No space left on device\)"):
        data.write_flat(tmp_path / "d", {"train": episodes}, image_shape=(H, W))
    assert sorted(os.listdir(tmp_path)) == [".d.lock"]  # no half dataset left behind


def size_limited_env() -> dict:
    """The environment of a process run under a file-size limit (a full disk): this checkout on
    CPU jax, without the test session's persistent compile cache (conftest), whose own writes
    would fail there too and warn on stderr beside the one line under test."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION_CACHE",
                                                                   "JAX_PERSISTENT_CACHE"))}
    return {**env, "JAX_PLATFORMS": "cpu", "PYTHONPATH": ROOT}


WRITE_UNDER_A_SIZE_LIMIT = """
import resource, signal, sys
import numpy as np
sys.path.insert(0, sys.argv[2])
from test_data import H, W, make_episode
from vlp_jax import data, errors
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails, as on a full disk
resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))
episodes = [make_episode(np.random.default_rng(0), 8, 0)]
errors.run_main(lambda argv: data.write_dataset(
    sys.argv[1], {"train": episodes}, image_shape=(H, W)), prog="write")
"""


def test_a_full_disk_writing_an_rlds_dataset_is_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-c", WRITE_UNDER_A_SIZE_LIMIT, str(tmp_path / "d"),
         os.path.join(ROOT, "tests")],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
        env=size_limited_env(),
    )
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert f"write: error: writing the dataset {tmp_path / 'd'} failed" in proc.stderr
    assert not os.path.exists(tmp_path / "d")


TRAIN_UNDER_A_SIZE_LIMIT = """
import resource, signal, sys
import jax, jax.numpy as jnp, numpy as np, ml_collections
from train import loop
from vlp_jax import errors
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails, as on a full disk
resource.setrlimit(resource.RLIMIT_FSIZE, (2000, 2000))
config = ml_collections.ConfigDict(dict(
    num_steps=4, batch_size=8, lr=1e-2, warmup_steps=1, weight_decay=0.0, grad_clip=1.0,
    ema_decay=0.9, log_every=2, eval_every=4, ckpt_every=2, keep_checkpoints=2, seed=0))
errors.run_main(lambda argv: loop.train_and_evaluate(
    config, sys.argv[1],
    init_fn=lambda rng: {"w": jax.random.normal(rng, (4096,))},  # 16 KB: past the limit
    loss_fn=lambda p, b, rng: (jnp.mean((b["x"] @ p["w"][:4] - 1.0) ** 2), {}),
    batch_fn=lambda rng, n: {"x": rng.normal(size=(n, 4)).astype(np.float32)}), prog="toy")
"""


def test_a_full_disk_during_a_checkpoint_save_is_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-c", TRAIN_UNDER_A_SIZE_LIMIT, str(tmp_path / "w")],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
        env=size_limited_env(),
    )
    lines = [line for line in proc.stderr.replace("\r", "\n").splitlines()
             if line.strip() and not line.startswith("train:")]
    assert proc.returncode == 1 and len(lines) == 1, proc.stderr[-3000:]
    assert lines[0].startswith(
        f"toy: error: saving a checkpoint in {tmp_path / 'w' / 'checkpoints'} failed "
        f"(is the disk full?)")

"""Closed-loop evaluation, methods, judge, tables and the resumable CLI, on CPU with tiny models."""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest
from PIL import Image

import configs as experiments
from envs.tabletop import tasks as T
from envs.tabletop.env import BatchEnv
from eval import judge as J
from eval import tables as TB
from eval.closed_loop import EXTRACTIONS, Chunk, LoopConfig, execution_loop, run_episodes
from eval.methods import METHODS, replanner
from eval.models import EvalModels, Part
from eval.tabletop import main as eval_main
from plan import stand_in
from plan.config import SETTINGS, PlanConfig, describe, setting, value_clip_in_clips
from vlp_jax.models import policy as P
from vlp_jax.models import video as V
from vlp_jax.text import Tokenizer

PLAN = PlanConfig(beams=1, text_branch=1, video_branch=1, horizon=1, ddim_steps=1, guidance=1.0)


@pytest.fixture(scope="module")
def models():
    """Stand-in planner (fast, known behaviour) and tiny random policies and UniPi video model."""
    tok = Tokenizer.build(T.all_goal_texts() + T.all_instruction_texts())
    gc = experiments.network("tiny", "goal_policy")
    lc = experiments.network("tiny", "lang_policy")
    lc.vocab_size = tok.vocab_size
    vc = experiments.network("tiny", "video")
    vc.frames = 2
    vc.text.vocab_size = tok.vocab_size
    goal = Part(P.init(gc, jax.random.PRNGKey(0)), gc)
    language = Part(P.init(lc, jax.random.PRNGKey(1)), lc, tok)
    unipi = Part(V.init(vc, jax.random.PRNGKey(2)), vc, tok)
    inverse = dataclasses.replace(goal, spacing=2)  # plan frames 2 control steps apart
    return EvalModels(
        stand_in.line_bundle(clip_len=2), goal, inverse, language, language, unipi, frame_stride=2
    )


@pytest.fixture(scope="module")
def probe():
    return J.train_probe(jax.random.PRNGKey(0), steps=150, batch=32, width=16)


def test_ci_known_values():
    lo, hi = TB.wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    assert TB.wilson(0, 10) == (0.0, pytest.approx(0.2775, abs=1e-4))
    assert TB.wilson(10, 10)[1] == pytest.approx(1.0) and TB.wilson(0, 0) == (0.0, 1.0)
    mean, lo, hi = TB.mean_ci([1.0, 2.0, 3.0])
    assert mean == 2.0 and hi - mean == pytest.approx(1.959964 / np.sqrt(3), rel=1e-5)
    assert TB.mean_ci([4.0])[1:] == (4.0, 4.0)
    with pytest.raises(ValueError):
        TB.wilson(3, 2)
    s = TB.summarize_execution(
        [{"reward": 100.0, "success": True}, {"reward": 50.0, "success": False}]
    )
    assert s["completion"] == 0.5 and s["episodes"] == 2 and s["reward"] == 75.0


def test_bad_inputs_give_clear_errors(models):
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        replanner("nope", models, LoopConfig(), PLAN)
    with pytest.raises(ValueError, match="unknown task"):
        eval_main(["--random-models", "--tasks", "stack_blocks"], models=models)
    with pytest.raises(ValueError, match="unknown method"):
        eval_main(["--random-models", "--methods", "vlp", "rt2"], models=models)
    with pytest.raises(ValueError, match="extraction"):
        LoopConfig(extraction="middle_frame").validate()
    with pytest.raises(ValueError, match="needs model parts"):
        replanner("unipi", EvalModels(), LoopConfig(), PLAN)


@pytest.mark.slow
@pytest.mark.parametrize("method", METHODS)
def test_closed_loop_runs_every_method(models, method):
    env = BatchEnv("make_line", 2)
    loop = LoopConfig(max_steps=5, frames_per_plan=2, calls_per_frame=2, text_steps=3)
    res = run_episodes(
        env, 0, replanner(method, models, loop, PLAN), loop, jax.random.PRNGKey(0), record=True
    )
    assert res.reward.shape == (2,) and res.success.dtype == bool and np.all(res.steps == 5)
    assert np.all((res.reward >= 0) & (res.reward <= 100))
    assert res.record["executed"].shape == (6, 24, 40, 3)
    expected_chunks = {
        "vlp": 2, "vlp_no_value": 2, "unipi": 2, "text_planner": 2, "oracle_plan": 2,
        "oracle_plan_inverse": 2,
    }
    assert res.replans == expected_chunks.get(method, 1)
    if method == "noop":  # the trivial baseline leaves the board as it was
        first = T.score(env.task_id, env.argument, env.reset(0)["block_poses"])[0]
        np.testing.assert_allclose(res.reward, np.asarray(first), atol=1e-4)


@pytest.mark.parametrize("extraction", EXTRACTIONS)
def test_extractions_aim_at_the_right_frames(models, extraction):
    env = BatchEnv("make_line", 2)
    loop = LoopConfig(max_steps=4, frames_per_plan=2, calls_per_frame=2, extraction=extraction)
    res = run_episodes(
        env, 1, replanner("vlp", models, loop, PLAN), loop, jax.random.PRNGKey(1), record=True
    )
    assert res.replans == 1 and np.all(res.steps == 4)


def test_expert_video_is_the_experts_future_and_leaves_the_worlds_as_they_were():
    env = BatchEnv("group_by_color", 2)
    first = env.reset(4)
    video = env.expert_video(num_frames=3, stride=4, seed=1)  # uint8 [2, 4, 24, 40, 3]
    assert video.shape == (2, 4, 24, 40, 3) and video.dtype == np.uint8
    np.testing.assert_array_equal(video[:, 0], first["image"])
    assert np.abs(video[:, -1].astype(int) - video[:, 0]).sum() > 0  # the expert moved
    np.testing.assert_array_equal(env.expert_video(3, 4, seed=1), video)  # restored, repeatable
    after, _, _ = env.step(np.zeros((2, 2), np.float32))
    fresh = BatchEnv("group_by_color", 2)
    fresh.reset(4)
    again, _, _ = fresh.step(np.zeros((2, 2), np.float32))
    np.testing.assert_array_equal(after["image"], again["image"])
    with pytest.raises(ValueError, match="num_frames and stride"):
        env.expert_video(0, 4)


class _FakeEnv:
    """Two worlds; world 0 succeeds at its second step. Records the actions it is given."""

    task, task_id, num_envs, image_shape = "make_line", T.task_index("make_line"), 2, (24, 40)
    channels, action_size = 3, 2
    goals = ["make a line in the center of the board"] * 2

    def score(self, obs):
        reward, success = T.score(self.task_id, self.argument, obs["block_poses"])
        return np.asarray(reward, np.float32), np.asarray(success, bool)

    def idle_actions(self):
        return np.zeros((2, 2), np.float32)

    def _obs(self):
        return {
            "image": np.zeros((2, 24, 40, 3), np.uint8),
            "block_poses": np.zeros((2, 8, 3), np.float32),
        }

    def reset(self, seed):
        self.argument, self.t, self.actions = np.zeros(2, np.int32), 0, []
        return self._obs()

    def step(self, actions):
        self.t += 1
        self.actions.append(np.array(actions))
        success = np.array([self.t >= 2, False])
        return self._obs(), np.where(success, 100.0, 10.0 * self.t), success


def test_succeeded_worlds_stop_acting():
    env = _FakeEnv()
    replan = lambda e, obs, rng: Chunk(10, lambda i, o: np.ones((2, 2), np.float32))
    res = run_episodes(env, 0, replan, LoopConfig(max_steps=5), jax.random.PRNGKey(0))
    assert res.success.tolist() == [True, False] and res.steps.tolist() == [2, 5]
    assert res.reward.tolist() == [100.0, 50.0]
    actions = np.stack(env.actions)  # [5, 2, 2]
    assert (
        np.all(actions[2:, 0] == 0) and np.all(actions[:2, 0] == 1) and np.all(actions[:, 1] == 1)
    )


@pytest.mark.slow
def test_judge_with_oracle_probe_matches_ground_truth():
    images, poses, task_id, argument = jax.device_get(J.sample_frames(jax.random.PRNGKey(3), 64))
    table = {img.tobytes(): p[:, :2] for img, p in zip(images, poses, strict=True)}

    class Oracle:
        def read(self, frames):
            return np.stack([table[f.tobytes()] for f in frames]), np.ones(len(frames), bool)

    for task in range(len(T.TASKS)):
        videos = images.reshape(16, 4, 24, 40, 3)
        args = argument.reshape(16, 4)[:, 0] if task == 0 else 0
        _, truth = T.score(
            task, np.broadcast_to(np.asarray(args)[..., None], (16, 4)), poses.reshape(16, 4, 8, 3)
        )
        judged = J.judge_plan(Oracle(), videos, task, args)
        assert judged.tolist() == np.asarray(truth).any(axis=1).tolist()
    assert np.asarray(T.score(task_id, argument, poses)[1]).any()  # solved frames are present
    assert J.judge_plan(Oracle(), images[:1], "make_line", 0) in (True, False)
    with pytest.raises(ValueError, match="unknown task"):
        J.judge_plan(Oracle(), images[:1], "stack", 0)


@pytest.mark.slow
def test_short_trained_probe_learns_and_round_trips(probe, tmp_path):
    metrics = J.validate(probe, jax.random.PRNGKey(9), 256)
    images, poses, _, _ = jax.device_get(J.sample_frames(jax.random.PRNGKey(9), 256))
    centre_error = np.linalg.norm(poses[..., :2] - np.asarray([0.375, 0.0]), axis=-1).mean()
    assert metrics["position_error_m"] < 0.9 * centre_error
    assert 0.0 <= metrics["success_agreement"] <= 1.0
    loaded = J.StateProbe.load(probe.save(str(tmp_path / "probe.npz")))
    np.testing.assert_allclose(loaded.predict(images[:4]), probe.predict(images[:4]), atol=1e-6)
    with pytest.raises(ValueError, match="frames"):
        probe.predict(images[:, :12])


@pytest.mark.slow
def test_tables_written_and_resume_does_not_recount(models, probe, tmp_path):
    out = str(tmp_path / "results")
    probe_path = probe.save(str(tmp_path / "probe.npz"))
    common = [
        "--random-models",
        "--out",
        out,
        "--judge",
        probe_path,
        "--num-envs",
        "2",
        "--execution",
        "max_steps=3",
        "frames_per_plan=1",
        "calls_per_frame=2",
        "text_steps=2",
        "beams=1",
        "text_branch=1",
        "video_branch=1",
        "horizon=1",
        "ddim_steps=1",
        "--video-plans",
        "beams=1",
        "text_branch=1",
        "video_branch=1",
        "horizon=1",
        "ddim_steps=1",
        "--tasks",
        "make_line",
        "--gifs",
        "1",
        "--budgets",
        "1x1x1",
        "1x2x1",
        "--horizons",
        "1",
        "--extraction-tasks",
        "make_line",
    ]
    methods = ["--methods", "expert", "lava_bc", "vlp"]
    eval_main(common + methods + ["--episodes", "1"], models=models)
    path = os.path.join(out, "episodes.jsonl")
    first = [json.loads(line) for line in open(path)]
    eval_main(common + methods + ["--episodes", "3"], models=models)
    lines = [json.loads(line) for line in open(path)]
    assert lines[: len(first)] == first
    keys = [r["key"] for r in lines]
    assert len(keys) == len(set(keys))
    data = json.load(open(os.path.join(out, "execution.json")))
    assert set(data) == {"expert", "lava_bc", "vlp"}
    cell = data["vlp"]["make_line"]
    assert set(cell) == {"reward", "completion", "episodes", "ci95", "budget"}
    assert cell["episodes"] == 3 and 0 <= cell["completion"] <= 1
    assert cell["budget"]["name"] == "reduced" and cell["budget"]["setting"] == "execution"
    assert cell["budget"]["differs"]["max_steps"] == [3, 1500]
    assert "plan" not in data["expert"]["make_line"]["budget"]
    stems = ("video_accuracy", "execution", "budget", "horizon", "action_extraction")
    for stem in stems:
        md = open(os.path.join(out, f"{stem}.md")).read()
        assert "n=3" in md and "Setting:" in md
    assert set(json.load(open(os.path.join(out, "action_extraction.json")))) == set(EXTRACTIONS)
    for stem in stems:
        with Image.open(os.path.join(out, f"{stem}.png")) as img:  # a bar chart per table
            assert img.size[0] > 100 and len(img.getcolors(1 << 16) or ()) > 3
    assert any(f.endswith(".gif") for f in os.listdir(os.path.join(out, "gifs")))
    # A third run with the same settings adds nothing.
    eval_main(common + methods + ["--episodes", "3"], models=models)
    assert len(open(path).readlines()) == len(lines)


def test_store_repairs_a_torn_last_line_so_the_next_record_is_kept(tmp_path):
    path = str(tmp_path / "episodes.jsonl")
    store = TB.ResultStore(path)
    store.add("a", {"success": True})
    store.add("b", {"success": False})
    with open(path, "a") as f:
        f.write('{"success": true, "key": "c"')  # killed mid-write
    store = TB.ResultStore(path)
    assert len(store) == 2
    store.add("c", {"success": True})
    assert len(TB.ResultStore(path)) == 3 and TB.ResultStore(path).get("c")["success"]


def test_stored_episodes_are_keyed_by_the_models_params_not_only_the_path(models, tmp_path):
    from eval.tabletop import Runner, parse_args

    args = parse_args(["--workdir", "workdirs/tiny", "--out", str(tmp_path)])
    retrained = dataclasses.replace(
        models,
        goal_policy=Part(
            jax.tree.map(lambda p: p + 1, models.goal_policy.params), models.goal_policy.config
        ),
    )
    settings = [
        Runner(args, m).settings("execution", "vlp", LoopConfig(), PLAN)
        for m in (models, models, retrained)
    ]
    assert settings[0] == settings[1] and settings[0] != settings[2]
    assert settings[0]["models"] == settings[2]["models"]  # the same workdir path


def test_stored_episodes_are_keyed_by_the_boards_seed_base_and_goal_phrasings(
        models, tmp_path, monkeypatch):
    import importlib.util

    from eval import runner
    from eval.tabletop import Runner, parse_args

    args = parse_args(["--workdir", "workdirs/tiny", "--out", str(tmp_path)])
    key = lambda: Runner(args, models).settings("execution", "vlp", LoopConfig(), PLAN)  # noqa
    before = key()
    assert before["boards"]["seed_base"] == runner.EVAL_SEED_BASE
    monkeypatch.setattr(runner, "EVAL_SEED_BASE", runner.EVAL_SEED_BASE + 1)
    assert key() != before
    monkeypatch.undo()
    phrasings = dict(T.HELD_OUT_GOAL_TEMPLATES, make_line=("line the blocks up", "a line"))
    monkeypatch.setattr(T, "HELD_OUT_GOAL_TEMPLATES", phrasings)
    assert key() != before
    monkeypatch.undo()
    assert key() == before
    # Stores written before the key carried the boards take them on, once, and then match.
    spec = importlib.util.spec_from_file_location(
        "add_board_keys", os.path.join(os.path.dirname(__file__), "..", "scripts",
                                       "add_board_keys.py"))
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    old = {k: v for k, v in before.items() if k != "boards"}
    path = tmp_path / "episodes.jsonl"
    path.write_text(json.dumps({"reward": 100.0, "success": True, "key": TB.episode_key(
        "execution", "vlp", "make_line", 0, 0, old)}) + "\n")
    assert tool.main([str(path), "--scene", "tabletop"]) == 1
    assert TB.ResultStore(str(path)).has(TB.episode_key("execution", "vlp", "make_line", 0, 0,
                                                        before))
    assert tool.main([str(path), "--scene", "tabletop"]) == 0


def test_cli_errors_are_one_line(tmp_path, capsys):
    from vlp_jax import errors

    for argv, message in (
        (["--workdir", str(tmp_path / "absent"), "--out", str(tmp_path)], "no training workdir"),
        (["--random-models", "--methods", "bogus"], "unknown method 'bogus'"),
        (["--random-models", "--tasks", "stack"], "unknown task 'stack'"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            errors.run_main(eval_main, argv, prog="python -m eval")
        err = capsys.readouterr().err
        assert exit_info.value.code == 1 and err.count("\n") == 1, err
        assert err.startswith("python -m eval: error: ") and message in err


def test_named_settings_are_the_papers():
    video, execution = SETTINGS["video_plans"], SETTINGS["execution"]
    assert (video.horizon, video.beams, video.text_branch, video.video_branch) == (16, 2, 4, 4)
    assert (video.ddim_steps, video.guidance, video.temperature) == (64, 5.0, 0.3)
    assert value_clip_in_clips(video) == 50 / (16 * 4)  # the paper's 50 steps, in clips
    assert video.replace_every == 5 == PlanConfig().replace_every
    assert execution.horizon == 2 and execution.beams == 2
    assert execution.text_branch * execution.video_branch == 16
    assert dataclasses.replace(execution, horizon=16) == video
    small = setting("execution", ddim_steps=8)
    assert small.horizon == 2 and small.ddim_steps == 8
    assert "ddim_steps 8 (paper 64)" in describe("execution", small)
    assert describe("video_plans", video).startswith("video_plans (the paper's: H 16, B 2")
    with pytest.raises(ValueError, match="no field"):
        setting("execution", beam_width=2)
    with pytest.raises(ValueError, match="unknown planner setting"):
        setting("table_9")
    loop = execution_loop()
    assert (loop.max_steps, loop.frames_per_plan, loop.calls_per_frame) == (1500, 16, 4)
    # Sized by the loaded video model: its clip length and frame spacing.
    assert execution_loop(clip_len=8, frame_stride=2).frames_per_plan == 8
    assert execution_loop(clip_len=8, frame_stride=2).calls_per_frame == 2
    with pytest.raises(ValueError, match="no field"):
        execution_loop(steps=3)


def _stored(out):
    """(kind, method, settings) of every stored episode."""
    lines = open(os.path.join(out, "episodes.jsonl"))
    rows = [json.loads(json.loads(line)["key"]) for line in lines]
    return [(kind, method, settings) for kind, method, _, _, _, settings in rows]


@pytest.mark.slow
def test_each_table_uses_its_setting_and_sweeps_run_the_papers_points(models, probe, tmp_path):
    out = str(tmp_path / "results")
    eval_main(
        [
            "--random-models",
            "--out",
            out,
            "--judge",
            probe.save(str(tmp_path / "j.npz")),
            "--episodes",
            "1",
            "--num-envs",
            "1",
            "--gifs",
            "0",
            "--tasks",
            "make_line",
            "--methods",
            "vlp",
            "--budget-name",
            "cpu",
            "--video-plans",
            "ddim_steps=1",
            "horizon=3",
            "--execution",
            "ddim_steps=1",
            "max_steps=2",
        ],
        models=models,
    )
    stored = _stored(out)
    video = [s for kind, _, s in stored if kind == "video"]
    execution = [s for kind, _, s in stored if kind == "execution"]
    # Table 1 at the video_plans setting (H overridden to 3); Table 2 and 4 at execution's H 2.
    assert {s["plan"]["horizon"] for s in video} == {3, 1, 2, 4, 16}  # + the horizon sweep
    assert {s["plan"]["horizon"] for s in execution} == {2, 1, 4, 16}
    table1 = json.load(open(os.path.join(out, "video_accuracy.json")))["vlp"]["make_line"]
    assert table1["budget"]["setting"] == "video_plans"
    assert table1["budget"]["differs"] == {"horizon": [3, 16], "ddim_steps": [1, 64]}
    table2 = json.load(open(os.path.join(out, "execution.json")))["vlp"]["make_line"]
    assert table2["budget"]["name"] == "cpu" and table2["budget"]["setting"] == "execution"
    assert "horizon" not in table2["budget"]["differs"]
    # The loop is sized by the stand-in bundle (2-frame clips) and the video's frame stride.
    assert table2["budget"]["loop"]["frames_per_plan"] == 2
    assert table2["budget"]["loop"]["calls_per_frame"] == models.frame_stride == 2
    budget = json.load(open(os.path.join(out, "budget.json")))
    assert list(budget) == ["B1_A1_D1", "B1_A1_D4", "B1_A4_D4", "B2_A4_D4"]
    assert set(budget["B1_A4_D4"]["video_accuracy"]) == {"make_line"}
    assert budget["B1_A1_D4"]["video_branch"] == 4
    horizon = json.load(open(os.path.join(out, "horizon.json")))
    assert list(horizon) == ["H1", "H2", "H4", "H16"]
    row = horizon["H16"]["execution"]["make_line"]
    assert row["budget"]["differs"]["horizon"] == [16, 2]
    md = open(os.path.join(out, "budget.md")).read()
    assert "budget cpu" in md and "B2_A4_D4 execution" in md and "B1_A1_D1 video accuracy" in md
    assert os.path.exists(os.path.join(out, "horizon.png"))
    with pytest.raises(ValueError, match="unknown setting field"):
        eval_main(["--random-models", "--execution", "beam_width=2"], models=models)


def test_evaluation_boards_and_goal_phrasings_are_not_the_training_ones():
    from eval.runner import EVAL_SEED_BASE

    # The generator's reset seeds are (2 * seed + 1) * 1_000_003 + batch at most (envs.generate).
    assert (2 * 499 + 1) * 1_000_003 + 10_000 < EVAL_SEED_BASE
    train_words = set(Tokenizer.build(T.all_goal_texts() + T.all_instruction_texts()).words)
    train_goals = set(T.all_goal_texts())
    env = BatchEnv("move_to_area", 6, "cpu", held_out_goals=True)
    env.reset(EVAL_SEED_BASE)
    held_out = {
        t.format(area=a) for ts in T.HELD_OUT_GOAL_TEMPLATES.values() for t in ts for a in T.AREAS
    }
    assert set(env.goals) <= held_out and not held_out & train_goals
    for text in held_out:  # every word known: the goal is read, not mapped to UNK
        assert set(text.split()) <= train_words, text
    same = BatchEnv("move_to_area", 6, "cpu")
    same.reset(EVAL_SEED_BASE)
    assert set(same.goals) <= train_goals and list(same.argument) == list(env.argument)


def test_replan_cost_is_measured_on_the_loaded_models(models):
    from eval.cost import time_replan

    row = time_replan(models, PLAN, boards=2)
    assert row["boards"] == 2 and row["first_s"] > 0 and row["replan_s"] > 0


def test_planner_flags_are_defined_once_from_plan_config():
    import argparse

    from plan import config as PC

    fields = {f.name for f in dataclasses.fields(PlanConfig)}
    assert set(PC.PLAN_FLAGS) <= fields
    parser = argparse.ArgumentParser()
    PC.add_plan_flags(parser, defaults={"beams": 3})
    args = parser.parse_args(["--text-branch", "5", "--guidance", "2.5"])
    config = PC.plan_from_flags(args, setting("execution"))
    assert (config.beams, config.text_branch, config.guidance) == (3, 5, 2.5)
    assert config.horizon == setting("execution").horizon  # unset: the base setting's
    with pytest.raises(ValueError, match="beams"):
        PC.plan_from_flags(parser.parse_args(["--beams", "0"]), setting("execution"))
    plan, loop = PC.parse_overrides(
        ["horizon=3", "max_steps=7", "use_value=no"], PlanConfig, LoopConfig
    )
    assert plan == {"horizon": 3, "use_value": False} and loop == {"max_steps": 7}
    with pytest.raises(ValueError, match="horizon takes int values"):
        PC.parse_overrides(["horizon=x"], PlanConfig)
    with pytest.raises(ValueError, match="unknown setting field 'beam'"):
        PC.parse_overrides(["beam=2"], PlanConfig)


@pytest.mark.slow
def test_stored_plan_verdicts_are_keyed_by_the_judge(models, probe, tmp_path):
    from eval.tabletop import Runner, parse_args

    other = J.StateProbe(jax.tree.map(lambda p: p + 0.01, probe.params), probe.image_shape, 16)
    keys = []
    for judge in (probe, probe, other):
        path = judge.save(str(tmp_path / f"judge{len(keys)}.npz"))
        args = parse_args(["--random-models", "--out", str(tmp_path), "--judge", path])
        keys.append(Runner(args, models).settings("video", "vlp", LoopConfig(), PLAN)["judge"])
    assert keys[0] == keys[1] != keys[2]


@pytest.mark.slow
def test_models_digest_is_the_same_in_every_process():
    """The store's key must not depend on the process (a bundle's functions have addresses)."""
    import subprocess
    import sys

    from eval.models import random_models

    code = "from eval.models import random_models; print(random_models(0).digest())"
    other = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()[-1]
    models = random_models(0)
    assert models.digest() == other
    rewrapped = dataclasses.replace(
        models, bundle=dataclasses.replace(models.bundle, propose_fn=lambda *a: None)
    )
    assert rewrapped.digest() == other


def test_a_config_sets_the_budget_and_the_flags_win():
    from eval.tabletop import parse_args

    args = parse_args(["--random-models", "--config", "cpu", "--config.episodes.budget=3"])
    assert args.budget_name == "cpu" and args.num_envs == 1 and args.horizons == [1, 2, 4]
    assert args.episodes_by_table == {
        "video_accuracy": 50, "execution": 10, "budget": 3, "horizon": 10, "extraction": 10
    }
    assert args.sweep_measures == ["video"]
    assert args.video_plans_plan == {
        "beams": 2, "text_branch": 2, "video_branch": 2, "ddim_steps": 8, "guidance": 2.0,
        "horizon": 4,
    }
    assert args.execution_plan["beams"] == 2 and args.execution_loop == {"max_steps": 200}
    flags = parse_args(["--random-models", "--config", "cpu", "--episodes", "2", "--num-envs",
                        "3", "--execution", "max_steps=9", "--horizons", "1"])
    assert set(flags.episodes_by_table.values()) == {2} and flags.num_envs == 3
    assert flags.execution_loop == {"max_steps": 9} and flags.horizons == [1]
    paper = parse_args(["--random-models"])
    assert paper.budget_name == "paper" and paper.num_envs == 10 and paper.horizons == [1, 2, 4, 16]
    with pytest.raises(ValueError, match="no .tables. section; these have one: aloha_cpu, cpu"):
        parse_args(["--random-models", "--config", "tiny"])
    with pytest.raises(ValueError, match="need --config"):
        parse_args(["--random-models", "--config.num_envs=2"])


def test_follow_measures_gain_and_direction_agreement():
    from eval.follow import compare

    rng = np.random.default_rng(0)
    expert = rng.normal(0.0, 0.02, (500, 2))  # [N, 2] metres
    same = compare(expert, expert)
    assert same["gain"] == pytest.approx(1.0) and same["agreement"] == 1.0
    fifth = compare(0.2 * expert, expert)  # the first goal policy's pathology
    assert fifth["gain"] == pytest.approx(0.2) and fifth["agreement"] == 1.0
    assert fifth["mae"] == pytest.approx(0.8 * np.abs(expert).mean())
    opposite = compare(-expert, expert)
    assert opposite["gain"] == pytest.approx(-1.0) and opposite["agreement"] == 0.0
    still = compare(np.zeros_like(expert), expert)  # the zero action: no gain, baseline MAE
    assert still["gain"] == 0.0 and still["mae"] == pytest.approx(still["baseline_mae"])
    # Pairs where the expert does not move have no direction to agree with.
    idle = compare(expert, np.zeros_like(expert))
    assert idle["moving_pairs"] == 0 and np.isnan(idle["agreement"])

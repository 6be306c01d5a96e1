"""The kitchen in the closed loop: the batched C-engine env, run_episodes on it, and the
`python -m eval.aloha` table end to end on untrained 12-channel models."""

import json

import jax
import numpy as np
import pytest

from envs.aloha import constants as C
from envs.aloha import tasks as AT
from envs.aloha.batch import KitchenBatchEnv
from eval.aloha import main as aloha_main
from eval.closed_loop import Chunk, LoopConfig, check_env_images, run_episodes
from eval.methods import replanner
from eval.models import EvalModels
from plan.config import PlanConfig

PLAN = PlanConfig(beams=1, text_branch=1, video_branch=1, horizon=1, ddim_steps=1, guidance=1.0)


@pytest.fixture(scope="module")
def env():
    return KitchenBatchEnv(2, C.IMAGE_SHAPE, supersample=1, num_threads=1)


@pytest.mark.slow
def test_kitchen_env_shapes_goals_and_errors(env):
    obs = env.reset(3)
    h, w = C.IMAGE_SHAPE
    assert obs["image"].shape == (2, h, w, 12) and obs["image"].dtype == np.uint8
    assert obs["joints"].shape == (2, 14) and obs["object_poses"].shape == (2, 6, 7)
    assert env.action_size == 14 and env.channels == 12
    assert all(g in AT.GOAL_TEMPLATES for g in env.goals)
    reward, success = env.score(obs)
    assert reward.shape == (2,) and success.dtype == bool and not success.any()
    np.testing.assert_allclose(obs["joints"], np.tile(C.HOME_ACTION, (2, 1)), atol=1e-5)
    idle = env.idle_actions()
    np.testing.assert_allclose(idle, np.tile(C.HOME_ACTION, (2, 1)))
    np.testing.assert_allclose(obs["joint_targets"], idle)  # the setpoint the policies read
    obs2, r, s = env.step(idle)
    assert r.shape == (2,) and s.shape == (2,)
    moved = idle.copy()
    moved[:, 0] += 0.05  # the left waist, well inside its range
    np.testing.assert_allclose(env.step(moved)[0]["joint_targets"], moved, atol=1e-6)
    env.reset(3)
    # Holding the targets keeps the arms where they are (within PD sag), not at the joints' zero.
    np.testing.assert_allclose(obs2["joints"], obs["joints"], atol=2e-2)
    # The same seed gives the same layouts; another seed, others.
    np.testing.assert_array_equal(env.reset(3)["object_poses"], obs["object_poses"])
    assert not np.allclose(env.reset(4)["object_poses"], obs["object_poses"])
    with pytest.raises(ValueError, match=r"expected actions \[2, 14\].*got \(2, 2\)"):
        env.step(np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"got \(14,\)"):
        env.step(np.zeros(14))
    with pytest.raises(ValueError, match="num_envs"):
        KitchenBatchEnv(0)
    with pytest.raises(RuntimeError, match="before reset"):
        KitchenBatchEnv(1, num_threads=1).step(np.zeros((1, 14)))
    with pytest.raises(ValueError, match="12-channel"):
        check_env_images(env, C.IMAGE_SHAPE, "a tabletop model", channels=3)


@pytest.mark.slow
def test_run_episodes_on_the_kitchen_with_a_fake_replanner(env):
    """Actions of the env's size go through; a wrong size is refused with the env's size."""
    calls = []

    def replan(e, obs, rng):
        calls.append(obs["image"].shape)
        target = e.idle_actions()
        return Chunk(3, lambda i, o: target, video=None)

    loop = LoopConfig(max_steps=5)
    res = run_episodes(env, 0, replan, loop, jax.random.PRNGKey(0), record=True)
    assert res.replans == 2 and np.all(res.steps == 5) and calls[0] == (2, 24, 40, 12)
    assert res.record["executed"].shape == (6, 24, 40, 12)
    assert np.all(res.reward == 0) and not res.success.any()
    bad = lambda e, obs, rng: Chunk(1, lambda i, o: np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match=r"not \(2, 14\)"):
        run_episodes(env, 0, bad, loop, jax.random.PRNGKey(0))


@pytest.mark.slow
def test_expert_video_continues_the_episodes_expert_rather_than_restarting_it(env):
    """The plan after 12 steps is the same expert's future from there: its frames are the views
    a single expert rollout reaches at steps 15 and 18 (an expert made afresh would start its
    primitive over from the approach: other frames). Two calls give the same frames and leave
    the worlds as they were."""
    obs = env.reset(5)
    env.expert_video(1, 3)  # the plan's expert starts with the episode
    expert = env.expert()
    truth = []
    for _ in range(18):
        obs, _, _ = env.step(expert.act(obs))
        truth.append(obs["image"])
    obs = env.reset(5)
    env.expert_video(1, 3)
    expert = env.expert()
    for _ in range(12):
        obs, _, _ = env.step(expert.act(obs))
    video = env.expert_video(2, 3)  # [2, 3, H, W, 12]: now, step 15, step 18
    np.testing.assert_array_equal(video[:, 0], obs["image"])
    np.testing.assert_array_equal(video[:, 1], truth[14])
    np.testing.assert_array_equal(video[:, 2], truth[17])
    np.testing.assert_array_equal(env.expert_video(2, 3), video)
    fresh = env.expert()  # the old plan: a new expert from the worlds as they are
    now = env._obs()
    for _ in range(3):
        now, _, _ = env.step(fresh.act(now))
    assert not np.array_equal(now["image"], truth[14])


@pytest.mark.slow
def test_noop_holds_the_arms_still(env):
    loop = LoopConfig(max_steps=2)
    res = run_episodes(
        env, 1, replanner("noop", EvalModels(), loop, PLAN), loop, jax.random.PRNGKey(0)
    )
    assert np.all(res.reward == 0) and np.all(res.steps == 2)


@pytest.mark.slow
def test_cli_end_to_end_on_untrained_kitchen_models(tmp_path):
    out = str(tmp_path / "results")
    argv = [
        "--config", "aloha_tiny", "--random-models", "--episodes", "1", "--max-steps", "3",
        "--out", out, "--execution", "frames_per_plan=1", "ddim_steps=1",
    ]  # fmt: skip
    result = aloha_main(argv)
    table = json.load(open(f"{out}/aloha_execution.json"))
    assert list(table) == [
        "expert", "noop", "oracle_plan", "oracle_plan_inverse", "unipi", "vlp_no_value", "vlp",
    ]
    for method, row in table.items():
        s = row[AT.TASK]
        assert s["episodes"] == 1 and 0 <= s["reward"] <= 100, method
        assert len(s["ci95"]["completion"]) == 2
    md = open(f"{out}/aloha_execution.md").read()
    assert "python -m eval.aloha" in md and "budget aloha_tiny" in md and "kitchen" in md
    assert len(result["gifs"]) == 5  # oracle_plan, oracle_plan_inverse, unipi, vlp_no_value, vlp
    from PIL import Image

    gif = Image.open(result["gifs"][0])
    assert gif.size[0] == 4 * 40 * 4  # four views side by side, scale 4
    # Rerunning reads every episode back.
    lines = open(f"{out}/aloha_episodes.jsonl").read().splitlines()
    aloha_main(argv)
    assert open(f"{out}/aloha_episodes.jsonl").read().splitlines() == lines

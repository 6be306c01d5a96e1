"""The scene registry (`envs.get`) and the batch-env contract both scenes implement."""

import inspect

import jax
import numpy as np
import pytest

import envs
from envs import base


def test_every_scene_is_registered_under_its_experiments_domain_name():
    assert [s.name for s in envs.all_scenes()] == list(envs.SCENES)
    for scene in envs.all_scenes():
        assert scene.domain().name == scene.data_domain
        assert envs.of_data_domain(scene.data_domain) is scene
        assert envs.of_channels(scene.channels) is scene


def test_an_unknown_scene_is_one_line_naming_the_known_ones():
    with pytest.raises(ValueError, match=r"no scene 'kitchen'; known scenes: tabletop, aloha"):
        envs.get("kitchen")
    with pytest.raises(ValueError, match="no scene has 5-channel frames"):
        envs.of_channels(5)
    assert envs.of_data_domain("x") is None


def test_a_scenes_facts_are_its_modules_facts():
    from envs.aloha import constants as AC
    from envs.aloha.batch import KitchenBatchEnv
    from envs.tabletop.env import BatchEnv

    tabletop, aloha = envs.get("tabletop"), envs.get("aloha")
    assert (tabletop.channels, tabletop.action_size) == (BatchEnv.channels, BatchEnv.action_size)
    assert (aloha.channels, aloha.action_size) == (KitchenBatchEnv.channels, AC.ACTION_SIZE)
    assert aloha.domain().views * 3 == aloha.channels
    for scene in (tabletop, aloha):
        texts = scene.texts()
        assert len(texts) == len(set(texts)) > 10
        assert scene.default_goal in texts
    # The kitchen's vocabulary is its own: no tabletop text in it.
    assert not set(aloha.texts()) & set(tabletop.texts())


CONTRACT = ["envs.tabletop.env:BatchEnv", "envs.aloha.batch:KitchenBatchEnv"]


@pytest.mark.parametrize("cls_path", CONTRACT)
def test_both_batch_envs_implement_the_whole_contract(cls_path):
    module, name = cls_path.split(":")
    cls = getattr(__import__(module, fromlist=[name]), name)
    assert issubclass(cls, base.BatchEnv) and not inspect.isabstract(cls)
    for attribute in ("channels", "action_size"):
        assert isinstance(getattr(cls, attribute), int)


def test_the_tabletop_expert_of_the_contract_solves_a_board_and_is_repeatable():
    scene = envs.get("tabletop")
    env = scene.batch_env(2, (24, 40), task="group_by_color")
    obs = env.reset(3)
    assert obs["image"].shape == (2, 24, 40, scene.channels)
    np.testing.assert_array_equal(env.idle_actions(), np.zeros((2, 2), np.float32))
    runs = []
    for _ in range(2):
        obs = env.reset(3)
        expert = env.expert(jax.random.PRNGKey(0))
        actions = [expert.act(obs)]
        for _ in range(40):
            obs, reward, success = env.step(actions[-1])
            actions.append(expert.act(obs))
        runs.append(np.stack(actions))
        score = env.score(obs)
        np.testing.assert_array_equal(score[0], reward)
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.abs(runs[0]).max() > 0  # it moves


def test_python_m_eval_hands_each_experiment_to_its_scenes_evaluator():
    from eval import __main__ as eval_main

    assert eval_main.evaluator(["--config", "aloha_cpu", "--out", "x"]) == "eval.aloha"
    assert eval_main.evaluator(["--config", "cpu", "--config.num_envs=2"]) == "eval.tabletop"
    assert eval_main.evaluator(["--random-models"]) == "eval.tabletop"


def test_the_kitchens_budget_and_bundle_come_from_its_experiment_file():
    from eval import aloha

    args = aloha.parse_args(["--config", "aloha_cpu"])
    assert (args.workdir, args.episodes) == ("bundles/aloha_cpu", 10)
    assert args.plan_overrides == {"beams": 1, "horizon": 1}
    flags = aloha.parse_args(["--config", "aloha_cpu", "--episodes", "3", "--execution", "beams=2"])
    assert flags.episodes == 3 and flags.plan_overrides == {"beams": 2}
    with pytest.raises(SystemExit):  # no bundle named and none given: a usage error
        aloha.parse_args(["--config", "aloha_tiny"])

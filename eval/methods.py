"""The evaluated methods, one function each, all run through `closed_loop.run_episodes`.

Each `<method>(models, loop, plan_config) -> Replanner`; `replanner(name, ...)` dispatches by name.

  vlp           Algorithm 1 with the VLM value, then the chosen extraction over the first K frames.
  vlp_no_value  the same with PlanConfig(use_value=False) (the paper's "No Value Function").
  unipi         the goal-conditioned video model (text = the long-horizon goal) rolled out for
                `horizon` clips by chaining last frames, then the same extraction.
  lava_bc       the language policy on the long-horizon goal text, every step, no planning.
  text_planner  the VLM policy's sampled text action, executed for `loop.text_steps` steps by the
                language policy trained on short instructions, then a new text action.
  expert        the scene's scripted expert on ground-truth poses (`env.expert`, the upper
                bound).
  oracle_plan   the scripted expert's own future frames from the worlds as they are (a perfect
                video plan: `env.expert_video`), executed as a VLP plan is, by the goal policy
                toward each of its first K frames; where the chain breaks when the video is right.
  oracle_plan_inverse  the same frames through inverse dynamics.
  noop          the env's idle action for the whole budget (the tabletop's zeros; the kitchen's
                arms holding still): the scene as it starts (the trivial baseline; a method that
                moves nothing scores what it scores).

The video methods run on any scene whose frames the models make (the kitchen's 12-channel four
views included); their goal policy returns the env's action (2 deltas, or 14 joint targets).

`plan_video(name, ...)` gives the video plan of a video method without executing it (Table 1).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from eval.closed_loop import (
    Chunk,
    LoopConfig,
    Replanner,
    check_env_images,
    video_chunk,
)
from eval.models import EvalModels
from plan.config import PlanConfig
from plan.search import frames_to_uint8
from plan.search import plan as vlp_plan
from vlp_jax.models import layers

METHODS = (
    "expert", "noop", "oracle_plan", "oracle_plan_inverse", "unipi", "lava_bc", "text_planner",
    "vlp_no_value", "vlp",
)
VIDEO_METHODS = ("unipi", "vlp_no_value", "vlp")
ORACLE_METHODS = ("oracle_plan", "oracle_plan_inverse")  # plans without a video model


def check_method(name: str, allowed=METHODS) -> str:
    if name not in allowed:
        raise ValueError(f"unknown method {name!r}; known methods: {', '.join(allowed)}")
    return name


def unipi_video(models: EvalModels, images, goals, plan_config: PlanConfig, rng) -> np.ndarray:
    """UniPi's plan: the goal-conditioned video model rolled out `plan_config.horizon` clips, each
    from the last frame of the one before.

    images uint8 [N, h, w, C] -> uint8 [N, 1 + H * S, h, w, C]."""
    models.need("unipi")
    part = models.unipi
    tokens = jnp.asarray(part.tokenizer.encode(list(goals), part.config.text.max_len))
    first = jnp.asarray(np.asarray(images), jnp.float32) / 255.0  # [N, h, w, C]
    clips = []
    for h in range(plan_config.horizon):
        clip = part.sample_video(
            jax.random.fold_in(rng, h), first, tokens, plan_config.ddim_steps, plan_config.guidance
        )  # [N, S, h, w, C]
        clips.append(frames_to_uint8(clip))
        first = clip[:, -1]
    return np.concatenate([np.asarray(images)[:, None]] + [np.asarray(c) for c in clips], axis=1)


def plan_video(name: str, models: EvalModels, images, goals, plan_config: PlanConfig, rng):
    """(video uint8 [N, 1 + H * S, h, w, C], text plan or None) of a video method."""
    check_method(name, VIDEO_METHODS)
    if name == "unipi":
        return unipi_video(models, images, goals, plan_config, rng), None
    models.need("bundle")
    if name == "vlp_no_value":
        plan_config = dataclasses.replace(plan_config, use_value=False)
    p = vlp_plan(models.bundle, images, list(goals), plan_config, rng)
    return p.video, p.text


def _video_method(name: str):
    def method(models: EvalModels, loop: LoopConfig, plan_config: PlanConfig) -> Replanner:
        policy = "inverse" if loop.extraction == "inverse_dynamics" else "goal_policy"
        models.need(policy, "unipi" if name == "unipi" else "bundle")
        if name == "unipi":
            config = models.unipi.config
            model_shape, channels = (config.height, config.width), layers.channels(config)
        else:
            model_shape, channels = models.bundle.image_shape, models.bundle.channels

        def replan(env, obs, rng) -> Chunk:
            check_env_images(env, model_shape, f"the {name} video model", channels)
            config = dataclasses.replace(plan_config, keep_tree_clips=False)
            video, text = plan_video(name, models, obs["image"], env.goals, config, rng)
            return video_chunk(video, models.goal_policy, models.inverse, loop, text)

        return replan

    method.__name__ = name
    method.__doc__ = f"The {name} replanner (see the module docstring)."
    return method


vlp = _video_method("vlp")
vlp_no_value = _video_method("vlp_no_value")
unipi = _video_method("unipi")


def lava_bc(models: EvalModels, loop: LoopConfig, plan_config: PlanConfig) -> Replanner:
    """The language policy on the long-horizon goal, every step."""
    models.need("lava")

    def replan(env, obs, rng) -> Chunk:
        check_env_images(env, models.lava.config.image_size, "the LAVA-style policy")
        goals = list(env.goals)
        act = lambda i, o: models.lava.act_text(o["image"], goals, o)
        return Chunk(loop.max_steps, act, text=[[g] for g in goals])

    return replan


def text_planner(models: EvalModels, loop: LoopConfig, plan_config: PlanConfig) -> Replanner:
    """The VLM's sampled text action, executed by the short-instruction language policy."""
    models.need("bundle", "instruction_policy")
    bundle = models.bundle
    propose = jax.jit(bundle.propose_fn)

    def replan(env, obs, rng) -> Chunk:
        check_env_images(env, models.instruction_policy.config.image_size, "the language policy")
        images = jnp.asarray(obs["image"], jnp.float32) / 255.0
        goal_tokens = jnp.asarray(bundle.tokenizer.encode(list(env.goals), bundle.goal_len))
        tokens = propose(bundle.params, rng, images, goal_tokens, plan_config.temperature)
        # An empty sample (EOS at once) cannot be encoded; the goal text stands in for it.
        texts = [
            t or g
            for t, g in zip(bundle.tokenizer.decode(np.asarray(tokens)), env.goals, strict=True)
        ]
        policy = models.instruction_policy
        act = lambda i, o: policy.act_text(o["image"], texts, o)
        return Chunk(loop.text_steps, act, text=[[t] for t in texts])

    return replan




def expert(models: EvalModels, loop: LoopConfig, plan_config: PlanConfig) -> Replanner:
    """The scripted expert on ground-truth poses for the whole budget."""

    def replan(env, obs, rng) -> Chunk:
        policy = env.expert(rng)  # one call per step, in order (run_episodes)
        return Chunk(loop.max_steps, lambda i, o: policy.act(o))

    return replan


def _oracle_method(name: str, extraction: str):
    def method(models: EvalModels, loop: LoopConfig, plan_config: PlanConfig) -> Replanner:
        models.need("inverse" if extraction == "inverse_dynamics" else "goal_policy")
        config = dataclasses.replace(loop, extraction=extraction)

        def replan(env, obs, rng) -> Chunk:
            seed = int(jax.random.randint(rng, (), 0, 2**31 - 1))
            video = env.expert_video(config.frames_per_plan, config.calls_per_frame, seed)
            return video_chunk(video, models.goal_policy, models.inverse, config)

        return replan

    method.__name__ = name
    method.__doc__ = f"The {name} replanner (see the module docstring)."
    return method


oracle_plan = _oracle_method("oracle_plan", "every_frame")
oracle_plan_inverse = _oracle_method("oracle_plan_inverse", "inverse_dynamics")


def noop(models: EvalModels, loop: LoopConfig, plan_config: PlanConfig) -> Replanner:
    """The env's idle action (the tabletop's zeros) for the whole budget."""

    def replan(env, obs, rng) -> Chunk:
        idle = env.idle_actions()
        return Chunk(loop.max_steps, lambda i, o: idle)

    return replan


_REGISTRY = {
    "expert": expert,
    "noop": noop,
    "oracle_plan": oracle_plan,
    "oracle_plan_inverse": oracle_plan_inverse,
    "unipi": unipi,
    "lava_bc": lava_bc,
    "text_planner": text_planner,
    "vlp_no_value": vlp_no_value,
    "vlp": vlp,
}


def replanner(name: str, models: EvalModels, loop: LoopConfig, plan_config: PlanConfig):
    """The replanner of method `name` (one of METHODS)."""
    check_method(name)
    loop.validate()
    plan_config.validate()
    return _REGISTRY[name](models, loop, plan_config)

"""Expert episodes of the bimanual kitchen as dataset episodes (`envs.generate` writes them).

One dataset step is `RECORD_EVERY` control ticks (0.1 s at 50 Hz): its observation is the world
at the first tick (four views uint8 [4, H, W, 3], top, front, left wrist, right wrist; the arms'
state [14] in the action's layout; the object poses [6, 7]) and its action [14] is the joint
target the expert commanded at the last tick. Targets are absolute, so a policy that holds each
predicted action for `RECORD_EVERY` ticks follows the expert's path (`AlohaEnv` steps at 50 Hz;
`hold` repeats). The short instruction of a step is its sub-step's label ("put the green cup in
the red bowl"); steps-to-go count dataset steps, within the sub-step and the episode.

Only episodes the expert finished (all five placements) within the step budget are written, as
for the tabletop: the value function regresses steps-to-go, which a failed episode does not define.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Iterator

import jax
import numpy as np

from envs.aloha import constants as C
from envs.aloha import tasks as T
from vlp_jax import data

RECORD_EVERY = 5
# Expert episodes in a row that may fail (or overrun data.max_steps) before generation gives up.
MAX_FAILED_EPISODES = 20

DOMAIN = data.Domain(
    name="aloha_kitchen",
    views=len(C.CAMERAS),
    state={
        "joints": (("observation", "joints"), np.float32, (C.ACTION_SIZE,)),
        "object_poses": (("observation", "object_poses"), np.float32, (C.NUM_OBJECTS, 7)),
    },
    action_dim=C.ACTION_SIZE,
    description=(
        "Scripted-expert bimanual kitchen stacking (bowls, cups, utensils) for Video Language "
        f"Planning; four views per step, one step = {RECORD_EVERY} control ticks at 50 Hz."
    ),
)


@functools.cache
def _renderer(image_shape: tuple[int, int], supersample: int):
    from mujoco import mjx

    from envs.aloha.render import render
    from envs.aloha.scene import mj_model

    sys = mjx.put_model(mj_model())
    h, w = image_shape
    return jax.jit(lambda qpos: render(sys, qpos, h, w, supersample))


def first_frame(seed: int, image_shape=C.IMAGE_SHAPE, supersample: int = 2) -> np.ndarray:
    """The four views of a fresh layout (seed `seed`, arms at home) as one frame uint8
    [H, W, 12], the views concatenated on channels as the models take them."""
    from envs.aloha import env as A
    from envs.aloha.expert import sample_reachable_layout

    poses, _ = sample_reachable_layout(jax.random.PRNGKey(seed))
    views = np.asarray(
        _renderer(tuple(image_shape), supersample)(A.qpos_from(C.HOME_ACTION, poses))
    )
    return np.concatenate(list(views), axis=-1)  # [4, H, W, 3] -> [H, W, 12]


def record_steps(num_ticks: int) -> np.ndarray:
    """Tick indices of the recorded steps of an episode of `num_ticks` control ticks."""
    return np.arange(0, num_ticks, RECORD_EVERY)


def episode_from_run(run: dict, goal: str, seed: int, image_shape, supersample: int) -> dict:
    """A dataset episode (the flat dict `vlp_jax.data.write_dataset` takes, in DOMAIN) from one
    `expert.run_episode` result: qpos [T + 1, nq], action [T, 14], instruction [T]."""
    from envs.aloha import env as A

    ticks = len(run["action"])
    at = record_steps(ticks)  # [S]
    last_tick = np.minimum(at + RECORD_EVERY, ticks) - 1  # [S]
    qpos = run["qpos"][at]  # [S, nq]
    segment = run["instruction"][at].astype(np.int32)  # [S]
    steps = len(at)
    seg_end = np.zeros(steps, np.int64)
    boundaries = np.flatnonzero(np.diff(segment)) + 1
    for s, e in zip(np.r_[0, boundaries], np.r_[boundaries, steps] - 1, strict=True):
        seg_end[s : e + 1] = e
    after = run["qpos"][np.minimum(at + RECORD_EVERY, ticks)]  # the world after each step
    reward, _ = jax.vmap(T.score)(np.asarray(A.object_poses(after)))
    images = np.asarray(_renderer(tuple(image_shape), supersample)(qpos))  # [S, 4, H, W, 3]
    is_terminal = np.zeros(steps, bool)
    is_terminal[-1] = True
    return {
        "image": images,
        "joints": np.asarray(A.joints_from_qpos(qpos), np.float32),
        "object_poses": np.asarray(A.object_poses(qpos), np.float32),
        "action": run["action"][last_tick].astype(np.float32),
        "reward": np.asarray(reward, np.float32),
        "instruction": [run["texts"][i] for i in segment],
        "goal": goal,
        "segment_index": segment,
        "steps_to_go_segment": (seg_end - np.arange(steps)).astype(np.int32),
        "steps_to_go_episode": (steps - 1 - np.arange(steps)).astype(np.int32),
        "is_terminal": is_terminal,
        "task": T.TASK,
        "seed": int(seed),
        "success": True,
    }


def episodes(config, num_episodes: int, seed: int, stats: dict) -> Iterator[dict]:
    """`num_episodes` finished expert episodes of the kitchen, from layouts drawn from seeds
    seed * 1_000_003 + k (k = 0, 1, ...), on MuJoCo's C engine; `stats` counts the attempts.
    Raises ValueError after `MAX_FAILED_EPISODES` failed episodes in a row."""
    from envs.aloha import env as A
    from envs.aloha.expert import run_episode, sample_reachable_layout

    engine = A.CEngine(num_threads=1)
    written, failed = 0, 0
    for k in itertools.count():
        if written == num_episodes:
            return
        episode_seed = seed * 1_000_003 + k
        # The layouts the arms reach (the scene's layout distribution, as the expert is measured).
        poses, _ = sample_reachable_layout(jax.random.PRNGKey(episode_seed), engine.model)
        run = run_episode(poses, engine)
        stats["attempted"] += 1
        if float(run["reward"][-1]) < 100.0 or len(run["action"]) > config.max_steps:
            failed += 1
            if failed == MAX_FAILED_EPISODES:
                raise ValueError(
                    f"gave up: {failed} expert episodes in a row failed or took more than "
                    f"data.max_steps={config.max_steps} ticks ({written} of {num_episodes} "
                    f"written); give the expert more steps (--config.max_steps)"
                )
            continue
        failed = 0
        stats["solved"] += 1
        goal = T.GOAL_TEMPLATES[episode_seed % len(T.GOAL_TEMPLATES)]
        yield episode_from_run(
            run, goal, episode_seed, tuple(config.image_shape), config.supersample
        )
        written += 1

"""The tabletop scene (Language Table-style block pushing): one pusher, eight blocks on a board.

Its registry row is in `envs/__init__.py`; the functions below are what its `envs.Scene` calls.
"""

IMAGE_SHAPE, SUPERSAMPLE = (24, 40), 2  # the datasets' defaults (configs/common.py DATA)


def domain():
    from vlp_jax import data

    return data.TABLETOP


def texts() -> list[str]:
    from envs.tabletop import tasks

    return tasks.all_goal_texts() + tasks.all_instruction_texts()


def first_frame(seed: int, image_shape=None):
    import jax
    import numpy as np

    from envs.tabletop.env import TabletopEnv

    env = TabletopEnv(image_shape=tuple(image_shape or IMAGE_SHAPE))
    return np.asarray(env.reset(jax.random.key(seed)).obs["image"], np.uint8)


def batch_env(num_envs: int, image_shape=None, supersample=None, **options):
    """`envs.tabletop.env.BatchEnv`; options: task (required), backend, held_out_goals."""
    from envs.tabletop.env import BatchEnv

    shape = tuple(image_shape or IMAGE_SHAPE)
    return BatchEnv(
        num_envs=num_envs, image_shape=shape, supersample=supersample or SUPERSAMPLE, **options
    )

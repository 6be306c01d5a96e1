"""The bimanual ALOHA-style kitchen scene: two arms, bowls, cups and utensils.

Its registry row is in `envs/__init__.py`; the functions below are what its `envs.Scene` calls.
"""


def domain():
    from envs.aloha import episodes

    return episodes.DOMAIN


def texts() -> list[str]:
    from envs.aloha import constants, tasks

    n = constants.NUM_OBJECTS
    pairs = [(o, t) for o in range(n) for t in range(n) if o != t]
    return list(tasks.GOAL_TEMPLATES) + [tasks.instruction_text(o, t) for o, t in pairs]


def first_frame(seed: int, image_shape=None):
    from envs.aloha import constants, episodes

    return episodes.first_frame(seed, tuple(image_shape or constants.IMAGE_SHAPE))


def batch_env(num_envs: int, image_shape=None, supersample=None, **options):
    """`envs.aloha.batch.KitchenBatchEnv`; options: num_threads."""
    from envs.aloha import constants
    from envs.aloha.batch import KitchenBatchEnv

    shape = tuple(image_shape or constants.IMAGE_SHAPE)
    return KitchenBatchEnv(num_envs, shape, supersample or 1, **options)

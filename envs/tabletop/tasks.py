"""Tasks on the tabletop board: language templates and ground-truth success functions.

Long-horizon tasks (the paper's Appendix definitions, in board units):

* ``move_to_area``  — every block within 0.2 (x) and 0.27 (y) of the named corner:
  ``|x_i - x_c| <= 0.2 and |y_i - y_c| <= 0.27``; reward = 100 * (share of blocks inside).
* ``group_by_color`` — the two blocks of each colour within 0.1 of each other (centre distance
  ``<= 0.1``); reward = 100 * (share of colours whose blocks are together).
* ``make_line``     — every block within 0.05 of the board's centre line ``x = 0.375`` (the line
  across the board, left to right in the image): ``|x_i - 0.375| <= 0.05``;
  reward = 100 * (share of blocks on the line).

Success is reward == 100 (every block / colour satisfied). Thresholds are inclusive.

Image orientation (see render.py): the top of the image is the far side of the board (large x),
the left of the image is +y. So "top left corner" is (x, y) = (0.60, 0.3048).

Short-horizon primitives, in Language Table's style, each naming one block and one place:
``push the red moon to the top left corner``, ``push the red moon next to the red cube``,
``push the red moon to the center line``.
A primitive is an integer id (kind, block, argument) inside jitted code, and text on the host.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs.tabletop import constants as C

# ---------------------------------------------------------------- long-horizon tasks

TASKS = ("move_to_area", "group_by_color", "make_line")
AREAS = ("top left corner", "top right corner", "bottom left corner", "bottom right corner")
# Corner points (x, y) in the order of AREAS.
AREA_CORNERS = np.array(
    [[C.X_MAX, C.Y_MAX], [C.X_MAX, C.Y_MIN], [C.X_MIN, C.Y_MAX], [C.X_MIN, C.Y_MIN]], np.float32
)
AREA_HALF_EXTENT = np.array([0.2, 0.27], np.float32)  # |dx| <= 0.2, |dy| <= 0.27
GROUP_DISTANCE = 0.1
LINE_X = float(C.BOARD_CENTER[0])
LINE_TOLERANCE = 0.05

GOAL_TEMPLATES = {
    "move_to_area": ("move all the blocks to the {area}", "put every block in the {area}"),
    "group_by_color": ("group the blocks by color", "put the blocks of the same color together"),
    "make_line": ("make a line in the center of the board", "line up the blocks across the middle"),
}
# Phrasings that no dataset uses (the generator writes GOAL_TEMPLATES only), for evaluation:
# the same number per task, made of words the training vocabulary has, so a goal is read, not
# looked up.
HELD_OUT_GOAL_TEMPLATES = {
    "move_to_area": ("push all the blocks to the {area}", "put all the blocks in the {area}"),
    "group_by_color": (
        "put the blocks together by color",
        "group the blocks of the same color together",
    ),
    "make_line": (
        "make a line across the middle of the board",
        "put every block in a line across the center",
    ),
}


def task_index(name: str) -> int:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")
    return TASKS.index(name)


@dataclasses.dataclass(frozen=True)
class Goal:
    """A sampled long-horizon goal: task, its argument (the area for move_to_area) and the text."""

    task: str
    argument: int
    paraphrase: int
    held_out: bool = False  # phrased with HELD_OUT_GOAL_TEMPLATES (evaluation)

    def __post_init__(self):
        task_index(self.task)
        arguments = len(AREAS) if self.task == "move_to_area" else 1
        if not 0 <= self.argument < arguments:
            raise ValueError(f"{self.task} takes argument 0..{arguments - 1}, got {self.argument}")
        paraphrases = len(self.templates)
        if not 0 <= self.paraphrase < paraphrases:
            raise ValueError(
                f"{self.task} has paraphrases 0..{paraphrases - 1}, got {self.paraphrase}"
            )

    @property
    def templates(self) -> tuple[str, ...]:
        return (HELD_OUT_GOAL_TEMPLATES if self.held_out else GOAL_TEMPLATES)[self.task]

    @property
    def text(self) -> str:
        template = self.templates[self.paraphrase]
        return template.format(area=AREAS[self.argument]) if "{area}" in template else template


def goal_from_ids(task_id: int, argument: int, paraphrase: int) -> Goal:
    return Goal(TASKS[int(task_id)], int(argument), int(paraphrase))


def sample_goal_ids(rng: jax.Array, task_id) -> tuple[jax.Array, jax.Array]:
    """(argument, paraphrase) for a task id, jit-able."""
    k1, k2 = jax.random.split(rng)
    argument = jnp.where(
        task_id == TASKS.index("move_to_area"), jax.random.randint(k1, (), 0, 4), 0
    )
    paraphrase = jax.random.randint(k2, (), 0, 2)
    return argument.astype(jnp.int32), paraphrase.astype(jnp.int32)


def all_goal_texts() -> list[str]:
    texts = []
    for task in TASKS:
        for p in range(len(GOAL_TEMPLATES[task])):
            args = range(len(AREAS)) if task == "move_to_area" else [0]
            texts += [Goal(task, a, p).text for a in args]
    return texts


# ---------------------------------------------------------------- scores


def _in_area(xy: jax.Array, area: jax.Array) -> jax.Array:
    corner = jnp.asarray(AREA_CORNERS)[area]
    return jnp.all(jnp.abs(xy - corner) <= jnp.asarray(AREA_HALF_EXTENT), axis=-1)


def _colour_pairs_together(xy: jax.Array) -> jax.Array:
    # Blocks are ordered colour-major with two shapes per colour: pairs are (0,1), (2,3), ...
    pairs = xy.reshape(len(C.COLORS), 2, 2)
    return jnp.linalg.norm(pairs[:, 0] - pairs[:, 1], axis=-1) <= GROUP_DISTANCE


def _on_line(xy: jax.Array) -> jax.Array:
    return jnp.abs(xy[:, 0] - LINE_X) <= LINE_TOLERANCE


def satisfied(task_id, argument, block_xy: jax.Array) -> jax.Array:
    """Per-item satisfaction mask [8] (blocks; for group_by_color the 4 colours, padded)."""
    area = _in_area(block_xy, argument)
    group = jnp.repeat(
        _colour_pairs_together(block_xy), 2
    )  # [8]: each block shares its pair's flag
    line = _on_line(block_xy)
    return jnp.stack([area, group, line])[task_id]


def score(task_id, argument, block_poses: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(reward in [0, 100], success) from ground-truth poses [..., 8, 3]. jit- and vmap-able.

    Ids known outside jit are checked (ValueError); inside jit an id out of range would be
    clamped by the indexing, so callers pass ids from `task_index` and `sample_goal_ids`."""
    _check_ids("task_id", task_id, len(TASKS))
    _check_ids("argument", argument, len(AREAS))
    block_poses = jnp.asarray(block_poses)
    if block_poses.ndim < 2 or block_poses.shape[-2:] != (C.NUM_BLOCKS, 3):
        raise ValueError(
            f"score expects block poses [..., {C.NUM_BLOCKS}, 3] (x, y, yaw), got "
            f"{block_poses.shape}"
        )
    fn = lambda t, a, p: _score_one(t, a, p[:, :2])
    batch = block_poses.shape[:-2]
    if batch:
        flat = block_poses.reshape((-1,) + block_poses.shape[-2:])
        t = jnp.broadcast_to(task_id, batch).reshape(-1)
        a = jnp.broadcast_to(argument, batch).reshape(-1)
        r, s = jax.vmap(fn)(t, a, flat)
        return r.reshape(batch), s.reshape(batch)
    return fn(task_id, argument, block_poses)


def _check_ids(name: str, ids, limit: int) -> None:
    if isinstance(ids, jax.core.Tracer):
        return
    ids = np.asarray(ids)
    if not np.issubdtype(ids.dtype, np.integer) or ids.size and not (
        0 <= ids.min() and ids.max() < limit
    ):
        raise ValueError(f"{name} must be ints in [0, {limit}), got {ids.tolist()}")


def _score_one(task_id, argument, block_xy):
    mask = satisfied(task_id, argument, block_xy)
    reward = 100.0 * jnp.mean(mask.astype(jnp.float32))
    return reward, jnp.all(mask)


# ---------------------------------------------------------------- short-horizon primitives

PRIMITIVES = ("to_area", "next_to", "to_line")
_PRIMITIVE_TEMPLATES = {
    "to_area": "push the {block} to the {area}",
    "next_to": "push the {block} next to the {other}",
    "to_line": "push the {block} to the center line",
}
_ARG_RANGE = 8  # argument slot: an area index or a block index


def block_index(name: str) -> int:
    """'red moon' -> 1. Clear errors for an unknown colour or shape."""
    parts = name.strip().lower().split()
    if len(parts) != 2:
        raise ValueError(f"a block is named '<colour> <shape>', got {name!r}")
    colour, shape = parts
    if colour not in C.COLORS:
        raise ValueError(f"unknown colour {colour!r} in {name!r}; colours: {', '.join(C.COLORS)}")
    if shape not in C.SHAPES:
        raise ValueError(f"unknown shape {shape!r} in {name!r}; shapes: {', '.join(C.SHAPES)}")
    return C.BLOCK_NAMES.index(f"{colour} {shape}")


def primitive_id(kind: str, block: int | str, argument: int | str = 0) -> int:
    """Integer id of a primitive instruction; `block`/`argument` may be names."""
    if kind not in PRIMITIVES:
        raise ValueError(f"unknown primitive {kind!r}; known: {', '.join(PRIMITIVES)}")
    if isinstance(block, str):
        block = block_index(block)
    if isinstance(argument, str):
        argument = AREAS.index(argument) if argument in AREAS else block_index(argument)
    block, argument = int(block), int(argument)
    pid = (PRIMITIVES.index(kind) * C.NUM_BLOCKS + block) * _ARG_RANGE + argument
    if not (0 <= block < C.NUM_BLOCKS and 0 <= argument < _ARG_RANGE and _valid_primitive(pid)):
        raise ValueError(f"no {kind} primitive for block {block} and argument {argument}")
    return pid


def instruction_text(pid: int) -> str:
    """Host-side text of a primitive id (the inverse of primitive_id)."""
    pid = int(pid)
    if pid < 0 or pid >= len(PRIMITIVES) * C.NUM_BLOCKS * _ARG_RANGE:
        raise ValueError(f"primitive id {pid} out of range")
    kind_block, argument = divmod(pid, _ARG_RANGE)
    kind, block = divmod(kind_block, C.NUM_BLOCKS)
    kind = PRIMITIVES[kind]
    fields = {"block": C.BLOCK_NAMES[block]}
    if kind == "to_area":
        fields["area"] = AREAS[argument]
    elif kind == "next_to":
        fields["other"] = C.BLOCK_NAMES[argument]
    return _PRIMITIVE_TEMPLATES[kind].format(**fields)


def all_instruction_texts() -> list[str]:
    return [
        instruction_text(i)
        for i in range(len(PRIMITIVES) * C.NUM_BLOCKS * _ARG_RANGE)
        if _valid_primitive(i)
    ]


def _valid_primitive(pid: int) -> bool:
    kind_block, argument = divmod(pid, _ARG_RANGE)
    kind, block = divmod(kind_block, C.NUM_BLOCKS)
    if PRIMITIVES[kind] == "to_area":
        return argument < len(AREAS)
    if PRIMITIVES[kind] == "to_line":
        return argument == 0
    return argument != block


def jnp_primitive_id(kind: int, block, argument) -> jax.Array:
    """primitive_id inside jit (kind given as its index in PRIMITIVES)."""
    return ((kind * C.NUM_BLOCKS + block) * _ARG_RANGE + argument).astype(jnp.int32)

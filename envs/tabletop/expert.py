"""Scripted expert, pure JAX (jit/vmap): solves each long-horizon task by sequencing labelled
short-horizon primitives ("push the red moon to the top left corner").

Closed loop from ground-truth poses. At a segment boundary (the current primitive's block
reached its target, or the segment timed out) the expert picks the next primitive from the
current state; within a segment a pushing controller moves the pusher behind the block
(orbiting around it when it is on the wrong side) and pushes it toward the primitive's target.
Gaussian action noise and a random per-episode speed make the data diverse.

Per-task choice of primitive:
* move_to_area: the outside block nearest the area goes to the free slot (of a 3 x 4 grid inset in
  the area) nearest to it.
* group_by_color: the colour whose pair is closest (but not yet together) is joined by pushing the
  block farther from the board centre next to its partner.
* make_line: blocks are ranked by y; the k-th goes to the k-th of 8 evenly spaced slots on the
  centre line; the block nearest its slot among those off it moves first.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.tabletop import constants as C
from envs.tabletop import tasks as T

CONTACT = C.BLOCK_RADIUS + C.PUSHER_RADIUS  # centre distance of pusher and block in contact
ORBIT_RADIUS = CONTACT + 0.03
ORBIT_STEP = 0.6  # radians of orbit per waypoint
TARGET_TOLERANCE = 0.02
SEGMENT_TIMEOUT = 60  # control steps before the expert re-chooses

_AREA_MARGIN = 0.045
_SLOT_DX = np.array([0.0, 0.065, 0.13], np.float32)
_SLOT_DY = np.array([0.0, 0.065, 0.13, 0.195], np.float32)
LINE_SLOTS_Y = np.linspace(0.245, -0.245, C.NUM_BLOCKS).astype(np.float32)  # left (+y) to right


@struct.dataclass
class ExpertState:
    block: jax.Array  # int32, block being pushed (-1: none chosen yet)
    target: jax.Array  # [2] float32, where that block should go
    primitive: jax.Array  # int32 primitive id (envs.tabletop.tasks) of the active segment
    segment: jax.Array  # int32 segment index
    segment_steps: jax.Array  # int32 steps spent in the current segment
    speed: jax.Array  # float32 metres per control step for this episode
    noise: jax.Array  # float32 action noise std for this episode


def init_state(rng: jax.Array, speed_range=(0.025, 0.04), noise_std=0.003) -> ExpertState:
    return ExpertState(
        block=jnp.int32(-1),
        target=jnp.zeros(2, jnp.float32),
        primitive=jnp.int32(0),
        segment=jnp.int32(-1),
        segment_steps=jnp.int32(0),
        speed=jax.random.uniform(rng, (), minval=speed_range[0], maxval=speed_range[1]),
        noise=jnp.float32(noise_std),
    )


# ---------------------------------------------------------------- choosing primitives


def _area_slots(area) -> jax.Array:
    """[12, 2] slot centres inside the area, deepest (nearest the corner) first."""
    corner = jnp.asarray(T.AREA_CORNERS)[area]
    inward = -jnp.sign(corner - jnp.asarray(C.BOARD_CENTER))  # direction from corner into board
    dx = _AREA_MARGIN + jnp.asarray(_SLOT_DX)
    dy = _AREA_MARGIN + jnp.asarray(_SLOT_DY)
    grid = jnp.stack(jnp.meshgrid(dx, dy, indexing="ij"), -1).reshape(-1, 2)
    return corner + inward * grid


def _choose_move_to_area(area, xy):
    corner = jnp.asarray(T.AREA_CORNERS)[area]
    inner = jnp.asarray(T.AREA_HALF_EXTENT) - 0.02
    inside = jnp.all(jnp.abs(xy - corner) <= inner, axis=-1)  # [8]
    slots = _area_slots(area)  # [12, 2]
    occupied = jnp.any(jnp.linalg.norm(slots[:, None] - xy[None], axis=-1) < 0.05, axis=1)
    dist_to_area = jnp.linalg.norm(jnp.maximum(jnp.abs(xy - corner) - inner, 0.0), axis=-1)
    block = jnp.argmin(jnp.where(inside, jnp.inf, dist_to_area))
    slot_cost = jnp.linalg.norm(slots - xy[block], axis=-1) + jnp.where(occupied, 1e3, 0.0)
    target = slots[jnp.argmin(slot_cost)]
    pid = T.jnp_primitive_id(T.PRIMITIVES.index("to_area"), block, area)
    return jnp.any(~inside), block, target, pid


def _choose_group(xy):
    pairs = xy.reshape(len(C.COLORS), 2, 2)
    gap = jnp.linalg.norm(pairs[:, 0] - pairs[:, 1], axis=-1)  # [4]
    apart = gap > 0.075
    colour = jnp.argmin(jnp.where(apart, gap, jnp.inf))
    a, b = 2 * colour, 2 * colour + 1
    centre = jnp.asarray(C.BOARD_CENTER)
    a_outer = jnp.linalg.norm(xy[a] - centre) > jnp.linalg.norm(xy[b] - centre)
    mover, partner = jnp.where(a_outer, a, b), jnp.where(a_outer, b, a)
    away = xy[mover] - xy[partner]
    target = xy[partner] + 0.066 * away / (jnp.linalg.norm(away) + 1e-6)
    pid = T.jnp_primitive_id(T.PRIMITIVES.index("next_to"), mover, partner)
    return jnp.any(apart), mover, target, pid


def _choose_line(xy):
    rank = jnp.argsort(jnp.argsort(-xy[:, 1]))  # 0 = leftmost (largest y)
    slots = jnp.stack([jnp.full(C.NUM_BLOCKS, T.LINE_X), jnp.asarray(LINE_SLOTS_Y)[rank]], -1)
    off = (jnp.abs(xy[:, 0] - T.LINE_X) > 0.03) | (jnp.abs(xy[:, 1] - slots[:, 1]) > 0.04)
    dist = jnp.linalg.norm(xy - slots, axis=-1)
    block = jnp.argmin(jnp.where(off, dist, jnp.inf))
    pid = T.jnp_primitive_id(T.PRIMITIVES.index("to_line"), block, 0)
    return jnp.any(off), block, slots[block], pid


def choose_primitive(task_id, argument, block_xy):
    """(needed, block, target [2], primitive id) for the next segment, from the current poses."""
    options = [
        _choose_move_to_area(argument, block_xy),
        _choose_group(block_xy),
        _choose_line(block_xy),
    ]
    return jax.tree.map(lambda *xs: jnp.stack(xs)[task_id], *options)


# ---------------------------------------------------------------- pushing controller


def _unit(v):
    return v / (jnp.linalg.norm(v) + 1e-9)


def push_waypoint(block_xy, target, pusher_xy, speed):
    """Where the pusher should be next to push `block_xy` toward `target`."""
    u = _unit(target - block_xy)
    perp = jnp.array([-u[1], u[0]])
    rel = pusher_xy - block_xy
    along, lateral = rel @ u, rel @ perp
    remaining = jnp.linalg.norm(target - block_xy)
    behind = (along < -(CONTACT - 0.006)) & (along > -(CONTACT + 0.03)) & (jnp.abs(lateral) < 0.012)
    # Pushing: the pusher goes where it will be once the block moved one step, steering back onto
    # the push line.
    push = block_xy - u * CONTACT + u * jnp.minimum(speed, remaining) - perp * lateral
    # Approaching: straight to the point behind the block, or around the block first.
    approach = block_xy - u * (CONTACT + 0.008)
    theta_e = jnp.arctan2(rel[1], rel[0])
    theta_a = jnp.arctan2(-u[1], -u[0])
    diff = jnp.angle(jnp.exp(1j * (theta_a - theta_e)))
    theta_w = theta_e + jnp.sign(diff) * ORBIT_STEP
    orbit = block_xy + ORBIT_RADIUS * jnp.stack([jnp.cos(theta_w), jnp.sin(theta_w)])
    far_side = jnp.abs(diff) > ORBIT_STEP
    return jnp.where(behind, push, jnp.where(far_side, orbit, approach))


def act(task_id, argument, state: ExpertState, block_poses, pusher_xy, setpoint, rng):
    """One expert step.

    Returns (action [2] delta of the pusher setpoint, new ExpertState, active primitive id, done).
    `done` is True once the task is solved; the action is then zero.
    """
    xy = block_poses[:, :2]
    _, solved = T.score(task_id, argument, block_poses)
    cur = jnp.maximum(state.block, 0)
    reached = jnp.linalg.norm(xy[cur] - state.target) < TARGET_TOLERANCE
    rechoose = (state.block < 0) | reached | (state.segment_steps >= SEGMENT_TIMEOUT)
    _, block, target, pid = choose_primitive(task_id, argument, xy)
    new_block = jnp.where(rechoose, block, state.block).astype(jnp.int32)
    new_target = jnp.where(rechoose, target, state.target)
    new_pid = jnp.where(rechoose, pid, state.primitive).astype(jnp.int32)
    state = state.replace(
        block=new_block,
        target=new_target,
        primitive=new_pid,
        segment=state.segment + rechoose.astype(jnp.int32),
        segment_steps=jnp.where(rechoose, 0, state.segment_steps + 1).astype(jnp.int32),
    )
    waypoint = push_waypoint(xy[new_block], new_target, pusher_xy, state.speed)
    action = jnp.clip(waypoint - setpoint, -state.speed, state.speed)
    action = action + state.noise * jax.random.normal(rng, (2,))
    action = jnp.where(solved, 0.0, action)
    return action.astype(jnp.float32), state, new_pid, solved


# One expert step for N worlds: (task_id, argument [N], state, block poses [N, 8, 3], pusher
# [N, 2], setpoint [N, 2], keys [N]) -> (actions [N, 2], state, primitive ids [N], done [N]).
batch_act = jax.jit(jax.vmap(act, in_axes=(None, 0, 0, 0, 0, 0, 0)))

"""The kitchen stacking task of the bimanual scene: goal text, sub-step instructions and the
ground-truth score.

Long-horizon goal (the paper's ALOHA domain): stack the bowls on each other, then the cups in the
top bowl, then the utensils into the cups. Five placements:

1. one bowl rests in the other (either way round);
2-3. each cup rests in the top bowl (the one resting in the other; none while the bowls are not
   stacked, so a cup in a lone bowl does not count);
4-5. each utensil rests in a cup (either cup).

reward = 100 x (share of the five placements done); success = all five. Thresholds are inclusive.

"A rests in B" from ground-truth poses (envs.aloha.env.object_poses: body position and quaternion;
a container's body frame is its bottom centre, z up):
* containers (bowl in bowl, cup in bowl): B and A are upright (tilt <= MAX_TILT), A's bottom
  centre is within `radius` of B's axis horizontally and 0 <= z_A - z_B <= `height` (A's bottom
  between B's bottom and rim);
* utensil in cup: the cup is upright and the utensil's lower end (the lower of its handle end and
  its head centre) is within CUP_INNER_RADIUS of the cup's axis, between its bottom and rim.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.aloha import constants as C

MAX_TILT = np.deg2rad(25.0)
BOWL_IN_BOWL_RADIUS = 0.03  # identical bowls nest nearly concentrically
BOWL_IN_BOWL_HEIGHT = C.BOWL["height"]
CUP_IN_BOWL_RADIUS = 0.06  # room for both cups side by side on the bowl's floor
CUP_IN_BOWL_HEIGHT = C.BOWL["height"]
CUP_INNER_RADIUS = C.CUP["rim_apothem"]
CUP_DEPTH = C.CUP["height"]
# Ends of each utensil's axis in its body frame [2 utensils, 2, 3]: handle end and head centre.
UTENSIL_ENDS = np.array(
    [[[-C.UTENSIL_HANDLE_HALF_LENGTH, 0, 0], [C.HEAD_X[C.OBJECTS[u]], 0, 0]] for u in C.UTENSILS],
    np.float32,
)

TASK = "stack_kitchen"
GOAL_TEMPLATES = (
    "stack the bowls, then put the cups in the bowls and the utensils in the cups",
    "put one bowl in the other, the cups in the top bowl and the utensils in the cups",
)
PLACEMENTS = (
    "bowl in bowl",
    "first cup in bowl",
    "second cup in bowl",
    "spoon in cup",
    "fork in cup",
)
NUM_PLACEMENTS = len(PLACEMENTS)


def instruction_text(obj: int, target: int) -> str:
    """Text of one sub-step: put object `obj` into object `target` (indices of C.OBJECTS)."""
    return f"put the {C.OBJECTS[obj]} in the {C.OBJECTS[target]}"


# ---------------------------------------------------------------- geometry of poses


def _rotate(quat: jax.Array, v: jax.Array) -> jax.Array:
    """Rotate v [3] by the unit quaternion quat [4] (w, x, y, z)."""
    w, u = quat[0], quat[1:]
    return v + 2.0 * jnp.cross(u, jnp.cross(u, v) + w * v)


def _upright(quat: jax.Array) -> jax.Array:
    up = _rotate(quat, jnp.array([0.0, 0.0, 1.0]))
    return up[2] >= np.cos(MAX_TILT)


def _in_container(a_pos, a_quat, b_pos, b_quat, radius, height) -> jax.Array:
    d = a_pos - b_pos
    return (
        _upright(a_quat)
        & _upright(b_quat)
        & (jnp.linalg.norm(d[:2]) <= radius)
        & (d[2] >= 0.0)
        & (d[2] <= height)
    )


def _utensil_in_cup(ends_local, u_pos, u_quat, c_pos, c_quat) -> jax.Array:
    ends = u_pos + jax.vmap(lambda e: _rotate(u_quat, e))(jnp.asarray(ends_local))  # [2, 3]
    low = ends[jnp.argmin(ends[:, 2])]
    d = low - c_pos
    return (
        _upright(c_quat)
        & (jnp.linalg.norm(d[:2]) <= CUP_INNER_RADIUS)
        & (d[2] >= 0.0)
        & (d[2] <= CUP_DEPTH)
    )


# ---------------------------------------------------------------- score


def placements(poses: jax.Array) -> jax.Array:
    """Poses [6, 7] -> the five placements' flags [5] (module docstring)."""
    pos, quat = poses[:, :3], poses[:, 3:]
    b0, b1 = C.BOWLS
    b0_in_b1 = _in_container(
        pos[b0], quat[b0], pos[b1], quat[b1], BOWL_IN_BOWL_RADIUS, BOWL_IN_BOWL_HEIGHT
    )
    b1_in_b0 = _in_container(
        pos[b1], quat[b1], pos[b0], quat[b0], BOWL_IN_BOWL_RADIUS, BOWL_IN_BOWL_HEIGHT
    )
    stacked = b0_in_b1 | b1_in_b0
    top = jnp.where(b0_in_b1, b0, b1)
    cups = [
        stacked
        & _in_container(
            pos[c], quat[c], pos[top], quat[top], CUP_IN_BOWL_RADIUS, CUP_IN_BOWL_HEIGHT
        )
        for c in C.CUPS
    ]
    utensils = [
        _utensil_in_cup(UTENSIL_ENDS[k], pos[u], quat[u], pos[C.CUPS[0]], quat[C.CUPS[0]])
        | _utensil_in_cup(UTENSIL_ENDS[k], pos[u], quat[u], pos[C.CUPS[1]], quat[C.CUPS[1]])
        for k, u in enumerate(C.UTENSILS)
    ]
    return jnp.stack([stacked, *cups, *utensils])


def score(poses: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(reward in [0, 100], success) from object poses [..., 6, 7]. jit- and vmap-able."""
    if poses.shape[-2:] != (C.NUM_OBJECTS, 7):
        raise ValueError(
            f"score expects object poses [..., {C.NUM_OBJECTS}, 7] (position, quaternion), got "
            f"{poses.shape}"
        )
    batch = poses.shape[:-2]
    flat = jnp.asarray(poses, jnp.float32).reshape((-1, C.NUM_OBJECTS, 7))
    done = jax.vmap(placements)(flat)  # [N, 5]
    reward = jnp.sum(done, axis=-1) * (100.0 / NUM_PLACEMENTS)  # exact multiples of 20
    return reward.reshape(batch), jnp.all(done, axis=-1).reshape(batch)

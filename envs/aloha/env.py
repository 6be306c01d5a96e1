"""The bimanual ALOHA-style kitchen world: a brax-style `Env` on MJX, and the same MJCF on MuJoCo's
C engine.

`AlohaEnv` is pure and Brax-style (`reset(rng)`, `step(state, action)`, jit- and vmap-able), the
accelerator path. `CEngine` steps the same model with MuJoCo's C engine (`mujoco.rollout`, batched
over worlds and threads), the CPU path. Both consume the same control vector (`ctrl_from_action`)
and both are rendered by the same renderer (`envs.aloha.render.render`, a function of qpos).

Action (ACT's layout, 14 numbers): per arm, left first, the 6 joint targets in radians (waist,
shoulder, elbow, forearm roll, wrist angle, wrist rotate) and the gripper command in [0, 1]
(0 closed, 1 open), held for one 50 Hz control step of N_SUBSTEPS physics steps. A concrete
action that has the wrong shape, a NaN or a value outside [ACTION_LOW, ACTION_HIGH] is refused
with a ValueError naming it; inside jit nothing can be raised, so a non-finite action holds the
previous targets, an out-of-range one is clipped, and both are counted in
`metrics["invalid_action"]`.

qpos layout [58]: per arm, left first, the 6 joints then the two fingers (their inner faces'
distance from the gripper's centre plane); then per object (envs.aloha.constants.OBJECTS) a free
joint: position [3] and quaternion [4] (w, x, y, z) of its body frame (a container's bottom
centre, a utensil's handle centre).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs import physics
from envs.aloha import constants as C
from envs.aloha import tasks as T
from envs.aloha.render import render
from envs.aloha.scene import mj_model
from envs.base import Env, State
from envs.physics import physics_step

ARM_QPOS = np.r_[0:6, 8:14]  # the 12 arm joints in qpos
FINGER_QPOS = np.array([6, 7, 14, 15])  # left arm's two fingers, then the right arm's
OBJECT_QPOS = 16  # first object's free joint
NQ = OBJECT_QPOS + 7 * C.NUM_OBJECTS
GRIPPER_ACTION = np.array([6, 13])  # gripper commands in the action


# ---------------------------------------------------------------- actions and controls


def check_action(action) -> None:
    """One clear ValueError each for a wrong shape, a NaN or inf, and a value out of range.
    Values are checked only where they are concrete (not inside jit)."""
    shape = getattr(action, "shape", None)
    if shape is None or shape[-1:] != (C.ACTION_SIZE,):
        raise ValueError(
            f"action must have shape [..., {C.ACTION_SIZE}] (per arm, left first: 6 joint "
            f"targets then the gripper command), got {shape}"
        )
    if isinstance(action, jax.core.Tracer):
        return
    a = np.asarray(action)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action contains NaN or inf at indices {np.argwhere(~np.isfinite(a))}")
    low, high = C.ACTION_LOW, C.ACTION_HIGH
    bad = np.argwhere((a < low) | (a > high))
    if bad.size:
        i = tuple(int(k) for k in bad[0])
        raise ValueError(
            f"action out of range at index {i}: {a[i]:.4g} not in [{low[i[-1]]:.4g}, "
            f"{high[i[-1]]:.4g}] ({action_name(i[-1])}); {len(bad)} value(s) out of range"
        )


def action_name(index: int) -> str:
    arm, k = divmod(int(index), 7)
    return f"{C.ARMS[arm]} {'gripper' if k == 6 else C.ARM_JOINTS[k]}"


def next_target(target, action):
    """The targets an action sets: the action clipped to [ACTION_LOW, ACTION_HIGH], or the previous
    `target` where the action is not finite. The MJX step and the C route both apply this."""
    xp = jnp if isinstance(target, jax.Array) or isinstance(action, jax.Array) else np
    finite = xp.all(xp.isfinite(action), axis=-1, keepdims=True)
    clipped = xp.clip(xp.where(finite, action, 0.0), C.ACTION_LOW, C.ACTION_HIGH)
    return xp.where(finite, clipped, target).astype(xp.float32)


def finger_from_gripper(g):
    """Gripper command in [0, 1] -> finger joint target in metres."""
    return C.FINGER_CLOSED + g * (C.FINGER_OPEN - C.FINGER_CLOSED)


def gripper_from_finger(q):
    return (q - C.FINGER_CLOSED) / (C.FINGER_OPEN - C.FINGER_CLOSED)


def ctrl_from_action(action):
    """action [..., 14] -> actuator controls [..., 16] (each gripper drives both its fingers)."""
    xp = jnp if isinstance(action, jax.Array) else np
    left, right = action[..., :7], action[..., 7:]

    def arm(a):
        f = finger_from_gripper(a[..., 6:7])
        return xp.concatenate([a[..., :6], f, f], axis=-1)

    return xp.concatenate([arm(left), arm(right)], axis=-1)


def joints_from_qpos(qpos):
    """qpos [..., 58] -> arm state [..., 14] in the action's layout (grippers as commands)."""
    xp = jnp if isinstance(qpos, jax.Array) else np
    fingers = qpos[..., FINGER_QPOS]
    g = gripper_from_finger((fingers[..., 0::2] + fingers[..., 1::2]) / 2)  # [..., 2]
    return xp.concatenate([qpos[..., 0:6], g[..., 0:1], qpos[..., 8:14], g[..., 1:2]], axis=-1)


def object_poses(qpos):
    """qpos [..., 58] -> object poses [..., 6, 7] (position, quaternion w x y z)."""
    return qpos[..., OBJECT_QPOS:].reshape(qpos.shape[:-1] + (C.NUM_OBJECTS, 7))


# ---------------------------------------------------------------- layouts


def _yaw_quat(yaw):
    return jnp.stack([jnp.cos(yaw / 2), 0 * yaw, 0 * yaw, jnp.sin(yaw / 2)], -1)


def _quat_mul(a, b):
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def utensil_rest(index: int) -> tuple[float, float]:
    """(height of the body frame, pitch) of a utensil lying on the table on its handle and head."""
    r, half = C.UTENSIL_HANDLE_RADIUS, C.UTENSIL_HANDLE_HALF_LENGTH
    if C.OBJECTS[index] != "spoon":
        return r, 0.0  # the fork's flat head is thinner than its handle
    big = C.SPOON_HEAD_RADIUS
    span = half + C.HEAD_X["spoon"]  # handle end to head centre
    pitch = float(np.arcsin((big - r) / span))  # head end down
    return r + (big - r) * half / span, pitch


def reach_regions() -> tuple[np.ndarray, np.ndarray]:
    """Per-object [6] bounds of |x| of the centre inside the object's side region (SIDE_X, shrunk
    so that the footprint stays inside WORKSPACE_X) and per-object [6, 2] bounds of y (footprint
    inside WORKSPACE_Y). The base bowl's region is |x| <= CENTRE_X instead (sample_layout)."""
    r = C.FOOTPRINT_RADIUS
    x_hi = np.minimum(C.SIDE_X[1], C.WORKSPACE_X - r)
    x_lo = np.full_like(r, C.SIDE_X[0])
    x_lo[list(C.BOWLS)] = C.SIDE_BOWL_X
    x = np.stack([x_lo, x_hi], axis=-1)
    y = np.stack([C.WORKSPACE_Y[0] + r, C.WORKSPACE_Y[1] - r], axis=-1)
    return x.astype(np.float32), y.astype(np.float32)


def base_bowl(poses):
    """Index of the bowl nearer the table's middle (|x|): the one the other is stacked into."""
    b0, b1 = C.BOWLS
    return b0 if abs(float(poses[b0][0])) <= abs(float(poses[b1][0])) else b1


# Largest first: the cups fit the gaps the utensils leave.
PLACING_ORDER = (*C.BOWLS, *C.UTENSILS, *C.CUPS)


def sample_layout(rng: jax.Array) -> jax.Array:
    """Random upright object poses [6, 7] on the table, footprints apart, each object inside its
    reach region (constants), jit-able: a random one of the two bowls in the middle, the other
    on a random side, and one cup and one utensil on each side (which one where at random). One of
    each kind per side keeps both arms busy and leaves each side room for what it holds.

    Objects are placed in PLACING_ORDER: each takes the first of LAYOUT_CANDIDATES
    uniform draws inside its region whose footprint disc clears the discs already placed. If some
    object finds none (rare), the whole layout is FALLBACK_LAYOUT instead, mirrored at random, with
    the two bowls, the two cups and the two utensils each swapped at random."""
    k_base, k_cand, k_side, k_yaw, k_fall = jax.random.split(rng, 5)
    side = jnp.where(jax.random.bernoulli(k_side, shape=(3,)), 1.0, -1.0)
    sign = jnp.stack([side[0], side[0], side[1], -side[1], side[2], -side[2]])
    x_side, y_bounds = (jnp.asarray(b) for b in reach_regions())
    radius = jnp.asarray(C.FOOTPRINT_RADIUS)
    n = C.NUM_OBJECTS
    base = jnp.asarray(C.BOWLS)[jax.random.bernoulli(k_base).astype(jnp.int32)]
    is_base = jnp.arange(n) == base
    x_lo = jnp.where(is_base, -C.CENTRE_X, x_side[:, 0])
    x_hi = jnp.where(is_base, C.CENTRE_X, x_side[:, 1])

    def place(carry, inputs):
        xy, ok, placed = carry
        i, key = inputs
        u = jax.random.uniform(key, (C.LAYOUT_CANDIDATES, 2))
        x = jnp.where(is_base[i], 1.0, sign[i]) * (x_lo[i] + u[:, 0] * (x_hi[i] - x_lo[i]))
        y = y_bounds[i, 0] + u[:, 1] * (y_bounds[i, 1] - y_bounds[i, 0])
        cand = jnp.stack([x, y], axis=-1)
        gap = jnp.linalg.norm(cand[:, None] - xy[None], axis=-1) - radius[None] - radius[i]
        free = jnp.all((gap >= C.LAYOUT_MARGIN) | ~placed[None], axis=1)
        pick = cand[jnp.argmax(free)]
        return (xy.at[i].set(pick), ok & jnp.any(free), placed.at[i].set(True)), None

    inputs = (jnp.asarray(PLACING_ORDER), jax.random.split(k_cand, n))
    init = (jnp.zeros((n, 2)), jnp.bool_(True), jnp.zeros(n, bool))
    (xy, ok, _), _ = jax.lax.scan(place, init, inputs)
    xy = jnp.where(ok, xy, _fallback_layout(k_fall, base))

    yaw = jax.random.uniform(k_yaw, (n,), minval=-np.pi, maxval=np.pi)
    z = np.zeros(n, np.float32)
    pitch = np.zeros(n, np.float32)
    for i in C.UTENSILS:
        z[i], pitch[i] = utensil_rest(i)
    tilt = jnp.stack([jnp.cos(pitch / 2), 0 * pitch, jnp.sin(pitch / 2), 0 * pitch], -1)
    quat = _quat_mul(_yaw_quat(yaw), tilt)
    pos = jnp.concatenate([xy, jnp.asarray(z)[:, None]], axis=-1)
    return jnp.concatenate([pos, quat], axis=-1).astype(jnp.float32)


def _fallback_layout(rng: jax.Array, base: jax.Array) -> jax.Array:
    """FALLBACK_LAYOUT's centres [6, 2] with `base` on the base bowl's cell, mirrored and its cups
    and utensils swapped at random."""
    k_mirror, k_cups, k_utensils = jax.random.split(rng, 3)
    cells = jnp.asarray(C.FALLBACK_LAYOUT)
    bowls = jnp.where(base == C.BOWLS[0], jnp.array([0, 1]), jnp.array([1, 0]))
    cups = jnp.where(jax.random.bernoulli(k_cups), jnp.array([2, 3]), jnp.array([3, 2]))
    utensils = jnp.where(jax.random.bernoulli(k_utensils), jnp.array([4, 5]), jnp.array([5, 4]))
    xy = cells[jnp.concatenate([bowls, cups, utensils])]
    mirror = jnp.where(jax.random.bernoulli(k_mirror), -1.0, 1.0)
    return xy * jnp.array([mirror, 1.0])


def qpos_from(arm_joints, poses) -> jax.Array:
    """Arm state [14] (action layout) and object poses [6, 7] -> qpos [58]."""
    arm_joints = jnp.asarray(arm_joints, jnp.float32)
    ctrl = ctrl_from_action(arm_joints)
    return jnp.concatenate([ctrl, jnp.asarray(poses, jnp.float32).reshape(-1)])


# ---------------------------------------------------------------- the MJX environment


def observation(sys, qpos, image_shape, supersample):
    h, w = image_shape
    return {
        "image": render(sys, qpos, height=h, width=w, supersample=supersample),  # [4, H, W, 3]
        "joints": joints_from_qpos(qpos),  # [14]
        "object_poses": object_poses(qpos),  # [6, 7]
    }


class AlohaEnv(Env):
    """Two ViperX-300-like arms stacking bowls, cups and utensils, on MJX.

    Args:
      image_shape: (H, W) of each of the four views (top, front, left wrist, right wrist).
      supersample: sub-pixel rays per axis in the renderer.
    """

    def __init__(self, image_shape=C.IMAGE_SHAPE, supersample: int = 2):
        self.image_shape = tuple(image_shape)
        self.supersample = supersample
        self.mj_model = mj_model()
        self.sys = mjx.put_model(self.mj_model)

    @property
    def observation_size(self):
        h, w = self.image_shape
        return {
            "image": (len(C.CAMERAS), h, w, 3),
            "joints": (C.ACTION_SIZE,),
            "object_poses": (C.NUM_OBJECTS, 7),
        }

    @property
    def action_size(self) -> int:
        return C.ACTION_SIZE

    @property
    def backend(self) -> str:
        return "mjx"

    def reset(self, rng: jax.Array) -> State:
        rng, k_layout = jax.random.split(rng)
        return self.init_state(sample_layout(k_layout), rng)

    def init_state(self, poses: jax.Array, rng: jax.Array, target=C.HOME_ACTION) -> State:
        """The state with objects at `poses` [6, 7], at rest, arms at `target` [14]."""
        target = jnp.asarray(target, jnp.float32)
        qpos = qpos_from(target, poses)
        data = mjx.make_data(self.sys).replace(qpos=qpos, ctrl=ctrl_from_action(target))
        # Positions only: every step recomputes the rest, and a full mjx.forward here would double
        # what jit(reset) compiles.
        data = mjx.kinematics(self.sys, data)
        reward, success = T.score(poses)
        info = {"rng": rng, "step": jnp.int32(0), "target": target}
        obs = observation(self.sys, qpos, self.image_shape, self.supersample)
        metrics = {"success": success.astype(jnp.float32), "invalid_action": jnp.float32(0)}
        return State(data, obs, reward, success.astype(jnp.float32), metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        check_action(action)
        if action.shape != (C.ACTION_SIZE,):
            raise ValueError(
                f"AlohaEnv.step takes one action [{C.ACTION_SIZE}] (vmap for batches), got "
                f"{action.shape}"
            )
        low, high = jnp.asarray(C.ACTION_LOW), jnp.asarray(C.ACTION_HIGH)
        valid = jnp.all(jnp.isfinite(action) & (action >= low) & (action <= high))
        target = next_target(state.info["target"], action)
        data = physics_step(self.sys, state.pipeline_state, ctrl_from_action(target), C.N_SUBSTEPS)
        poses = object_poses(data.qpos)
        reward, success = T.score(poses)
        info = dict(state.info, step=state.info["step"] + 1, target=target)
        obs = observation(self.sys, data.qpos, self.image_shape, self.supersample)
        metrics = {
            "success": success.astype(jnp.float32),
            "invalid_action": 1.0 - valid.astype(jnp.float32),
        }
        return State(data, obs, reward, success.astype(jnp.float32), metrics, info)


# ---------------------------------------------------------------- the C-engine route (CPU)


class CEngine(physics.CEngine):
    """The kitchen's MJCF on the C engine, `C.N_SUBSTEPS` physics steps per 50 Hz control step."""

    def __init__(self, num_threads: int | None = None):
        super().__init__(mj_model(), C.N_SUBSTEPS, num_threads)

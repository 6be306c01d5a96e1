"""The tabletop pushing world: a brax-style `Env` whose physics is MJX or MuJoCo's C engine.

`TabletopEnv` is pure and Brax-style (`reset(rng)`, `step(state, action)`, jit- and vmap-able; brax
wrappers apply, though the interface comes from `envs.base` and brax itself is not imported). Its
`step` is the world's only control step: data generation (`episodes`, a `lax.scan` over
`vmap(env.step)`) and the closed loop (`BatchEnv`) both run it.

The physics behind it is a backend: "mjx" (`MjxPhysics`, everything inside jit: the accelerator
route) or "cpu" (`CEnginePhysics`: `CEngine` steps the same model with MuJoCo's C engine,
`mujoco.rollout` batched over worlds and threads, called from jit as a host callback; on a 2-core
CPU it is ~200x faster than MJX, so tests, `tiny` and `cpu` data and the CPU demo use it). Both
consume the same setpoints; `tests/test_envs.py` checks that they agree within tolerance.

qpos layout: [pusher x, pusher y, (block x, block y, block yaw) x 8]. Slide-joint values equal world
coordinates (bodies sit at the origin of the plane).
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs import base, physics
from envs.base import Env, State, check_batch_args
from envs.physics import physics_step
from envs.tabletop import constants as C
from envs.tabletop import expert as E
from envs.tabletop import tasks as T
from envs.tabletop.render import render
from vlp_jax.checks import check_seed

ASSET = os.path.join(os.path.dirname(__file__), "assets", "tabletop.xml")
BACKENDS = ("cpu", "mjx")


def check_backend(backend: str) -> None:
    """Raises ValueError unless `backend` names a physics route (one of `BACKENDS`)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")


@functools.lru_cache(maxsize=1)
def mj_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(ASSET)


# ---------------------------------------------------------------- layouts and state helpers


def sample_layout(rng: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Random block poses [8, 3] and pusher position [2] with minimum separation, rejection-free.

    A jittered grid: the inset board is cut into 4 x 5 cells, 9 distinct cells are drawn by a
    random permutation (8 blocks + the pusher), and each point is jittered inside its cell by at
    most half of (cell size - MIN_SEPARATION), so any two points are at least MIN_SEPARATION apart.
    """
    rows, cols = 4, 5
    inset = C.BLOCK_RADIUS + 0.01
    x0, x1 = C.X_MIN + inset, C.X_MAX - inset
    y0, y1 = C.Y_MIN + inset, C.Y_MAX - inset
    cell = np.array([(x1 - x0) / rows, (y1 - y0) / cols], np.float32)
    jitter = np.maximum((cell - C.MIN_SEPARATION) / 2, 0.0)
    k_cells, k_jit, k_yaw = jax.random.split(rng, 3)
    cells = jax.random.permutation(k_cells, rows * cols)[: C.NUM_BLOCKS + 1]
    centre = jnp.stack(
        [x0 + (cells // cols + 0.5) * cell[0], y0 + (cells % cols + 0.5) * cell[1]], -1
    )
    xy = centre + jax.random.uniform(k_jit, centre.shape, minval=-1.0, maxval=1.0) * jitter
    yaw = jax.random.uniform(k_yaw, (C.NUM_BLOCKS,), minval=-np.pi, maxval=np.pi)
    poses = jnp.concatenate([xy[: C.NUM_BLOCKS], yaw[:, None]], axis=-1)
    return poses.astype(jnp.float32), xy[C.NUM_BLOCKS].astype(jnp.float32)


def qpos_from(poses: jax.Array, pusher_xy: jax.Array) -> jax.Array:
    return jnp.concatenate([pusher_xy, poses.reshape(-1)])


def poses_from_qpos(qpos) -> tuple:
    """qpos [..., 26] -> (block poses [..., 8, 3], pusher xy [..., 2]). Works on numpy and jax."""
    return qpos[..., 2:].reshape(qpos.shape[:-1] + (C.NUM_BLOCKS, 3)), qpos[..., :2]


def clip_setpoint(setpoint, action):
    """New pusher setpoint: the action is clipped to [-ACTION_LIMIT, ACTION_LIMIT] per axis and the
    result to the pusher's reach (the board plus its rim)."""
    xp = jnp if isinstance(setpoint, jax.Array) or isinstance(action, jax.Array) else np
    action = xp.clip(action, -C.ACTION_LIMIT, C.ACTION_LIMIT)
    lo = xp.asarray([C.PUSHER_X_RANGE[0], C.PUSHER_Y_RANGE[0]], dtype=xp.float32)
    hi = xp.asarray([C.PUSHER_X_RANGE[1], C.PUSHER_Y_RANGE[1]], dtype=xp.float32)
    return xp.clip(setpoint + action, lo, hi)


def check_action(action) -> None:
    """Clear errors for a wrong action shape or NaN; skipped for traced values inside jit."""
    shape = getattr(action, "shape", None)
    if shape is None or shape[-1:] != (2,):
        raise ValueError(f"action must have shape [..., 2] (delta x, delta y), got {shape}")
    if not isinstance(action, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(action))):
        raise ValueError(f"action contains NaN or inf: {np.asarray(action)}")


def observation(poses, pusher_xy, setpoint, image_shape, supersample):
    h, w = image_shape
    return {
        "image": render(poses, pusher_xy, height=h, width=w, supersample=supersample),
        "effector_translation": pusher_xy,
        "effector_target": setpoint,
        "block_poses": poses,
    }


# ---------------------------------------------------------------- the MJX environment


class TabletopEnv(Env):
    """Language-Table-like block pushing.

    Args:
      task: a name from envs.tabletop.tasks.TASKS, or None to draw one uniformly at each reset.
      image_shape: (H, W) of the rendered image (paper base: 24 x 40; 48 x 80 supported).
      supersample: sub-pixel samples per axis in the renderer.
      backend: the physics, "mjx" (`MjxPhysics`; State.pipeline_state is `mjx.Data`) or "cpu"
        (`CEnginePhysics`; State.pipeline_state is an `EngineState`).
    """

    def __init__(
        self,
        task: str | None = None,
        image_shape=(24, 40),
        supersample: int = 2,
        backend: str = "mjx",
    ):
        check_backend(backend)
        self.task_id = None if task is None else T.task_index(task)
        self.image_shape = tuple(image_shape)
        self.supersample = supersample
        self.mj_model = mj_model()
        self.physics = MjxPhysics() if backend == "mjx" else CEnginePhysics()
        self._backend = backend

    @property
    def sys(self) -> mjx.Model:
        """The MJX model ("mjx" backend)."""
        return self.physics.sys

    # brax Env properties
    @property
    def observation_size(self):
        h, w = self.image_shape
        return {
            "image": (h, w, 3),
            "effector_translation": (2,),
            "effector_target": (2,),
            "block_poses": (C.NUM_BLOCKS, 3),
        }

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return self._backend

    def reset(self, rng: jax.Array) -> State:
        rng, k_layout, k_task, k_goal = jax.random.split(rng, 4)
        poses, pusher = sample_layout(k_layout)
        if self.task_id is None:
            task_id = jax.random.randint(k_task, (), 0, len(T.TASKS)).astype(jnp.int32)
        else:
            task_id = jnp.int32(self.task_id)
        argument, paraphrase = T.sample_goal_ids(k_goal, task_id)
        return self.reset_to(poses, pusher, task_id, argument, paraphrase, rng)

    def reset_to(self, poses, pusher, task_id, argument, paraphrase, rng) -> State:
        """The state of a given board (block poses [8, 3], pusher xy [2]) and goal (task id,
        argument and paraphrase ids), at rest with the setpoint on the pusher; `rng` is kept in
        info. `reset` draws all of them from its key; the data generator draws its own."""
        data = self.physics.reset(poses, pusher)
        reward, success = T.score(task_id, argument, poses)
        info = {
            "rng": rng,
            "step": jnp.int32(0),
            "setpoint": pusher,
            "task_id": task_id,
            "argument": argument,
            "paraphrase": paraphrase,
        }
        obs = observation(poses, pusher, pusher, self.image_shape, self.supersample)
        metrics = {"success": success.astype(jnp.float32), "invalid_action": jnp.float32(0)}
        return State(data, obs, reward, success.astype(jnp.float32), metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        check_action(action)
        if action.shape != (2,):
            raise ValueError(
                f"TabletopEnv.step takes one action [2] (vmap for batches), got {action.shape}"
            )
        finite = jnp.all(jnp.isfinite(action))
        action = jnp.where(finite, action, 0.0)  # a NaN inside jit is zeroed and counted
        setpoint = clip_setpoint(state.info["setpoint"], action)
        data = self.physics.step(state.pipeline_state, setpoint)
        poses, pusher = poses_from_qpos(data.qpos)
        reward, success = T.score(state.info["task_id"], state.info["argument"], poses)
        info = dict(state.info, step=state.info["step"] + 1, setpoint=setpoint)
        obs = observation(poses, pusher, setpoint, self.image_shape, self.supersample)
        metrics = {
            "success": success.astype(jnp.float32),
            "invalid_action": 1.0 - finite.astype(jnp.float32),
        }
        return State(data, obs, reward, success.astype(jnp.float32), metrics, info)


# ---------------------------------------------------------------- the two physics backends
# Each has `reset(poses, pusher) -> physics state` and `step(physics state, setpoint) -> physics
# state`, pure JAX functions of one world (vmap for batches); the state has `qpos` [26].


class MjxPhysics:
    """MJX: the physics state is `mjx.Data`, stepped inside jit (the accelerator route)."""

    def __init__(self):
        self.sys = mjx.put_model(mj_model())

    def reset(self, poses: jax.Array, pusher: jax.Array) -> mjx.Data:
        data = mjx.make_data(self.sys).replace(qpos=qpos_from(poses, pusher), ctrl=pusher)
        return mjx.forward(self.sys, data)

    def step(self, data: mjx.Data, setpoint: jax.Array) -> mjx.Data:
        return physics_step(self.sys, data, setpoint, C.N_SUBSTEPS)


@struct.dataclass
class EngineState:
    """The C engine's physics state of one world: what `CEngine.step` carries between steps."""

    qpos: jax.Array  # f32 [nq]
    qvel: jax.Array  # f32 [nv]


class CEnginePhysics:
    """MuJoCo's C engine behind a pure JAX function: each step is one host callback into
    `CEngine.step`, which a vmapped step makes with every world of the batch at once."""

    def __init__(self, num_threads: int | None = None):
        self.engine = CEngine(num_threads)

    def reset(self, poses: jax.Array, pusher: jax.Array) -> EngineState:
        qpos = qpos_from(poses, pusher)
        return EngineState(qpos, jnp.zeros(self.engine.model.nv, qpos.dtype))

    def step(self, state: EngineState, setpoint: jax.Array) -> EngineState:
        nq, nv = self.engine.model.nq, self.engine.model.nv

        def host(qpos, qvel, setpoint):  # [..., nq], [..., nv], [..., 2]: every world at once
            lead = qpos.shape[:-1]
            qpos, qvel = self.engine.step(
                qpos.reshape(-1, nq), qvel.reshape(-1, nv), setpoint.reshape(-1, 2)
            )
            return qpos.reshape(lead + (nq,)), qvel.reshape(lead + (nv,))

        shapes = (
            jax.ShapeDtypeStruct(state.qpos.shape, jnp.float32),
            jax.ShapeDtypeStruct(state.qvel.shape, jnp.float32),
        )
        qpos, qvel = jax.pure_callback(
            host, shapes, state.qpos, state.qvel, setpoint, vmap_method="broadcast_all"
        )
        return EngineState(qpos, qvel)


# ---------------------------------------------------------------- the C engine (CPU)


class CEngine(physics.CEngine):
    """The tabletop's MJCF on the C engine, `C.N_SUBSTEPS` physics steps per control step."""

    def __init__(self, num_threads: int | None = None):
        super().__init__(mj_model(), C.N_SUBSTEPS, num_threads)


# ---------------------------------------------------------------- a batched numpy-facing world


class BatchEnv(base.BatchEnv):
    """N worlds of one task stepped together, numpy in and out, on either physics route.

    The closed-loop evaluation and the demo use this. It steps the jitted, vmapped TabletopEnv
    with the `backend`'s physics: "cpu" MuJoCo's C engine, "mjx" MJX (the accelerator path).
    Observations are the same renderer's images either way.

        env = BatchEnv("group_by_color", num_envs=8, backend="cpu")
        obs = env.reset(seed=0)            # obs["image"]: uint8 [N, H, W, 3]
        obs, reward, success = env.step(actions)   # actions: [N, 2] deltas in metres

    `held_out_goals` phrases the goals with `tasks.HELD_OUT_GOAL_TEMPLATES`, which no dataset
    uses (evaluation); the boards and goals are otherwise the same.
    """

    channels = 3  # one camera
    action_size = 2  # (dx, dy) of the pusher's target

    def __init__(
        self,
        task: str,
        num_envs: int,
        backend: str = "cpu",
        image_shape=(24, 40),
        supersample: int = 2,
        held_out_goals: bool = False,
    ):
        check_backend(backend)
        check_batch_args(num_envs, image_shape, supersample)
        self.task_id = T.task_index(task)
        self.task, self.num_envs, self.backend = task, num_envs, backend
        self.image_shape, self.supersample = tuple(image_shape), supersample
        self.held_out_goals = bool(held_out_goals)
        self._env = TabletopEnv(task, image_shape, supersample, backend)
        self._reset = jax.jit(jax.vmap(self._env.reset))
        self._step = jax.jit(jax.vmap(self._env.step))

    def reset(self, seed: int) -> dict:
        state = self._reset(
            jax.random.split(jax.random.PRNGKey(check_seed(seed)), self.num_envs)
        )
        self.argument = np.asarray(state.info["argument"])
        self.goals = [
            T.Goal(self.task, int(a), int(p), self.held_out_goals).text
            for a, p in zip(self.argument, np.asarray(state.info["paraphrase"]), strict=True)
        ]
        self._state = state
        return jax.tree.map(np.asarray, state.obs)

    def step(self, actions) -> tuple[dict, np.ndarray, np.ndarray]:
        if not hasattr(self, "argument"):
            raise RuntimeError("BatchEnv.step before reset: call reset(seed) first")
        actions = np.asarray(actions, np.float32)
        check_action(actions)
        if actions.shape != (self.num_envs, 2):
            raise ValueError(f"expected actions [{self.num_envs}, 2], got {actions.shape}")
        self._state = self._step(self._state, jnp.asarray(actions))
        s = self._state
        return jax.tree.map(np.asarray, s.obs), np.asarray(s.reward), np.asarray(s.done) > 0

    def score(self, obs) -> tuple[np.ndarray, np.ndarray]:
        """(reward f32 [N], success bool [N]) of an observation's block poses."""
        reward, success = T.score(
            self.task_id, np.asarray(self.argument), np.asarray(obs["block_poses"])
        )
        return np.asarray(reward).astype(np.float32), np.asarray(success).astype(bool)

    def idle_actions(self) -> np.ndarray:
        """[N, 2] zeros: the pusher's target stays where it is."""
        return np.zeros((self.num_envs, self.action_size), np.float32)

    def expert(self, rng: jax.Array) -> TabletopExpert:
        """The scripted expert of every world; `rng` draws its speed and action noise."""
        if not hasattr(self, "argument"):
            raise RuntimeError("BatchEnv.expert before reset: call reset(seed) first")
        return TabletopExpert(self.task_id, self.argument, self.num_envs, rng)

    def expert_video(self, num_frames: int, stride: int, seed: int = 0) -> np.ndarray:
        """The scripted expert's own future from the worlds as they are now: uint8 [N, 1 +
        num_frames, H, W, 3], frame 0 the current image, then every `stride`-th control step of
        the expert's rollout (a perfect video plan). The worlds are left as they were; `seed`
        draws the expert's speed and action noise."""
        if not hasattr(self, "argument"):
            raise RuntimeError("BatchEnv.expert_video before reset: call reset(seed) first")
        if num_frames < 1 or stride < 1:
            raise ValueError(f"num_frames and stride must be >= 1, got {num_frames}, {stride}")
        saved = self._state
        expert = self.expert(jax.random.PRNGKey(check_seed(seed)))
        frames = [np.asarray(saved.obs["image"])]
        try:
            for t in range(num_frames * stride):
                self._state = self._step(self._state, jnp.asarray(expert.act(self._state.obs)))
                if (t + 1) % stride == 0:
                    frames.append(np.asarray(self._state.obs["image"]))
        finally:
            self._state = saved
        return np.stack(frames, axis=1)  # [N, 1 + num_frames, H, W, 3]


class TabletopExpert:
    """The scripted expert of N boards on ground-truth poses: `act(obs) -> actions [N, 2]`, one
    call per control step (the k-th call's noise is drawn from `fold_in(k_act, k)`)."""

    def __init__(self, task_id: int, argument, num_envs: int, rng: jax.Array):
        k_init, self._k_act = jax.random.split(rng)
        self._state = jax.vmap(E.init_state)(jax.random.split(k_init, num_envs))
        self._task_id, self._argument = task_id, jnp.asarray(argument)
        self._num_envs, self._calls = num_envs, 0

    def act(self, obs) -> np.ndarray:
        keys = jax.random.split(jax.random.fold_in(self._k_act, self._calls), self._num_envs)
        action, self._state, _, _ = E.batch_act(
            self._task_id,
            self._argument,
            self._state,
            jnp.asarray(obs["block_poses"]),
            jnp.asarray(obs["effector_translation"]),
            jnp.asarray(obs["effector_target"]),
            keys,
        )
        self._calls += 1
        return np.asarray(action)

"""Batched expert rollouts on either physics route, returning whole trajectories as numpy.

`rollout_expert(task, num_episodes, max_steps, seed, backend="mjx"|"cpu")` runs the scripted
expert in `num_episodes` worlds at once: the whole episode is one jitted `lax.scan` of the expert
and `vmap(TabletopEnv.step)`, the environment's own step, whose physics is MJX (the accelerator
path) or MuJoCo's C engine (a host callback). The images are rendered afterwards, in jitted
batches, from the recorded poses (rendering is a pure function of them), and only up to each
episode's first success.

Trajectories hold max_steps + 1 observations (the last one after the final action) and max_steps
actions; `first_success` gives, per episode, the index of the first observation at which the task
is solved (or -1), so an episode is steps [0, first_success] (RLDS: its last step holds the final
observation and a zero action).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from envs.tabletop import constants as C
from envs.tabletop import expert as E
from envs.tabletop import tasks as T
from envs.tabletop.env import TabletopEnv, check_backend, sample_layout
from envs.tabletop.render import render


@functools.cache
def _env(backend: str) -> TabletopEnv:
    """One environment per backend, so the jitted rollout compiles once per shape."""
    return TabletopEnv(backend=backend)


def _episode_init(rng, task_id):
    k_layout, k_goal, k_expert, k_run = jax.random.split(rng, 4)
    poses, pusher = sample_layout(k_layout)
    argument, paraphrase = T.sample_goal_ids(k_goal, task_id)
    return poses, pusher, argument, paraphrase, E.init_state(k_expert), k_run


def _task_ids(task, num_episodes, rng):
    if task is None:
        return jax.random.randint(rng, (num_episodes,), 0, len(T.TASKS)).astype(jnp.int32)
    return jnp.full((num_episodes,), T.task_index(task), jnp.int32)


def render_trajectory(block_poses, effector, image_shape=(24, 40), supersample=2, chunk=512):
    """Images for recorded poses [N, T, 8, 3] / [N, T, 2] -> uint8 [N, T, H, W, 3], jitted chunks.

    Rendering is a pure function of the poses, so it runs once over the whole batch after the
    physics (the same renderer as TabletopEnv's observations)."""
    h, w = image_shape
    lead = block_poses.shape[:-2]
    poses = np.asarray(block_poses).reshape(-1, C.NUM_BLOCKS, 3)
    eff = np.asarray(effector).reshape(-1, 2)
    out = np.empty((poses.shape[0], h, w, 3), np.uint8)
    for i in range(0, poses.shape[0], chunk):
        p, e = poses[i : i + chunk], eff[i : i + chunk]
        pad = (
            chunk - p.shape[0] if poses.shape[0] > chunk else 0
        )  # one compiled shape per call site
        img = render(
            jnp.asarray(np.pad(p, ((0, pad), (0, 0), (0, 0)))),
            jnp.asarray(np.pad(e, ((0, pad), (0, 0)))),
            height=h,
            width=w,
            supersample=supersample,
        )
        out[i : i + p.shape[0]] = np.asarray(img)[: p.shape[0]]
    return out.reshape(lead + (h, w, 3))


def _finalise(out: dict, task_id, argument, paraphrase) -> dict:
    success = out["success"]  # [N, T+1]
    solved_any = success.any(axis=1)
    out["first_success"] = np.where(solved_any, success.argmax(axis=1), -1).astype(np.int32)
    out["task_id"] = np.asarray(task_id)
    out["argument"] = np.asarray(argument)
    out["paraphrase"] = np.asarray(paraphrase)
    return out


def rollout_expert(
    task: str | None,
    num_episodes: int,
    max_steps: int,
    seed: int,
    backend: str = "cpu",
    image_shape=(24, 40),
    supersample: int = 2,
    render_images: bool = True,
) -> dict:
    """Expert trajectories, numpy, leading axes [N, T(+1)]:
    image [N, T+1, H, W, 3] uint8 (zeros after an episode's first success; absent when
    render_images is False), block_poses [N, T+1, 8, 3], effector_translation [N, T+1, 2],
    effector_target [N, T+1, 2], reward [N, T+1], success [N, T+1], action [N, T, 2],
    primitive [N, T] (envs.tabletop.tasks ids), segment [N, T], plus first_success [N], task_id [N],
    argument [N], paraphrase [N]."""
    check_backend(backend)
    rng = jax.random.PRNGKey(seed)
    k_task, k_eps = jax.random.split(rng)
    task_id = _task_ids(task, num_episodes, k_task)
    poses, pusher, argument, paraphrase, expert_state, k_run = jax.jit(jax.vmap(_episode_init))(
        jax.random.split(k_eps, num_episodes), task_id
    )
    traj = _rollout(
        _env(backend), task_id, poses, pusher, argument, paraphrase, expert_state, k_run,
        max_steps=max_steps,
    )
    traj = _finalise({k: np.asarray(v) for k, v in traj.items()}, task_id, argument, paraphrase)
    if not render_images:
        return traj
    # Frames after an episode's first success are never used: render up to it only (zeros after).
    end = np.where(traj["first_success"] >= 0, traj["first_success"], max_steps)
    needed = np.arange(max_steps + 1)[None, :] <= end[:, None]  # [N, T+1]
    images = np.zeros(needed.shape + tuple(image_shape) + (3,), np.uint8)
    images[needed] = render_trajectory(
        traj["block_poses"][needed], traj["effector_translation"][needed], image_shape, supersample
    )
    traj["image"] = images
    return traj


@functools.partial(jax.jit, static_argnames=("env", "max_steps"))
def _rollout(env, task_id, poses, pusher, argument, paraphrase, expert_state, rng, *, max_steps):
    """The expert and `env.step` over max_steps control steps of N worlds, in one lax.scan."""
    state = jax.vmap(env.reset_to)(poses, pusher, task_id, argument, paraphrase, rng)
    keys = jax.vmap(lambda k: jax.random.split(k, max_steps + 1))(rng).swapaxes(0, 1)  # [T+1, N, 2]

    def observe(state):
        # The images are rendered afterwards: the scan leaves state.obs["image"] unused.
        return {
            "block_poses": state.obs["block_poses"],
            "effector_translation": state.obs["effector_translation"],
            "effector_target": state.info["setpoint"],
            "reward": state.reward,
            "success": state.done > 0,
        }

    def step(carry, key):
        state, es = carry
        obs = observe(state)
        action, es, pid, _ = jax.vmap(E.act)(
            task_id, argument, es, obs["block_poses"], obs["effector_translation"],
            obs["effector_target"], key,
        )
        state = jax.vmap(env.step)(state, action)
        return (state, es), dict(obs, action=action, primitive=pid, segment=es.segment)

    (state, _), traj = jax.lax.scan(step, (state, expert_state), keys[:-1])
    last = observe(state)
    out = {k: jnp.concatenate([traj[k], last[k][None]], axis=0) for k in last}
    out.update(action=traj["action"], primitive=traj["primitive"], segment=traj["segment"])
    return jax.tree.map(lambda x: x.swapaxes(0, 1), out)  # time-major -> [N, T(+1), ...]


def success_summary(traj: dict) -> dict:
    """Per-task success fraction, episode count and mean steps-to-success of a rollout."""
    out = {}
    for tid, name in enumerate(T.TASKS):
        sel = traj["task_id"] == tid
        if not sel.any():
            continue
        fs = traj["first_success"][sel]
        ok = fs >= 0
        out[name] = {
            "success": float(ok.mean()),
            "episodes": int(sel.sum()),
            "mean_steps": float(fs[ok].mean()) if ok.any() else float("nan"),
        }
    return out


def instruction_texts(primitive_ids: np.ndarray) -> np.ndarray:
    """Vectorised host-side text of primitive ids (object array of str, same shape)."""
    table = {int(i): T.instruction_text(int(i)) for i in np.unique(primitive_ids)}
    return np.vectorize(table.__getitem__, otypes=[object])(primitive_ids)

"""N kitchens stepped together on MuJoCo's C engine, numpy in and out, at the dataset's step: the
bimanual scene's counterpart of `envs.tabletop.env.BatchEnv` for the closed loop.

    env = KitchenBatchEnv(num_envs=4)
    obs = env.reset(seed=0)   # image uint8 [N, H, W, 12], joints [N, 14], object_poses [N, 6, 7]
    obs, reward, success = env.step(actions)   # actions [N, 14]: absolute joint targets

One step holds each world's action for `episodes.RECORD_EVERY` 50 Hz control ticks, as one
dataset step does, so a policy trained on the dataset acts once per step. A frame is the four
views (top, front, left wrist, right wrist) concatenated on channels, as the models take them.
Actions are clipped to [ACTION_LOW, ACTION_HIGH] and a non-finite one holds the previous targets
(`env.next_target`, as on MJX); a learned policy's out-of-range output is thus executed as
the nearest reachable target, not refused. Only a wrong shape is an error.

`KitchenExpert` is the scripted expert at the same step, for the closed loop's upper bound.
"""

from __future__ import annotations

import copy
import functools

import jax
import numpy as np

from envs import base
from envs.aloha import constants as C
from envs.aloha import env as A
from envs.aloha import tasks as T
from envs.aloha.episodes import RECORD_EVERY, _renderer
from envs.aloha.expert import PickPlace, plan_substeps, sample_reachable_layout
from envs.base import check_batch_args
from vlp_jax.checks import check_seed


@functools.cache
def _score():
    return jax.jit(T.score)


class KitchenBatchEnv(base.BatchEnv):
    """`num_envs` kitchens (see the module docstring).

    Args:
      num_envs: worlds stepped together.
      image_shape: (H, W) of each view.
      supersample: sub-pixel rays per axis in the renderer (the dataset's `data.supersample`).
      num_threads: C-engine threads (default: every core).
    """

    action_size = C.ACTION_SIZE
    channels = 3 * len(C.CAMERAS)

    def __init__(
        self,
        num_envs: int,
        image_shape=C.IMAGE_SHAPE,
        supersample: int = 1,
        num_threads: int | None = None,
    ):
        check_batch_args(num_envs, image_shape, supersample)
        self.num_envs = num_envs
        self.image_shape, self.supersample = tuple(image_shape), supersample
        self.engine = A.CEngine(num_threads=num_threads)
        self.task = T.TASK

    def reset(self, seed: int) -> dict:
        """Fresh layouts (world i: `sample_reachable_layout` from key i of PRNGKey(seed) split N
        ways, as the dataset and the expert's measurement draw them), arms at home, at rest;
        world i's goal is GOAL_TEMPLATES[(seed + i) % 2]."""
        keys = jax.random.split(jax.random.PRNGKey(check_seed(seed)), self.num_envs)
        poses = np.stack(
            [sample_reachable_layout(k, self.engine.model)[0] for k in keys]
        )  # [N, 6, 7]
        self._target = np.tile(C.HOME_ACTION, (self.num_envs, 1)).astype(np.float32)  # [N, 14]
        self._qpos = np.stack([np.asarray(A.qpos_from(C.HOME_ACTION, p)) for p in poses])
        self._qvel = np.zeros((self.num_envs, self.engine.model.nv), np.float32)
        templates = T.GOAL_TEMPLATES
        self.goals = [templates[(seed + i) % len(templates)] for i in range(self.num_envs)]
        self._schedule = None  # the expert whose future `expert_video` shows, made on first use
        return self._obs()

    def step(self, actions) -> tuple[dict, np.ndarray, np.ndarray]:
        """actions [N, 14] -> (obs, reward f32 [N] in [0, 100], success bool [N]) after
        RECORD_EVERY control ticks holding them."""
        if not hasattr(self, "_qpos"):
            raise RuntimeError("KitchenBatchEnv.step before reset: call reset(seed) first")
        actions = np.asarray(actions, np.float32)
        if actions.shape != (self.num_envs, C.ACTION_SIZE):
            raise ValueError(
                f"expected actions [{self.num_envs}, {C.ACTION_SIZE}] (per world, per arm left "
                f"first: 6 joint targets then the gripper command), got {actions.shape}"
            )
        if getattr(self, "_schedule", None) is not None:
            # Its clock runs with the world: it acts on the world as it is before the step,
            # as the expert would; its action is not taken.
            self._schedule.act({"qpos": self._qpos})
        self._target = A.next_target(self._target, actions)
        ctrl = A.ctrl_from_action(self._target)
        for _ in range(RECORD_EVERY):
            self._qpos, self._qvel = self.engine.step(self._qpos, self._qvel, ctrl)
        obs = self._obs()
        return (obs, *self.score(obs))

    def score(self, obs) -> tuple[np.ndarray, np.ndarray]:
        """(reward f32 [N], success bool [N]) of an observation's object poses."""
        reward, success = _score()(np.asarray(obs["object_poses"]))
        return np.asarray(reward, np.float32), np.asarray(success, bool)

    def idle_actions(self) -> np.ndarray:
        """[N, 14]: the targets in force, which hold every arm where it is (zeros would swing the
        arms to the joints' zero)."""
        return self._target.copy()

    def expert(self, rng: jax.Array | None = None) -> KitchenExpert:
        """The scripted expert of every world, planned from the worlds as they are now (it is
        deterministic: `rng` is unused)."""
        del rng
        return KitchenExpert(self.engine.model, self._qpos, self._target)

    def expert_video(self, num_frames: int, stride: int, seed: int = 0) -> np.ndarray:
        """The scripted expert's own future from the worlds as they are now: uint8 [N, 1 +
        num_frames, H, W, 12], frame 0 the current views, then every `stride`-th dataset step of
        the expert's rollout (a perfect video plan). The worlds are left as they were; the
        expert is deterministic, so `seed` is unused.

        The kitchen's expert is a schedule (pick-and-place primitives, each a timed path of
        phases), not a reaction to the scene: an expert made afresh at every replan would start
        its primitive over from the approach each time and never grasp (on 5 held-out layouts,
        rebuilt every 12 steps, it placed nothing in 600 steps; the expert alone places 4.5 of
        5). So the plan is the future of one expert of the episode, made at the first call
        after `reset` and advanced by every `step` from the world as it is (its own action not
        taken): its clock runs with the world, it notices a grasp that failed in the world and
        tries again, and each plan shows what it would do from here. The rollout runs on a copy;
        the schedule and the worlds are left as they were, so two calls give the same frames."""
        del seed
        if not hasattr(self, "_qpos"):
            raise RuntimeError("KitchenBatchEnv.expert_video before reset: call reset(seed) first")
        if num_frames < 1 or stride < 1:
            raise ValueError(f"num_frames and stride must be >= 1, got {num_frames}, {stride}")
        if getattr(self, "_schedule", None) is None:
            self._schedule = self.expert()
        saved = (self._qpos.copy(), self._qvel.copy(), self._target.copy(), self._schedule)
        obs = self._obs()
        frames = [obs["image"]]
        try:
            # The MjModel and the env module are shared, not copied: the copy only reads them.
            shared = {id(self.engine.model): self.engine.model, id(A): A}
            expert = copy.deepcopy(self._schedule, shared)
            self._schedule = None  # the rollout's steps do not advance the schedule
            for t in range(num_frames * stride):
                obs, _, _ = self.step(expert.act(obs))
                if (t + 1) % stride == 0:
                    frames.append(obs["image"])
        finally:
            self._qpos, self._qvel, self._target, self._schedule = saved
        return np.stack(frames, axis=1)  # [N, 1 + num_frames, H, W, 12]

    def _obs(self) -> dict:
        n, (h, w) = self.num_envs, self.image_shape
        views = np.asarray(_renderer(self.image_shape, self.supersample)(self._qpos))
        image = views.transpose(0, 2, 3, 1, 4).reshape(n, h, w, self.channels)  # [N, H, W, 12]
        return {
            "image": image,
            "joints": np.asarray(A.joints_from_qpos(self._qpos), np.float32),  # [N, 14]
            # The targets in force (the last action's, home after a reset): the arms' setpoint,
            # as the dataset derives it (`data.FlatDataset`).
            "joint_targets": self._target.copy(),  # [N, 14]
            "object_poses": np.asarray(A.object_poses(self._qpos), np.float32),  # [N, 6, 7]
            "qpos": self._qpos.copy(),  # [N, 58], for the scripted expert
        }


class _WorldExpert:
    """One world's scripted expert at the dataset's step: the sub-steps `plan_substeps` gives for
    the poses it starts from, less the placements already made, each a `PickPlace` tried up to
    `attempts` times as in `expert.run_episode`. A call advances the primitive by
    RECORD_EVERY ticks (or to its end) and returns its target at the last of them, the dataset's
    action; once every sub-step is over it holds its last targets."""

    def __init__(self, model, qpos, action, attempts: int = 3):
        poses = np.asarray(A.object_poses(qpos))
        placed = np.asarray(T.placements(poses))
        self.model, self.attempts = model, attempts
        self.steps = [s for s in plan_substeps(poses, model) if not placed[s.placement]]
        self.action = np.asarray(action, np.float32).copy()
        self.index, self.tries, self.primitive = 0, 0, None

    def act(self, qpos) -> np.ndarray:
        if self.primitive is not None and self.primitive.done:
            placed = np.asarray(T.placements(A.object_poses(qpos)))
            step = self.steps[self.index]
            if placed[step.placement] or self.tries >= self.attempts:
                self.index, self.tries = self.index + 1, 0
            self.primitive = None
        if self.primitive is None and self.index < len(self.steps):
            self.primitive = PickPlace(self.model, self.steps[self.index], qpos, self.action)
            self.tries += 1
        if self.primitive is not None:
            for _ in range(RECORD_EVERY):
                self.action = self.primitive.act(qpos)
                if self.primitive.done:
                    break
        return self.action.copy()


class KitchenExpert:
    """The scripted expert of N worlds: `act(obs) -> actions [N, 14]` (see `_WorldExpert`)."""

    def __init__(self, model, qpos, targets):
        self.worlds = [_WorldExpert(model, q, t) for q, t in zip(qpos, targets, strict=True)]

    def act(self, obs) -> np.ndarray:
        qpos = np.asarray(obs["qpos"])
        return np.stack([w.act(q) for w, q in zip(self.worlds, qpos, strict=True)])

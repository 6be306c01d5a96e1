"""The Brax environment interface (`State`, `Env`), written out so that the accelerator path does
not import brax.

`brax.envs.base` is the interface the DESIGN names, but importing it runs `brax/envs/__init__.py`,
which imports every brax environment, its physics pipelines and jaxopt. These two classes have the
fields and abstract members of brax 0.14's, so brax's wrappers (`brax.envs.wrappers.training.wrap`)
take a `TabletopEnv` as they take their own environments; `tests/test_envs.py` checks it.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np
from flax import struct


@struct.dataclass
class State:
    """One environment state: physics data, observation, reward, done, metrics and info."""

    pipeline_state: Any  # mjx.Data
    obs: Mapping[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array] = struct.field(default_factory=dict)
    info: dict[str, Any] = struct.field(default_factory=dict)


class Env(abc.ABC):
    """Pure `reset(rng) -> State` and `step(state, action) -> State`, both jit- and vmap-able."""

    @abc.abstractmethod
    def reset(self, rng: jax.Array) -> State:
        """A fresh state drawn from `rng`."""

    @abc.abstractmethod
    def step(self, state: State, action: jax.Array) -> State:
        """The state one control step after `state` under `action`."""

    @property
    @abc.abstractmethod
    def observation_size(self):
        """The shape of each observation entry."""

    @property
    @abc.abstractmethod
    def action_size(self) -> int:
        """The length of the action vector."""

    @property
    @abc.abstractmethod
    def backend(self) -> str:
        """The physics backend ("mjx")."""

    @property
    def unwrapped(self) -> Env:
        return self


class BatchEnv(abc.ABC):
    """N worlds of one scene stepped together, numpy in and out: what the closed-loop evaluation,
    the demo and the executors ask of a scene (`envs.tabletop.env.BatchEnv`,
    `envs.aloha.batch.KitchenBatchEnv`). Every scene implements all of it, so no caller needs to
    know which scene it holds.

        obs = env.reset(seed)                      # obs["image"]: uint8 [N, H, W, channels]
        obs, reward, success = env.step(actions)   # actions [N, action_size]
    """

    num_envs: int
    image_shape: tuple[int, int]  # (H, W) of each view
    channels: int  # 3 per camera view, the views concatenated on channels
    action_size: int
    task: str
    goals: list[str]  # the long-horizon goal text of each world, set by reset

    @abc.abstractmethod
    def reset(self, seed: int) -> dict:
        """Fresh worlds drawn from `seed`; their observation."""

    @abc.abstractmethod
    def step(self, actions) -> tuple[dict, np.ndarray, np.ndarray]:
        """(observation, reward f32 [N], success bool [N]) one control step after `actions`."""

    @abc.abstractmethod
    def score(self, obs) -> tuple[np.ndarray, np.ndarray]:
        """(reward f32 [N], success bool [N]) of an observation of these worlds."""

    @abc.abstractmethod
    def idle_actions(self) -> np.ndarray:
        """[N, action_size]: what a finished world is given so that it stays as it is."""

    @abc.abstractmethod
    def expert(self, rng: jax.Array):
        """The scripted expert of every world from the worlds as they are now: an object whose
        `act(obs)` gives the actions [N, action_size] of the next step; `rng` draws whatever the
        expert draws (a deterministic expert ignores it)."""

    @abc.abstractmethod
    def expert_video(self, num_frames: int, stride: int, seed: int = 0) -> np.ndarray:
        """The expert's own future from the worlds as they are now: uint8 [N, 1 + num_frames, H,
        W, channels], frame 0 the current image, then every `stride`-th step of its rollout (a
        perfect video plan). The worlds are left as they were."""


def _positive_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 1


def check_batch_args(num_envs, image_shape, supersample) -> None:
    """Raises ValueError unless a batch env's `num_envs`, `image_shape` (H, W) and `supersample`
    are ints >= 1: checked where the numpy-facing envs are built, before anything compiles."""
    if not _positive_int(num_envs):
        raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
    if len(tuple(image_shape)) != 2 or not all(map(_positive_int, image_shape)):
        raise ValueError(f"image_shape must be two ints >= 1 (H, W), got {image_shape!r}")
    if not _positive_int(supersample):
        raise ValueError(f"supersample must be an int >= 1, got {supersample!r}")

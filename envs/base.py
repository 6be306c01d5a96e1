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

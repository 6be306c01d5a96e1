"""The bundle: every trained part the planner needs, as parameters plus pure functions.

The planner depends only on this contract, so models can be swapped or replaced by stand-ins:

  propose_fn(params, rng, images [M, H, W, 3] f32 in [0, 1], goal_tokens [M, Lg] int32,
             temperature: float) -> action_tokens [M, La] int32          (VLM policy)
  video_fn(params, rng, first_frames [M, H, W, 3] f32, action_tokens [M, La] int32,
           num_steps: int (static), guidance: float) -> clips [M, S, H, W, 3] f32 in [0, 1]
                                                                          (video model; the S frames
                                                                           after the first)
  value_fn(params, images [M, H, W, 3] f32, goal_tokens [M, Lg] int32) -> f32 [M]
                                                                          (VLM value; higher is
                                                                           better: -steps_to_go)
  tokenizer.encode(list[str], max_len) -> int32 [B, L];  tokenizer.decode(int32 [B, L]) -> list[str]
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any


@dataclasses.dataclass(frozen=True)
class Bundle:
    """Parameters and pure, jit-able model functions for planning (see the module docstring)."""

    params: dict[str, Any]
    propose_fn: Callable | None
    video_fn: Callable | None
    value_fn: Callable | None
    tokenizer: Any
    goal_len: int
    image_shape: tuple[int, int]  # (H, W)
    clip_len: int  # S, frames generated after the first
    configs: dict[str, Any] = dataclasses.field(default_factory=dict)

    def validate(self, need_value: bool = True) -> Bundle:
        """Raises ValueError naming the first missing or malformed part; returns self.

        `need_value=False` accepts a bundle without a value model (planning without values)."""
        if self.propose_fn is None:
            raise ValueError("bundle has no VLM policy (propose_fn is None)")
        if self.video_fn is None:
            raise ValueError("bundle has no video model (video_fn is None)")
        if need_value and self.value_fn is None:
            raise ValueError("bundle has no VLM value (value_fn is None)")
        for name in ("propose_fn", "video_fn") + (("value_fn",) if need_value else ()):
            if not callable(getattr(self, name)):
                raise ValueError(f"bundle.{name} must be callable, got {type(getattr(self, name))}")
        if self.tokenizer is None:
            raise ValueError("bundle has no tokenizer (tokenizer is None)")
        for method in ("encode", "decode"):
            if not callable(getattr(self.tokenizer, method, None)):
                raise ValueError(f"bundle.tokenizer has no {method}() method")
        if not isinstance(self.params, dict):
            raise ValueError(f"bundle.params must be a dict pytree, got {type(self.params)}")
        if not (isinstance(self.goal_len, int) and self.goal_len >= 1):
            raise ValueError(f"bundle.goal_len must be a positive int, got {self.goal_len!r}")
        shape = tuple(self.image_shape)
        if len(shape) != 2 or not all(isinstance(s, int) and s >= 1 for s in shape):
            raise ValueError(
                f"bundle.image_shape must be (H, W) positive ints, got {self.image_shape!r}"
            )
        if not (isinstance(self.clip_len, int) and self.clip_len >= 1):
            raise ValueError(f"bundle.clip_len must be a positive int, got {self.clip_len!r}")
        return self
